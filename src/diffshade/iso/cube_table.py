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


# ----------------------------------------------------------------------------------------------
# the three methods: "asymptotic" (above), "lewiner" (MC33) and "lorensen" (classic)
#
# A row of a method's table is ``key * 2 + tunnel`` with ``key = case * 64 + word`` as above and
# ``tunnel`` the result of the cell's interior test (0 where the row has none). 32768 rows.

METHODS = ("lewiner", "lorensen", "asymptotic")


def _popcount(x: int) -> int:
    return bin(x).count("1")


_CORNER_NEIGHBOURS = [[c ^ (1 << d) for d in range(3)] for c in range(8)]


def base_case(case: int) -> int:
    """The Lorensen-Cline / MC33 base case (0..14) of a sign case, up to rotation, reflection
    and complement (11 and 14, mirror images of each other, are both reported as 11)."""
    k = _popcount(case)
    marked = case if k <= 4 else 255 - case
    k = min(k, 8 - k)
    cs = [c for c in range(8) if (marked >> c) & 1]
    edges = [(a, b) for a in cs for b in _CORNER_NEIGHBOURS[a] if b in cs and a < b]
    amb = sum(face_ambiguous(case, f) for f in range(N_FACES))
    if k <= 1:
        return k
    if k == 2:
        return 2 if edges else (3 if amb == 1 else 4)
    if k == 3:
        return {2: 5, 1: 6, 0: 7}[len(edges)]
    deg = [sum(c in e for e in edges) for c in cs]
    if len(edges) == 4:
        return 8
    if len(edges) == 3:
        return 9 if max(deg) == 3 else 11
    if len(edges) == 2:
        return 12 if max(deg) == 2 else 10
    return 13


def _corner_regions(case: int, word: int) -> list[int]:
    """Label of each corner's region on the cube's surface: same-sign corners joined by a cube
    edge, or by the diagonal of a face where that sign is joined (word bit set: positives)."""
    lab = list(range(8))

    def find(x):
        while lab[x] != x:
            lab[x] = lab[lab[x]]
            x = lab[x]
        return x

    def union(a, b):
        lab[find(a)] = find(b)

    pos = [(case >> c) & 1 for c in range(8)]
    for c in range(8):
        for d in _CORNER_NEIGHBOURS[c]:
            if pos[c] == pos[d]:
                union(c, d)
    for f in range(N_FACES):
        if face_ambiguous(case, f):
            ring = FACE_CORNERS[f]
            joined_sign = (word >> f) & 1
            for i in (0, 1):
                if pos[ring[i]] == joined_sign:
                    union(ring[i], ring[i + 2])
    return [find(c) for c in range(8)]


def _loop_sides(case: int, word: int, loop: list[int]) -> tuple[int, int]:
    """(positive region, non-positive region) bordered by a loop of crossed edges."""
    reg = _corner_regions(case, word)
    p, q = EDGE_CORNERS[loop[0]]
    if (case >> p) & 1:
        return reg[p], reg[q]
    return reg[q], reg[p]


def tunnel_candidates(case: int, word: int) -> list[tuple[int, int, int]]:
    """Pairs of loops ``(i, j, sign)`` that a tube could join inside the cell.

    A tube joining loops ``i`` and ``j`` merges two regions of sign ``sign`` (1: positive,
    0: non-positive) that lie on the same side of both loops, and keeps the region of the other
    sign, which both loops must border, connected.
    """
    loops = cell_loops(case, word)
    sides = [_loop_sides(case, word, lp) for lp in loops]
    out = []
    for i in range(len(loops)):
        for j in range(i + 1, len(loops)):
            for s in (1, 0):
                mine = 0 if s else 1  # index into (positive, non-positive)
                other = 1 - mine
                if sides[i][mine] != sides[j][mine] and sides[i][other] == sides[j][other]:
                    out.append((i, j, s))
    return out


def _mc33_tunnel(case: int, word: int) -> tuple[int, int, int] | None:
    """The MC33 (Lewiner et al. 2003) interior ambiguity of a (case, word) row, if any.

    MC33 tests the cell's interior only in the subcases where the trilinear interpolant may
    hold a tunnel: 4 (always), 6.1 (the face separates the minority corners), 7.4 (all three
    faces join the minority corners; the tube joins the majority corners), 10.1 and 12.1 (both
    ambiguous faces separate one sign), 13.5 (three faces around one corner decided alike,
    the loop around the other isolated corner joins the hexagon).
    """
    bc = base_case(case)
    if bc not in (4, 6, 7, 10, 12, 13):
        return None
    cands = tunnel_candidates(case, word)
    if not cands:
        return None
    minority = 1 if _popcount(case) < 4 else 0
    loops = cell_loops(case, word)
    sizes = sorted(len(lp) for lp in loops)
    if bc in (4, 6):
        cands = [c for c in cands if c[2] == minority]
    elif bc == 7:
        if len(loops) != 2:
            return None
        cands = [c for c in cands if c[2] != minority]
    elif bc in (10, 12):
        if len(loops) != 2:
            return None
        cands = [c for c in cands if c[2] == 1]  # MC33 10.1, 12.1: tubes of positive values
    elif bc == 13:
        if sizes != [3, 3, 6]:
            return None
        small = [i for i, lp in enumerate(loops) if len(lp) == 3]
        signs = [_loop_sides(case, word, loops[i]) for i in small]
        tiny_pos = [i for i, (p, n) in zip(small, signs, strict=True)
                    if sum(1 for c in range(8) if _corner_regions(case, word)[c] == p) == 1]
        if len(tiny_pos) != 1:  # 13.2: both small loops cut off corners of one sign
            return None
        cands = [c for c in cands if c[2] == 1 and tiny_pos[0] in c[:2]]
    if len(cands) != 1:
        return None
    return cands[0]


def _orient(tris: list[tuple[int, int, int]], loops: list[list[int]]):
    """Orient unordered triangles so that each loop edge ``l[k] -> l[k+1]`` appears as such and
    every interior edge once in each direction; None if impossible."""
    want = {}
    for lp in loops:
        for k in range(len(lp)):
            want[(lp[k], lp[(k + 1) % len(lp)])] = True
    out: list[tuple[int, int, int] | None] = [None] * len(tris)
    edge_tris: dict[frozenset, list[int]] = {}
    for i, t in enumerate(tris):
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            edge_tris.setdefault(frozenset((a, b)), []).append(i)

    def directed(t):
        return {(t[0], t[1]), (t[1], t[2]), (t[2], t[0])}

    todo = []
    for i, t in enumerate(tris):
        if out[i] is None:
            for cand in (t, (t[0], t[2], t[1])):
                if directed(cand) & set(want):
                    out[i] = cand
                    todo.append(i)
                    break
        while todo:
            j = todo.pop()
            for a, b in directed(out[j]):
                for k in edge_tris[frozenset((a, b))]:
                    if k == j:
                        continue
                    t2 = tris[k]
                    fix = t2 if (b, a) in directed(t2) else (t2[0], t2[2], t2[1])
                    if out[k] is None:
                        out[k] = fix
                        todo.append(k)
                    elif out[k] != fix:
                        return None
    if any(o is None for o in out):
        return None
    seen = set()
    for o in out:
        for e in directed(o):
            if e in seen:
                return None
            seen.add(e)
    if any(e not in seen or e[::-1] in seen for e in want):
        return None
    return out


def _tube(a_loop: list[int], b_loop: list[int], centre: bool) -> list[tuple[int, int, int]]:
    """Triangles of a tube joining two loops (``p + q`` triangles, or ``p + q + 2`` around a
    centre vertex), of least total chord cost; oriented as the loops (see `_orient`)."""
    p, q = len(a_loop), len(b_loop)
    best = None
    for rb in (b_loop, b_loop[::-1]):
        for off in range(q):
            bb = rb[off:] + rb[:off]
            for ia in range(p):
                aa = a_loop[ia:] + a_loop[:ia]
                if centre:
                    # fan around the centre over the ring (A path, rung aa[-1]-bb[0], B path,
                    # rung bb[-1]-aa[0]) and a quad closing the gap edges aa[-1]-aa[0] and
                    # bb[-1]-bb[0], split along aa[-1]-bb[-1]
                    ring = aa + bb
                    tris = [(CENTER, ring[k], ring[(k + 1) % len(ring)])
                            for k in range(len(ring))]
                    tris += [(aa[0], aa[-1], bb[-1]), (aa[-1], bb[0], bb[-1])]
                    cost = (_CHORD_COST[aa[-1]][bb[0]] + _CHORD_COST[bb[-1]][aa[0]]
                            + _CHORD_COST[aa[-1]][bb[-1]])
                else:
                    # strip: dynamic programming over the merge of A (aa, closed) and B (bb)
                    tris, cost = _strip(aa + aa[:1], bb + bb[:1])
                if best is not None and cost >= best[0]:
                    continue
                oriented = _orient(tris, [a_loop, b_loop])
                if oriented is not None and _is_annulus(oriented, a_loop, b_loop):
                    best = (cost, oriented)
    assert best is not None, (a_loop, b_loop, centre)
    return best[1]


def _strip(aa: list[int], bb: list[int]) -> tuple[list[tuple[int, int, int]], float]:
    """Least-cost triangle strip between paths ``aa`` and ``bb`` (first rung aa[0]-bb[0], last
    rung aa[-1]-bb[-1]); cost = sum of the interior rungs' chord costs."""
    n, m = len(aa), len(bb)
    inf = float("inf")
    cost = [[inf] * m for _ in range(n)]
    back = [[None] * m for _ in range(n)]
    cost[0][0] = 0.0
    for i in range(n):
        for j in range(m):
            if i == 0 and j == 0:
                continue
            rung = _CHORD_COST[aa[i]][bb[j]] if (i, j) != (n - 1, m - 1) else 0.0
            if i > 0 and cost[i - 1][j] + rung < cost[i][j]:
                cost[i][j] = cost[i - 1][j] + rung
                back[i][j] = (i - 1, j, (aa[i - 1], aa[i], bb[j]))
            if j > 0 and cost[i][j - 1] + rung < cost[i][j]:
                cost[i][j] = cost[i][j - 1] + rung
                back[i][j] = (i, j - 1, (bb[j - 1], bb[j], aa[i]))
    tris = []
    i, j = n - 1, m - 1
    while (i, j) != (0, 0):
        pi, pj, t = back[i][j]
        tris.append(t)
        i, j = pi, pj
    return tris[::-1], cost[n - 1][m - 1] + _CHORD_COST[aa[0]][bb[0]]


def _is_annulus(tris, a_loop, b_loop) -> bool:
    """Every vertex's triangles form one fan (no pinch), boundary = the two loops."""
    verts = {v for t in tris for v in t}
    e = len({frozenset(x) for t in tris for x in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))})
    return len(verts) - e + len(tris) == 0 and len(set(a_loop) | set(b_loop)) == len(
        verts - {CENTER})


def _disk(loop: list[int], centre: bool, avoid_chords: bool):
    """Triangles of a disk spanning one loop (a centre fan, or ``k - 2`` triangles)."""
    k = len(loop)
    if centre:
        return [(CENTER, loop[i], loop[(i + 1) % k]) for i in range(k)], True
    lt = list(_triangulate_cached(tuple(loop)))
    if avoid_chords and _chord_count(loop, lt):
        return [(CENTER, loop[i], loop[(i + 1) % k]) for i in range(k)], True
    return lt, False


def method_triangles(method: str, case: int, word: int, tunnel: bool):
    """Triangles of one row of a method's table (wound towards the positive side), and the
    centre-vertex edge mask (``asymptotic``: edges averaged into the centre; ``lewiner``: 4095
    marks Lewiner's centre, a weighted mean of the 8 corners; 0: no centre)."""
    if method == "asymptotic":
        return cell_triangles(case, word)
    if method == "lorensen":
        # Lorensen-Cline as scikit-image's classic table: every ambiguous face separates its
        # positive corners (a fixed choice, so neighbours agree); no interior test, no extra
        # vertex
        word = 0
        tris = []
        for loop in cell_loops(case, word):
            tris += _disk(loop, False, False)[0]
        return _wind(tris), 0
    loops = cell_loops(case, word)
    pair = _mc33_tunnel(case, word) if tunnel else None
    tris: list[tuple[int, int, int]] = []
    centre = False
    skip = set()
    if pair is not None:
        i, j, _ = pair
        sizes = sorted((len(loops[i]), len(loops[j])))
        c = sizes == [3, 4]  # MC33 6.1.2: the tube passes through the centre vertex
        tris += _tube(loops[i], loops[j], c)
        centre |= c
        skip = {i, j}
    for n, loop in enumerate(loops):
        if n in skip:
            continue
        lt, c = _disk(loop, len(loop) >= 8, False)  # MC33: 8-, 9-, 12-gons around the centre
        tris += lt
        centre |= c
    return _wind(tris), (4095 if centre else 0)


def _wind(tris):
    if _WINDING < 0:
        return [(t[0], t[2], t[1]) for t in tris]
    return list(tris)


def interior_test(case: int, word: int) -> tuple[int, int, int]:
    """MC33's interior test of a (case, word) row: ``(kind, edge, sign)``.

    kind 0: none. kind 1 (cases 4 and 10): the slice normal to axis 0 at the ``t`` where
    ``A C - B D`` of the slice's bilinear corners ``A, B, C, D`` is extremal (none if ``t`` is
    outside [0, 1]). kind 2 (cases 6, 7, 12, 13): the slice through the crossing point on cube
    edge ``edge``, normal to it; the crossing point counts as non-negative. The test passes
    when the slice's non-negative region joins two opposite corners of the slice; the tube
    (of sign ``sign``: 1 positive, 0 non-positive) is built when the test passes for
    ``sign = 1`` and when it fails for ``sign = 0``.
    """
    pair = _mc33_tunnel(case, word)
    if pair is None:
        return 0, -1, 0
    i, j, s = pair
    if base_case(case) in (4, 10):
        return 1, -1, s
    loops = cell_loops(case, word)
    small = loops[i] if len(loops[i]) <= len(loops[j]) else loops[j]
    pos = [(case >> c) & 1 for c in range(8)]
    for e in sorted(small):
        a = EDGE_AXIS[e]
        others = [x for x in range(N_EDGES) if EDGE_AXIS[x] == a and x != e]
        sure = sum(pos[EDGE_CORNERS[x][0]] and pos[EDGE_CORNERS[x][1]] for x in others)
        maybe = sum(pos[EDGE_CORNERS[x][0]] != pos[EDGE_CORNERS[x][1]] for x in others)
        if sure < 2 and sure + maybe >= 2:
            return 2, e, s
    return 2, int(sorted(small)[0]), s


# ----------------------------------------------------------------------------------------------
# scikit-image's decisions at exact ties, probed as a black box (single-cube volumes run through
# ``skimage.measure.marching_cubes`` 0.26 and matched against the rows of this table; see
# ``tests/test_skimage_cubes.py``, which re-probes them). Everything else in this module is
# constructed from the geometry.

# (case, face, corner): on an ambiguous face of ``case`` (method "lewiner"), a sample exactly at
# the level at ``corner`` (a non-positive corner of ``face``) makes scikit-image separate the
# face's positive corners, although the bilinear saddle joins them (the saddle value is above
# the level). All other zero corners leave the saddle's decision. Only the triples of MC33
# cases 3, 6 and 7 are kept: those probed in cases 12 and 13 do not hold for other values of
# the cell (the interior test, itself at a tie, decides there).
LEWINER_ZERO_SEPARATES = (
    (61, 1, 1), (62, 0, 0), (94, 2, 0), (103, 5, 4), (107, 0, 4), (107, 5, 4),
    (109, 1, 1), (109, 2, 1), (109, 2, 4), (109, 5, 4), (110, 5, 4), (111, 5, 4), (121, 1, 1),
    (121, 3, 2), (121, 4, 1), (121, 4, 2), (124, 1, 1), (125, 1, 1),
    (151, 3, 6), (151, 5, 6), (158, 0, 0), (158, 2, 0), (167, 3, 6), (181, 3, 6), (182, 0, 0),
    (182, 0, 6), (182, 3, 6), (182, 4, 0), (183, 3, 6), (185, 4, 2), (188, 0, 0), (190, 0, 0),
    (214, 2, 0), (214, 4, 0), (217, 4, 2), (218, 2, 0), (222, 2, 0), (233, 0, 2), (233, 4, 2),
    (249, 4, 2),
)

# (case, face word) -> edge: the reference edge of the kind-2 interior test where the rule of
# `interior_test` picks one that decides exact ties (a slice corner exactly at 0) otherwise
# than scikit-image (probed on all integer cubes with values 0..3 at level 1.5).
LEWINER_REFERENCE_EDGES = {(146, 38): 7, (22, 21): 8, (97, 37): 6, (41, 22): 9,
                           (227, 1): 8, (211, 2): 9}


def zero_rule_table() -> np.ndarray:
    """(256,) int32: bit ``4 f + p`` set when a sample at the level at corner
    ``FACE_CORNERS[f][p]`` separates face ``f`` of the case (`LEWINER_ZERO_SEPARATES`)."""
    out = np.zeros(256, np.int32)
    for case, f, c in LEWINER_ZERO_SEPARATES:
        out[case] |= 1 << (4 * f + list(FACE_CORNERS[f]).index(c))
    return out


class MethodTable:
    """A method's table: ``tris`` (32768, MAX, 3) int8 edge ids (12 = centre, -1 = padding),
    ``ntri`` (32768,) int8, ``center`` (32768,) int16 (see `method_triangles`), ``test``
    (16384, 3) int8 ``(kind, edge, sign)`` per key (see `interior_test`)."""

    def __init__(self, method: str):
        rows = {}
        tris_rows = []
        for key in range(256 * 64):
            case, word = key >> 6, key & 63
            amb = sum(1 << f for f in range(N_FACES) if face_ambiguous(case, f))
            canon = (case, word & amb)
            for tunnel in (0, 1):
                r = rows.get((canon, tunnel))
                if r is None:
                    r = method_triangles(method, case, word & amb, bool(tunnel))
                    rows[(canon, tunnel)] = r
                tris_rows.append(r)
        mx = max(len(r[0]) for r in tris_rows)
        self.tris = np.full((len(tris_rows), mx, 3), -1, np.int8)
        self.ntri = np.array([len(r[0]) for r in tris_rows], np.int8)
        self.center = np.array([r[1] for r in tris_rows], np.int16)
        for n, (r, _) in enumerate(tris_rows):
            if r:
                self.tris[n, : len(r)] = r
        self.test = np.zeros((256 * 64, 3), np.int8)
        if method == "lewiner":
            cache = {}
            for key in range(256 * 64):
                case, word = key >> 6, key & 63
                amb = sum(1 << f for f in range(N_FACES) if face_ambiguous(case, f))
                canon = (case, word & amb)
                if canon not in cache:
                    cache[canon] = interior_test(*canon)
                    if canon in LEWINER_REFERENCE_EDGES and cache[canon][0] == 2:
                        cache[canon] = (2, LEWINER_REFERENCE_EDGES[canon], cache[canon][2])
                self.test[key] = cache[canon]
        self.max_tris = mx


@functools.cache
def method_table(method: str) -> MethodTable:
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS}, got {method!r}")
    return MethodTable(method)
