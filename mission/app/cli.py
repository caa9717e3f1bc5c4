"""`formation`: run, fly, replay and compare formation missions."""
from __future__ import annotations

import argparse
import gc
import json
import math
import sys
from pathlib import Path

from bridge.errors import LinkError
from contracts.constants import PX4_BASE_PORT
from mission.app.fast import run_fast
from mission.app.progress import Progress
from mission.config.load import load_scenario
from mission.config.types import ConfigError, Scenario
from mission.method.registry import METHODS


def _overrides(args) -> dict:
    overrides = {}
    if getattr(args, "no_constraints", False):
        overrides["constraints.enabled"] = False
    if getattr(args, "method", None):
        overrides["method"] = args.method
    if getattr(args, "seed", None) is not None:
        overrides["seed"] = args.seed
    if getattr(args, "duration", None) is not None:
        overrides["duration"] = args.duration
    if getattr(args, "base_port", None) is not None:
        overrides["sim.base_port"] = args.base_port
    if getattr(args, "persona", None) is not None:
        overrides["sim.persona"] = args.persona
    if getattr(args, "airframe", None) is not None:
        overrides["sim.airframe"] = args.airframe
    return overrides


def _load(args) -> Scenario:
    return load_scenario(args.config, _overrides(args))


def _default_out(scenario: Scenario, suffix: str = "") -> Path:
    return Path("out") / (scenario.name + suffix)


SUMMARY_KEYS = ("reached", "settle_time_s", "formation_error_max_m", "formation_error_mean_m",
                "edge_error_max_m", "min_clearance_m", "min_separation_m", "max_tilt_rad", "max_speed_mps",
                "coordinator_step_ms_median")


def _print_summary(report: dict, out_dir: Path | None) -> None:
    for key in SUMMARY_KEYS:
        value = report.get(key)
        print(f"  {key:28s} {value:.4f}" if isinstance(value, float) else f"  {key:28s} {value}")
    if out_dir is not None:
        print(f"  wrote {out_dir}/report.json")


def cmd_run(args) -> int:
    scenario = _load(args)
    out_dir = Path(args.out) if args.out else _default_out(scenario, "-fast" if args.fast else "")
    if args.fast:
        report = run_fast(scenario, out_dir, plots=args.plots)
    else:
        from mission.app.live import run_live
        report = run_live(scenario, out_dir, speedup=args.speedup, backend=args.backend,
                          overrides=_overrides(args), progress=Progress(scenario.duration_s, scenario.name),
                          link_faults=_impairment(args) if args.link_faults else None, plots=args.plots,
                          sim_params=args.sim_param)
    _print_summary(report, out_dir)
    return _exit_code(report)


def _impairment(args):
    from bridge.fault_proxy import Impairment
    outages = tuple((float(a), float(b)) for a, b in (o.split("+") for o in (args.outage or [])))
    try:
        return Impairment(loss=args.loss, latency_s=args.latency, jitter_s=args.jitter,
                          duplicate=args.duplicate, reorder=args.reorder, outages=outages)
    except ValueError as e:
        field, _, why = str(e).partition(": ")
        flag = {"latency_s": "latency", "jitter_s": "jitter"}.get(field, field)
        raise SystemExit(f"formation: error: --{flag}: {why}")


def cmd_fault_proxy(args) -> int:
    from bridge.fault_proxy import FaultProxy, Route
    routes = [Route(args.listen_base + i, ("127.0.0.1", args.forward_base + i)) for i in range(args.count)]
    proxy = FaultProxy(routes, uplink=_impairment(args), time_scale=args.time_scale, seed=args.seed)
    for r in routes:
        print(f"  relaying udp 127.0.0.1:{r.listen_port} <-> 127.0.0.1:{r.forward[1]}", flush=True)
    try:
        proxy.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        stats = proxy.stats()
        proxy.stop()
        print(json.dumps(stats, indent=2))
    return 0


def _fault_args(sp) -> None:
    sp.add_argument("--loss", type=float, default=0.0, help="drop probability per datagram")
    sp.add_argument("--latency", type=float, default=0.0, help="one-way delay [s, vehicle time]")
    sp.add_argument("--jitter", type=float, default=0.0, help="+/- uniform jitter on the delay [s]")
    sp.add_argument("--duplicate", type=float, default=0.0, help="duplication probability")
    sp.add_argument("--reorder", type=float, default=0.0, help="probability a datagram is held back (reordered)")
    sp.add_argument("--outage", action="append", metavar="START+DURATION",
                    help="100 %% loss window in seconds after start, e.g. 10+3 (repeatable)")


EXIT_CODES = """exit codes: 0 done (reached; --land-only: every vehicle down and disarmed), 1 the vehicles
could not be flown or commanded (once any was armed: every armed one landed first), 2 bad config,
or a vehicle, start slot, goal or obstacle beyond geofence.max_distance / max_altitude of the
origin (nothing armed), 3 not reached (every vehicle landed and disarmed), 4 not every vehicle
landed and disarmed in time (whether or not the mission reached; --land-only, a refused --resume), 5 --resume
refused: a vehicle was on the ground or in a mode not to take over from (LAND, RTL, manual), so no
formation was flown; the airborne ones were landed and every vehicle is disarmed"""


def _exit_code(report: dict) -> int:
    """0 reached; 3 not reached; 4 the vehicles did not all land and disarm, reached or not: a vehicle
    left in the air matters more than the mission's result (EXIT_CODES)."""
    if report.get("landing_error"):
        return 4
    return 0 if report.get("reached") else 3


def cmd_fly(args) -> int:
    from bridge.fleet import TakeOverRefused
    from mission.app.live import BeyondBounds, fly_over_links
    scenario = _load(args)
    resume = "fly" if args.resume else "land" if args.land_only else None
    # its own default directory: a resumed flight must not overwrite the lost one's tlog
    suffix = {None: "-fly", "fly": "-resume", "land": "-land"}[resume]
    out_dir = Path(args.out) if args.out else _default_out(scenario, suffix)
    try:
        report = fly_over_links(scenario, out_dir, args.endpoint, spawned=False, speedup=args.speedup,
                                backend=args.backend, overrides=_overrides(args),
                                assemble_alt_m=None if args.no_assemble else args.assemble_alt,
                                progress=Progress(scenario.duration_s, scenario.name), resume=resume,
                                ready_timeout_s=args.ready_timeout, origin=args.origin,
                                assemble_timeout_s=args.assemble_timeout, plots=args.plots)
    except BeyondBounds as e:
        print(f"formation: {e}", file=sys.stderr)
        return 2
    except TakeOverRefused as e:
        print(f"formation: not resumed, no formation flown: {str(e)[:2000]}", file=sys.stderr)
        print(f"formation: landed vehicle(s) {e.landed}; " + (f"landing incomplete: {e.landing_error[:1000]}"
              if e.landing_error else "every vehicle is disarmed"), file=sys.stderr)
        return 4 if e.landing_error else 5
    if resume == "land":
        print(f"  landed {report['landed']}: " + (f"incomplete: {report['landing_error'][:1000]}"
              if report["landing_error"] else "every vehicle disarmed"))
        print(f"  wrote {out_dir / report['tlog']}")
        return 4 if report["landing_error"] else 0
    _print_summary(report, out_dir)
    return _exit_code(report)


def cmd_replay(args) -> int:
    from mission.app.outputs import write_outputs
    from mission.app.replay import FlightMeta, meta_from_log, meta_path_for, stream_log, trajectory_from_tlog
    from mission.method.registry import make_controller
    import dataclasses
    import numpy as np

    log = Path(args.log)
    if not log.is_file():
        print(f"formation: error: LOG: no such file {str(log)!r}", file=sys.stderr)
        return 2
    if args.stream:
        n = stream_log(log, args.stream, args.rate)
        print(f"  streamed {n} frames to {args.stream}")
        return 0
    sidecar = meta_path_for(log)
    if sidecar.is_file():
        meta = FlightMeta.load(sidecar)
        scenario = load_scenario(args.config or meta.config, meta.overrides)
    elif args.config:
        scenario = load_scenario(args.config)
        meta = meta_from_log(log, args.config, scenario.sim.home, scenario.rate_hz, scenario.formation.offsets)
    else:
        print(f"formation: error: LOG: {log} has no sidecar {sidecar.name}; give --config", file=sys.stderr)
        return 2
    offsets = np.asarray(meta.offsets, dtype=float)
    scenario = dataclasses.replace(scenario, formation=dataclasses.replace(scenario.formation, offsets=offsets))
    traj = trajectory_from_tlog(log, meta)
    start = traj.pos[0] if len(traj.t) else scenario.vehicles.spawn
    controller = make_controller(scenario, np.where(np.isfinite(start), start, scenario.vehicles.spawn))
    out_dir = Path(args.out) if args.out else log.parent / "replay"
    report = write_outputs(out_dir, traj, scenario, controller.edges, controller.desired,
                           extra={"mode": "replay", "tlog": str(log), "complete": meta.t_end_s is not None})
    _print_summary(report, out_dir)
    return 0


def cmd_compare(args) -> int:
    base = _load(args)
    rows = []
    for method in METHODS:
        scenario = load_scenario(args.config, {**_overrides(args), "method": method})
        report = run_fast(scenario, None, show_progress=False)
        rows.append({"method": method, **{k: report.get(k) for k in SUMMARY_KEYS}})
    if args.json:
        print(json.dumps({"scenario": base.name, "rows": rows}, indent=2))
        return 0
    header = f"{'method':20s} {'mean Δσ [m]':>12s} {'max Δσ [m]':>11s} {'step [ms]':>10s} {'clearance [m]':>14s} {'settle [s]':>11s}"
    print(f"{base.name}: methods compared on the same vehicles (in-process 6-DOF sim)")
    print(header)
    print("-" * len(header))

    def fmt(v, w):
        return f"{v:{w}.3f}" if isinstance(v, float) else f"{str(v):>{w}s}"
    for r in rows:
        print(f"{r['method']:20s} {fmt(r['formation_error_mean_m'], 12)} {fmt(r['formation_error_max_m'], 11)} "
              f"{fmt(r['coordinator_step_ms_median'], 10)} {fmt(r['min_clearance_m'], 14)} {fmt(r['settle_time_s'], 11)}")
    return 0


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number (got {text!r})") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be > 0 (got {text!r})")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer (got {text!r})") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 (got {text!r})")
    return value


def _lat_lon_alt(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be LAT,LON,ALT (got {text!r})") from None
    if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0 and -1000.0 <= alt <= 10000.0):
        raise argparse.ArgumentTypeError(f"must be lat in (-90, 90), lon in [-180, 180], alt in "
                                         f"[-1000, 10000] m (got {text!r})")
    return lat, lon, alt


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formation", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    def scenario_args(sp):
        sp.add_argument("config", help="scenario YAML (configs/*.yaml)")
        sp.add_argument("--no-constraints", action="store_true", help="fly without formation constraints")
        sp.add_argument("--method", choices=METHODS, help="override the scenario's method")
        sp.add_argument("--seed", type=int, help="override the scenario's seed")
        sp.add_argument("--duration", type=float, help="override the run length [s]")
        sp.add_argument("--no-plots", dest="plots", action="store_false",
                        help="write report.json, the tlog and trajectory.npz, but no PNG plots")

    r = sub.add_parser("run", help="fly a scenario with the built-in simulated vehicles")
    scenario_args(r)
    r.add_argument("--out", help="output directory (default out/<scenario>)")
    r.add_argument("--fast", action="store_true", help="in-process vehicle model, no network, as fast as possible")
    r.add_argument("--speedup", type=float, default=1.0, help="sim time / wall time for the spawned vehicles")
    r.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink", help="link implementation")
    r.add_argument("--base-port", type=int, help="UDP base port of the spawned vehicles (default: the config's sim.base_port)")
    r.add_argument("--persona", help="the built-in vehicles' autopilot, px4 or ardupilot (default: the config's sim.persona)")
    r.add_argument("--airframe", help="the built-in vehicles' model: auto (the persona's calibrated one, default: "
                                      "the config's sim.airframe), px4-sih, arducopter-sitl or ideal")
    r.add_argument("--sim-param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter on every built-in vehicle at start (sim-vehicle --param), e.g. "
                        "SIM_BAT_DRAIN=60 (PX4 SITL's fast battery)")
    r.add_argument("--link-faults", action="store_true",
                   help="put a fault proxy between vehicles and coordinator (see --loss/--latency/...)")
    _fault_args(r)
    r.set_defaults(func=cmd_run)

    fp = sub.add_parser("fault-proxy", help="relay UDP between vehicles and a ground station, badly on purpose")
    fp.add_argument("--count", type=int, default=1, help="number of vehicle links to relay")
    fp.add_argument("--listen-base", type=int, required=True,
                    help="vehicles send here (sim-vehicle --target-port); link i uses LISTEN_BASE+i")
    fp.add_argument("--forward-base", type=int, default=PX4_BASE_PORT, help="the ground station's ports (link i: +i)")
    fp.add_argument("--time-scale", type=float, default=1.0, help="sim speedup: delays are in vehicle seconds")
    fp.add_argument("--seed", type=int, default=0)
    _fault_args(fp)
    fp.set_defaults(func=cmd_fault_proxy)

    f = sub.add_parser("fly", help="fly a scenario with vehicles that are already running (nothing is spawned)",
                       epilog=EXIT_CODES)
    scenario_args(f)
    f.add_argument("--endpoint", action="append", required=True,
                   help="pymavlink connection string, e.g. udpin:0.0.0.0:14540 (repeatable)")
    f.add_argument("--out", help="output directory (default out/<scenario>-fly, -resume, -land)")
    f.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink", help="link implementation")
    f.add_argument("--speedup", type=float, default=1.0, help="the vehicles' sim speedup, if simulated (timeouts)")
    f.add_argument("--ready-timeout", type=float, default=180.0, metavar="S",
                   help="wall seconds to wait for every vehicle's position estimate, home and pre-arm checks "
                        "(real autopilots: ArduCopter ~40 s after boot, PX4 ~30 s); default 180")
    f.add_argument("--assemble-alt", type=float, default=5.0,
                   help="altitude above the start slots the vehicles assemble at [m]")
    f.add_argument("--assemble-timeout", type=_positive, default=120.0, metavar="S",
                   help="wall seconds each assembly phase may take before every vehicle is landed (default 120)")
    f.add_argument("--no-assemble", action="store_true", help="vehicles already stand on their slots")
    f.add_argument("--origin", type=_lat_lon_alt, metavar="LAT,LON,ALT",
                   help="the scenario frame's origin (deg, deg, m AMSL); default: the config's origin or "
                        "sim.home, else the first vehicle's HOME_POSITION")
    restart = f.add_mutually_exclusive_group()
    restart.add_argument("--resume", action="store_true",
                         help="after a lost coordinator: take over vehicles holding in the air (PX4 AUTO.LOITER/OFFBOARD, "
                              "ArduPilot BRAKE/LOITER/GUIDED) without arming, fly the mission from where they are; "
                              "if any is on the ground or in another mode, land the airborne ones and exit 5")
    restart.add_argument("--land-only", action="store_true",
                         help="land every armed vehicle, wait until disarmed, write the tlog; no mission")
    f.set_defaults(func=cmd_fly)

    rp = sub.add_parser("replay", help="rebuild report and plots from a tlog, or stream it to a ground station")
    rp.add_argument("log", help="flight.tlog")
    rp.add_argument("--config", help="scenario, when the log has no flight.json sidecar")
    rp.add_argument("--out", help="output directory (default <log dir>/replay)")
    rp.add_argument("--stream", metavar="URL", help="re-send the log to a ground station, e.g. udpout:127.0.0.1:14550")
    rp.add_argument("--rate", type=float, default=1.0, help="replay speed factor for --stream")
    rp.set_defaults(func=cmd_replay)

    c = sub.add_parser("compare", help="run all four methods on a scenario (in-process) and print a table")
    scenario_args(c)
    c.add_argument("--json", action="store_true", help="print JSON instead of a table")
    c.set_defaults(func=cmd_compare)

    sw = sub.add_parser("sweep", help="many seeded --fast runs of a scenario under varied settings; per-method statistics")
    sw.add_argument("sweep", help="sweep YAML (configs/sweeps/*.yaml): base scenario, fixed / grid / random fields, samples")
    sw.add_argument("--out", help="output directory (default out/sweep-<name>); a rerun skips the rows already there")
    sw.add_argument("--jobs", type=_positive_int, help="parallel runs (default: all cores)")
    sw.add_argument("--ray", metavar="ADDRESS", help="run on Ray instead of this machine's process pool: local (a "
                    "private instance here), auto (the cluster this machine joined), or a cluster address")
    sw.add_argument("--summary", action="store_true", help="only summarise the results already in --out (no runs)")
    sw.add_argument("--no-plots", dest="plots", action="store_false", help="no box plots")
    sw.set_defaults(func=cmd_sweep)
    return p


def cmd_sweep(args) -> int:
    from mission.app import sweep
    out_dir = Path(args.out) if args.out else Path("out") / f"sweep-{Path(args.sweep).stem}"
    results = out_dir / "results.csv"
    if not args.summary:
        spec = sweep.load_sweep(args.sweep)
        todo = len(sweep.variations(spec))
        done = sweep.run_sweep(spec, out_dir, jobs=args.jobs, progress=Progress(todo, f"sweep {Path(args.sweep).stem}"),
                               ray=args.ray)
        print(f"  ran {done['ran']} ({done['failed']} failed), skipped {done['skipped']} already in {results}")
    elif not results.exists():
        raise ConfigError(f"{results}: no results to summarise (run the sweep first)")
    table = sweep.summarize(results)
    (out_dir / "summary.json").write_text(json.dumps(table, indent=2))
    text = sweep.format_summary(table)
    (out_dir / "summary.txt").write_text(text + "\n")
    print(text)
    if args.plots:
        sweep.box_plots(results, out_dir)
    print(f"  wrote {out_dir}/summary.json, summary.txt" + (", box_*.png" if args.plots else ""))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "speedup", 1.0) is not None and getattr(args, "speedup", 1.0) <= 0:
        parser.error(f"--speedup: must be > 0 (got {args.speedup})")
    if getattr(args, "fast", False) and getattr(args, "sim_param", None):
        parser.error("--sim-param: for the built-in UDP vehicles (--fast has no sim-vehicle)")
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"formation: error: {e}", file=sys.stderr)
        return 2
    except (LinkError, TimeoutError) as e:   # vehicles unreachable, a command refused, ...
        print(f"formation: error: {str(e)[:2000]}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\nformation: interrupted", file=sys.stderr)
        return 130
    finally:
        if argv is None:
            # the command, about to exit: the interpreter's last garbage collection walks numba's
            # compiled kernels, ~0.3 s of CPU; frozen objects are not collected (atexit handlers
            # and the flush of sys.stdout/stderr still run, every output file is closed by now)
            gc.freeze()


if __name__ == "__main__":
    sys.exit(main())
