"""Record the real autopilots' behaviour the simulator's personas are calibrated against.

    python tests/data/record_sitl_traces.py steps px4 [--runs 3]        # PX4 SIH instances 0..runs-1
    python tests/data/record_sitl_traces.py steps arducopter [--runs 2] # ArduCopter instances 60..
    python tests/data/record_sitl_traces.py triangle px4|arducopter     # formation fly configs/triangle.yaml
    python tests/data/record_sitl_traces.py steps px4 --sim             # the same on sim-vehicle --persona px4
    python tests/data/record_sitl_traces.py figures                     # recompute figures.json from the traces

Needs ../shared/sitl (tests/sitl/sitlproc.py). Every run is at speedup 1 (PX4 SIH is lockstep, so
its own clock is right under load; ArduCopter at 1 is what its figures were taken at), each
vehicle flown by its own thread. Writes tests/data/sitl/: steps_<kind>_<k>.npz (tests/steptest.py's
trace), triangle_<kind>_<k>.json (the flight report's figures) and figures.json (every run's
derived figures, keyed by file name), which tests/sim_vehicle/test_calibration.py compares with.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import threading
from pathlib import Path

HERE = Path(__file__).resolve().parent
TESTS = HERE.parent
sys.path[:0] = [str(TESTS), str(TESTS / "sitl"), str(TESTS.parent)]

import sitlproc  # noqa: E402
import steptest  # noqa: E402

OUT = HERE / "sitl"
FIRST = {"px4": 0, "arducopter": 60}     # the instance numbers this machine leaves to us
SYSID0 = {"px4": FIRST["px4"], "arducopter": 0}   # PX4's sysid is instance + 1, ArduCopter's k + 1
PERSONA = {kind: persona for persona, kind in steptest.SITL_KIND.items()}
TRIANGLE_KEYS = ("reached", "settle_time_s", "formation_error_max_m", "formation_error_mean_m", "edge_error_max_m",
                 "min_separation_m", "max_tilt_rad", "max_speed_mps", "duration_s")


def _next_index(prefix: str) -> int:
    taken = [int(p.stem.rsplit("_", 1)[1]) for p in OUT.glob(prefix + "_*.*") if p.stem.rsplit("_", 1)[1].isdigit()]
    return max(taken, default=-1) + 1


def update_figures(name: str, figs: dict) -> None:
    path = OUT / "figures.json"
    allf = json.loads(path.read_text()) if path.exists() else {}
    allf[name] = figs
    path.write_text(json.dumps(dict(sorted(allf.items())), indent=1) + "\n")


def record_steps(kind: str, runs: int, sim: bool) -> None:
    if sim:
        from simproc import start_sim
        ctx = start_sim(count=runs, persona=PERSONA[kind], speedup=1.0, airframe=None)   # its calibrated model
        sim_proc = ctx.__enter__()
        urls = [f"udpin:127.0.0.1:{sim_proc.base_port + i}" for i in range(runs)]
        stop = lambda: ctx.__exit__(None, None, None)   # noqa: E731
    else:
        fleet = sitlproc.start(kind, runs, 1.0, first=FIRST[kind])
        urls, stop = fleet.endpoints, fleet.stop
    prefix = f"steps_{'sim' + PERSONA[kind] if sim else kind}"
    first = _next_index(prefix)
    results, params, errors = {}, {}, []

    def one(k, url):
        link = steptest.UdpLink(url)
        try:
            flight = steptest.Flight(link, PERSONA[kind], target_system=SYSID0[kind] + k + 1)
            results[k] = flight.fly(log=lambda s: print(f"[{kind} {k}] {s}", flush=True))
            params[k] = flight.params_read
        except Exception as e:      # one vehicle's failure must not lose the others' runs
            errors.append((k, repr(e)))
        finally:
            link.close()
    try:
        threads = [threading.Thread(target=one, args=(k, u)) for k, u in enumerate(urls)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    finally:
        stop()
    OUT.mkdir(exist_ok=True)
    for k, trace in sorted(results.items()):
        name = f"{prefix}_{first + k}"
        steptest.save(OUT / f"{name}.npz", trace, {"kind": kind, "sim": sim, "speedup": 1.0,
                                                   "params": params.get(k, {})})
        figs = steptest.figures(trace)
        update_figures(name, figs)
        print(name, json.dumps(figs))
    if errors:
        print("failed:", errors, file=sys.stderr)


def record_triangle(kind: str, sim: bool) -> None:
    from simproc import TRIANGLE, formation
    out = Path(tempfile.mkdtemp(prefix="triangle-"))
    if sim:   # the built-in vehicles, UDP, on the persona's calibrated model
        args = ["run", TRIANGLE, "--speedup", "1", "--out", out, "--persona", PERSONA[kind], "--airframe", "auto"]
        stop = lambda: None   # noqa: E731
    else:
        fleet = sitlproc.start(kind, 3, 1.0, first=FIRST[kind])
        stop = fleet.stop
        args = ["fly", TRIANGLE, "--speedup", "1", "--out", out]
        for url in fleet.endpoints:
            args += ["--endpoint", url]
    try:
        proc = formation(*args, timeout=600)
    finally:
        stop()
    print(proc.stdout[-2000:], proc.stderr[-2000:])
    report = json.loads((out / "report.json").read_text())
    figs = {k: report.get(k) for k in TRIANGLE_KEYS}
    OUT.mkdir(exist_ok=True)
    prefix = f"triangle_{'sim' + PERSONA[kind] if sim else kind}"
    name = f"{prefix}_{_next_index(prefix)}"
    (OUT / f"{name}.json").write_text(json.dumps(figs, indent=1) + "\n")
    update_figures(name, figs)
    print(name, figs)
    shutil.rmtree(out, ignore_errors=True)


def refigure() -> None:
    """Recompute every stored trace's figures (after a change to steptest.figures)."""
    for path in sorted(OUT.glob("steps_*.npz")):
        update_figures(path.stem, steptest.figures(steptest.load(path)[0]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=("steps", "triangle", "figures"))
    p.add_argument("kind", choices=("px4", "arducopter"), nargs="?", default="px4")
    p.add_argument("--runs", type=int, default=3, help="vehicles flown at once, one run each (steps)")
    p.add_argument("--sim", action="store_true", help="fly sim-vehicle's persona instead of the real SITL")
    a = p.parse_args()
    if a.what != "figures" and not a.sim and sitlproc.available():
        sys.exit(sitlproc.available())
    if a.what == "figures":
        refigure()
    elif a.what == "steps":
        record_steps(a.kind, a.runs, a.sim)
    else:
        record_triangle(a.kind, a.sim)


if __name__ == "__main__":
    main()
