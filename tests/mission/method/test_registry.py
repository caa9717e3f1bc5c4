"""mission.method.registry: one list of methods, read by the loader and the CLI, building each."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from contracts.fleet import FleetState
from mission.config.load import load_scenario
from mission.config.types import ConfigError
from mission.method.reference_formation import ReferenceFormation
from mission.method.registry import METHODS, make_controller

TRIANGLE = Path(__file__).resolve().parents[3] / "configs" / "triangle.yaml"


@pytest.mark.parametrize("name", METHODS)
def test_every_registered_method_loads_builds_and_steps(name):
    sc = load_scenario(TRIANGLE, {"method": name})
    ctl = make_controller(sc, sc.vehicles.spawn)
    assert type(ctl) is METHODS[name] and isinstance(ctl, ReferenceFormation)
    assert ctl.edges.shape[1] == 2 and ctl.desired.shape == (ctl.edges.shape[0],)
    n = sc.vehicles.count
    sp = ctl.step(0.02, FleetState(t=0.02, pos=sc.vehicles.spawn.copy(), vel=np.zeros((n, 3)), tilt=np.zeros(n),
                                   healthy=np.ones(n, bool)))
    assert sp.pos.shape == (n, 3) and np.all(np.isfinite(sp.pos))


def test_an_unregistered_method_is_refused_by_the_loader_and_by_make_controller():
    with pytest.raises(ConfigError, match="method: must be one of " + " [|] ".join(METHODS)):
        load_scenario(TRIANGLE, {"method": "swarm-magic"})
    sc = dataclasses.replace(load_scenario(TRIANGLE), method="swarm-magic")
    with pytest.raises(ValueError, match="swarm-magic"):
        make_controller(sc, sc.vehicles.spawn)


def test_only_the_coordinator_builds_constraint_dynamics():
    sc = load_scenario(TRIANGLE)
    built = {name: hasattr(make_controller(dataclasses.replace(sc, method=name), sc.vehicles.spawn), "dynamics")
             for name in METHODS}
    assert built == {name: name == "apf-cd" for name in METHODS}
