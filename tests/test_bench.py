"""The benchmark end to end (``--quick``), sharding over forced host devices and over
``jax.distributed`` processes."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stgjax.bench import plan as bench_plan
from stgjax.bench import report
from stgjax.bench import table as bench
from stgjax.core import start


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bench")
    copy = tmp / "copy.msgpack"  # the shipped start, as another file
    copy.write_bytes(start.SHIPPED.read_bytes())
    out = subprocess.run(
        [sys.executable, "-m", "stgjax.bench", "--quick", "--json", str(tmp / "b.json"),
         "--out", str(tmp / "out"), "--cache", str(tmp / "cache"), "--start-seeds", "0,1",
         "--weights", f"shipped,{copy}"],
        capture_output=True, text=True, timeout=1500,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads((tmp / "b.json").read_text()), out.stdout, tmp


@pytest.mark.slow
def test_quick_json_matches_the_schema(quick):
    report, stdout, tmp = quick
    assert set(report) >= {"machine", "config", "results", "timing", "per_scenario"}
    assert {"platform", "devices", "jax"} <= set(report["machine"])
    assert {"n_per_density", "iters"} <= set(report["config"])
    for key in ("compile_s", "stg_wall_s", "plans_per_s", "batch1_latency_ms",
                "replan_latency_ms", "mfp_wall_s"):  # fmt: skip
        assert report["timing"][key] > 0
    assert list(report["results"]) == ["low", "medium", "high"]
    for per in report["results"].values():
        assert list(per) == ["STG", "MFP", "SL2015"]
        for r in per.values():
            assert {
                "n",
                "success_rate",
                "discomfort_median",
                "risk_median",
                "distance_median",
            } <= set(r)
    # the printed table has every density and planner
    for density in ("low", "medium", "high"):
        for planner in ("STG", "MFP", "SL2015"):
            assert f"| {density} | {planner} |" in stdout
    assert (tmp / "out" / "report.md").exists() and (tmp / "out" / "boxplots.png").exists()
    # progress by phase with the elapsed time, and where everything went
    for phase in ("scenarios:", "STG: compiling", "STG: planning", "MFP:", "drawing the figures"):
        assert f"s] {phase}" in stdout, phase
    assert str(tmp / "out" / "bench.json") in stdout and str(tmp / "b.json") in stdout
    assert "figures: " in stdout and "total " in stdout and "restarted" in stdout
    # the statistics: every density, both rivals, every score
    stats = report["statistics"]
    assert list(stats) == ["low", "medium", "high"]
    for rows in stats.values():
        assert list(rows) == ["MFP", "SL2015"]
        for scores in rows.values():
            assert set(scores) == {"discomfort", "risk", "distance", "u_total"}
    assert "## Statistics" in (tmp / "out" / "report.md").read_text()
    # --start-seeds 0,1: Table II is start seed 0's, and each density's spread
    # over the two seeds is the median of |U_total(0) - U_total(1)| (>= 0)
    assert report["config"]["start_seeds"] == [0, 1]
    assert report["config"]["planner"]["optimiser"]["start_seed"] == 0
    assert list(report["start_seed_spread"]) == ["low", "medium", "high"]
    for r in report["start_seed_spread"].values():
        assert len(r["better_than_mfp"]) == 2 and r["spread"][0] >= 0
    assert "## Start-seed spread" in (tmp / "out" / "report.md").read_text()
    # --weights shipped,<a copy of it>: both files listed, Table II from the
    # package's; the same weights from another file plan every scenario alike
    assert report["config"]["weights"] == ["shipped", str(tmp / "copy.msgpack")]
    assert report["config"]["planner"]["optimiser"]["weights"] is None
    for r in report["weights_spread"].values():
        assert len(r["better_than_mfp"]) == 2 and r["spread"] == [0.0, 0.0, 0.0] and r["max"] == 0
    assert "## Weights file spread" in (tmp / "out" / "report.md").read_text()
    # the paper's random start beside the default (the trained start)
    for per in report["starts"]["densities"].values():
        assert list(per) == ["default", "random start"]
        assert all(0 <= r["feasible"] <= 3 for r in per.values())
    assert report["config"]["planner"]["optimiser"]["start"] == "trained"
    assert report["starts"]["random start"]["steps_median"] >= 1
    assert "## The start" in (tmp / "out" / "report.md").read_text()


def test_the_gap_to_the_reference_by_hand():
    # plans 10, 5 (infeasible), 7; the reference found 8, 3, inf (none feasible)
    u = np.array([10.0, 5.0, 7.0])
    ok = np.array([True, False, True])
    g = bench_plan.gap(u, ok, np.array([8.0, 3.0, np.inf]))
    np.testing.assert_array_equal(g, [2.0, np.inf, 0.0])  # 10 - 8; infeasible; 7 is the best
    s = bench_plan.gap_summary(g)
    assert s["infeasible"] == 1 and s["median"] == 2.0 and s["max"] == np.inf
    # ten gaps, two of them infeasible: the 90th percentile's rank 0.9 * 9 = 8.1
    # lies between the two infinite ones, so it is inf (numpy's lerp: NaN);
    # the median is 0
    s = bench_plan.gap_summary(np.array([0.0] * 7 + [5.0, np.inf, np.inf]))
    assert s["p90"] == np.inf and s["median"] == 0.0 and s["infeasible"] == 2
    assert bench_plan.gap_summary(np.arange(11.0))["p90"] == 9.0  # rank 9 of 0..10
    # the reference: one random start, no MFP, 150 steps with no early stop
    import stgjax

    o = bench_plan.reference_config(stgjax.PlannerConfig(), 3).optimiser
    assert (o.start, o.pull, o.starts, o.iters, o.start_seed) == ("random", 0.0, 1, 150, 3)
    assert o.patience > o.iters


def test_the_reference_floor_by_hand(monkeypatch):
    # benchmarks/optimiser.py --reference-floor: each reference's gap to the best of both
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "optimiser.py"
    monkeypatch.syspath_prepend(str(path.parent))  # its studies.py, as when run as a script
    spec = importlib.util.spec_from_file_location("optimiser_study", path)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    assert not set(study.SECOND_DRAWS) & set(bench_plan.REFERENCE_DRAWS)
    # best of both: 1, 3, 3, 2, so the first is 0, 2, 0, 2 behind and the second 1, 0, 0, 0
    first = {"high": np.array([1.0, 5.0, 3.0, 4.0])}
    second = {"high": np.array([2.0, 3.0, 3.0, 2.0])}
    (line,) = study.floor_lines(first, second)
    # median / p90 (linear, at 0.9 * 3 = 2.7 of the sorted gaps) / max by hand:
    # (0, 0, 2, 2) -> 1.00 / 2.00 / 2.0; (0, 0, 0, 1) -> 0.00 / 0.70 / 1.0
    assert line == "- high: the reference 1.00 / 2.00 / 2.0; the second reference 0.00 / 0.70 / 1.0"
    # the reference's cache is per config: another objective or start computes anew
    import stgjax

    base = stgjax.PlannerConfig()
    path = study.reference_path(base, 303, 30)
    assert path == study.reference_path(stgjax.PlannerConfig(), 303, 30)
    assert path != study.reference_path(base.replace(smooth=0), 303, 30)
    assert path != study.reference_path(base, 303, 30, study.SECOND_DRAWS)
    assert path.parent.name == "results" and path.name.startswith("reference-seed303-n30-")


def test_the_plans_are_split_into_calls_of_one_size():
    for n, n_dev in [(300, 2), (3, 2), (1, 1), (301, 2), (100, 1), (7, 4)]:
        size, pieces = bench_plan.chunks(n, n_dev)
        assert size % n_dev == 0 and size <= max(bench_plan.CHUNK * n_dev, n_dev)
        covered = [i for sl in pieces for i in range(sl.start, sl.stop)]
        assert covered == list(range(n))  # every scenario once, in order
        assert all(sl.stop - sl.start <= size for sl in pieces)


def test_previous_phases_come_only_from_a_run_of_as_many_scenarios(tmp_path):
    assert bench_plan.previous_phases(tmp_path, 300) == {}  # no report yet
    report = {"results": {"low": {"STG": {"n": 100}}, "high": {"STG": {"n": 200}}},
              "timing": {"phases_s": {"stg_batch": 61.5}}}  # fmt: skip
    (tmp_path / "bench.json").write_text(json.dumps(report))
    assert bench_plan.previous_phases(tmp_path, 300) == {"stg_batch": 61.5}
    assert bench_plan.previous_phases(tmp_path, 9) == {}
    (tmp_path / "bench.json").write_text("{ truncated")
    assert bench_plan.previous_phases(tmp_path, 300) == {}


@pytest.mark.slow
def test_a_repeat_run_loads_the_compiled_planner_and_plans_the_same(quick):
    report, _, tmp = quick
    out = subprocess.run(
        [sys.executable, "-m", "stgjax.bench", "--quick", "--no-figures", "--json",
         str(tmp / "again.json"), "--out", str(tmp / "out"), "--cache", str(tmp / "cache")],
        capture_output=True, text=True, timeout=1500,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    again = json.loads((tmp / "again.json").read_text())
    assert not report["timing"]["compile_cached"]  # the first run compiled, into <cache>/xla
    assert any((tmp / "cache" / "xla").iterdir())
    assert again["timing"]["compile_cached"], out.stdout
    assert "from the compilation cache" in out.stdout
    # the phases say what they took in the last run written to the same folder
    last = report["timing"]["phases_s"]["stg_batch"]
    assert f"(the last run here took {last:.0f} s)" in out.stdout, out.stdout
    # the cached executable is the same program: the same plans, to the bit
    for density, per in report["per_scenario"].items():
        for name in ("discomfort", "risk", "distance", "u_total"):
            assert per["STG"][name] == again["per_scenario"][density]["STG"][name]


@pytest.mark.slow
def test_summary_is_recomputed_from_per_scenario_metrics(quick):
    report = quick[0]
    for density, per in report["per_scenario"].items():
        for planner, m in per.items():
            ok = np.asarray(m["feasible"], bool)
            got = report["results"][density][planner]
            assert got["n"] == ok.size == 3
            assert got["success_rate"] == pytest.approx(ok.mean())
            for name in ("discomfort", "risk", "distance"):
                x = np.asarray(m[name])[ok]
                want = float(np.median(x)) if x.size else None
                assert got[f"{name}_median"] == (pytest.approx(want) if want is not None else None)
        # the win rate over MFP where both found a feasible plan, recomputed
        stg, mfp = per["STG"], per["MFP"]
        both = np.asarray(stg["feasible"], bool) & np.asarray(mfp["feasible"], bool)
        below = np.asarray(stg["u_total"]) < np.asarray(mfp["u_total"])
        want = float(below[both].mean()) if both.any() else None
        assert report["results"][density]["STG"]["u_total_below_mfp_both_feasible"] == want
        # feasible first: STG wins where only its plan is feasible, or both are and
        # its U_total is the lower
        stg_ok = np.asarray(stg["feasible"], bool)
        want = np.mean(stg_ok & (~np.asarray(mfp["feasible"], bool) | below))
        assert report["results"][density]["STG"]["better_than_mfp"] == pytest.approx(want)


def test_summarize_by_hand():
    per = dict(
        feasible=np.array([True, False, True, True]),
        discomfort=np.array([1.0, 100.0, 3.0, 2.0]),
        risk=np.array([0.0, 0.0, 0.0, 4.0]),
        distance=np.array([10.0, 0.0, 30.0, 20.0]),
    )
    s = report.summarize(per)
    assert s["success_rate"] == 0.75 and s["discomfort_median"] == 2.0
    assert s["distance_mean"] == 20.0 and s["distance_iqr"] == 10.0  # 25 - 15


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--coordinator", "h:1"], "go together"),
        (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "process-id"),
        (
            ["--coordinator", "h:1", "--num-processes", "2", "--process-id", "0", "--devices", "1"],
            "--devices",
        ),
    ],
)
def test_distributed_flags_are_checked(argv, match, capsys):
    with pytest.raises(SystemExit):
        bench.parse(argv)
    assert match in capsys.readouterr().err


def test_closed_loop_workers_end_when_the_bench_is_killed(tmp_path):
    # a parent starts a worker pool as the closed-loop bench does, prints the
    # worker's pid and is killed with SIGKILL (no chance to end its children)
    script = tmp_path / "parent.py"
    script.write_text(
        "import concurrent.futures as cf, multiprocessing, os, time\n"
        "from stgjax.bench import jobs\n"
        "if __name__ == '__main__':\n"
        "    ctx = multiprocessing.get_context('spawn')\n"
        "    init = jobs.init_worker\n"
        "    pool = cf.ProcessPoolExecutor(1, mp_context=ctx, initializer=init)\n"
        "    print(pool.submit(os.getpid).result(), flush=True)\n"
        "    time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()

    def alive(pid):  # a zombie (ended, not yet reaped by whoever adopted it) is not
        try:
            return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
        except (FileNotFoundError, IndexError):
            return False

    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        if not alive(worker):
            break
        time.sleep(0.2)
    else:
        os.kill(worker, signal.SIGKILL)
        raise AssertionError(f"worker {worker} outlived its killed parent by 10 s")
