"""Property tests of the scenario loader: whatever the YAML, the only exception is a one-line
ConfigError that names the file and a field path (or the line, for YAML syntax errors)."""
from __future__ import annotations

import copy
import re
import tempfile
from pathlib import Path

import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from mission.config.load import load_scenario
from mission.config.types import ConfigError, Scenario
from mission.config.validate import parse_scenario

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
# swarm100 is left out only for speed (its rigidity rank check takes ~0.3 s per load)
BASES = {p.stem: yaml.safe_load(p.read_text()) for p in sorted(CONFIGS.glob("*.yaml")) if p.stem != "swarm100"}
SRC = "fuzz.yaml"
# a field path: dotted names and [index] / [quoted odd key] parts, or "(top level)"
PATH = r"(\(top level\)|[A-Za-z_][\w-]*|\[.*?\])(\.[A-Za-z_][\w-]*|\[.*?\])*"
FIELD_MSG = re.compile(rf"^fuzz\.yaml: (?P<path>{PATH}): (?P<problem>.+)$")
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

scalars = (st.none() | st.booleans() | st.integers(-10**30, 10**30)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8)
           | st.sampled_from(["apf-cd", "paper", "tuned", "ellipsoid", "cylinder", "grid", "explicit"]))
values = st.recursive(scalars, lambda kids: st.lists(kids, max_size=5)
                      | st.dictionaries(st.text(max_size=8), kids, max_size=4), max_leaves=25)


def check(fn) -> Scenario | None:
    """Run a load; the only acceptable failure is a ConfigError naming a field path."""
    try:
        return fn()
    except ConfigError as exc:
        msg = str(exc)
        assert "\n" not in msg and len(msg) < 400, msg
        assert FIELD_MSG.match(msg), msg
        return None


def paths(tree, prefix=()):
    """Every (key/index path) inside a YAML tree."""
    out = [prefix] if prefix else []
    if isinstance(tree, dict):
        for k, v in tree.items():
            out += paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out += paths(v, prefix + (i,))
    return out


def dotted(path) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path).lstrip(".")


@SETTINGS
@given(values)
def test_arbitrary_trees_raise_only_config_errors(tree):
    assert check(lambda: parse_scenario(tree, source=SRC)) is None or isinstance(tree, dict)


@SETTINGS
@given(st.dictionaries(st.sampled_from(["name", "method", "param_set", "vehicles", "formation", "target",
                                        "obstacles", "field", "constraints", "limits", "dt", "sim",
                                        "geofence", "security"]),
                       values, max_size=8))
def test_trees_with_the_right_top_keys_raise_only_config_errors(tree):
    check(lambda: parse_scenario(tree, source=SRC))


@SETTINGS
@given(st.sampled_from(sorted(BASES)), st.data())
def test_mutated_valid_configs_raise_only_config_errors(name, data):
    tree = copy.deepcopy(BASES[name])
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(paths(tree)))
        parent = tree
        for p in path[:-1]:
            parent = parent[p]
        action = data.draw(st.sampled_from(["replace", "delete", "add-key"]))
        if action == "replace":
            parent[path[-1]] = data.draw(values)
        elif action == "delete":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[data.draw(st.text(min_size=1, max_size=6))] = data.draw(values)
        if not paths(tree):
            break
    check(lambda: parse_scenario(tree, source=SRC))


@SETTINGS
@given(st.sampled_from(sorted(BASES)), st.data())
def test_overrides_raise_only_config_errors(name, data):
    existing = [dotted(p) for p in paths(BASES[name])]
    keys = st.sampled_from(existing) | st.text(max_size=12) | st.from_regex(r"[a-z_]{1,6}(\.[a-z_]{1,6}){0,2}", fullmatch=True)
    overrides = data.draw(st.dictionaries(keys, values, max_size=3))
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / SRC
        p.write_text(yaml.safe_dump(BASES[name]))
        try:
            load_scenario(p, overrides)
        except ConfigError as exc:
            msg = str(exc)
            assert msg.startswith(f"{p}: ") and "\n" not in msg, msg
            rest = msg[len(f"{p}: "):]
            assert re.match(rf"({PATH}: .+|override .+: .+)", rest), msg


@SETTINGS
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode)
       | st.sampled_from(sorted(BASES)).flatmap(
           lambda n: st.integers(0, 2000).map(lambda k: (CONFIGS / f"{n}.yaml").read_bytes()[:k])))
def test_arbitrary_file_bytes_raise_only_config_errors(blob):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / SRC
        p.write_bytes(blob)
        try:
            load_scenario(p)
        except ConfigError as exc:
            msg = str(exc)
            assert msg.startswith(f"{p}: ") and "\n" not in msg, msg
            rest = msg[len(f"{p}: "):]
            # a field path, a YAML line, or a file-level problem (encoding)
            assert re.match(rf"({PATH}: .+|line \d+, column \d+: YAML syntax error: .+|not UTF-8 text"
                            r"|YAML (value )?error|YAML nested too deeply)", rest), msg
