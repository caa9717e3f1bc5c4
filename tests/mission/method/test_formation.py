"""Formation geometry: slots, rigid edge sets (3n - 6 vs 2n - 3), reconfiguration."""
from __future__ import annotations

import numpy as np
import pytest

from mission.method.dynamics import ConstraintDynamics
from mission.method.formation import (all_pairs_edges, auto_rigid_edges, build_edges, desired_distances, reconfigure,
                               rigidity_rank, rigidity_report, slot_offsets, validate_edges)


def test_triangle_is_the_papers_geometry_minus_centroid():
    off = slot_offsets("triangle", 3, 4.0)
    abc = np.array([[0, 4, 0], [4, 4, 0], [4, 0, 0.0]])
    np.testing.assert_allclose(off, abc - abc.mean(axis=0))
    d = desired_distances(off, all_pairs_edges(3))
    np.testing.assert_allclose(sorted(d), [4.0, 4.0, np.hypot(4, 4)])


@pytest.mark.parametrize("shape, n", [("line", 4), ("grid", 7), ("polygon", 5), ("circle", 8), ("grid", 100)])
def test_offsets_are_centred(shape, n):
    off = slot_offsets(shape, n, 5.0)
    assert off.shape == (n, 3)
    np.testing.assert_allclose(off.mean(axis=0), 0.0, atol=1e-12)


def test_polygon_side_length_and_grid_pitch():
    pent = slot_offsets("polygon", 5, 5.0)
    sides = np.linalg.norm(pent - np.roll(pent, -1, axis=0), axis=1)
    np.testing.assert_allclose(sides, 5.0)
    grid = slot_offsets("grid", 9, 3.0)
    assert np.isclose(np.min([np.linalg.norm(grid[i] - grid[j]) for i in range(9) for j in range(i)]), 3.0)
    line = slot_offsets("line", 3, 2.0)
    np.testing.assert_allclose(np.diff(line[:, 0]), 2.0)


def test_explicit_offsets_recentred():
    pts = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 1.0]])
    np.testing.assert_allclose(slot_offsets("explicit", 3, 1.0, pts), pts - pts.mean(axis=0))


@pytest.mark.parametrize("args, msg", [
    (("hexagon", 3, 1.0), "unknown formation shape"),
    (("triangle", 4, 1.0), "needs 3 vehicles"),
    (("grid", 0, 1.0), "positive integer"),
    (("grid", 3, -1.0), "spacing_m"),
    (("explicit", 2, 1.0, np.zeros((3, 3))), "offsets must be finite"),
])
def test_bad_slot_arguments(args, msg):
    with pytest.raises(ValueError, match=msg):
        slot_offsets(*args)


@pytest.mark.parametrize("shape, n", [("polygon", 5), ("grid", 9), ("grid", 12), ("circle", 7)])
def test_auto_rigid_has_3n_minus_6_edges_and_is_rigid(shape, n):
    off = slot_offsets(shape, n, 4.0)
    e = auto_rigid_edges(off)
    assert e.shape == (3 * n - 6, 2)
    assert len(np.unique(e, axis=0)) == len(e)
    rep = rigidity_report(off, e)
    # flat formation: planar infinitesimal rigidity (2n - 3) + generic 3D rigidity (3n - 6)
    assert rep["planar"] and rep["rank"] == 2 * n - 3 and rep["generic_rank"] == 3 * n - 6 and rep["rigid"]


def test_non_planar_formation_is_infinitesimally_rigid():
    pts = np.array([[0, 0, 0], [4, 0, 0], [0, 4, 0], [0, 0, 4], [4, 4, 2], [2, 1, 5.0]])
    e = auto_rigid_edges(pts)
    assert rigidity_rank(pts, e) == 3 * 6 - 6
    assert not rigidity_report(pts, e)["planar"]


def test_deterministic_edges():
    off = slot_offsets("grid", 16, 4.0)
    np.testing.assert_array_equal(auto_rigid_edges(off), auto_rigid_edges(off.copy()))


def _fold(points: np.ndarray, a: int, b: int, side: np.ndarray, angle: float) -> np.ndarray:
    """Rotate the vertices in `side` about the line through points a, b."""
    axis = points[b] - points[a]
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    out = points.copy()
    out[side] = (points[side] - points[a]) @ rot.T + points[a]
    return out


PENT_2N3 = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 0], [0, 2], [0, 3]])   # fan: 2n - 3 = 7


def test_2n_minus_3_pentagon_folds_3n_minus_6_does_not():
    off = slot_offsets("polygon", 5, 5.0)
    rigid = auto_rigid_edges(off)
    assert rigidity_report(off, PENT_2N3)["generic_rank"] < 9          # a finite flex exists
    folded = _fold(off, 0, 2, np.array([1]), 0.8)                      # fold vertex 1 about diagonal 0-2
    # every 2n - 3 edge keeps its length in the folded shape (a zero-energy folding mode) ...
    np.testing.assert_allclose(desired_distances(folded, PENT_2N3), desired_distances(off, PENT_2N3), atol=1e-12)
    # ... but the 3n - 6 set sees it
    assert np.max(np.abs(desired_distances(folded, rigid) - desired_distances(off, rigid))) > 0.5


def test_folded_pentagon_stays_folded_with_2n_minus_3_recovers_with_3n_minus_6():
    off = slot_offsets("polygon", 5, 5.0)
    folded = _fold(off, 0, 2, np.array([1]), 0.8)
    allpairs = all_pairs_edges(5)
    results = {}
    for name, edges in (("2n-3", PENT_2N3), ("3n-6", auto_rigid_edges(off))):
        dyn = ConstraintDynamics(5, edges, desired_distances(off, edges), ks=10.0, kd=5.0)
        q, v = folded.copy(), np.zeros((5, 3))
        for _ in range(1000):                                         # 10 s at dt = 0.01
            q, v = dyn.step(q, v, np.zeros((5, 3)), 0.01)
        results[name] = np.max(np.abs(desired_distances(q, allpairs) - desired_distances(off, allpairs)))
    assert results["2n-3"] > 0.5          # no force restores the fold
    assert results["3n-6"] < 0.05         # back to the flat pentagon (all pair distances)


def test_line_formation_gets_chain_and_skip_edges():
    off = slot_offsets("line", 5, 2.0)
    e = auto_rigid_edges(off)
    assert e.shape == (2 * 5 - 3, 2)
    assert {(0, 1), (0, 2), (3, 4), (2, 4)} <= set(map(tuple, e))


def test_build_edges_modes_and_bad_explicit():
    off = slot_offsets("polygon", 4, 3.0)
    assert build_edges("all-pairs", off).shape == (6, 2)
    np.testing.assert_array_equal(build_edges("explicit", off, ((1, 0), (2, 3))), [[0, 1], [2, 3]])
    with pytest.raises(ValueError, match=r"bad edge \(0, 7\)"):
        validate_edges(((0, 7),), 4)
    with pytest.raises(ValueError, match="duplicate"):
        validate_edges(((0, 1), (1, 0)), 4)
    with pytest.raises(ValueError, match="unknown mode"):
        build_edges("rigid-ish", off)


def test_reconfigure_pentagon_to_square_with_rigid_edges():
    off = slot_offsets("polygon", 5, 5.0)
    keep = np.array([0, 1, 3, 4])
    new = reconfigure("polygon", 5.0, off, keep, off[keep] - off[keep].mean(axis=0))
    assert new.shape == (4, 3)
    sides = sorted(np.linalg.norm(new[i] - new[j]) for i in range(4) for j in range(i))
    np.testing.assert_allclose(sides[:4], 5.0)                       # a square of side 5
    e = auto_rigid_edges(new)
    assert e.shape == (6, 2) and rigidity_report(new, e)["rigid"]
    tri = reconfigure("triangle", 4.0, slot_offsets("triangle", 3, 4.0), np.array([0, 2]), np.zeros((2, 3)))
    np.testing.assert_allclose(np.linalg.norm(tri[0] - tri[1]), np.hypot(4, 4))
