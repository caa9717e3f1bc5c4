import itertools

import numpy as np

from mission.method.assembly import plan_assembly


def _min_separation_along(phases, start, samples=50):
    """Min pairwise distance while everyone moves linearly and synchronously between waypoints."""
    best = np.inf
    prev = start
    for nxt in phases:
        for s in np.linspace(0, 1, samples):
            p = prev + s * (nxt - prev)
            d = np.linalg.norm(p[:, None] - p[None], axis=-1)
            best = min(best, d[np.triu_indices(len(p), 1)].min())
        prev = nxt
    return best


def test_assignment_is_least_total_distance():
    rng = np.random.default_rng(3)
    slots = np.array([[0, 0, 5], [4, 0, 5], [0, 4, 5], [4, 4, 5], [8, 0, 5]], float)
    current = slots[[3, 0, 4, 1, 2]] + rng.normal(scale=0.3, size=(5, 3)) * [1, 1, 0]
    plan = plan_assembly(current, slots, layer_base_m=5.0, layer_spacing_m=2.0)
    np.testing.assert_array_equal(plan.slot_of_vehicle, [3, 0, 4, 1, 2])
    best = min(sum(np.linalg.norm(current[i] - slots[p[i]]) for i in range(5))
               for p in itertools.permutations(range(5)))
    got = sum(np.linalg.norm(current[i] - slots[plan.slot_of_vehicle[i]]) for i in range(5))
    assert got == best


def test_paths_keep_separation_when_crossing():
    # vehicles on a line must swap ends: straight lines would collide in the middle
    current = np.array([[0, 0, 2], [3, 0, 2], [6, 0, 2], [9, 0, 2]], float)
    slots = np.array([[9, 1, 6], [6, 1, 6], [3, 1, 6], [0, 1, 6]], float)
    plan = plan_assembly(current, slots, layer_base_m=8.0, layer_spacing_m=2.0)
    assert _min_separation_along(plan.phases, current) >= 1.9
    np.testing.assert_allclose(plan.phases[-1], slots[plan.slot_of_vehicle])
    # each vehicle has its own layer, all above the base altitude
    layers = plan.phases[0][:, 2]
    assert len(set(np.round(layers, 6))) == 4 and layers.min() >= 8.0
