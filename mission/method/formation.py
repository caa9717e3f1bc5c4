"""Formation geometry: slot offsets per shape, rigid edge sets, desired distances, reconfiguration.

ENU metres. Offsets are (N, 3) with the centroid at the origin.

Rigidity in 3D (what `auto_rigid_edges` builds and what it verifies):
- The edge set is a 3D Henneberg (vertex-addition) construction: a triangle, then every further
  vertex joined to 3 earlier, non-collinear vertices (the nearest ones). That gives exactly 3n - 6
  edges and is *generically* rigid in 3D by construction (vertex addition preserves generic rigidity).
- For a non-planar formation we verify infinitesimal rigidity: rank(R(p)) == 3n - 6.
- A planar formation (every slot at one altitude, the usual case) can never be infinitesimally
  rigid in 3D: moving each vertex out of the plane is a first-order flex of any edge set, so
  rank(R(p)) <= 2n - 3. What we verify instead is (a) planar infinitesimal rigidity,
  rank(R(p)) == 2n - 3, and (b) generic 3D rigidity of the graph, rank == 3n - 6 at a deterministic
  small out-of-plane perturbation of p. Together they rule out finite folding motions (each vertex
  is pinned by 3 non-collinear neighbours up to a mirror image, which coincides with itself in the
  plane); out-of-plane deviations are resisted only at second order. A 2n - 3 edge set passes (a)
  but fails (b): it folds freely about its diagonals.
"""
from __future__ import annotations

import numpy as np

SHAPES = ("triangle", "line", "grid", "polygon", "circle", "explicit")
EDGE_MODES = ("auto-rigid", "all-pairs", "explicit")
# Above this many vehicles the dense SVD is slow and loses the rank numerically (the smallest
# singular values of long triangle chains approach round-off); the construction is rigid anyway.
RANK_CHECK_MAX_N = 150

# The paper's triangle: A(0,4,0), B(4,4,0), C(4,0,0) at spacing 4 m.
_PAPER_TRIANGLE = np.array([[0.0, 4.0, 0.0], [4.0, 4.0, 0.0], [4.0, 0.0, 0.0]])


def slot_offsets(shape: str, n: int, spacing: float, explicit: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) ENU offsets of each slot from the formation centroid (centroid at the origin).

    triangle: the paper's A, B, C scaled by spacing/4 (n must be 3); line: along east, `spacing`
    apart; grid: row-major, ceil(sqrt(n)) columns, `spacing` apart; polygon/circle: regular n-gon
    with side length `spacing`; explicit: the given (n, 3) offsets re-centred.
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"formation count must be a positive integer, got {n!r}")
    if not np.isfinite(spacing) or spacing <= 0:
        raise ValueError(f"formation spacing_m must be > 0, got {spacing!r}")
    if shape == "triangle":
        if n != 3:
            raise ValueError(f"formation shape 'triangle' needs 3 vehicles, got count={n}")
        pts = _PAPER_TRIANGLE * (spacing / 4.0)
    elif shape == "line":
        pts = np.zeros((n, 3))
        pts[:, 0] = np.arange(n) * spacing
    elif shape == "grid":
        cols = int(np.ceil(np.sqrt(n)))
        idx = np.arange(n)
        pts = np.stack([(idx % cols) * spacing, (idx // cols) * spacing, np.zeros(n)], axis=1)
    elif shape in ("polygon", "circle"):
        if n < 3:
            raise ValueError(f"formation shape {shape!r} needs at least 3 vehicles, got count={n}")
        radius = spacing / (2.0 * np.sin(np.pi / n))
        ang = np.pi / 2 + 2 * np.pi * np.arange(n) / n
        pts = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(n)], axis=1)
    elif shape == "explicit":
        if explicit is None:
            raise ValueError("formation shape 'explicit' needs explicit offsets")
        pts = np.asarray(explicit, dtype=float)
        if pts.shape != (n, 3) or not np.all(np.isfinite(pts)):
            raise ValueError(f"formation offsets must be finite ({n}, 3), got shape {pts.shape}")
    else:
        raise ValueError(f"unknown formation shape {shape!r}; expected one of {SHAPES}")
    return pts - pts.mean(axis=0)


def desired_distances(offsets: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(E,) desired edge lengths d*_ij from the slot offsets."""
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    return np.linalg.norm(offsets[edges[:, 0]] - offsets[edges[:, 1]], axis=1)


def rigidity_matrix(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Dense (E, 3N) rigidity matrix: row e has p_i - p_j at i and p_j - p_i at j."""
    points = np.asarray(points, dtype=float)
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    n = points.shape[0]
    r = np.zeros((edges.shape[0], 3 * n))
    diff = points[edges[:, 0]] - points[edges[:, 1]]
    rows = np.arange(edges.shape[0])
    for k in range(3):
        r[rows, 3 * edges[:, 0] + k] = diff[:, k]
        r[rows, 3 * edges[:, 1] + k] = -diff[:, k]
    return r


def rigidity_rank(points: np.ndarray, edges: np.ndarray) -> int:
    """Rank of the rigidity matrix at `points` (3n - 6 = infinitesimally rigid in 3D, n >= 3)."""
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    if edges.shape[0] == 0:
        return 0
    # numpy's default tolerance (s_max * max(E, 3N) * eps) scales with the problem size
    return int(np.linalg.matrix_rank(rigidity_matrix(points, edges)))


def is_planar(points: np.ndarray, tol: float = 1e-9) -> bool:
    """True if all points lie on one plane (or line)."""
    c = np.asarray(points, dtype=float) - np.mean(points, axis=0)
    if c.shape[0] < 4:
        return True
    s = np.linalg.svd(c, compute_uv=False)
    return bool(s[2] <= tol * max(s[0], 1.0))


def generic_perturbation(points: np.ndarray, scale: float = 0.05) -> np.ndarray:
    """Deterministic small perturbation used to test the graph's generic rigidity."""
    points = np.asarray(points, dtype=float)
    extent = max(float(np.ptp(points, axis=0).max()), 1.0)
    rng = np.random.default_rng(12345)
    return points + scale * extent * rng.standard_normal(points.shape)


def rigidity_report(points: np.ndarray, edges: np.ndarray) -> dict:
    """What `auto_rigid_edges` verifies (see module docstring): ranks and the verdict."""
    points = np.asarray(points, dtype=float)
    n = points.shape[0]
    need3 = max(3 * n - 6, 0) if n >= 3 else (1 if n == 2 else 0)
    rank = rigidity_rank(points, edges)
    generic = rigidity_rank(generic_perturbation(points), edges)
    planar = is_planar(points)
    if n < 3:
        rigid = rank >= need3
    elif planar:
        rigid = rank >= 2 * n - 3 and generic >= need3
    else:
        rigid = rank >= need3
    return dict(n=n, edges=int(np.asarray(edges).reshape(-1, 2).shape[0]), rank=rank,
                generic_rank=generic, planar=planar, required_rank_3d=need3, rigid=bool(rigid))


def _collinear(a: np.ndarray, b: np.ndarray, c: np.ndarray, tol: float) -> bool:
    return float(np.linalg.norm(np.cross(b - a, c - a))) <= tol * max(
        float(np.linalg.norm(b - a) * np.linalg.norm(c - a)), 1e-12)


def _all_collinear(pts: np.ndarray) -> bool:
    c = pts - pts.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    return bool(s[1] <= 1e-9 * max(s[0], 1.0))


def auto_rigid_edges(offsets: np.ndarray, verify: bool = True) -> np.ndarray:
    """(3n - 6, 2) Henneberg edge set (n >= 3); n = 2: one edge; n = 1: none.

    Deterministic: seeded with slot 0, its nearest slot and the nearest non-collinear slot; the
    other slots are added in index order, each joined to its 3 nearest placed slots that are not
    collinear. Collinear slots (a line) get the 2n - 3 chain + skip-one set instead (no 3D-rigid
    graph exists on a line; see the comment there). Raises ValueError if the verification in the
    module docstring fails.
    """
    pts = np.asarray(offsets, dtype=float)
    n = pts.shape[0]
    if n < 2:
        return np.zeros((0, 2), dtype=int)
    if n == 2:
        return np.array([[0, 1]])
    if _all_collinear(pts):
        # No 3D-rigid graph exists on a line; the chain plus skip-one edges makes every middle
        # vertex sit on the segment between its neighbours (triangle equality), so no finite flex.
        i = np.arange(n - 1)
        k = np.arange(n - 2)
        return np.concatenate([np.stack([i, i + 1], 1), np.stack([k, k + 2], 1)])
    # seed: slot 0, its nearest slot, then the nearest slot not collinear with both
    order0 = np.argsort(np.linalg.norm(pts - pts[0], axis=1), kind="stable")
    a, b = 0, int(order0[1])
    c = next(int(x) for x in order0[2:] if not _collinear(pts[a], pts[b], pts[x], 1e-6))
    placed = [a, b, c]
    edges = [(min(a, b), max(a, b)), (min(a, c), max(a, c)), (min(b, c), max(b, c))]
    for v in (x for x in range(n) if x not in (a, b, c)):
        prev = np.array(placed)
        order = prev[np.argsort(np.linalg.norm(pts[prev] - pts[v], axis=1), kind="stable")]
        chosen = None
        for j in range(1, len(order)):
            third = next((int(x) for x in order if x != order[0] and x != order[j]
                          and not _collinear(pts[order[0]], pts[order[j]], pts[x], 1e-6)), None)
            if third is not None:
                chosen = (int(order[0]), int(order[j]), third)
                break
        edges.extend((min(x, v), max(x, v)) for x in chosen)
        placed.append(v)
    e = np.array(edges, dtype=int)
    if verify and n <= RANK_CHECK_MAX_N:
        rep = rigidity_report(pts, e)
        if not rep["rigid"]:
            raise ValueError(f"auto-rigid edge set failed the rigidity check: {rep}")
    return e


def all_pairs_edges(n: int) -> np.ndarray:
    i, j = np.triu_indices(n, k=1)
    return np.stack([i, j], axis=1)


def validate_edges(edges, n: int) -> np.ndarray:
    """(E, 2) int array of distinct i < j pairs within 0..n-1, or a ValueError naming the bad edge."""
    e = np.asarray(edges, dtype=int).reshape(-1, 2) if len(edges) else np.zeros((0, 2), dtype=int)
    for i, j in e:
        if not (0 <= i < n and 0 <= j < n) or i == j:
            raise ValueError(f"constraints explicit_edges: bad edge ({i}, {j}) for {n} vehicles")
    e = np.sort(e, axis=1)
    if len(np.unique(e, axis=0)) != len(e):
        raise ValueError("constraints explicit_edges: duplicate edges")
    return e


def build_edges(mode: str, offsets: np.ndarray, explicit=()) -> np.ndarray:
    """Edge set for a constraint mode: 'auto-rigid' | 'all-pairs' | 'explicit'."""
    n = np.asarray(offsets).shape[0]
    if mode == "auto-rigid":
        return auto_rigid_edges(offsets)
    if mode == "all-pairs":
        return all_pairs_edges(n)
    if mode == "explicit":
        return validate_edges(explicit, n)
    raise ValueError(f"constraints edges: unknown mode {mode!r}; expected one of {EDGE_MODES}")


def reconfigure(shape: str, spacing: float, offsets: np.ndarray, keep: np.ndarray,
                current_rel: np.ndarray) -> np.ndarray:
    """New (K, 3) offsets for the kept vehicles after a loss.

    Regular shapes (line, grid, polygon/circle) are rebuilt for K vehicles and slots assigned to
    vehicles by minimum total squared travel from their current positions relative to their
    centroid (`current_rel`, (K, 3)), so the survivors close ranks with little crossing. Other
    shapes keep the survivors' old offsets, re-centred.
    """
    keep = np.asarray(keep, dtype=int)
    k = keep.size
    if shape in ("line", "grid") or (shape in ("polygon", "circle") and k >= 3):
        new = slot_offsets(shape, k, spacing)
        cost = ((current_rel[:, None, :] - new[None, :, :]) ** 2).sum(axis=2)
        # (imported here: scipy.optimize is ~0.6 s of every process's start-up; only a loss needs it)
        from scipy.optimize import linear_sum_assignment
        rows, cols = linear_sum_assignment(cost)
        out = np.empty_like(new)
        out[rows] = new[cols]
        return out
    old = np.asarray(offsets, dtype=float)[keep]
    return old - old.mean(axis=0)
