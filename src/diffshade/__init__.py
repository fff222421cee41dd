"""diffshade: exact, differentiable classic shading and isosurfaces on JAX."""
