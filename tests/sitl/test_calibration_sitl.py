"""Real PX4 SITL and ArduCopter SITL at speedup 1, flown side by side with the personas calibrated on
them: the position steps (tests/steptest.py STEP_PROFILE) on three of each, then `formation fly` of the triangle
on each real fleet, held to the issue's quality targets and to its model flown the same way at the
same time (tests/sim_vehicle/test_calibration.py compares with the stored real flights instead).

One fleet of three per autopilot for the module, both started together: their estimators settle
(~40 s of vehicle time) once, and at speedup 1 the six instances and the six simulated vehicles
take well under the host's two cores, so both personas' profiles are flown at once."""
import json
import math
import threading

import pytest

import sitlproc
import steptest
from flights import assert_flown, fly
from simproc import start_sim

pytestmark = pytest.mark.sitl

RUNS = 3
PERSONAS = ("ardupilot", "px4")
FIRST = {"px4": 0, "arducopter": 60}     # PX4 API links 14540-14542; ArduCopter UDP 15980+
SYSID0 = {"px4": FIRST["px4"], "arducopter": 0}   # PX4's sysid is its instance + 1, ArduCopter's k + 1


@pytest.fixture(scope="module")
def fleets():
    started = {}
    try:
        for persona in PERSONAS:
            kind = steptest.SITL_KIND[persona]
            started[persona] = sitlproc.start(kind, RUNS, 1.0, first=FIRST[kind])
        yield started
    finally:
        for fleet in started.values():
            fleet.stop()


def _fly_profiles(flights: list[tuple[str, int, str]]) -> list[dict]:
    """(url, sysid, persona) each flown through the profile by its own thread; the traces."""
    traces: list = [None] * len(flights)

    def one(k, url, sysid, persona):
        link = steptest.UdpLink(url)
        try:
            traces[k] = steptest.Flight(link, persona, target_system=sysid,
                                        profile=steptest.STEP_PROFILE).fly(log=lambda s: None)
        finally:
            link.close()
    threads = [threading.Thread(target=one, args=(k, *f)) for k, f in enumerate(flights)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    missing = [flights[k] for k, tr in enumerate(traces) if tr is None]
    assert not missing, f"profile not flown on {missing}"
    return traces


@pytest.fixture(scope="module")
def step_traces(fleets, tmp_path_factory):
    """persona -> (real traces, simulated traces): every real and simulated vehicle flown at once."""
    out = tmp_path_factory.mktemp("steps")
    flights, groups = [], []
    with start_sim(count=RUNS, persona="px4", speedup=1.0, airframe=None) as px4_sim, \
            start_sim(count=RUNS, persona="ardupilot", speedup=1.0, airframe=None) as ap_sim:
        sims = {"px4": px4_sim, "ardupilot": ap_sim}
        for persona in PERSONAS:
            kind, sim = steptest.SITL_KIND[persona], sims[persona]
            for k, url in enumerate(fleets[persona].endpoints):
                flights.append((url, SYSID0[kind] + k + 1, persona))
                groups.append((persona, "real", k))
            for k in range(RUNS):
                flights.append((f"udpin:127.0.0.1:{sim.base_port + k}", sim.sysid(k), persona))
                groups.append((persona, "sim", k))
        traces = _fly_profiles(flights)
    result = {p: ([], []) for p in PERSONAS}
    for (persona, which, k), trace in zip(groups, traces):   # for a post-mortem (steptest.load / figures)
        steptest.save(out / f"{persona}_{which}_{k}.npz", trace, {"persona": persona})
        result[persona][0 if which == "real" else 1].append(trace)
    return result, out


@pytest.mark.parametrize("persona", PERSONAS)
def test_step_profile_side_by_side(persona, step_traces):
    traces, where = step_traces
    real, simulated = traces[persona]
    # A real run whose vehicle did not follow a step (PX4 failing safe on a starved setpoint stream,
    # once: its step never rose, and the ensemble's mean rise read NaN) measures the host, not the
    # autopilot: left out, as long as two real runs remain. The simulated runs are never left out.
    flown = [tr for tr in real if _followed_every_step(tr)]
    assert len(flown) >= 2, f"{persona}: only {len(flown)} of {RUNS} real runs followed every step; traces in {where}"
    for k, trace in enumerate(simulated):
        assert _followed_every_step(trace), f"{persona}: simulated run {k} missed a step; traces in {where}"
    real_figs, sim_figs = steptest.ensemble_figures(flown), steptest.ensemble_figures(simulated)
    gaps: list[str] = []
    for group in ("horizontal", "vertical"):
        noise = steptest.step_noise(flown, simulated, group)
        off = steptest.step_differences(sim_figs[group], real_figs[group], persona, noise)
        gap = steptest.known_step_gap(persona, group, off)
        assert not off or gap, f"{persona} {group} (sim, real) outside {steptest.STEP_TOLERANCE:.0%}: {off}; traces in {where}"
        if gap:
            gaps.append(f"{group}: {gap}")
    if gaps:
        pytest.xfail("; ".join(gaps) + f"; traces in {where}")


def _followed_every_step(trace: dict) -> bool:
    figs = steptest.figures(trace)
    return all(math.isfinite(figs[name]["rise_s"]) for name in steptest.STEPS)


@pytest.fixture(scope="module")
def triangles(fleets, tmp_path_factory):
    """persona -> its output folder with real/ and sim/: the triangle flown by `formation fly` on the
    real fleet and, at the same time, on the model standing where the real ones stand. Flown on
    first use, one persona at a time."""
    flown = {}

    def flight(persona):
        if persona not in flown:
            out = tmp_path_factory.mktemp(f"triangle_{persona}")
            results = {}
            run = threading.Thread(target=lambda: results.setdefault(
                "sim", steptest.fly_triangle_like_the_sitl(persona, out / "sim")))
            run.start()
            results["real"] = fly(fleets[persona], out / "real")
            run.join()
            flown[persona] = (out, results)
        return flown[persona]
    return flight


@pytest.mark.parametrize("persona", PERSONAS)
def test_triangle_at_speedup_1(persona, triangles):
    out, results = triangles(persona)
    if persona == "ardupilot":
        assert_flown(results["real"], out / "real", settle_s=22.0, formation_error_m=0.10, tilt_rad=0.35,
                     speed_mps=5.5)
    else:
        assert_flown(results["real"], out / "real", settle_s=22.0, formation_error_m=0.15, tilt_rad=0.35)


@pytest.mark.parametrize("persona", PERSONAS)
def test_triangle_side_by_side(persona, triangles):
    out, results = triangles(persona)
    for name, proc in results.items():
        assert proc.returncode == 0, (name, proc.stderr[-3000:])
    sim, real = (json.loads((out / name / "report.json").read_text()) for name in ("sim", "real"))
    off = steptest.flight_differences(sim, real)
    gap = steptest.known_flight_gap(persona, off)
    if gap:
        pytest.xfail(gap)
    assert not off, f"{persona} (sim, real) outside {steptest.FLIGHT_TOLERANCE:.0%}: {off}"
