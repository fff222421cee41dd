"""Marching-cubes case table, constructed at import time (0.03-0.1 s on the CPU).

The table is not typed in: it is derived from the geometry of the unit cube.

Numbering (index coordinates, axis order = the volume's axis order 0, 1, 2):

* corner ``c`` in ``0..7`` sits at offset ``(c & 1, (c >> 1) & 1, (c >> 2) & 1)``;
* edge ``e = 4 * a + m`` runs along axis ``a``; ``m = o_u + 2 * o_v`` gives the offsets of the
  edge along the two other axes ``u < v``; it joins the corner with bit ``a`` clear to the one with
  bit ``a`` set;
* face ``f = 2 * a + side`` is the face of the cube where the offset along axis ``a`` equals
  ``side``.

A cell's *case* has bit ``c`` set when corner ``c`` is strictly above the level ("positive").
The *face word* has bit ``f`` set when face ``f`` is ambiguous (its two positive corners lie on
one diagonal, its two non-positive corners on the other) and the asymptotic decider says the
positive corners are connected across the face (the bilinear interpolant's saddle value is above
the level). Bits of unambiguous faces are ignored: all 64 words give the same triangles.

Construction, for every ``(case, face word)`` pair:

1. on each face, walk its corners counter-clockwise as seen from outside the cube; a face edge that
   goes from a positive to a non-positive corner starts a segment, one that goes from
   non-positive to positive ends one (the positive side lies on the segment's left, seen from
   outside). With two crossings the start joins the end; with four (an ambiguous face) each start
   joins the next end when the positive corners are connected, the previous end otherwise;
2. each crossed cube edge belongs to two faces, where it is once a start and once an end, so
   the segments chain into closed loops;
3. each loop of ``k`` edge points is triangulated into ``k - 2`` triangles by the split of
   least total diagonal length (between edge midpoints) among those with no diagonal joining two
   points of one cube face: such a chord would lie in the face, where the neighbouring cell may
   use the same chord, and the grid edge would then belong to four triangles. The few loops that
   cannot avoid one (8-, 9- and 12-point loops in cells with several ambiguous faces: 632 of
   the 16384 rows) become a fan of ``k`` triangles around a centre vertex (edge id 12), the mean
   of the loop's crossing points (``CENTER_MASK`` lists them);
4. triangles are wound so that the right-hand normal of ``(p0, p1, p2)`` in index coordinates
   points to the positive side.

Hence every cell's triangles form a surface whose boundary lies on the cube faces and is exactly
the union of the faces' marching-squares segments; neighbours compute the same segments on a
shared face (same four values, same rule), so the pieces stitch without cracks. Inside a cell each
loop becomes its own disk: interior ambiguities (the tunnels of MC33 cases 4, 6, 7, 10, 12, 13)
are not resolved, so such cells never contain a tunnel.
"""

from __future__ import annotations

import functools

import numpy as np

N_EDGES = 12
N_FACES = 6

CORNER_OFFSETS = np.array([[(c >> d) & 1 for d in range(3)] for c in range(8)], dtype=np.int64)


def _edge_corners() -> np.ndarray:
    """(12, 2) corners joined by each edge, low corner first."""
    out = np.zeros((N_EDGES, 2), dtype=np.int64)
    for a in range(3):
        u, v = [d for d in range(3) if d != a]
        for m in range(4):
            lo = ((m & 1) << u) | (((m >> 1) & 1) << v)
            out[4 * a + m] = (lo, lo | (1 << a))
    return out


EDGE_CORNERS = _edge_corners()
EDGE_AXIS = np.repeat(np.arange(3), 4)


def _edge_of(c0: int, c1: int) -> int:
    for e, (p, q) in enumerate(EDGE_CORNERS):
        if {p, q} == {c0, c1}:
            return e
    raise AssertionError((c0, c1))


def _face_corners() -> np.ndarray:
    """(6, 4) corners of each face, counter-clockwise seen from outside the cube."""
    out = np.zeros((N_FACES, 4), dtype=np.int64)
    for a in range(3):
        u, v = [d for d in range(3) if d != a]
        for side in range(2):
            base = side << a
            ring = [base, base | (1 << u), base | (1 << u) | (1 << v), base | (1 << v)]
            p = CORNER_OFFSETS[ring].astype(float)
            normal = np.cross(p[1] - p[0], p[2] - p[1])
            outward = np.zeros(3)
            outward[a] = 2 * side - 1
            if normal @ outward < 0:
                ring = ring[::-1]
            out[2 * a + side] = ring
    return out


FACE_CORNERS = _face_corners()
# (6, 4): the cube edge from FACE_CORNERS[f, i] to FACE_CORNERS[f, i + 1].
FACE_EDGES = np.array(
    [[_edge_of(FACE_CORNERS[f, i], FACE_CORNERS[f, (i + 1) % 4]) for i in range(4)]
     for f in range(N_FACES)],
    dtype=np.int64,
)
# bit f set when edge e lies on face f
_EDGE_FACES = [sum(1 << f for f in range(N_FACES) if e in FACE_EDGES[f]) for e in range(N_EDGES)]


def face_ambiguous(case: int, f: int) -> bool:
    """True when face ``f`` of a cell with this case is a saddle (checkerboard) face."""
    s = [(case >> c) & 1 for c in FACE_CORNERS[f]]
    return s[0] == s[2] and s[1] == s[3] and s[0] != s[1]


def face_segments(case: int, f: int, connected: bool) -> list[tuple[int, int]]:
    """Oriented marching-squares segments ``(start edge, end edge)`` on face ``f``.

    ``connected`` only matters on an ambiguous face: True joins the positive corners.
    """
    s = [(case >> c) & 1 for c in FACE_CORNERS[f]]
    starts = [i for i in range(4) if s[i] and not s[(i + 1) % 4]]
    ends = [i for i in range(4) if not s[i] and s[(i + 1) % 4]]
    if not starts:
        return []
    if len(starts) == 1:
        return [(int(FACE_EDGES[f, starts[0]]), int(FACE_EDGES[f, ends[0]]))]
    step = 1 if connected else -1
    return [(int(FACE_EDGES[f, i]), int(FACE_EDGES[f, (i + step) % 4])) for i in starts]


def cell_loops(case: int, word: int) -> list[list[int]]:
    """Closed loops of crossed edges for one cell, each in segment order."""
    nxt: dict[int, int] = {}
    for f in range(N_FACES):
        for a, b in face_segments(case, f, bool((word >> f) & 1)):
            assert a not in nxt
            nxt[a] = b
    loops = []
    seen: set[int] = set()
    for e0 in sorted(nxt):
        if e0 in seen:
            continue
        loop = [e0]
        seen.add(e0)
        e = nxt[e0]
        while e != e0:
            loop.append(e)
            seen.add(e)
            e = nxt[e]
        loops.append(loop)
    return loops


def _winding_sign() -> int:
    """+1 if fans of the segment-ordered loops already point to the positive side, else -1."""
    (loop,) = cell_loops(1, 0)  # corner 0 alone positive
    mid = {e: CORNER_OFFSETS[EDGE_CORNERS[e]].mean(0) for e in loop}
    n = np.cross(mid[loop[1]] - mid[loop[0]], mid[loop[2]] - mid[loop[0]])
    centre = np.mean([mid[e] for e in loop], axis=0)
    return 1 if n @ (CORNER_OFFSETS[0] - centre) > 0 else -1


def _cofacial(e0: int, e1: int) -> bool:
    """True when cube edges ``e0`` and ``e1`` lie on a common face."""
    return bool(_EDGE_FACES[e0] & _EDGE_FACES[e1])


_MID = CORNER_OFFSETS[EDGE_CORNERS].mean(1)  # (12, 3) edge midpoints
# cost of a diagonal between two edge points: its length, plus 1000 for a chord in a cube face
_CHORD_COST = [[float(np.linalg.norm(_MID[a] - _MID[b])) + (1000.0 if _cofacial(a, b) else 0.0)
                for b in range(N_EDGES)] for a in range(N_EDGES)]


@functools.cache
def _triangulate_cached(loop: tuple[int, ...]) -> tuple[tuple[int, int, int], ...]:
    return tuple(_triangulate(list(loop)))


def _triangulate(loop: list[int]) -> list[tuple[int, int, int]]:
    """Triangulate a loop of crossed edges (a polygon with ``k`` corners) into ``k - 2`` triangles.

    A diagonal joining two points on one cube face would lie in that face, where the neighbour
    cell may use the same chord: the shared grid edge would then belong to four triangles. Such
    diagonals cost 1000 each; otherwise the total diagonal length (between edge midpoints) is
    minimised, which gives the well-shaped splits (dynamic programming over sub-polygons).
    """
    k = len(loop)
    if k == 3:
        return [tuple(loop)]

    def cost(i: int, j: int) -> float:
        if (j - i) % k in (1, k - 1):
            return 0.0
        return _CHORD_COST[loop[i]][loop[j]]

    best: dict[tuple[int, int], tuple[float, int]] = {}
    for span in range(2, k):
        for i in range(k - span):
            j = i + span
            opts = []
            for m in range(i + 1, j):
                c = cost(i, m) + cost(m, j)
                c += best[(i, m)][0] if m - i >= 2 else 0.0
                c += best[(m, j)][0] if j - m >= 2 else 0.0
                opts.append((c, m))
            best[(i, j)] = min(opts)
    out = []

    def emit(i: int, j: int) -> None:
        if j - i < 2:
            return
        m = best[(i, j)][1]
        out.append((loop[i], loop[m], loop[j]))
        emit(i, m)
        emit(m, j)

    emit(0, k - 1)
    return out


def _chord_count(loop: list[int], tris: list[tuple[int, int, int]]) -> int:
    """Number of triangle edges of ``tris`` that are chords lying in a cube face."""
    k = len(loop)
    adjacent = {frozenset((loop[i], loop[(i + 1) % k])) for i in range(k)}
    n = 0
    for t in tris:
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            if frozenset((a, b)) not in adjacent and _cofacial(a, b):
                n += 1
    return n


def cell_triangles(case: int, word: int) -> tuple[list[tuple[int, int, int]], int]:
    """Triangles for one cell, wound towards the positive side, and the centre-vertex edge mask.

    Entries are edge ids, or ``CENTER`` (12) for a vertex at the mean of the crossing points of
    the edges in the returned 12-bit mask. The centre is used only for the (rare) loops that no
    triangulation can split without a chord in a face (8-, 9- and 12-point loops around several
    ambiguous faces): they become a fan around the centre.
    """
    flip = _WINDING < 0
    tris = []
    center_mask = 0
    for loop in cell_loops(case, word):
        lt = list(_triangulate_cached(tuple(loop)))
        if _chord_count(loop, lt):
            assert center_mask == 0  # at most one such loop per cell
            center_mask = sum(1 << e for e in loop)
            k = len(loop)
            lt = [(CENTER, loop[i], loop[(i + 1) % k]) for i in range(k)]
        for t in lt:
            tris.append((t[0], t[2], t[1]) if flip else t)
    return tris, center_mask


CENTER = 12
_WINDING = _winding_sign()


def build_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(tris, ntri, center_mask)`` over the 16384 rows ``case * 64 + word``.

    tris: (16384, MAX_TRIS, 3) int8 edge ids (12 = centre vertex, -1 = padding);
    ntri: (16384,) int8 triangle count; center_mask: (16384,) int16 edges averaged into the
    centre vertex (0 when the row has none).
    """
    amb_mask = np.zeros(256, dtype=np.int64)
    uid = np.full((256, 64), -1, dtype=np.int64)
    uniq = []
    for case in range(256):
        amb_mask[case] = sum(1 << f for f in range(N_FACES) if face_ambiguous(case, f))
        for word in range(64):
            if word & ~amb_mask[case]:
                continue  # only the ambiguous faces' bits matter
            uid[case, word] = len(uniq)
            uniq.append(cell_triangles(case, word))
    max_tris = max(len(r[0]) for r in uniq)
    u_tris = np.full((len(uniq), max_tris, 3), -1, dtype=np.int8)
    u_ntri = np.array([len(r[0]) for r in uniq], dtype=np.int8)
    u_center = np.array([r[1] for r in uniq], dtype=np.int16)
    for i, (r, _) in enumerate(uniq):
        if r:
            u_tris[i, : len(r)] = r
    case = np.arange(256 * 64) >> 6
    word = np.arange(256 * 64) & 63
    row_uid = uid[case, word & amb_mask[case]]
    return u_tris[row_uid], u_ntri[row_uid], u_center[row_uid]


TRIS, NTRI, CENTER_MASK = build_table()
MAX_TRIS = TRIS.shape[1]
