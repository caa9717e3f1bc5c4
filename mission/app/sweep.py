"""`formation sweep`: many seeded `--fast` runs of one scenario under varied settings, one table row
per run, and the per-method statistics a paper's comparison table needs.

A sweep file names a base scenario and how to vary it (every path is a scenario field by its dotted
path, as `load_scenario`'s overrides take them):

    base: ../triangle.yaml          # relative to the sweep file
    samples: 30                     # runs per grid point; sample k flies with scenario seed k
    seed: 0                         # the random axes' own generator
    fixed: {duration: 40}           # the same for every run
    grid:                           # every combination
      method: [apf-cd, leader-follower, virtual-structure, behavior]
      sim.gust_std: [0.0, 1.5]
    random:                         # drawn per sample, the same draw at every grid point
      sim.gps_noise: {uniform: [0.0, 0.1]}
      sim.wind: {normal: [[3.0, 0.0, 0.0], [1.0, 1.0, 0.0]]}     # mean, std (per component)

Rows go to `results.csv` in the output directory as each run ends (flushed); a run is keyed by a
hash of its overrides, so a rerun skips every row already written (finished or failed) and a
killed sweep loses nothing but the runs in flight. A run that raises is a `failed` row with its
error. Runs go to a process pool (all cores by default): each is an independent `--fast` flight.
With `ray` they go to a Ray cluster instead (RayPool): the same tasks, Ray's own scheduling,
retries of a task whose worker died, and its object store for the results; the rows are the same.
"""
from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import signal
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from mission.config.load import load_scenario
from mission.config.types import ConfigError

def _die_with_the_sweep() -> None:
    """Pool worker initializer: a worker outlives a killed sweep otherwise (kill -9, OOM), idle
    forever on its task queue (four were found an hour later, left by the killed-sweep test).
    Linux's PR_SET_PDEATHSIG sends it SIGTERM when the sweep dies."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() == 1:           # the sweep died before the signal was asked for
        os._exit(1)


# report fields kept per run, in this column order
METRICS = ("reached", "settle_time_s", "formation_error_max_m", "formation_error_mean_m", "edge_error_max_m",
           "min_clearance_m", "min_separation_m", "max_tilt_rad", "max_speed_mps", "coordinator_step_ms_median")
# what the summary reports per method (Table 3 of the paper: formation error and step time)
SUMMARY_METRICS = ("formation_error_max_m", "formation_error_mean_m", "settle_time_s", "min_clearance_m",
                   "coordinator_step_ms_median")
_KEYS = {"base", "samples", "seed", "fixed", "grid", "random"}
_DISTRIBUTIONS = {"uniform", "normal"}


@dataclass(frozen=True)
class SweepSpec:
    source: str
    base: Path
    samples: int
    seed: int
    fixed: tuple[tuple[str, object], ...]
    grid: tuple[tuple[str, tuple], ...]
    random: tuple[tuple[str, str, object, object], ...]   # (path, distribution, a, b)

    @property
    def input_paths(self) -> tuple[str, ...]:
        return tuple(p for p, _ in self.fixed) + tuple(p for p, _ in self.grid) + tuple(r[0] for r in self.random)


def _fail(source: str, field: str, problem: str, value) -> ConfigError:
    return ConfigError(f"{source}: {field}: {problem} (got {value!r})")


def load_sweep(path) -> SweepSpec:
    """Read and check a sweep file; ConfigError names the file, the field and the value. Every
    grid point is checked against the scenario loader here, before anything runs."""
    path = Path(path)
    source = str(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"{source}: cannot read: {e}") from None
    if not isinstance(raw, dict):
        raise _fail(source, "<top>", "must be a mapping", raw)
    unknown = set(raw) - _KEYS
    if unknown:
        raise _fail(source, sorted(unknown)[0], f"unknown key (known: {', '.join(sorted(_KEYS))})", raw[sorted(unknown)[0]])
    if not isinstance(raw.get("base"), str):
        raise _fail(source, "base", "must name the base scenario file", raw.get("base"))
    base = (path.parent / raw["base"]).resolve()
    samples, seed = raw.get("samples", 1), raw.get("seed", 0)
    if not isinstance(samples, int) or isinstance(samples, bool) or not 1 <= samples <= 100_000:
        raise _fail(source, "samples", "must be an integer in [1, 100000]", samples)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise _fail(source, "seed", "must be an integer >= 0", seed)
    sections = {}
    for key in ("fixed", "grid", "random"):
        value = raw.get(key) or {}
        if not isinstance(value, dict):
            raise _fail(source, key, "must be a mapping of scenario field paths", value)
        sections[key] = value
    grid = []
    for p, values in sections["grid"].items():
        if not isinstance(values, list) or not values:
            raise _fail(source, f"grid.{p}", "must be a non-empty list of values", values)
        grid.append((p, tuple(values)))
    rand = []
    for p, dist in sections["random"].items():
        if not isinstance(dist, dict) or len(dist) != 1 or next(iter(dist)) not in _DISTRIBUTIONS:
            raise _fail(source, f"random.{p}", f"must be one of {{{' | '.join(sorted(_DISTRIBUTIONS))}: [a, b]}}", dist)
        (kind, args), = dist.items()
        if not isinstance(args, list) or len(args) != 2:
            raise _fail(source, f"random.{p}.{kind}", "must be [a, b] (uniform: low, high; normal: mean, std)", args)
        a, b = (np.asarray(v, dtype=float) for v in args)
        if a.shape != b.shape or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise _fail(source, f"random.{p}.{kind}", "needs two finite numbers or two lists of one length", args)
        if kind == "normal" and np.any(b < 0) or kind == "uniform" and np.any(b < a):
            raise _fail(source, f"random.{p}.{kind}", "std must be >= 0 / high >= low", args)
        rand.append((p, kind, args[0], args[1]))
    paths = list(sections["fixed"]) + [p for p, _ in grid] + [r[0] for r in rand]
    twice = {p for p in paths if paths.count(p) > 1} | ({"seed"} & set(paths))
    if twice:
        p = sorted(twice)[0]
        raise _fail(source, p, "set twice (or 'seed', which is the sample index)", p)
    spec = SweepSpec(source, base, samples, seed, tuple(sections["fixed"].items()), tuple(grid), tuple(rand))
    for overrides in _grid_points(spec):   # a bad path or value fails here, naming the field
        load_scenario(base, overrides)
    return spec


def _grid_points(spec: SweepSpec):
    names = [p for p, _ in spec.grid]
    for values in itertools.product(*(v for _, v in spec.grid)):
        yield dict(spec.fixed, **dict(zip(names, values)))


def _draw(spec: SweepSpec, sample: int) -> dict:
    """Sample `sample`'s random values: one generator per sample (sweep seed, sample), so every grid
    point flies the same draw (methods are compared on the same disturbances) and adding samples
    leaves the earlier ones' draws unchanged."""
    rng = np.random.default_rng([spec.seed, sample])
    out = {}
    for p, kind, a, b in spec.random:
        v = rng.uniform(a, b) if kind == "uniform" else rng.normal(a, b)
        out[p] = np.round(v, 9).tolist()     # stable through JSON/CSV and the key hash
    return out


def variations(spec: SweepSpec) -> list[dict]:
    """Every run's overrides (fixed + grid point + random draw + seed = the sample index)."""
    runs = []
    for point in _grid_points(spec):
        for k in range(spec.samples):
            runs.append(dict(point, **_draw(spec, k), seed=k))
    return runs


def run_key(overrides: dict) -> str:
    return hashlib.sha256(json.dumps(overrides, sort_keys=True).encode()).hexdigest()[:16]


def run_one(base: str, overrides: dict) -> dict:
    """One `--fast` flight (in a pool worker); an exception is a failed row, not a lost one."""
    from mission.app.fast import run_fast
    t0 = time.monotonic()
    try:
        scenario = load_scenario(base, overrides)
        report = run_fast(scenario, None, show_progress=False)
        row = {"status": "ok", "error": "", "method": scenario.method}
        row.update({m: report.get(m) for m in METRICS})
    except Exception as e:   # a crash in one variation must not end the sweep
        row = {"status": "failed", "error": f"{type(e).__name__}: {e}"[:500],
               "method": overrides.get("method", "")}
    row["wall_s"] = round(time.monotonic() - t0, 3)
    return row


class RayPool:
    """The process pool's submit() over Ray: each run a Ray task (retried by Ray when its worker
    dies: a crash inside the flight is a failed row, not a retry), its result a concurrent Future.

    address: "local" starts a private Ray instance on this machine (num_cpus = jobs), "auto" joins
    the cluster this machine belongs to (`ray start`, RAY_ADDRESS), anything else is a cluster
    address (host:6379, ray://host:10001). The cluster's nodes run this package's code: install it
    there as here (the same version), as for any Ray job that ships no runtime_env."""

    def __init__(self, address: str, jobs: int | None = None):
        try:
            import ray
        except ImportError:
            raise ConfigError("--ray needs Ray: pip install 'ray>=2.40' (or this package's [test] extra)") from None
        self._ray = ray
        self._own = not ray.is_initialized()
        if self._own:
            local = address == "local"
            ray.init(address=None if local else address, num_cpus=jobs if local else None,
                     include_dashboard=False, log_to_driver=False)
        self._run = ray.remote(max_retries=2)(run_one)

    def submit(self, fn, *args):
        if fn is not run_one:
            raise ValueError("RayPool runs sweep runs (run_one) only")
        return self._run.remote(*args).future()

    def __enter__(self) -> "RayPool":
        return self

    def __exit__(self, *exc) -> None:
        if self._own:
            self._ray.shutdown()


def _columns(spec: SweepSpec) -> list[str]:
    return ["key", "status", "error", "method", "seed", *(f"in.{p}" for p in spec.input_paths), *METRICS, "wall_s"]


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return str(v)


def _done_keys(results: Path, columns: list[str]) -> set[str]:
    if not results.exists():
        return set()
    with results.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            return set()
        if header != columns:
            raise ConfigError(f"{results}: written by a different sweep (its columns differ); use another --out")
        # a row cut by a kill (fewer cells) is not finished: it runs again
        return {row[0] for row in reader if len(row) == len(columns)}


def _drop_cut_line(results: Path) -> None:
    """A kill mid-write can leave a line without its newline: cut it, so the next row starts clean
    (that run is simply run again)."""
    if not results.exists():
        return
    data = results.read_bytes()
    if data and not data.endswith(b"\n"):
        with results.open("r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


def run_sweep(spec: SweepSpec, out_dir: Path, jobs: int | None = None, progress=None, ray: str | None = None) -> dict:
    """Run every variation not yet in out_dir/results.csv; returns {"ran", "skipped", "failed"}.
    ray: a Ray address (RayPool) to run them on instead of this machine's process pool."""
    out_dir.mkdir(parents=True, exist_ok=True)
    results = out_dir / "results.csv"
    columns = _columns(spec)
    done = _done_keys(results, columns)
    todo = [(run_key(o), o) for o in variations(spec)]
    skipped = sum(k in done for k, _ in todo)
    todo = [(k, o) for k, o in todo if k not in done]
    if not todo:     # finished: no pool (nor Ray instance) to start
        return {"ran": 0, "skipped": skipped, "failed": 0, "results": str(results)}
    jobs = jobs or os.cpu_count() or 1
    _drop_cut_line(results)
    fresh = not results.exists() or results.stat().st_size == 0
    ran = failed = 0
    t0 = time.monotonic()
    pool_cm = (RayPool(ray, jobs=jobs) if ray is not None
               else ProcessPoolExecutor(max_workers=jobs, initializer=_die_with_the_sweep))
    with results.open("a", newline="") as f, pool_cm as pool:
        writer = csv.writer(f)
        if fresh:
            writer.writerow(columns)
            f.flush()
        pending = {}
        queue = iter(todo)
        try:
            for key, o in itertools.islice(queue, 2 * jobs):   # a bounded backlog: Ctrl-C stops soon
                pending[pool.submit(run_one, str(spec.base), o)] = (key, o)
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    key, o = pending.pop(fut)
                    try:
                        result = fut.result()
                    except Exception as e:   # the run's worker itself died (and Ray's retries with it)
                        result = {"status": "failed", "error": f"{type(e).__name__}: {e}"[:500],
                                  "method": o.get("method", ""), "wall_s": None}
                    row = dict(result, key=key, seed=o["seed"], **{f"in.{p}": o.get(p) for p in spec.input_paths})
                    writer.writerow([_cell(row.get(c)) for c in columns])
                    f.flush()
                    ran += 1
                    failed += row["status"] != "ok"
                    if progress is not None:
                        rate = ran / max(time.monotonic() - t0, 1e-9)
                        eta = (len(todo) - ran) / rate
                        progress(ran, f"{ran}/{len(todo)} runs, {failed} failed, ETA {eta:.0f} s")
                    nxt = next(queue, None)
                    if nxt is not None:
                        pending[pool.submit(run_one, str(spec.base), nxt[1])] = nxt
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise
    return {"ran": ran, "skipped": skipped, "failed": failed, "results": str(results)}


def _t95(n: int) -> float:
    from scipy.stats import t
    return float(t.ppf(0.975, n - 1)) if n > 1 else math.nan


def summarize(results: Path) -> list[dict]:
    """Per method: runs, failures, success rate (reached) with its 95 % Wilson interval, and per
    metric the mean, median, p95 and the 95 % confidence half-width of the mean (Student t)."""
    with results.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("wall_s")]
    table = []
    for method in sorted({r["method"] for r in rows}):
        mine = [r for r in rows if r["method"] == method]
        ok = [r for r in mine if r["status"] == "ok"]
        entry = {"method": method, "runs": len(mine), "failed": len(mine) - len(ok)}
        n, k = len(ok), sum(r["reached"] == "True" for r in ok)
        if n:
            z = 1.959964
            centre = (k + z * z / 2) / (n + z * z)
            half = z * math.sqrt(k * (n - k) / n + z * z / 4) / (n + z * z)
            entry["success_rate"] = k / n
            entry["success_ci95"] = [max(0.0, centre - half), min(1.0, centre + half)]
        for m in SUMMARY_METRICS:
            x = np.array([float(r[m]) for r in ok if r[m] not in ("", "None", "nan")])
            x = x[np.isfinite(x)]
            if x.size == 0:
                continue
            half = _t95(x.size) * x.std(ddof=1) / math.sqrt(x.size) if x.size > 1 else math.nan
            entry[m] = {"n": int(x.size), "mean": float(x.mean()), "median": float(np.median(x)),
                        "p95": float(np.percentile(x, 95)), "ci95": float(half)}
        table.append(entry)
    return table


def format_summary(table: list[dict]) -> str:
    cols = ("formation_error_max_m", "formation_error_mean_m", "settle_time_s", "min_clearance_m",
            "coordinator_step_ms_median")
    head = f"{'method':18s} {'runs':>5s} {'fail':>4s} {'success':>14s}  " + "  ".join(f"{c[:22]:>24s}" for c in cols)
    lines = [head, "  (each metric: mean +- 95 % CI half-width [p95])"]
    for e in table:
        sr = (f"{100 * e['success_rate']:5.1f}% [{100 * e['success_ci95'][0]:.0f}-{100 * e['success_ci95'][1]:.0f}]"
              if "success_rate" in e else "-")
        cells = []
        for c in cols:
            s = e.get(c)
            cells.append(f"{s['mean']:9.4f} +-{s['ci95']:7.4f} [{s['p95']:.3f}]" if s else "-")
        lines.append(f"{e['method']:18s} {e['runs']:5d} {e['failed']:4d} {sr:>14s}  " + "  ".join(f"{c:>24s}" for c in cells))
    return "\n".join(lines)


def box_plots(results: Path, out_dir: Path) -> list[Path]:
    """One box plot per summary metric, a box per method (matplotlib, imported only here)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    with results.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("status") == "ok"]
    methods = sorted({r["method"] for r in rows})
    written = []
    for m in SUMMARY_METRICS:
        data = [[float(r[m]) for r in rows if r["method"] == meth and r[m] not in ("", "None", "nan")]
                for meth in methods]
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.boxplot(data)
        ax.set_xticks(range(1, len(methods) + 1), methods)
        ax.set_ylabel(m)
        ax.set_title(f"{m} per method ({len(rows)} runs)")
        fig.tight_layout()
        path = out_dir / f"box_{m}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written
