"""Validating a scenario's YAML tree (already read: mission.config.load) into mission.config.types.

A generic checker (_Ctx and the value checks: _mapping, _float, _int, _vec, _rows, ... and
_params, which checks a YAML section against a param dataclass's fields by their defaults' types)
and the scenario's own checks (parse_scenario: shapes, edges, obstacles, the fence, security);
the geometry questions go to mission.method.obstacles and mission.method.geofence.
"""
from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contracts.constants import PX4_LISTEN_OFFSET
from mission.config.types import (ConfigError, ConstraintParams, FailsafeSpec, FieldParams, FormationSpec,
                                  GeofenceSpec, LimitParams, ObstacleSpec, Scenario, SecuritySpec, SimSpec,
                                  Vec3, VehicleSpec)
from mission.method.formation import SHAPES, build_edges, slot_offsets
from mission.method.geofence import Geofence, beyond_bounds, fence_items

# YAML key names are the dataclass field names without their unit suffix (``max_speed_mps`` ->
# ``max_speed``, ``dt_s`` -> ``dt``), except where _YAML_NAME says otherwise. A param field added
# to FieldParams / ConstraintParams / LimitParams is therefore loadable with no loader change; it
# is checked for type and finiteness, and for range if it has an entry in _RANGES.

PARAM_SETS = ("tuned", "paper")
OBSTACLE_TYPES = ("ellipsoid", "cylinder", "hemisphere")
PERSONAS = ("px4", "ardupilot")
AIRFRAMES = ("auto", "px4-sih", "arducopter-sitl", "ideal")   # "auto" and sim_vehicle.models.MODELS
EDGE_MODES = ("auto-rigid", "all-pairs", "explicit")
G = 9.81
MAX_VEHICLES = 10000

_UNIT_SUFFIXES = ("_mps3", "_mps2", "_mps", "_rad", "_per_s", "_m", "_s")
_YAML_NAME = {"wind_enu_mps": "wind"}

# The parameter sets: defaults (YAML names) that keys in the file override.
# paper: exactly the published gains; the reference limits are effectively off (the paper has
# none) but stay physical: tilt below 90 deg, downward acceleration above -g.
_PAPER = {
    "field": dict(eps=1.0, kp=0.5, m=2.0, k=2.0, eta=0.8, ko=2.0, d_l=10.0, k_s=5.0,
                  vertical_gain=0.0, vortex_gain=0.0),
    "constraints": dict(ks=10.0, kd=5.0),
    "limits": dict(max_speed=1000.0, tilt_max=1.55, accel_z_min=-9.0, accel_z_max=1000.0,
                   jerk_max=1e6),
    "top": dict(dt=0.01),
}
# tuned: method.md's guidance for real limits, tuned in the 6-DOF sim on the triangle scene. The
# reference's tilt cap sits below the 0.22 rad target because the vehicles overshoot it a little.
_TUNED = {
    "field": dict(eps=1.0, kp=0.5, m=2.0, k=2.0, eta=300.0, ko=2.0, d_l=10.0, k_s=5.0,
                  vertical_gain=4.0, vertical_margin=3.0, vortex_gain=3.0),
    "constraints": dict(ks=1000.0, kd=100.0),
    "limits": dict(max_speed=5.0, tilt_max=0.15, accel_z_min=-3.0, accel_z_max=5.0,
                   min_separation=1.0, jerk_max=8.0),
    "top": dict(dt=0.01),
}
_SETS = {"paper": _PAPER, "tuned": _TUNED}


@dataclass(frozen=True)
class _Range:
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False      # lo < x instead of lo <= x
    hi_open: bool = False

    def problem(self) -> str:
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {self.hi:g}")
        return "must be " + " and ".join(parts)

    def ok(self, x: float) -> bool:
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        if self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi):
            return False
        return True


_POS = _Range(0.0, lo_open=True)
_NONNEG = _Range(0.0)
_SIZE = _Range(0.0, 1e6, lo_open=True)
_RANGES = {
    "field.eps": _POS, "field.kp": _NONNEG, "field.m": _Range(1.0, 10.0), "field.k": _Range(1.0, 10.0),
    "field.eta": _NONNEG, "field.ko": _POS, "field.d_l": _POS, "field.k_s": _NONNEG,
    "field.inside_gain": _NONNEG, "field.vertical_gain": _NONNEG, "field.vertical_margin": _NONNEG,
    "field.vortex_gain": _NONNEG, "field.stall_speed": _NONNEG, "field.stall_time": _POS,
    "field.separation_gain": _NONNEG,
    "constraints.ks": _NONNEG, "constraints.kd": _NONNEG,
    "limits.max_speed": _POS, "limits.tilt_max": _Range(0.0, np.pi / 2, lo_open=True, hi_open=True),
    "limits.accel_z_min": _Range(-G, 0.0, lo_open=True), "limits.accel_z_max": _POS,
    "limits.min_separation": _NONNEG, "limits.drag": _NONNEG, "limits.jerk_max": _POS,
    "limits.vehicle_drag": _NONNEG,
    "rate_hz": _Range(0.0, 1000.0, lo_open=True), "dt": _Range(0.0, 1.0, lo_open=True),
    "duration": _Range(0.0, 1e6, lo_open=True), "goal_tolerance": _POS,
    "formation.spacing": _Range(0.0, 1e4, lo_open=True),
    "sim.gust_std": _Range(0.0, 10.0), "sim.gust_length": _Range(0.0, 1e4), "sim.airframe_spread": _Range(0.0, 0.5), "sim.gps_noise": _Range(0.0, 50.0),   # sim-vehicle's ranges
    "failsafe.battery_low": _Range(0.0, 1.0), "failsafe.failure_tilt": _Range(0.0, np.pi, lo_open=True),
    "failsafe.failure_time": _NONNEG, "failsafe.failure_descent": _POS, "failsafe.separation_guard": _NONNEG,
    "geofence.max_altitude": _POS, "geofence.max_distance": _POS,
}

# floats that also take "auto" (NaN: resolved later, see their fields)
_AUTO_FLOATS = {"limits.vehicle_drag"}
_INT_RANGES = {"sim.base_port": (1024, 65535), "sim.vehicles_per_process": (1, MAX_VEHICLES)}
_CHOICES = {"sim.persona": PERSONAS, "sim.airframe": AIRFRAMES, "geofence.action": ("hold", "land"),
            "failsafe.coordinator_lost": ("land", "hold")}

_MISSING = object()


def _yaml_name(field_name: str) -> str:
    if field_name in _YAML_NAME:
        return _YAML_NAME[field_name]
    for suf in _UNIT_SUFFIXES:
        stem = field_name[: -len(suf)]
        # keep short names whole: "k_s" is the paper's K_s, not "k" in seconds
        if field_name.endswith(suf) and len(stem) >= 2:
            return stem
    return field_name


def show_value(value) -> str:
    try:
        text = repr(value)
    except RecursionError:
        return "<deeply nested value>"
    text = text.replace("\n", "\\n")
    return text if len(text) <= 80 else text[:77] + "..."


_SIMPLE_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_-]{0,59}")


def _key_text(key) -> str:
    """A path element: a plain name as is, anything else quoted in brackets (keeps paths parseable)."""
    if isinstance(key, str) and _SIMPLE_KEY.fullmatch(key):
        return key
    return f"[{show_value(key)[:40]}]"


class _Ctx:
    """Where we are: the file name for messages and which paths came from overrides."""

    def __init__(self, source: str, overridden: frozenset[str]):
        self.source = source
        self.overridden = overridden

    def fail(self, path: str, problem: str, value=_MISSING):
        msg = f"{self.source}: {path}: {problem}"
        if value is not _MISSING:
            msg += f" (got {show_value(value)})"
        if path in self.overridden:
            msg += " [from override]"
        raise ConfigError(msg)


def _join(path: str, key) -> str:
    text = _key_text(key)
    return text if not path else f"{path}{text}" if text.startswith("[") else f"{path}.{text}"


def _mapping(ctx: _Ctx, path: str, raw, allowed, required=()) -> dict:
    """A dict with string keys, all in `allowed`, every `required` key present."""
    if not isinstance(raw, dict):
        ctx.fail(path or "(top level)", "must be a mapping of key: value", raw)
    allowed = tuple(allowed)
    for key in raw:
        if key not in allowed:
            # the value is not shown: under a misspelt key it may be anything, even a signing key
            ctx.fail(_join(path, key), f"unknown key (allowed: {', '.join(allowed)})")
    for key in required:
        if key not in raw:
            ctx.fail(_join(path, key), "required field missing")
    return raw


def _float(ctx: _Ctx, path: str, raw, rng: _Range | None = None) -> float:
    if isinstance(raw, bool) or not isinstance(raw, (int, float)):
        ctx.fail(path, "must be a number", raw)
    try:
        x = float(raw)
    except OverflowError:
        ctx.fail(path, "must be a finite number", raw)
    if not np.isfinite(x):
        ctx.fail(path, "must be a finite number", raw)
    rng = rng if rng is not None else _RANGES.get(path)
    if rng is not None and not rng.ok(x):
        ctx.fail(path, rng.problem(), raw)
    return x


def _int(ctx: _Ctx, path: str, raw, lo: int, hi: int) -> int:
    if isinstance(raw, bool) or not isinstance(raw, int):
        ctx.fail(path, "must be an integer", raw)
    if not lo <= raw <= hi:
        ctx.fail(path, f"must be an integer in [{lo}, {hi}]", raw)
    return int(raw)


def _bool(ctx: _Ctx, path: str, raw) -> bool:
    if not isinstance(raw, bool):
        ctx.fail(path, "must be true or false", raw)
    return raw


def _choice(ctx: _Ctx, path: str, raw, choices) -> str:
    if not isinstance(raw, str) or raw not in choices:
        ctx.fail(path, f"must be one of {' | '.join(choices)}", raw)
    return raw


def _vec(ctx: _Ctx, path: str, raw, n: int = 3, what: str = "finite numbers within +-1e6",
         rng: _Range = _Range(-1e6, 1e6)) -> tuple[float, ...]:
    """n numbers; the default bound keeps every coordinate (and sums of them) finite."""
    problem = f"must be {n} {what}"
    if not isinstance(raw, list) or len(raw) != n:
        ctx.fail(path, problem, raw)
    out = []
    for x in raw:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            ctx.fail(path, problem, raw)
        try:
            xf = float(x)
        except OverflowError:
            ctx.fail(path, problem, raw)
        if not np.isfinite(xf) or not rng.ok(xf):
            ctx.fail(path, problem, raw)
        out.append(xf)
    return tuple(out)


def _rows(ctx: _Ctx, path: str, raw, cols: int) -> np.ndarray:
    """A non-empty list of rows of `cols` bounded finite numbers -> (R, cols) float array."""
    if not isinstance(raw, list) or not raw:
        ctx.fail(path, f"must be a non-empty list of [{cols} numbers] rows", raw)
    return np.array([_vec(ctx, f"{path}[{i}]", row, cols) for i, row in enumerate(raw)], dtype=float)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.setflags(write=False)
    return a


def _params(ctx: _Ctx, section: str, raw, cls, defaults: dict, skip=()):
    """One of the param dataclasses from its YAML section over the parameter set's defaults.

    The field's default gives its type: bool, int (range from _INT_RANGES), float (range from
    _RANGES), str (choices from _CHOICES), or a 3-tuple of floats.
    """
    fields_ = [f for f in dataclasses.fields(cls) if f.name not in skip]
    names = {_yaml_name(f.name): f for f in fields_}
    raw = {} if raw is None else raw
    _mapping(ctx, section, raw, names)
    merged = {**defaults, **raw}
    kwargs = {}
    for yname, f in names.items():
        if yname not in merged:
            continue
        path = f"{section}.{yname}"
        value, default = merged[yname], f.default
        if isinstance(default, bool):
            kwargs[f.name] = _bool(ctx, path, value)
        elif isinstance(default, int):
            kwargs[f.name] = _int(ctx, path, value, *_INT_RANGES.get(path, (0, 2**31 - 1)))
        elif isinstance(default, float) and path in _AUTO_FLOATS and isinstance(value, str):
            if value != "auto":
                ctx.fail(path, "must be a number or auto", value)
            kwargs[f.name] = math.nan
        elif isinstance(default, float):
            kwargs[f.name] = _float(ctx, path, value)
        elif isinstance(default, str) and path in _CHOICES:
            kwargs[f.name] = _choice(ctx, path, value, _CHOICES[path])
        elif isinstance(default, str):
            if not isinstance(value, str) or not value.isprintable():
                ctx.fail(path, "must be a single-line string", value)
            kwargs[f.name] = value
        elif isinstance(default, tuple) and len(default) == 3:
            kwargs[f.name] = _vec(ctx, path, value)
        else:
            ctx.fail(path, "cannot be set from a scenario file", value)
    return cls(**kwargs)


def _parse_obstacle(ctx: _Ctx, path: str, raw) -> ObstacleSpec:
    if not isinstance(raw, dict):
        ctx.fail(path, "must be a mapping with a type", raw)
    if "type" not in raw:
        ctx.fail(f"{path}.type", f"required field missing (one of {' | '.join(OBSTACLE_TYPES)})")
    kind = _choice(ctx, f"{path}.type", raw["type"], OBSTACLE_TYPES)
    size_keys = {"ellipsoid": ("radii",), "cylinder": ("radius", "height"), "hemisphere": ("radius",)}[kind]
    allowed = ("type", "center", *size_keys, "velocity", "waypoints")
    _mapping(ctx, path, raw, allowed, required=size_keys)
    if kind == "ellipsoid":
        radii = _vec(ctx, f"{path}.radii", raw["radii"], 3, "positive numbers <= 1e6", _SIZE)
    else:
        r = _float(ctx, f"{path}.radius", raw["radius"], _SIZE)
        h = _float(ctx, f"{path}.height", raw["height"], _SIZE) if kind == "cylinder" else r
        radii = (r, r, h)
    velocity = _vec(ctx, f"{path}.velocity", raw["velocity"]) if "velocity" in raw else (0.0, 0.0, 0.0)
    waypoints: tuple[tuple[float, float, float, float], ...] = ()
    if "waypoints" in raw:
        if "center" in raw:
            ctx.fail(f"{path}.center", "give center or waypoints, not both (waypoints set the centre path)",
                     raw["center"])
        if "velocity" in raw:
            ctx.fail(f"{path}.velocity", "give velocity or waypoints, not both", raw["velocity"])
        wp = _rows(ctx, f"{path}.waypoints", raw["waypoints"], 4)
        if len(wp) < 2:
            ctx.fail(f"{path}.waypoints", "needs at least 2 [t, x, y, z] rows", raw["waypoints"])
        if wp[0, 0] < 0 or np.any(np.diff(wp[:, 0]) <= 0):
            ctx.fail(f"{path}.waypoints", "times (first column) must be >= 0 and strictly increasing",
                     raw["waypoints"])
        waypoints = tuple(tuple(float(x) for x in row) for row in wp)
        center = tuple(float(x) for x in wp[0, 1:])
    else:
        if "center" not in raw:
            ctx.fail(f"{path}.center", "required field missing")
        center = _vec(ctx, f"{path}.center", raw["center"])
    return ObstacleSpec(kind=kind, center=center, radii=radii, velocity=velocity, waypoints=waypoints)


def _min_pair_distance(p: np.ndarray) -> tuple[float, int, int]:
    from scipy.spatial import cKDTree
    if len(p) < 2:
        return np.inf, -1, -1
    dist, idx = cKDTree(p).query(p, k=2)
    i = int(np.argmin(dist[:, 1]))
    return float(dist[i, 1]), min(i, int(idx[i, 1])), max(i, int(idx[i, 1]))


_TOP_KEYS = ("name", "method", "param_set", "vehicles", "formation", "target", "obstacles", "field",
             "constraints", "limits", "rate_hz", "dt", "duration", "goal_tolerance", "seed", "sim",
             "geofence", "security", "failsafe", "origin")


def parse_scenario(raw, source: str = "<scenario>", overridden: frozenset[str] = frozenset()) -> Scenario:
    """Validate an already-parsed YAML tree (what load_scenario does after reading the file)."""
    ctx = _Ctx(source, overridden)
    _mapping(ctx, "", raw, _TOP_KEYS, required=("vehicles", "formation", "target"))

    name = raw.get("name", Path(source).stem)
    if not isinstance(name, str) or not name.strip() or not name.isprintable():
        ctx.fail("name", "must be a non-empty single-line string", name)
    from mission.method.registry import METHODS   # not at import: the registry imports the controllers
    method = _choice(ctx, "method", raw.get("method", "apf-cd"), METHODS)
    param_set = _choice(ctx, "param_set", raw.get("param_set", "tuned"), PARAM_SETS)
    pset = _SETS[param_set]

    field_p = _params(ctx, "field", raw.get("field"), FieldParams, pset["field"])
    constraints_raw = raw.get("constraints")
    limits = _params(ctx, "limits", raw.get("limits"), LimitParams, pset["limits"])

    top = {**pset["top"], **raw}
    rate_hz = _float(ctx, "rate_hz", top.get("rate_hz", 50.0))
    dt = _float(ctx, "dt", top["dt"])
    duration = _float(ctx, "duration", top.get("duration", 40.0))
    goal_tol = _float(ctx, "goal_tolerance", top.get("goal_tolerance", 0.5))
    seed = _int(ctx, "seed", top.get("seed", 0), 0, 2**63 - 1)

    # vehicles and formation
    veh = _mapping(ctx, "vehicles", raw["vehicles"], ("count", "spawn", "anchor"), required=("count",))
    n = _int(ctx, "vehicles.count", veh["count"], 1, MAX_VEHICLES)
    form = _mapping(ctx, "formation", raw["formation"],
                    ("shape", "spacing", "offsets", "edges", "explicit_edges"), required=("shape",))
    shape = _choice(ctx, "formation.shape", form["shape"], SHAPES)
    spacing = _float(ctx, "formation.spacing", form.get("spacing", 4.0))
    explicit = None
    if shape == "explicit":
        if "offsets" not in form:
            ctx.fail("formation.offsets", "required field missing (shape is explicit)")
        explicit = _rows(ctx, "formation.offsets", form["offsets"], 3)
        if len(explicit) != n:
            ctx.fail("formation.offsets", f"must have vehicles.count = {n} rows", form["offsets"])
    elif "offsets" in form:
        ctx.fail("formation.offsets", f"only for shape explicit (shape is {shape})", form["offsets"])
    try:
        offsets = slot_offsets(shape, n, spacing, explicit)
    except ValueError as exc:
        ctx.fail("formation.shape", str(exc), shape)
    d_min, i, j = _min_pair_distance(offsets)
    if d_min < limits.min_separation_m:
        key = "offsets" if shape == "explicit" else "spacing"
        ctx.fail(f"formation.{key}", f"slots {i} and {j} are {d_min:.3g} m apart, closer than "
                 f"limits.min_separation = {limits.min_separation_m:g} m", form.get(key, spacing))

    edge_mode = _choice(ctx, "formation.edges", form.get("edges", "auto-rigid"), EDGE_MODES)
    explicit_edges: tuple[tuple[int, int], ...] = ()
    if edge_mode == "explicit":
        if "explicit_edges" not in form:
            ctx.fail("formation.explicit_edges", "required field missing (edges is explicit)")
        raw_edges = form["explicit_edges"]
        if not isinstance(raw_edges, list) or not raw_edges:
            ctx.fail("formation.explicit_edges", "must be a non-empty list of [i, j] pairs", raw_edges)
        pairs = set()
        for k, e in enumerate(raw_edges):
            p = f"formation.explicit_edges[{k}]"
            if (not isinstance(e, list) or len(e) != 2
                    or any(isinstance(v, bool) or not isinstance(v, int) for v in e)):
                ctx.fail(p, "must be a pair [i, j] of vehicle indices", e)
            i, j = e
            if not (0 <= i < n and 0 <= j < n) or i == j:
                ctx.fail(p, f"must be two different indices in 0..{n - 1}", e)
            if (min(i, j), max(i, j)) in pairs:
                ctx.fail(p, "duplicate edge", e)
            pairs.add((min(i, j), max(i, j)))
        explicit_edges = tuple((int(i), int(j)) for i, j in raw_edges)
    elif "explicit_edges" in form:
        ctx.fail("formation.explicit_edges", f"only for edges explicit (edges is {edge_mode})",
                 form["explicit_edges"])
    try:
        build_edges(edge_mode, offsets, explicit_edges)
    except ValueError as exc:
        ctx.fail("formation.edges", " ".join(str(exc).split())[:200], edge_mode)

    constraints = _params(ctx, "constraints", constraints_raw, ConstraintParams, pset["constraints"],
                          skip=("edges", "explicit_edges"))
    constraints = dataclasses.replace(constraints, edges=edge_mode, explicit_edges=explicit_edges)

    if "spawn" in veh:
        if "anchor" in veh:
            ctx.fail("vehicles.anchor", "give spawn or anchor, not both", veh["anchor"])
        spawn = _rows(ctx, "vehicles.spawn", veh["spawn"], 3)
        if len(spawn) != n:
            ctx.fail("vehicles.spawn", f"must have vehicles.count = {n} rows (has {len(spawn)})", veh["spawn"])
    else:
        anchor = _vec(ctx, "vehicles.anchor", veh["anchor"]) if "anchor" in veh else (0.0, 0.0, 0.0)
        spawn = np.asarray(anchor) + offsets

    target = _vec(ctx, "target", raw["target"])

    obstacles_raw = raw.get("obstacles", [])
    obstacles_raw = [] if obstacles_raw is None else obstacles_raw
    if not isinstance(obstacles_raw, list):
        ctx.fail("obstacles", "must be a list of obstacles", obstacles_raw)
    obstacles = tuple(_parse_obstacle(ctx, f"obstacles[{i}]", o) for i, o in enumerate(obstacles_raw))

    # geometry sanity: nothing may start inside an obstacle or too close to another vehicle,
    # and no goal may sit inside an obstacle that never moves
    goals = np.asarray(target) + offsets
    spawn_path = "vehicles.spawn" if "spawn" in veh else "vehicles.anchor"
    if obstacles:
        from mission.method.obstacles import Obstacles   # not at import: it loads the compiled kernels
        shapes = Obstacles.from_specs(obstacles)
        spawn_inside, goal_inside = shapes.contains(spawn, 0.0), shapes.contains(goals, 0.0)
    for k, ob in enumerate(obstacles):
        bad = np.flatnonzero(spawn_inside[:, k])
        if bad.size:
            ctx.fail(spawn_path, f"vehicle {bad[0]} starts inside obstacles[{k}]",
                     [round(float(x), 3) for x in spawn[bad[0]]])
        static = ob.waypoints == () and ob.velocity == (0.0, 0.0, 0.0)
        bad = np.flatnonzero(goal_inside[:, k]) if static else ()
        if len(bad):
            ctx.fail("target", f"vehicle {bad[0]}'s goal is inside obstacles[{k}]", list(target))
    d_min, i, j = _min_pair_distance(spawn)
    if d_min < max(limits.min_separation_m, 1e-6):
        ctx.fail(spawn_path, f"vehicles {i} and {j} start {d_min:.3g} m apart, closer than "
                 f"limits.min_separation = {limits.min_separation_m:g} m",
                 [[round(float(x), 3) for x in spawn[i]], [round(float(x), 3) for x in spawn[j]]])

    sim = _parse_sim(ctx, raw.get("sim"), n)
    origin = _parse_origin(ctx, raw, sim)
    if origin is not None:
        sim = dataclasses.replace(sim, home=origin)   # the built-in vehicles start at the origin
    geofence = _parse_geofence(ctx, raw.get("geofence"), spawn, goals)
    security = _parse_security(ctx, raw.get("security"))
    failsafe = _params(ctx, "failsafe", raw.get("failsafe"), FailsafeSpec, {})

    scenario = Scenario(
        name=name, source=source, method=method, param_set=param_set,
        vehicles=VehicleSpec(count=n, spawn=_frozen(spawn)),
        formation=FormationSpec(shape=shape, offsets=_frozen(offsets), spacing_m=spacing),
        target=target, obstacles=obstacles, field=field_p, constraints=constraints, limits=limits,
        rate_hz=rate_hz, dt_s=dt, duration_s=duration, goal_tolerance_m=goal_tol, seed=seed, sim=sim,
        geofence=geofence, security=security, failsafe=failsafe, origin=origin)
    paths = {"slot": spawn_path, "goal": "target"}
    for label, point in fence_items(scenario):
        beyond = beyond_bounds(geofence, point)
        if beyond is not None:
            kind = label.split()[0]
            ctx.fail(paths.get(kind, label), f"{label if kind in paths else 'the obstacle'} is {beyond}",
                     [round(float(x), 3) for x in point])
    return scenario


def _parse_sim(ctx: _Ctx, raw, n: int) -> SimSpec:
    sim = _params(ctx, "sim", raw, SimSpec, {})
    if sim.base_port + PX4_LISTEN_OFFSET + n - 1 > 65535:
        ctx.fail("sim.base_port", f"too high for {n} vehicles (listen ports base + {PX4_LISTEN_OFFSET} + i "
                 "must stay <= 65535)", sim.base_port)
    _check_lla(ctx, "sim.home", sim.home)
    return sim


def _check_lla(ctx: _Ctx, path: str, lla: Vec3) -> Vec3:
    lat, lon, alt = lla
    if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0 and -1000.0 <= alt <= 10000.0):
        ctx.fail(path, "must be [lat in (-90, 90), lon in [-180, 180], alt in [-1000, 10000] m]", list(lla))
    return lla


def _parse_origin(ctx: _Ctx, raw: dict, sim: SimSpec) -> Vec3 | None:
    """The `origin` key, else sim.home when the file (or an override) writes it, else None: the
    default sim.home is PX4 SITL's Zurich, and a fleet elsewhere flown about it is lost."""
    home_written = isinstance(raw.get("sim"), dict) and "home" in raw["sim"]
    if "origin" not in raw:
        return sim.home if home_written else None
    origin = _check_lla(ctx, "origin", _vec(ctx, "origin", raw["origin"]))
    if home_written and origin != sim.home:
        ctx.fail("origin", f"differs from sim.home {list(sim.home)}: give one of them", list(origin))
    return origin


def _parse_geofence(ctx: _Ctx, raw, spawn: np.ndarray, goals: np.ndarray) -> GeofenceSpec:
    raw = {} if raw is None else raw
    _mapping(ctx, "geofence", raw, ("enabled", "max_altitude", "max_distance", "polygon", "action"))
    fence = _params(ctx, "geofence", {k: v for k, v in raw.items() if k != "polygon"}, GeofenceSpec, {},
                    skip=("polygon",))
    polygon: tuple[tuple[float, float], ...] = ()
    if "polygon" in raw:
        poly = _rows(ctx, "geofence.polygon", raw["polygon"], 2)
        if len(poly) < 3:
            ctx.fail("geofence.polygon", "needs at least 3 [x, y] vertices", raw["polygon"])
        polygon = tuple((float(x), float(y)) for x, y in poly)
    fence = dataclasses.replace(fence, polygon=polygon)
    if not fence.enabled:
        return fence
    # a mission that starts or ends outside its own fence is a config error, not a breach
    shape = Geofence.from_spec(fence, margin_m=0.0)
    for what, pts in (("start", spawn), ("goal", goals)):
        bad = np.flatnonzero(~shape.contains(pts, tol=0.0))
        if bad.size:
            ctx.fail("geofence", f"the {what} of vehicle {bad[0]} is outside the fence",
                     [round(float(x), 3) for x in pts[bad[0]]])
    return fence


_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")


def _parse_security(ctx: _Ctx, raw) -> SecuritySpec:
    """signing_key: 64 hex characters, or key_file: a file holding them (relative to the config)."""
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        ctx.fail("security", "must be a mapping with signing_key or key_file (value not shown)")
    _mapping(ctx, "security", raw, ("signing_key", "key_file"))
    if "signing_key" in raw and "key_file" in raw:
        ctx.fail("security", "give signing_key or key_file, not both")
    if "signing_key" in raw:
        key = raw["signing_key"]
        if not isinstance(key, str) or not _HEX_KEY.fullmatch(key.strip()):
            size = f"{len(key)} characters" if isinstance(key, str) else type(key).__name__
            # never echo key material, not even a wrong key
            ctx.fail("security.signing_key", f"must be 64 hex characters (32 bytes) (got <hidden: {size}>)")
        return SecuritySpec(signing_key=bytes.fromhex(key.strip()))
    if "key_file" in raw:
        name = raw["key_file"]
        if not isinstance(name, str) or not name.strip() or not name.isprintable():
            ctx.fail("security.key_file", "must be a file path", name)
        path = Path(name).expanduser()
        if not path.is_absolute():
            path = Path(ctx.source).parent / path
        try:
            # a regular, small file only: a device or FIFO would block the loader
            if not path.is_file() or path.stat().st_size > 1024:
                ctx.fail("security.key_file", "must be a regular file of at most 1 KiB", str(path))
            text = path.read_text(encoding="ascii").strip()
        except (OSError, UnicodeDecodeError) as exc:
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else "not ASCII text"
            ctx.fail("security.key_file", f"cannot read the key file: {reason}", str(path))
        if not _HEX_KEY.fullmatch(text):
            ctx.fail("security.key_file", "the file must hold 64 hex characters (32 bytes); contents not shown",
                     str(path))
        return SecuritySpec(signing_key=bytes.fromhex(text), key_file=str(path))
    return SecuritySpec()
