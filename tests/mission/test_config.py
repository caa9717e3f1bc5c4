"""Scenario loader: shipped configs load with the right values; every class of bad input gets one
clear line naming the file, the field path and the value."""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from mission.config.load import load_scenario
from mission.config.types import ConfigError
from mission.config.validate import parse_scenario
from mission.method.formation import slot_offsets

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SHIPPED = sorted(CONFIGS.glob("*.yaml"))
PAPER_SPAWN = np.array([[0.0, 4.0, 0.0], [4.0, 4.0, 0.0], [4.0, 0.0, 0.0]])


def base() -> dict:
    return yaml.safe_load((CONFIGS / "triangle.yaml").read_text())


def write(tmp_path: Path, tree, name: str = "x.yaml") -> Path:
    p = tmp_path / name
    p.write_text(tree if isinstance(tree, str) else yaml.safe_dump(tree))
    return p


def error_of(tmp_path: Path, tree, overrides=None) -> str:
    p = write(tmp_path, tree)
    with pytest.raises(ConfigError) as exc:
        load_scenario(p, overrides)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: ") and "\n" not in msg
    return msg[len(f"{p}: "):]


def test_ships_the_required_scenarios():
    names = {p.stem for p in SHIPPED}
    assert {"paper_triangle", "triangle", "pentagon", "cylinders", "hemisphere", "moving_obstacle",
            "swarm10", "swarm100"} <= names


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_config_loads_and_is_sane(path):
    s = load_scenario(path)
    n = s.vehicles.count
    assert s.name == path.stem
    assert path.read_text().startswith("#"), "each config starts with a comment saying what it shows"
    assert s.vehicles.spawn.shape == (n, 3) and s.formation.offsets.shape == (n, 3)
    np.testing.assert_allclose(s.formation.offsets.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(s.goals.mean(axis=0), s.target, atol=1e-9)
    d = np.linalg.norm(s.vehicles.spawn[:, None] - s.vehicles.spawn[None], axis=2)
    assert d[np.triu_indices(n, 1)].min() >= 1.5
    # clear of every obstacle by >= 1 m: inflate each shape by 1 m and test containment
    for ob in s.obstacles:
        rel = s.vehicles.spawn - np.asarray(ob.center)
        r = np.asarray(ob.radii)
        if ob.kind == "cylinder":
            assert np.all(np.hypot(rel[:, 0], rel[:, 1]) >= r[0] + 1.0)
        else:
            assert np.all(np.sum((rel / (r + 1.0)) ** 2, axis=1) >= 1.0)
    assert s.vehicles.spawn.flags.writeable is False


def test_paper_triangle_is_the_paper_exactly():
    s = load_scenario(CONFIGS / "paper_triangle.yaml")
    assert (s.method, s.param_set) == ("apf-cd", "paper")
    np.testing.assert_array_equal(s.vehicles.spawn, PAPER_SPAWN)
    assert s.target == (30.0, 30.0, 30.0)
    (ob,) = s.obstacles
    assert (ob.kind, ob.center, ob.radii, ob.velocity, ob.waypoints) == (
        "ellipsoid", (15.0, 15.0, 0.0), (5.0, 5.0, 30.0), (0.0, 0.0, 0.0), ())
    f = s.field
    assert (f.eps, f.kp, f.m, f.k, f.eta, f.ko, f.d_l, f.k_s) == (1.0, 0.5, 2.0, 2.0, 0.8, 2.0, 10.0, 5.0)
    assert (f.vertical_gain, f.vortex_gain) == (0.0, 0.0)
    assert (s.constraints.enabled, s.constraints.ks, s.constraints.kd) == (True, 10.0, 5.0)
    assert s.dt_s == 0.01
    assert s.limits.max_speed_mps >= 1000 and s.limits.accel_z_max_mps2 >= 1000
    # the triangle's slots reproduce the paper's geometry around its centroid
    np.testing.assert_allclose(s.formation.offsets, PAPER_SPAWN - PAPER_SPAWN.mean(axis=0))
    np.testing.assert_allclose(s.goals, PAPER_SPAWN - PAPER_SPAWN.mean(axis=0) + 30.0)


def test_triangle_uses_the_tuned_set_in_the_same_scene():
    s = load_scenario(CONFIGS / "triangle.yaml")
    p = load_scenario(CONFIGS / "paper_triangle.yaml")
    assert s.param_set == "tuned"
    np.testing.assert_array_equal(s.vehicles.spawn, p.vehicles.spawn)
    assert (s.target, s.obstacles) == (p.target, p.obstacles)
    assert (s.limits.max_speed_mps, s.limits.tilt_max_rad) == (5.0, 0.15)
    assert (s.limits.accel_z_min_mps2, s.limits.accel_z_max_mps2) == (-3.0, 5.0)
    assert s.field.vertical_gain > 0 and s.field.eta == 300.0
    assert (s.constraints.ks, s.constraints.kd) == (1000.0, 100.0)


def test_pentagon_spawns_on_its_slots_with_5m_sides():
    s = load_scenario(CONFIGS / "pentagon.yaml")
    np.testing.assert_allclose(s.vehicles.spawn, slot_offsets("polygon", 5, 5.0))
    sides = np.linalg.norm(s.formation.offsets - np.roll(s.formation.offsets, 1, axis=0), axis=1)
    np.testing.assert_allclose(sides, 5.0)
    assert s.constraints.edges == "auto-rigid"


def test_swarm100_is_a_10x10_grid_at_4m():
    s = load_scenario(CONFIGS / "swarm100.yaml")
    o = s.formation.offsets
    assert s.vehicles.count == 100
    assert len(np.unique(o[:, 0].round(6))) == 10 and len(np.unique(o[:, 1].round(6))) == 10
    np.testing.assert_allclose(np.ptp(o[:, :2], axis=0), 36.0)


def test_moving_obstacle_paths_parse():
    s = load_scenario(CONFIGS / "moving_obstacle.yaml")
    cyl, ell = s.obstacles
    assert cyl.waypoints == ((0.0, 20.0, -10.0, 0.0), (20.0, 20.0, 10.0, 0.0))
    assert cyl.center == (20.0, -10.0, 0.0) and cyl.radii == (2.0, 2.0, 30.0)
    assert ell.kind == "ellipsoid" and len(ell.waypoints) == 3 and ell.velocity == (0.0, 0.0, 0.0)
    tree = base()
    tree["obstacles"] = [{"type": "hemisphere", "center": [20, 9, 0], "radius": 4, "velocity": [0, -0.4, 0]}]
    (dome,) = parse_scenario(tree).obstacles
    assert dome.velocity == (0.0, -0.4, 0.0) and dome.radii == (4.0, 4.0, 4.0) and dome.waypoints == ()


def test_file_keys_override_the_parameter_set(tmp_path):
    tree = base()
    tree["param_set"] = "paper"
    tree["field"] = {"eta": 7.5}
    tree["limits"] = {"max_speed": 3.0}
    s = load_scenario(write(tmp_path, tree))
    assert s.field.eta == 7.5 and s.field.ko == 2.0
    assert s.limits.max_speed_mps == 3.0 and s.constraints.ks == 10.0


def test_overrides_apply_with_validation(tmp_path):
    p = CONFIGS / "triangle.yaml"
    s = load_scenario(p, {"constraints.enabled": False, "method": "leader-follower", "duration": 30})
    assert (s.constraints.enabled, s.method, s.duration_s) == (False, "leader-follower", 30.0)
    assert load_scenario(p, {"obstacles[0].radii": [6, 6, 20]}).obstacles[0].radii == (6.0, 6.0, 20.0)
    assert load_scenario(p, {"param_set": "paper"}).constraints.ks == 10.0
    # a section the file does not have is created
    assert load_scenario(p, {"sim.persona": "ardupilot"}).sim.persona == "ardupilot"
    with pytest.raises(ConfigError, match=r"triangle\.yaml: method: must be one of .* \(got 'lf'\) \[from override\]"):
        load_scenario(p, {"method": "lf"})
    with pytest.raises(ConfigError, match=r"constraints\.enable: unknown key \(allowed: enabled, ks, kd"):
        load_scenario(p, {"constraints.enable": False})
    with pytest.raises(ConfigError, match=r"override 'obstacles\[4\]\.radius': index \[4\] out of range"):
        load_scenario(p, {"obstacles[4].radius": 1.0})
    with pytest.raises(ConfigError, match=r"override 'a\.\.b': must be a dotted path"):
        load_scenario(p, {"a..b": 1})


def test_spawn_defaults_to_anchor_plus_slots(tmp_path):
    tree = base()
    tree["vehicles"] = {"count": 3, "anchor": [10, 0, 2]}
    s = load_scenario(write(tmp_path, tree))
    np.testing.assert_allclose(s.vehicles.spawn, np.array([10, 0, 2]) + s.formation.offsets)


def test_explicit_offsets_and_edges(tmp_path):
    tree = base()
    tree["formation"] = {"shape": "explicit", "offsets": [[0, 0, 0], [3, 0, 0], [0, 3, 1]],
                         "edges": "explicit", "explicit_edges": [[0, 1], [1, 2], [2, 0]]}
    tree["vehicles"] = {"count": 3, "anchor": [0, 0, 0]}
    s = load_scenario(write(tmp_path, tree))
    np.testing.assert_allclose(s.formation.offsets.mean(axis=0), 0.0, atol=1e-12)
    assert s.constraints.edges == "explicit" and s.constraints.explicit_edges == ((0, 1), (1, 2), (2, 0))


def mutate(path: str, value):
    """A mutation setting a.b.c (dict keys / list indices) to value."""
    def apply(tree):
        keys = [int(k) if k.isdigit() else k for k in path.split(".")]
        node = tree
        for k in keys[:-1]:
            node = node.setdefault(k, {}) if isinstance(node, dict) else node[k]
        node[keys[-1]] = value
        return tree
    return apply


def via(fn):
    """A mutation from an in-place edit."""
    return lambda tree: (fn(tree), tree)[1]


@pytest.mark.parametrize("change, expected", [
    (mutate("field.etaa", 3), "field.etaa: unknown key (allowed: eps, kp, "),
    (mutate("colour", "red"), "colour: unknown key (allowed: name, method, "),
    (mutate("obstacles.0.colour", "red"), "obstacles[0].colour: unknown key (allowed: type, center, radii, "),
    (mutate("limits.max_speed", "fast"), "limits.max_speed: must be a number (got 'fast')"),
    (mutate("constraints.enabled", 1), "constraints.enabled: must be true or false (got 1)"),
    (mutate("vehicles.count", 2.5), "vehicles.count: must be an integer (got 2.5)"),
    (mutate("dt", float("nan")), "dt: must be a finite number (got nan)"),
    (mutate("target", [30, float("inf"), 30]), "target: must be 3 finite numbers within +-1e6 (got [30, inf, 30])"),
    (mutate("field.eta", -1.0), "field.eta: must be >= 0 (got -1.0)"),
    (mutate("limits.tilt_max", 2.0), "limits.tilt_max: must be > 0 and < 1.5708 (got 2.0)"),
    (mutate("obstacles.0.radii", [5, -1, 3]), "obstacles[0].radii: must be 3 positive numbers <= 1e6 (got [5, -1, 3])"),
    (via(lambda t: t["obstacles"].append({"type": "cylinder", "center": [40, 0, 0], "radius": -2, "height": 9})),
     "obstacles[1].radius: must be > 0 and <= 1e+06 (got -2)"),
    (via(lambda t: t["obstacles"].append({"type": "cone", "center": [40, 0, 0]})),
     "obstacles[1].type: must be one of ellipsoid | cylinder | hemisphere (got 'cone')"),
    (via(lambda t: t["obstacles"].append({"type": "hemisphere", "center": [40, 0, 0]})),
     "obstacles[1].radius: required field missing"),
    (via(lambda t: t["obstacles"].append({"type": "hemisphere", "radius": 1,
                                      "waypoints": [[0, 40, 0, 0], [0, 41, 0, 0]]})),
     "obstacles[1].waypoints: times (first column) must be >= 0 and strictly increasing"),
    (mutate("method", "lf"), "method: must be one of apf-cd | leader-follower | virtual-structure | behavior (got 'lf')"),
    (mutate("param_set", "fast"), "param_set: must be one of tuned | paper (got 'fast')"),
    (mutate("vehicles.spawn", [[0, 4, 0], [4, 4, 0]]),
     "vehicles.spawn: must have vehicles.count = 3 rows (has 2) (got [[0, 4, 0], [4, 4, 0]])"),
    (mutate("vehicles.spawn", [[0, 4, 0], [4, 4, 0], [4, 4.5, 0]]),
     "vehicles.spawn: vehicles 1 and 2 start 0.5 m apart, closer than limits.min_separation = 1 m"),
    (mutate("vehicles.spawn", [[15, 15, 0], [4, 4, 0], [4, 0, 0]]),
     "vehicles.spawn: vehicle 0 starts inside obstacles[0] (got [15.0, 15.0, 0.0])"),
    (mutate("vehicles.count", 4), "formation.shape: formation shape 'triangle' needs 3 vehicles"),
    (mutate("formation.edges", "explicit"), "formation.explicit_edges: required field missing"),
    (mutate("formation.explicit_edges", [[0, 1]]), "formation.explicit_edges: only for edges explicit"),
    (mutate("sim.home", [91, 0, 0]), "sim.home: must be [lat in (-90, 90)"),
    (mutate("sim.persona", "dji"), "sim.persona: must be one of px4 | ardupilot (got 'dji')"),
    (mutate("sim.base_port", 65500), "sim.base_port: too high for 3 vehicles"),
    (mutate("sim.base_port", 80), "sim.base_port: must be an integer in [1024, 65535] (got 80)"),
    (mutate("sim.wind", [1, 2]), "sim.wind: must be 3 finite numbers within +-1e6 (got [1, 2])"),
    (via(lambda t: t.pop("target")), "target: required field missing"),
])
def test_each_bad_input_names_file_field_and_value(tmp_path, change, expected):
    assert error_of(tmp_path, change(base())).startswith(expected)


def test_explicit_edge_errors_name_the_edge(tmp_path):
    tree = base()
    tree["formation"].update(edges="explicit", explicit_edges=[[0, 1], [1, 3]])
    assert error_of(tmp_path, tree) == "formation.explicit_edges[1]: must be two different indices in 0..2 (got [1, 3])"
    tree["formation"]["explicit_edges"] = [[0, 1], [1, 0]]
    assert error_of(tmp_path, tree) == "formation.explicit_edges[1]: duplicate edge (got [1, 0])"


def test_yaml_syntax_error_names_file_and_line(tmp_path):
    msg = error_of(tmp_path, "name: x\nvehicles:\n  count: 3\n  spawn: [[0, 4, 0], [4, 4\n")
    assert msg.startswith("line 5, column 1: YAML syntax error: ")
    msg = error_of(tmp_path, "name: x\n\tvehicles: 3\n")
    assert msg.startswith("line 2, column 1: YAML syntax error: ")


def test_not_a_mapping_and_empty_file(tmp_path):
    assert error_of(tmp_path, "") == "(top level): must be a mapping of key: value (got None)"
    assert error_of(tmp_path, "- 1\n- 2\n") == "(top level): must be a mapping of key: value (got [1, 2])"


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(ConfigError, match=r"^.*nope\.yaml: file not found$"):
        load_scenario(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="cannot read file"):
        load_scenario(tmp_path)


def test_long_values_are_shortened_to_one_line(tmp_path):
    tree = base()
    tree["name"] = "a\nb"
    assert error_of(tmp_path, tree) == "name: must be a non-empty single-line string (got 'a\\nb')"
    tree = base()
    tree["target"] = list(range(500))
    msg = error_of(tmp_path, tree)
    assert msg.startswith("target: must be 3 finite numbers within +-1e6 (got [0, 1, 2") and len(msg) < 150


def test_parse_scenario_takes_a_tree():
    s = parse_scenario(base(), source="inline")
    assert s.source == "inline" and s.vehicles.count == 3
    with pytest.raises(ConfigError, match=r"^inline: vehicles: required field missing$"):
        parse_scenario({k: v for k, v in base().items() if k != "vehicles"}, source="inline")


def test_loading_does_not_mutate_or_depend_on_order():
    tree = base()
    snapshot = copy.deepcopy(tree)
    a = parse_scenario(tree)
    assert tree == snapshot
    b = parse_scenario(dict(reversed(list(tree.items()))))
    np.testing.assert_array_equal(a.vehicles.spawn, b.vehicles.spawn)
    assert a.field == b.field and a.limits == b.limits


def test_slots_closer_than_the_separation_are_refused(tmp_path):
    tree = base()
    tree["vehicles"] = {"count": 3, "anchor": [0, 0, 0]}
    tree["formation"]["spacing"] = 0.8
    assert error_of(tmp_path, tree).startswith(
        "formation.spacing: slots 0 and 1 are 0.8 m apart, closer than limits.min_separation = 1 m (got 0.8)")


def test_param_fields_added_by_the_coordinator_load_by_their_short_name(tmp_path):
    # limits.jerk_max is LimitParams.jerk_max_mps3: loaded with no loader change, range-checked
    tree = base()
    tree["limits"] = {"jerk_max": 12.0}
    assert load_scenario(write(tmp_path, tree)).limits.jerk_max_mps3 == 12.0
    assert load_scenario(CONFIGS / "paper_triangle.yaml").limits.jerk_max_mps3 >= 1e5
    tree["limits"] = {"jerk_max": 0}
    assert error_of(tmp_path, tree) == "limits.jerk_max: must be > 0 (got 0)"


def test_vehicle_drag_is_auto_unless_given(tmp_path):
    tree = base()
    assert np.isnan(load_scenario(write(tmp_path, tree)).limits.vehicle_drag_per_s)   # auto by default
    for given, expected in (("auto", None), (1.0, 1.0), (0, 0.0)):
        tree["limits"] = {"vehicle_drag": given}
        got = load_scenario(write(tmp_path, tree)).limits.vehicle_drag_per_s
        assert np.isnan(got) if expected is None else got == expected
    tree["limits"] = {"vehicle_drag": "sih"}
    assert error_of(tmp_path, tree) == "limits.vehicle_drag: must be a number or auto (got 'sih')"
    tree["limits"] = {"vehicle_drag": -0.5}
    assert error_of(tmp_path, tree) == "limits.vehicle_drag: must be >= 0 (got -0.5)"


def test_geofence_section(tmp_path):
    tree = base()
    tree["geofence"] = {"enabled": True, "max_altitude": 50, "max_distance": 200, "action": "land",
                        "polygon": [[-10, -10], [40, -10], [40, 40], [-10, 40]]}
    g = load_scenario(write(tmp_path, tree)).geofence
    assert (g.enabled, g.max_altitude_m, g.max_distance_m, g.action) == (True, 50.0, 200.0, "land")
    assert g.polygon == ((-10.0, -10.0), (40.0, -10.0), (40.0, 40.0), (-10.0, 40.0))
    assert load_scenario(CONFIGS / "triangle.yaml").geofence.enabled is False
    tree["geofence"]["max_altitude"] = 20
    assert error_of(tmp_path, tree) == "geofence: the goal of vehicle 0 is outside the fence (got [27.333, 31.333, 30.0])"
    tree["geofence"]["max_altitude"] = 50
    tree["geofence"]["polygon"] = [[-10, -10], [20, -10], [20, 20], [-10, 20]]
    assert error_of(tmp_path, tree).startswith("geofence: the goal of vehicle 0 is outside the fence")
    tree["geofence"]["polygon"] = [[0, 0], [1, 1]]
    assert error_of(tmp_path, tree) == "geofence.polygon: needs at least 3 [x, y] vertices (got [[0, 0], [1, 1]])"
    tree["geofence"] = {"action": "explode"}
    assert error_of(tmp_path, tree) == "geofence.action: must be one of hold | land (got 'explode')"


KEY = "0123456789abcdef" * 4


def test_signing_key_inline_or_from_file_and_never_shown(tmp_path):
    tree = base()
    tree["security"] = {"signing_key": KEY}
    sec = load_scenario(write(tmp_path, tree)).security
    assert sec.signing_key == bytes.fromhex(KEY) and KEY not in repr(sec)
    (tmp_path / "fleet.key").write_text(KEY + "\n")
    tree["security"] = {"key_file": "fleet.key"}          # relative to the config file
    sec = load_scenario(write(tmp_path, tree)).security
    assert sec.signing_key == bytes.fromhex(KEY) and sec.key_file == str(tmp_path / "fleet.key")
    for bad, expected in [
        ({"signing_key": KEY[:-1] + "z"}, "security.signing_key: must be 64 hex characters (32 bytes) (got <hidden: 64 characters>)"),
        ({"signing_kee": KEY}, "security.signing_kee: unknown key (allowed: signing_key, key_file)"),
        ({"signing_key": KEY, "key_file": "fleet.key"}, "security: give signing_key or key_file, not both"),
        (KEY, "security: must be a mapping with signing_key or key_file (value not shown)"),
    ]:
        tree["security"] = bad
        assert error_of(tmp_path, tree) == expected
    tree = base()
    tree["securty"] = {"signing_key": KEY}
    assert KEY not in error_of(tmp_path, tree)
    tree = base()
    tree["security"] = {"key_file": "/dev/zero"}
    assert error_of(tmp_path, tree) == "security.key_file: must be a regular file of at most 1 KiB (got '/dev/zero')"
    (tmp_path / "bad.key").write_text(KEY[:10])
    tree["security"] = {"key_file": "bad.key"}
    msg = error_of(tmp_path, tree)
    assert msg.startswith("security.key_file: the file must hold 64 hex characters") and KEY[:10] not in msg


def test_origin_from_the_origin_key_or_a_written_sim_home(tmp_path):
    assert load_scenario(CONFIGS / "triangle.yaml").origin is None   # `fly` asks the vehicles
    tree = base()
    tree["origin"] = [-35.363262, 149.165237, 584]
    s = load_scenario(write(tmp_path, tree))
    assert s.origin == s.sim.home == (-35.363262, 149.165237, 584.0)   # also the built-in vehicles' home
    del tree["origin"]
    tree["sim"] = {"home": [47.0, 8.0, 400]}
    assert load_scenario(write(tmp_path, tree)).origin == (47.0, 8.0, 400.0)
    assert load_scenario(CONFIGS / "triangle.yaml", {"sim.home": [1, 2, 3]}).origin == (1.0, 2.0, 3.0)
    tree["origin"] = [47.0, 8.5, 400]
    assert error_of(tmp_path, tree) == ("origin: differs from sim.home [47.0, 8.0, 400.0]: give one of them "
                                        "(got [47.0, 8.5, 400.0])")
    del tree["sim"]
    tree["origin"] = [91, 0, 0]
    assert error_of(tmp_path, tree).startswith("origin: must be [lat in (-90, 90)")


def test_coordinator_lost_defaults_to_land(tmp_path):
    assert load_scenario(CONFIGS / "triangle.yaml").failsafe.coordinator_lost == "land"
    tree = base()
    tree["failsafe"] = {"coordinator_lost": "hold"}
    assert load_scenario(write(tmp_path, tree)).failsafe.coordinator_lost == "hold"
    tree["failsafe"] = {"coordinator_lost": "rtl"}
    assert error_of(tmp_path, tree) == "failsafe.coordinator_lost: must be one of land | hold (got 'rtl')"


@pytest.mark.parametrize("change,expected", [
    (lambda t: t.update(target=[1200, 0, 30]),
     "target: goal 0 is 1197 m from the origin - beyond geofence.max_distance 1000 m (got [1197.333, 1.333, 30.0])"),
    (lambda t: t.update(target=[30, 30, 130]),
     "target: goal 0 is 130 m above the origin - beyond geofence.max_altitude 120 m (got [27.333, 31.333, 130.0])"),
    (lambda t: t["vehicles"].update(spawn=[[0, 4, 0], [4, 4, 0], [4, 0, 200]]),
     "vehicles.spawn: slot 2 is 200 m above the origin - beyond geofence.max_altitude 120 m (got [4.0, 0.0, 200.0])"),
    (lambda t: t["obstacles"].append({"type": "hemisphere", "center": [900, 500, 0], "radius": 5}),
     "obstacles[1]: the obstacle is 1030 m from the origin - beyond geofence.max_distance 1000 m (got [900.0, 500.0, 0.0])"),
])
def test_mission_items_beyond_the_fence_bounds_are_refused_fence_on_or_off(tmp_path, change, expected):
    tree = base()
    change(tree)
    assert error_of(tmp_path, tree) == expected
