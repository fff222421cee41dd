"""Sharded batches on 8 simulated CPU devices equal the unsharded ones.

The device count is fixed when jax starts, so the check runs in a subprocess with
XLA_FLAGS=--xla_force_host_platform_device_count=8 set before jax is imported.
"""

import json
import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent('''
    import json
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    import diffshade as ds
    from diffshade.fitting._demo_cases import gbuffer_batch_case

    out = {"devices": len(jax.devices())}
    mesh = Mesh(np.array(jax.devices()), ("batch",))

    # fit_batch: 6 problems over 8 devices (padded), shared start
    case = gbuffer_batch_case(12)
    render, free, p0 = case.render, case.free, case.p0
    kd, s, targets = case.targets(np.random.default_rng(0), 6)
    plain = ds.fit_batch(render, p0, targets, free=free)
    sharded = ds.fit_batch(render, p0, targets, free=free, mesh=mesh)
    out["batch_devices"] = sharded.devices
    out["batch_diff"] = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                            for a, b in [(plain.params[1].diffuse, sharded.params[1].diffuse),
                                         (plain.params[1].shininess, sharded.params[1].shininess),
                                         (plain.loss, sharded.loss),
                                         (plain.covariance, sharded.covariance),
                                         (plain.stderr[1].shininess, sharded.stderr[1].shininess)])
    out["batch_err"] = float(np.max(np.abs(np.asarray(sharded.params[1].shininess) - s)))
    # inputs already sharded along B select the mesh themselves
    t8 = np.concatenate([targets, targets[:2]])
    placed = jax.device_put(jnp.asarray(t8), NamedSharding(mesh, P("batch")))
    pre = ds.fit_batch(render, p0, placed, free=free)
    out["presharded_devices"] = pre.devices
    out["presharded_diff"] = float(np.max(np.abs(np.asarray(pre.params[1].shininess[:6])
                                                 - np.asarray(plain.params[1].shininess))))

    # fit_texels: a small sphere, chunks split over the 8 devices
    h = w = 12
    x = (np.arange(w) + 0.5) / w * 2 - 1
    gx, gy = np.meshgrid(x, -x)
    mask = gx**2 + gy**2 < 0.8
    n = np.stack([gx, gy, np.sqrt(np.maximum(1 - gx**2 - gy**2, 0))], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    pts = np.stack([gx, gy, 0 * gx], -1)
    mat = ds.Material(ambient=0.0, diffuse=np.stack([0.3 + 0.4 * (gx > 0), 0.5 + 0 * gx,
                                                     0.4 + 0.1 * gy], -1),
                      specular=0.4, shininess=20.0 + 10 * gx)
    lights = []
    for i in range(8):
        a, t = 2 * np.pi * i / 4 + 0.3 * (i >= 4), 0.35 if i < 4 else 0.9
        lights.append(ds.DirectionalLight(direction=(t * np.cos(a), t * np.sin(a), 1.0)))
    # one compiled shade for the 8 images (eagerly, each call would compile parts anew)
    shade = jax.jit(lambda lt: ds.shade(pts, n, lt, mat, global_ambient=0.0))
    imgs = np.stack([np.asarray(shade(lt)) for lt in lights])
    # the start (Woodham, no refinement rounds) is computed unsharded in both calls; only the
    # solver is split over the devices
    kw = dict(mask=mask, progress=False, chunk_size=64, refine_start=0)
    a = ds.fit_texels(imgs, lights, **kw)
    b = ds.fit_texels(imgs, lights, **kw, mesh=mesh)
    m = mask
    diff = lambda k: float(np.max(np.abs(getattr(a, k)[m] - getattr(b, k)[m])))
    out["texels_diff"] = max(diff(k) for k in ("diffuse", "normals", "loss"))
    out["texels_spec_rel"] = max(diff(k) / float(np.max(np.abs(getattr(a, k)[m])))
                                 for k in ("specular", "shininess"))
    out["texels_steps_equal"] = bool(np.array_equal(a.steps, b.steps))
    print("RESULT" + json.dumps(out))
''')


def test_sharded_equals_unsharded_on_8_cpu_devices():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8")
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")][-1]
    out = json.loads(line[len("RESULT"):])
    assert out["devices"] == 8
    assert out["batch_devices"] == 8 and out["presharded_devices"] == 8
    # the same arithmetic per problem; XLA may vectorize a batch of 1 and of 6 differently
    assert out["batch_diff"] < 1e-12, out
    assert out["presharded_diff"] < 1e-12, out
    assert out["batch_err"] < 1e-8
    # every texel takes the same steps; values agree to rounding, except that a weak highlight
    # (an ill-conditioned ks / shininess pair) can amplify ulp differences of the vectorized
    # arithmetic (batches of 8 per device against 64 in one)
    assert out["texels_steps_equal"], out
    assert out["texels_diff"] < 1e-9, out
    assert out["texels_spec_rel"] < 1e-3, out
