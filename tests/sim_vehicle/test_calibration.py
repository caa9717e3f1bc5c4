"""The personas' default vehicle models against the real SITLs' recorded behaviour (tests/data/sitl,
recorded by tests/data/record_sitl_traces.py): the same step profile (tests/steptest.py) flown on
an in-process SimServer, and the triangle flight, compared with what PX4 SIH and ArduCopter SITL did.
No SITL needed; tests/sitl/test_calibration_sitl.py flies both side by side when it is there."""
import json
from functools import lru_cache
from pathlib import Path

import pytest

import steptest
from sim_vehicle.models import persona_model
from sim_vehicle.personas import make_persona

# ~20 simulated minutes of flight (six step profiles, two triangles at speedup 1): its own tier, run
# by CI after the main suite, so its CPU-bound step profiles do not starve the suite's UDP flights
pytestmark = [pytest.mark.slow, pytest.mark.conformance]

DATA = Path(__file__).resolve().parents[1] / "data" / "sitl"
# Simulated runs per persona. PX4's model wanders like EKF2 on SIH, and three runs' mean step is
# mostly that wander: seeds 0-2 read a 12.8 % horizontal overshoot, 3-5 8.2 % (real: 8.5 %), and
# which one a run meets depends on when it starts (reading two more parameters moved it); six
# runs' mean is 9.5 %. ArduCopter's hovers within millimetres: three are enough.
SEEDS = {"px4": tuple(range(6)), "ardupilot": (0, 1, 2)}


@lru_cache
def real_figures(kind: str) -> dict:
    traces = [steptest.load(p)[0] for p in sorted(DATA.glob(f"steps_{kind}_*.npz"))]
    assert len(traces) >= 2, f"no stored {kind} traces in {DATA}"
    return steptest.ensemble_figures(traces)


@lru_cache
def sim_figures(persona: str) -> dict:
    traces = [steptest.Flight(steptest.InProcessLink(persona, seed=seed), persona).fly(log=lambda s: None)
              for seed in SEEDS[persona]]
    return steptest.ensemble_figures(traces)


@pytest.mark.parametrize("group", ["horizontal", "vertical"])
@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_step_response_within_20_percent_of_the_real_sitl(persona, group):
    real = real_figures(steptest.SITL_KIND[persona])[group]
    off = steptest.step_differences(sim_figures(persona)[group], real, persona)
    assert not off, f"{persona} {group} (sim, real) outside {steptest.STEP_TOLERANCE:.0%}: {off}"


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_velocity_step_speed_and_tilt_within_20_percent(persona):
    # a 4 m/s step: PX4 SIH's drag (SIH_KDV) holds it near 3.4 m/s without feed-forward; the tilt it
    # takes comes from MPC_XY_VEL_P_ACC / the path's acceleration limit
    real, sim = real_figures(steptest.SITL_KIND[persona])["vel_step"], sim_figures(persona)["vel_step"]
    for key in ("speed_max_mps", "tilt_max_rad"):
        assert steptest.within(sim[key], real[key], steptest.STEP_TOLERANCE), (persona, key, sim[key], real[key])


def test_px4_hover_wanders_like_its_estimator():
    # tenths of a metre off the setpoint, as EKF2 on SIH (0.29-0.39 m rms, 0.7-0.9 m at most measured)
    sim, real = sim_figures("px4"), real_figures("px4")
    assert 0.5 * real["hover_std_m"] <= sim["hover_std_m"] <= 1.2 * real["hover_std_m"], (sim, real)
    assert sim_figures("ardupilot")["hover_err_max_m"] <= 1.2 * real_figures("arducopter")["hover_err_max_m"]


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_limits_and_gains_come_from_the_real_parameters(persona):
    # the parameters each stored real flight read off its autopilot
    params = steptest.load(sorted(DATA.glob(f"steps_{steptest.SITL_KIND[persona]}_*.npz"))[0])[1]["params"]
    p = make_persona(persona)
    defaults = {d.name: d.default for d in p.params}
    for name in (("MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN", "MPC_TILTMAX_AIR") if persona == "px4"
                 else ("WPNAV_SPEED", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN", "ANGLE_MAX")):
        assert defaults[name] == pytest.approx(params[name], rel=1e-6), name
    m = persona_model(p)
    if persona == "px4":
        g, af = m.gains, m.airframe
        assert (g.pos_p_xy, g.vel_p_xy, g.vel_i_xy, g.vel_d_xy, g.pos_p_z, g.vel_p_z, g.vel_i_z) == pytest.approx(
            tuple(params[k] for k in ("MPC_XY_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC",
                                      "MPC_Z_P", "MPC_Z_VEL_P_ACC", "MPC_Z_VEL_I_ACC")), rel=1e-6)
        assert (af.mass_kg, af.max_thrust_per_motor_n, af.motor_time_constant_s, af.drag_coeff_n_s_per_m[0]) == \
            pytest.approx((params["SIH_MASS"], params["SIH_T_MAX"], params["SIH_T_TAU"], params["SIH_KDV"]), rel=1e-6)
        assert (g.thrust_min, g.thrust_max) == pytest.approx((params["MPC_THR_MIN"], params["MPC_THR_MAX"]), rel=1e-6)
    else:
        g = m.gains
        assert (g.vel_p_xy, g.vel_p_z) == pytest.approx((params["PSC_VELXY_P"], params["PSC_VELZ_P"]))
        assert (g.shape_acc_xy, g.shape_jerk_xy, g.shape_jerk_z) == pytest.approx(
            (params["WPNAV_ACCEL"] / 100, params["PSC_JERK_XY"], params["PSC_JERK_Z"]))


# ------------------------------------------------------------------------------ triangle flight --
def real_triangle(kind: str) -> dict:
    reports = [json.loads(p.read_text()) for p in sorted(DATA.glob(f"triangle_{kind}_*.json"))]
    assert reports, f"no stored {kind} triangle flight in {DATA}"
    return {k: sum(r[k] for r in reports) / len(reports) for k in steptest.TRIANGLE_FIGURES}


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_triangle_flight_within_25_percent_of_the_real_sitl(persona, tmp_path):
    # at speedup 1 as the real ones flew (at speedup 4 beside a busy suite the coordinator falls
    # behind and the figures change)
    res = steptest.fly_triangle_like_the_sitl(persona, tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads((tmp_path / "report.json").read_text())
    assert r["reached"]
    off = steptest.flight_differences(r, real_triangle(steptest.SITL_KIND[persona]))
    gap = steptest.known_flight_gap(persona, off)
    if gap:
        pytest.xfail(gap)
    assert not off, f"{persona} (sim, real) outside {steptest.FLIGHT_TOLERANCE:.0%}: {off}"
