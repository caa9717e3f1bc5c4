"""The personas flown side by side with the real SITL each is calibrated on, at the same time and
speedup 1: the step profile (tests/steptest.py) on three of each, then the triangle flight
(tests/sim_vehicle/test_calibration.py compares with the stored real flights instead)."""
import json
import math
import threading

import pytest

import sitlproc
import steptest
from flights import fly
from simproc import start_sim

pytestmark = pytest.mark.sitl

RUNS = 3
FIRST = {"px4": 0, "arducopter": 60}     # PX4 API links 14540-14542; ArduCopter UDP 15980+
SYSID0 = {"px4": FIRST["px4"], "arducopter": 0}   # PX4's sysid is its instance + 1, ArduCopter's k + 1


def _fly_profiles(flights: list[tuple[str, int, str]]) -> list[dict]:
    """(url, sysid, persona) each flown through the profile by its own thread; the traces."""
    traces: list = [None] * len(flights)

    def one(k, url, sysid, persona):
        link = steptest.UdpLink(url)
        try:
            traces[k] = steptest.Flight(link, persona, target_system=sysid).fly(log=lambda s: None)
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


@pytest.mark.parametrize("persona", ["ardupilot", "px4"])
def test_step_profile_side_by_side(persona, tmp_path):
    kind = steptest.SITL_KIND[persona]
    fleet = sitlproc.start(kind, RUNS, 1.0, first=FIRST[kind])
    try:
        with start_sim(count=RUNS, persona=persona, speedup=1.0, airframe=None) as sim:
            real_urls = [(url, SYSID0[kind] + k + 1, persona) for k, url in enumerate(fleet.endpoints)]
            sim_urls = [(f"udpin:127.0.0.1:{sim.base_port + k}", sim.sysid(k), persona) for k in range(RUNS)]
            traces = _fly_profiles(real_urls + sim_urls)
    finally:
        fleet.stop()
    for k, trace in enumerate(traces):   # for a post-mortem (tests/steptest.py load / figures)
        steptest.save(tmp_path / f"{'real' if k < RUNS else 'sim'}_{k % RUNS}.npz", trace, {"persona": persona})
    # A real run whose vehicle did not follow a step (PX4 failing safe on a starved setpoint stream,
    # once: its step never rose, and the ensemble's mean rise read NaN) measures the host, not the
    # autopilot: left out, as long as two real runs remain. The simulated runs are never left out.
    flown = [tr for tr in traces[:RUNS] if _followed_every_step(tr)]
    assert len(flown) >= 2, f"{persona}: only {len(flown)} of {RUNS} real runs followed every step; traces in {tmp_path}"
    for k in range(RUNS, len(traces)):
        assert _followed_every_step(traces[k]), f"{persona}: simulated run {k - RUNS} missed a step; traces in {tmp_path}"
    real, simulated = steptest.ensemble_figures(flown), steptest.ensemble_figures(traces[RUNS:])
    for group in ("horizontal", "vertical"):
        off = steptest.step_differences(simulated[group], real[group], persona)
        assert not off, f"{persona} {group} (sim, real) outside {steptest.STEP_TOLERANCE:.0%}: {off}; traces in {tmp_path}"


def _followed_every_step(trace: dict) -> bool:
    figs = steptest.figures(trace)
    return all(math.isfinite(figs[name]["rise_s"]) for name in steptest.STEPS)


@pytest.mark.parametrize("persona", ["ardupilot", "px4"])
def test_triangle_side_by_side(persona, tmp_path):
    kind = steptest.SITL_KIND[persona]
    fleet = sitlproc.start(kind, 3, 1.0, first=FIRST[kind])
    results = {}
    try:
        run = threading.Thread(target=lambda: results.setdefault(
            "sim", steptest.fly_triangle_like_the_sitl(persona, tmp_path / "sim")))
        run.start()
        results["real"] = fly(fleet, tmp_path / "real")
        run.join()
    finally:
        fleet.stop()
    for name, proc in results.items():
        assert proc.returncode == 0, (name, proc.stderr[-3000:])
    sim, real = (json.loads((tmp_path / name / "report.json").read_text()) for name in ("sim", "real"))
    off = steptest.flight_differences(sim, real)
    gap = steptest.known_flight_gap(persona, off)
    if gap:
        pytest.xfail(gap)
    assert not off, f"{persona} (sim, real) outside {steptest.FLIGHT_TOLERANCE:.0%}: {off}"
