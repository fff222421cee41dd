"""An independent float64 NumPy transcription of the OpenGL 2.1 fixed-function lighting equation.

Written from the specification (section 2.14.1, "Lighting"), one point and one light at a time, with
plain Python control flow, so that it shares no code and no structure with diffshade.lighting. Used
as the reference in tests/test_lighting.py.

Lights are given as dicts: {"kind": "point"|"directional"|"spot", "position" or "direction",
"ambient", "diffuse", "specular", "attenuation", "spot_direction", "cutoff", "exponent"}.
"""

from __future__ import annotations

import math

import numpy as np


def _unit(v):
    n = math.sqrt(float(v @ v))
    return v / n if n > 0 else np.zeros(3)


def shade_point(p, n, lights, mat, *, model="blinn", global_ambient=(0.2, 0.2, 0.2),
                local_viewer=False, eye=(0.0, 0.0, 0.0), two_sided=False):
    p = np.asarray(p, float)
    n = _unit(np.asarray(n, float))
    eye = np.asarray(eye, float)
    v = _unit(eye - p) if local_viewer else np.array([0.0, 0.0, 1.0])
    if two_sided and n @ v < 0:
        n = -n
    ka, kd, ks = (np.asarray(mat[k], float) for k in ("ambient", "diffuse", "specular"))
    color = np.asarray(mat["emission"], float) + ka * np.asarray(global_ambient, float)
    for light in lights:
        if light["kind"] == "directional":
            l = _unit(np.asarray(light["direction"], float))
            att = 1.0
        else:
            to_light = np.asarray(light["position"], float) - p
            d = math.sqrt(float(to_light @ to_light))
            l = to_light / d if d > 0 else np.zeros(3)
            kc, kl, kq = light["attenuation"]
            att = 1.0 / (kc + kl * d + kq * d * d)
        spot = 1.0
        if light["kind"] == "spot" and light["cutoff"] != 180.0:
            s = _unit(np.asarray(light["spot_direction"], float))
            c = float(-l @ s)
            if c >= math.cos(math.radians(light["cutoff"])):
                spot = max(c, 0.0) ** light["exponent"]
            else:
                spot = 0.0
        n_dot_l = float(n @ l)
        if model == "blinn":
            h = _unit(l + v)
            base = max(float(n @ h), 0.0)
        else:
            r = 2.0 * n_dot_l * n - l
            base = max(float(v @ r), 0.0)
        f = 1.0 if n_dot_l > 0 else 0.0
        spec = f * base ** mat["shininess"]  # Python's 0.0 ** 0 == 1.0, like C's pow
        term = (ka * np.asarray(light["ambient"], float)
                + max(n_dot_l, 0.0) * kd * np.asarray(light["diffuse"], float)
                + spec * ks * np.asarray(light["specular"], float))
        color = color + att * spot * term
    return color
