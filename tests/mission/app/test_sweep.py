"""`formation sweep` (mission/app/sweep.py): expanding a sweep file into runs, one row per run written as
it ends, resuming without rerunning or losing a row, failed runs kept as rows, per-method summary."""
import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mission.app.sweep import box_plots, load_sweep, run_key, run_one, run_sweep, summarize, variations
from mission.config.types import ConfigError

REPO = Path(__file__).resolve().parents[3]


def _sweep_file(tmp_path, text: str) -> Path:
    path = tmp_path / "sweep.yaml"
    path.write_text(f"base: {REPO / 'configs' / 'triangle.yaml'}\n" + text)
    return path


SMALL = """
samples: 2
fixed: {duration: 3}
grid:
  method: [apf-cd, leader-follower]
random:
  sim.gust_std: {uniform: [0.0, 1.0]}
"""


def _rows(out: Path) -> list[dict]:
    with (out / "results.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def test_variations_are_the_grid_times_the_samples_with_shared_draws(tmp_path):
    spec = load_sweep(_sweep_file(tmp_path, SMALL))
    runs = variations(spec)
    assert len(runs) == 2 * 2 and len({run_key(o) for o in runs}) == 4
    by_method = {m: [o for o in runs if o["method"] == m] for m in ("apf-cd", "leader-follower")}
    # sample k flies seed k, and every method meets the same random draw (common random numbers)
    assert [o["seed"] for o in by_method["apf-cd"]] == [0, 1]
    assert [o["sim.gust_std"] for o in by_method["apf-cd"]] == [o["sim.gust_std"] for o in by_method["leader-follower"]]
    assert all(0.0 <= o["sim.gust_std"] <= 1.0 and o["duration"] == 3 for o in runs)
    # more samples leave the earlier draws (and so the finished rows' keys) as they were
    more = load_sweep(_sweep_file(tmp_path, SMALL.replace("samples: 2", "samples: 3")))
    assert {run_key(o) for o in runs} < {run_key(o) for o in variations(more)}


@pytest.mark.parametrize("text, field", [
    ("samples: 0\n", "samples"),
    ("grid: {method: []}\n", "grid.method"),
    ("grid: {method: [apf-cd, no-such-method]}\n", "method"),          # checked by the scenario loader
    ("random: {sim.gust_std: {poisson: [1, 2]}}\n", "random.sim.gust_std"),
    ("random: {sim.gust_std: {uniform: [2.0, 1.0]}}\n", "random.sim.gust_std.uniform"),
    ("grid: {seed: [1, 2]}\n", "seed"),
    ("repeats: 3\n", "repeats"),
])
def test_a_bad_sweep_file_names_the_field(tmp_path, text, field):
    with pytest.raises(ConfigError, match=f": {field}"):
        load_sweep(_sweep_file(tmp_path, text))


def test_a_run_that_raises_is_a_failed_row_with_its_error():
    row = run_one(str(REPO / "configs" / "triangle.yaml"), {"sim.gust_std": -1.0, "seed": 0})
    assert row["status"] == "failed" and "sim.gust_std" in row["error"]


def test_sweep_writes_a_row_per_run_and_a_rerun_runs_nothing(tmp_path):
    spec = load_sweep(_sweep_file(tmp_path, SMALL))
    out = tmp_path / "out"
    first = run_sweep(spec, out, jobs=2)
    assert first == {"ran": 4, "skipped": 0, "failed": 0, "results": str(out / "results.csv")}
    rows = _rows(out)
    assert sorted(r["key"] for r in rows) == sorted(run_key(o) for o in variations(spec))
    for r in rows:
        assert r["status"] == "ok" and r["reached"] == "False"       # 3 s of a 40 s mission
        assert float(r["formation_error_max_m"]) >= 0.0 and float(r["coordinator_step_ms_median"]) > 0.0
    # the same seed and overrides fly the same flight: a row is reproducible from its inputs
    again = run_one(str(spec.base), variations(spec)[0])
    first_row = next(r for r in rows if r["key"] == run_key(variations(spec)[0]))
    assert float(first_row["formation_error_max_m"]) == again["formation_error_max_m"]
    assert run_sweep(spec, out, jobs=2)["ran"] == 0 and len(_rows(out)) == 4
    table = summarize(out / "results.csv")
    assert [e["method"] for e in table] == ["apf-cd", "leader-follower"]
    for e in table:
        assert e["runs"] == 2 and e["failed"] == 0 and e["success_rate"] == 0.0
        fe = e["formation_error_max_m"]
        assert fe["n"] == 2 and np.isfinite(fe["ci95"]) and fe["median"] <= fe["p95"] + 1e-12
    assert all(p.stat().st_size > 0 for p in box_plots(out / "results.csv", out))


# what depends on the host's speed, not on the flight
TIMING = ("wall_s", "coordinator_step_ms_median")


def test_the_same_sweep_through_ray_gives_the_same_rows(tmp_path):
    """`--ray local`: the runs as Ray tasks on a private local instance; every row (inputs and every
    report metric but the timings) equals the process pool's, and a rerun through either skips all."""
    pytest.importorskip("ray", reason="Ray is in the [test] extra")
    spec = load_sweep(_sweep_file(tmp_path, SMALL))
    assert run_sweep(spec, tmp_path / "pool", jobs=2)["ran"] == 4
    assert run_sweep(spec, tmp_path / "ray", jobs=2, ray="local")["ran"] == 4
    by_key = {name: {r["key"]: {k: v for k, v in r.items() if k not in TIMING} for r in _rows(tmp_path / name)}
              for name in ("pool", "ray")}
    assert by_key["ray"] == by_key["pool"] and len(by_key["ray"]) == 4
    assert all(r["status"] == "ok" for r in by_key["ray"].values())
    assert run_sweep(spec, tmp_path / "ray", jobs=2, ray="local") == {
        "ran": 0, "skipped": 4, "failed": 0, "results": str(tmp_path / "ray" / "results.csv")}


def test_a_sweep_file_from_another_sweep_is_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.csv").write_text("key,status\n")
    with pytest.raises(ConfigError, match="different sweep"):
        run_sweep(load_sweep(_sweep_file(tmp_path, SMALL)), out, jobs=1)


def _children(pid: int) -> list[int]:
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def _alive(pid: int) -> bool:
    """Running (not a zombie waiting for its reaper)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow
def test_a_killed_sweep_loses_no_row_and_reruns_none(tmp_path):
    sweep = _sweep_file(tmp_path, SMALL.replace("samples: 2", "samples: 3"))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mission.app.cli", "sweep", str(sweep), "--out", str(out), "--jobs", "1", "--no-plots"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while not ((out / "results.csv").exists() and len(_rows(out)) >= 2):
            assert proc.poll() is None and time.monotonic() < deadline, "the sweep wrote no rows"
            time.sleep(0.2)
        workers = _children(proc.pid)
        assert workers, "no pool worker under the sweep"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    deadline = time.monotonic() + 30
    while (alive := [p for p in workers if _alive(p)]) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive, f"pool workers {alive} outlived the killed sweep"
    kept = {r["key"]: r for r in _rows(out)}
    assert 2 <= len(kept) < 6
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    rows = _rows(out)
    assert len(rows) == 6 and len({r["key"] for r in rows}) == 6             # every run once
    assert all(kept[k] == r for r in rows if (k := r["key"]) in kept)        # finished rows untouched
    assert f"skipped {len(kept)} already" in res.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(e["method"] for e in summary) == ["apf-cd", "leader-follower"]
