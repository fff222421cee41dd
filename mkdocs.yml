site_name: diffshade
site_description: Exact, fast and differentiable classic shading and isosurfaces on JAX
docs_dir: docs
site_dir: site
strict: true
validation:             # under strict, a link to a missing page or heading fails the build
  links:
    anchors: warn

theme:
  name: material
  font: false          # the system's fonts: the site works offline (no font downloads)
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    scheme: default

hooks:
  - docs/hooks.py

plugins:
  - search
  - mkdocs-jupyter:
      include: ["notebooks/*.ipynb"]
      # the notebooks store their outputs (`python docs/hooks.py --execute-notebooks`, about
      # 2 min; tests/test_docs.py checks they are current): executing them here would add those
      # minutes to every build, and the test suite already runs them under nbmake
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            docstring_options:
              # several parameters share one entry ("rtol, atol: ..."), and types live in the
              # signatures (jaxtyping shapes), so neither is worth a warning
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            members_order: source
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            filters: ["!^_"]

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight

exclude_docs: |
  /hooks.py

nav:
  - Home: index.md
  - Guide:
      - Conventions: conventions.md
      - The lighting equation: lighting.md
      - Meshes, the rasterizer and render(): rendering.md
      - Contours and isosurfaces: contours-and-isosurfaces.md
      - Compatibility with scikit-image: skimage-compatibility.md
      - Fitting lights and materials: fitting.md
      - Fitting real images: fitting-real-images.md
      - Datasets: datasets.md
      - Scale: scale.md
      # objects-and-poses.md (antialiased edges, poses, multi-object scenes) goes here
  - Command line: cli.md
  - Scene files: scene-files.md
  - Benchmarks: benchmarks.md
  - How it is tested: testing.md
  - Layout: layout.md
  - Notebooks:
      - Lighting: notebooks/01_lighting.ipynb
      - Rendering: notebooks/02_rendering.ipynb
      - Contours: notebooks/03_contours.ipynb
      - Fitting: notebooks/04_fitting.ipynb
      - Isosurfaces: notebooks/05_isosurfaces.ipynb
  - API reference:
      - Shading: api/shading.md
      - Geometry: api/geometry.md
      - Cameras, scenes, rendering: api/raster.md
      - Contours and isosurfaces: api/iso.md
      - Fitting: api/fitting.md
      - Files and images: api/files.md
      - Plot helpers: plot.md
