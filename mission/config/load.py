"""Reading a scenario file: YAML (errors as ConfigError lines), overrides by dotted path, then
validation (mission.config.validate.parse_scenario)."""
from __future__ import annotations

import copy
import re
from pathlib import Path

import yaml

from mission.config.types import ConfigError, Scenario
from mission.config.validate import parse_scenario, show_value


def _apply_overrides(ctx_source: str, raw, overrides) -> tuple[dict, frozenset[str]]:
    """Set dotted paths (``a.b``, ``obstacles[1].radius``) in the raw YAML tree before validation."""
    if overrides is None:
        return raw, frozenset()
    if not isinstance(overrides, dict):
        raise ConfigError(f"{ctx_source}: overrides: must be a dict of dotted path -> value "
                          f"(got {show_value(overrides)})")
    if not isinstance(raw, dict):
        return raw, frozenset()      # the top-level error is reported by the normal validation
    tree = copy.deepcopy(raw)
    done = set()
    for dotted, value in overrides.items():
        if not isinstance(dotted, str) or not _OVERRIDE_PATH.fullmatch(dotted):
            raise ConfigError(f"{ctx_source}: override {show_value(dotted)}: must be a dotted path like "
                              f"'constraints.enabled' or 'obstacles[0].radius' (got {show_value(value)})")
        tokens = _OVERRIDE_TOKEN.findall(dotted)
        node = tree
        for n_tok, (key, index) in enumerate(tokens):
            last = n_tok == len(tokens) - 1
            slot = key if key else int(index)
            if isinstance(slot, str):
                if not isinstance(node, dict):
                    raise ConfigError(f"{ctx_source}: override {dotted!r}: {slot!r} is inside a "
                                      f"non-mapping (got {show_value(node)})")
                if last:
                    node[slot] = copy.deepcopy(value)
                else:
                    if node.get(slot) is None:
                        node[slot] = {} if tokens[n_tok + 1][0] else []
                    node = node[slot]
            else:
                if not isinstance(node, list) or not -len(node) <= slot < len(node):
                    raise ConfigError(f"{ctx_source}: override {dotted!r}: index [{slot}] out of range "
                                      f"(got {show_value(node)})")
                if last:
                    node[slot] = copy.deepcopy(value)
                else:
                    node = node[slot]
        done.add(dotted)
    return tree, frozenset(done)


_OVERRIDE_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\[\d+\])*(\.[A-Za-z_][A-Za-z0-9_]*(\[\d+\])*)*")
_OVERRIDE_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")

def _read_yaml(source: str, path: Path):
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{source}: file not found") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{source}: not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise ConfigError(f"{source}: cannot read file: {exc.strerror or exc}") from None
    try:
        return yaml.safe_load(text)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "somewhere"
        what = " ".join(str(exc.problem or exc.context or "invalid YAML").split())
        raise ConfigError(f"{source}: {where}: YAML syntax error: {what}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: YAML error: {' '.join(str(exc).split())}") from None
    except RecursionError:
        raise ConfigError(f"{source}: YAML nested too deeply") from None
    except (ValueError, TypeError, OverflowError) as exc:
        # safe_load itself raises these for e.g. an impossible date (2021-02-30)
        raise ConfigError(f"{source}: YAML value error: {' '.join(str(exc).split())}") from None


def load_scenario(path, overrides: dict[str, object] | None = None) -> Scenario:
    """Load and validate a scenario YAML file; `overrides` sets dotted paths before validation.

    Raises ConfigError with one line "<file>: <field.path>: <problem> (got <value>)".
    """
    source = str(path)
    raw = _read_yaml(source, Path(path))
    raw, overridden = _apply_overrides(source, raw, overrides)
    return parse_scenario(raw, source=source, overridden=overridden)
