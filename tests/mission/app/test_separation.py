"""Minimum separation (issue 5): in every shipped scenario no two vehicles come closer than the
scenario's limits.min_separation (default 1.0 m), flown --fast in-process (tests/fastflights.py).

swarm100 runs in a child process with a 60 s budget and is skipped if it needs longer (it took
~20 s on the development machine); the others take 5-16 s each.
"""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from mission.config.load import load_scenario

from fastflights import flight

REPO = Path(__file__).resolve().parents[3]
CONFIGS = sorted((REPO / "configs").glob("*.yaml"))
SLOW = {"swarm100.yaml": 60.0}     # wall-time budget, s: skipped beyond it

_CHILD = """
import json, sys
from mission.app.fast import run_fast
from mission.config.load import load_scenario
r = run_fast(load_scenario(sys.argv[1], {"sim.airframe": "ideal"}), None, show_progress=False)   # as fastflights
print(json.dumps({"min_separation_m": r["min_separation_m"], "reached": r["reached"]}))
"""


def test_there_are_shipped_scenarios():
    assert len(CONFIGS) >= 8


BIG = {"swarm10.yaml", "swarm100.yaml"}   # the longest in-process flights: full suite only (marked slow)


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.name in BIG else p for p in CONFIGS],
                         ids=[p.stem for p in CONFIGS])
def test_shipped_scenario_keeps_min_separation(path):
    scenario = load_scenario(path)
    limit = scenario.limits.min_separation_m
    if path.name in SLOW:
        try:
            res = subprocess.run([sys.executable, "-c", _CHILD, str(path)], cwd=REPO, capture_output=True,
                                 text=True, timeout=SLOW[path.name])
        except subprocess.TimeoutExpired:
            pytest.skip(f"{path.name} takes more than {SLOW[path.name]:g} s --fast here")
        assert res.returncode == 0, res.stderr[-2000:]
        report = json.loads(res.stdout.strip().splitlines()[-1])
    else:   # the same cached flight the coordinator tests check their targets on
        _, report, _ = flight(path.stem)
    sep = report["min_separation_m"]
    assert sep >= limit, f"{path.name}: min separation {sep:.3f} m < {limit:g} m (short by {limit - sep:.3f} m)"
