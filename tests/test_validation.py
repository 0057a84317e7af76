"""Bad input raises ValueError naming the field, on the host."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import constant_speed_actors

import stgjax.scenarios
from stgjax.bench import table as bench
from stgjax.core import checks, predict
from stgjax.scenarios import __main__ as scenarios_cli

ACTORS, SPEED = constant_speed_actors([30.0, -20.0], [0.0, 3.2], [15.0, 20.0])


def make(**kw):
    args = dict(ego=[0.0, 0.0, 20.0, 0.0], actors=ACTORS, actor_speed=SPEED)
    args.update(kw)
    return stgjax.make_scenario(**args)


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(ego=[0.0, 0.0, 20.0]), "ego"),
        (dict(actors=ACTORS[:10]), "actors"),
        (dict(actor_speed=SPEED[:, :1]), "actor_speed"),
        (dict(ego=[0.0, np.nan, 20.0, 0.0]), "ego"),
        (dict(actors=np.where(np.isfinite(ACTORS), ACTORS, 0) + np.inf), "actors"),
        (dict(ego_size=[-4.5, 1.8]), "ego_size"),
        (dict(actor_size=np.array([[4.5, 1.8], [0.0, 1.8]])), "actor_size"),
        (dict(lane_width=-3.2), "lane_width"),
        (dict(task="merge"), "task"),
        (dict(max_actors=10), "max_actors"),
        (dict(actors=np.zeros((51, 25, 2)), actor_speed=np.zeros((51, 25))), "max_actors"),
        (dict(ego=[0.0, 0.0, -1.0, 0.0]), "speed"),
        (dict(ego=[0.0, 6.5, 20.0, 0.0]), "off the road"),  # lanes -3.2..3.2, 1.6 m each side
        (dict(reference_path=np.zeros((0, 2))), "reference_path"),
        (dict(dt=0.0), "dt"),
        (dict(reference_path=np.zeros((1, 2))), "reference_path"),
        (dict(horizon=True), "horizon"),
        (dict(ego=[3000.0, 0.0, 20.0, 0.0]), "outside the reference path"),  # path: 2500 m
        (dict(ego=[0.0, 5.0, 20.0, 0.0], lane_centers=(-10.0, 0.0, 10.0)), "on no lane"),
        (
            dict(ego=[1e7, 0.0, 20.0, 0.0], reference_path=np.array([[0.0, 0.0], [2e7, 0.0]])),
            "coarser than 1 mm",
        ),
    ],
)
def test_make_scenario_rejects(kw, field):
    with pytest.raises(ValueError, match=field):
        make(**kw)


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(v_min=30.0), "v_min"),
        (dict(a_max_long=-1.0), "a_max_long"),
        (dict(s_safe=np.inf), "s_safe"),
        (dict(v_max=0.0), "v_max"),
        (dict(v_rec=50.0), "v_rec"),
        (dict(a_brake=0.0), "a_brake"),
        (dict(t_response=-0.1), "t_response"),
    ],
)
def test_limits_reject(kw, field):
    with pytest.raises(ValueError, match=field):
        stgjax.Limits.create(**kw)


@pytest.mark.parametrize(
    "make_cfg, field",
    [
        (lambda: stgjax.PlannerConfig(dt=0.0), "dt"),
        (lambda: stgjax.PlannerConfig(dt=-0.1), "dt"),
        (lambda: stgjax.PlannerConfig(horizon=0), "horizon"),
        (lambda: stgjax.PlannerConfig(virtual_nodes="exact"), "virtual_nodes"),
        (lambda: stgjax.PlannerConfig(safety_margin=-1.0), "safety_margin"),
        (lambda: stgjax.PlannerConfig(safety_margin=float("nan")), "safety_margin"),
        (lambda: stgjax.ModelConfig(width=30, heads=4), "width"),
        (lambda: stgjax.ModelConfig(n_virtual=1), "n_virtual"),
        (lambda: stgjax.PotentialConfig(c2=0.5), "c2"),
        (lambda: stgjax.OptimiserConfig(iters=0), "iters"),
        (lambda: stgjax.OptimiserConfig(iters=2.5), "iters"),
        (lambda: stgjax.OptimiserConfig(starts=0), "starts"),
        (lambda: stgjax.OptimiserConfig(start_seed=-1), "start_seed"),
        (lambda: stgjax.OptimiserConfig(start_seed=2**32), "start_seed"),
        (lambda: stgjax.OptimiserConfig(start_seed=1.0), "start_seed"),
        (lambda: stgjax.OptimiserConfig(pull=-1.0), "pull"),
        (lambda: stgjax.OptimiserConfig(pull=float("nan")), "pull"),
        (lambda: stgjax.OptimiserConfig(pull_steps=0), "pull_steps"),
        (lambda: stgjax.OptimiserConfig(pull_steps=1.5), "pull_steps"),
        (
            lambda: stgjax.OptimiserConfig(pull_grid=(0.0,)),
            "pull_grid must be a stgjax.baselines.MFPConfig",
        ),
        (lambda: stgjax.OptimiserConfig(patience=0), "patience"),
        (lambda: stgjax.PlannerConfig(horizon=2.5), "horizon"),
        (lambda: stgjax.PlannerConfig(comfort=-1.0), "comfort"),
        (lambda: stgjax.ModelConfig(logit_norm=0.0), "logit_norm"),
        (lambda: stgjax.Tolerance(road=float("nan")), "road"),
        (lambda: stgjax.Tolerance(speed=-0.1), "speed"),
    ],
)
def test_configs_reject(make_cfg, field):
    with pytest.raises(ValueError, match=field):
        make_cfg()


def test_config_fields_of_the_wrong_type_are_named():
    with pytest.raises(TypeError, match="PlannerConfig.model"):
        stgjax.PlannerConfig(model="x")


def test_empty_batch_is_rejected_before_any_work():
    empty = jax.tree.map(lambda x: x[:0], stgjax.stack([make()]))
    with pytest.raises(ValueError, match="empty batch"):
        stgjax.plan_batch(empty, stgjax.PlannerConfig())


def test_plan_rejects_mismatched_horizon_and_batches():
    sc = make()
    with pytest.raises(ValueError, match="horizon"):
        stgjax.plan(sc, stgjax.PlannerConfig(horizon=40))
    with pytest.raises(ValueError, match="leading axis"):
        stgjax.plan_batch(sc, stgjax.PlannerConfig())
    with pytest.raises(ValueError, match="v_min"):
        bad = sc.replace(limits=sc.limits.replace(v_min=sc.limits.v_max + 1))
        stgjax.plan(bad)


def test_ego_at_the_road_edge_is_accepted():
    # centre 4.7 m: its body overhangs the 4.8 m edge, its centre is on the road
    assert float(make(ego=[0.0, 4.7, 20.0, 0.0]).ego[1]) == pytest.approx(4.7)


def test_actor_valid_must_be_a_bool_mask():
    with pytest.raises(TypeError, match="actor_valid.*bool"):
        make(actor_valid=np.ones(SPEED.shape))  # floats
    sc = make()
    with pytest.raises(TypeError, match="actor_valid"):
        sc.replace(actor_valid=sc.actor_valid.astype(np.float32)).validate()


def test_stack_of_mixed_paddings_names_the_field_and_the_fix():
    with pytest.raises(ValueError, match=r"Scenario.actors.*max_actors"):
        stgjax.stack([make(), make(max_actors=30)])


def test_traffic_rejects_bad_workers_before_sumo(tmp_path):
    for workers in (-1, 0, 2.5):
        with pytest.raises(ValueError, match="workers"):
            stgjax.scenarios.traffic("low", 1, cache_path=tmp_path, workers=workers)
    assert not any(tmp_path.iterdir())  # nothing was simulated or built


def _cli(*args, env=None):
    return subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, env=env, timeout=300
    )


@pytest.mark.parametrize(
    "args, match",
    [
        (["--replan-iters", "0"], "--replan-iters"),
        (["--devices", "-1"], "--devices"),
        (["--iters", "0"], "--iters"),
        (["--densities", "low,rush"], "rush"),
        (["--densities", ""], "at least one"),
        (["--seed", str(2**32)], "--seed"),
        (["--start-seeds", "0,0"], "--start-seeds [0, 0]: distinct"),
        (["--start-seeds", "0,x"], "--start-seeds '0,x': give integers"),
        (["--weights", "shipped,shipped"], "--weights ['shipped', 'shipped']: distinct"),
        (["--weights", "no-such.msgpack"], "--weights no-such.msgpack: OptimiserConfig"),
    ],
)
def test_bench_arguments_are_checked_before_any_work(tmp_path, capsys, args, match):
    # parse() runs before any SUMO run, compile or network build in bench.main
    with pytest.raises(SystemExit) as exit_:
        bench.parse(["--cache", str(tmp_path / "cache"), "--out", str(tmp_path), *args])
    assert exit_.value.code == 2 and match in capsys.readouterr().err
    assert not (tmp_path / "cache").exists()


def test_bench_weights_of_another_network_are_refused_by_name(tmp_path, capsys):
    from stgjax.core import start
    from stgjax.core.config import ModelConfig

    # the shipped weights, saved as a network of another width
    shipped = start.read(start.SHIPPED)
    other = tmp_path / "other.msgpack"
    start.save(other, shipped["variables"], ModelConfig(width=32))
    with pytest.raises(SystemExit) as exit_:
        bench.parse(["--out", str(tmp_path), "--weights", f"shipped,{other}"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and f"--weights {other}" in err and "width=32" in err


def test_bench_unwritable_out_fails_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for flag in ("--out", "--json"):
        target = blocker / "sub" if flag == "--out" else blocker / "sub" / "b.json"
        with pytest.raises(SystemExit) as exit_:
            bench.parse(["--out", str(tmp_path), flag, str(target)])
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and flag in err and "writable" in err


def test_generate_arguments_are_checked_before_any_work(tmp_path, capsys):
    base = ["generate", "--cache", str(tmp_path)]
    for extra, match in ((["--workers", "-1"], "--workers"), (["--densities", "low,rush"], "rush")):
        with pytest.raises(SystemExit) as exit_:
            scenarios_cli.main([*base, *extra])
        assert exit_.value.code == 2 and match in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_help_shows_defaults(capsys):
    with pytest.raises(SystemExit):
        bench.parse(["--help"])
    out = capsys.readouterr().out
    assert "default: 100" in out and "default: results" in out
    with pytest.raises(SystemExit):
        scenarios_cli.main(["generate", "--help"])
    assert "default: all" in capsys.readouterr().out


def test_one_spelling_per_flag_and_help_for_every_option(tmp_path, capsys):
    from stgjax.bench import sumo as cosim_bench

    common = ["--n", "3", "--densities", "low", "--cache", str(tmp_path)]
    assert bench.parse([*common, "--out", str(tmp_path)]).n_per_density == 3
    assert cosim_bench.parse([*common, "--out", str(tmp_path)]).n == 3
    for show in (
        lambda: bench.parse(["--help"]),
        lambda: cosim_bench.parse(["--help"]),
        lambda: scenarios_cli.main(["generate", "--help"]),
    ):
        with pytest.raises(SystemExit):
            show()
        out = capsys.readouterr().out
        assert "``" not in out and "--densities" in out and "--n " in out
        # an option's help follows it on its line (after two spaces) or on the next one
        lines = out.splitlines() + [""]
        for i, ln in enumerate(lines):
            if ln.strip().startswith("--") and "  " not in ln.strip():
                nxt = lines[i + 1].strip()
                assert nxt and not nxt.startswith("-"), f"no help for {ln.strip()}"


def test_inspect_reports_corrupt_files_and_counts_nothing_from_them(tmp_path, capsys):
    (tmp_path / "traffic").mkdir()
    (tmp_path / "tasks").mkdir()
    (tmp_path / "traffic" / "low-s0-c0-0123.npz").write_bytes(b"garbage")
    np.savez(tmp_path / "traffic" / "high-s0-c0-4567.npz", ego=np.zeros((3, 4)))  # no checksum
    (tmp_path / "tasks" / "merge-89ab.npz").write_bytes(b"PK\x03\x04 truncated")
    report = stgjax.scenarios.inspect(tmp_path)
    assert report["low"]["n"] == 0 and report["high"]["n"] == 0
    assert report["tasks"]["merge"] == 0
    assert len(report["corrupt"]) == 3
    assert scenarios_cli.main(["inspect", "--cache", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "corrupt" in out and "merge-89ab.npz" in out


def test_viz_leaves_the_matplotlib_backend_alone():
    env = dict(os.environ, MPLBACKEND="svg")
    code = "import stgjax.viz, matplotlib; print(matplotlib.get_backend())"
    out = _cli("-c", code, env=env)
    assert out.returncode == 0 and out.stdout.strip() == "svg", out.stdout + out.stderr


def test_scenario_time_step_must_match_the_config():
    sc = make(dt=0.2)
    assert float(sc.dt) == pytest.approx(0.2)
    with pytest.raises(ValueError, match=r"Scenario.dt=0.2 s but PlannerConfig.dt=0.1 s"):
        stgjax.plan(sc, stgjax.PlannerConfig())
    with pytest.raises(ValueError, match="dt"):
        stgjax.plan_batch(stgjax.stack([make(), sc]), stgjax.PlannerConfig())


def test_a_cache_that_cannot_hold_files_is_named_before_any_work(tmp_path, capsys, monkeypatch):
    from stgjax.bench import sumo as cosim_bench

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    monkeypatch.setenv("STGJAX_CACHE", str(blocker))  # a regular file, not a folder
    for parse in (
        lambda: bench.parse(["--out", str(tmp_path / "out")]),
        lambda: cosim_bench.parse(["--out", str(tmp_path / "out")]),
        lambda: scenarios_cli.main(["generate"]),
    ):
        with pytest.raises(SystemExit) as exit_:
            parse()
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and "--cache" in err and str(blocker) in err


def test_closed_loop_bench_arguments_are_named(tmp_path, capsys):
    from stgjax.bench import cli
    from stgjax.bench import sumo as cosim_bench

    base = ["--out", str(tmp_path), "--cache", str(tmp_path)]
    args = cosim_bench.parse(base)
    # a repeated density is run once, in the order first given, by every benchmark
    again = ["--densities", "high,low,high,low"]
    assert cosim_bench.parse([*base, *again]).densities == ["high", "low"]
    assert bench.parse([*base, *again]).densities == ["high", "low"]
    assert args.safety_margin == cli.CLOSED_LOOP_MARGIN == 1.0
    assert args.heading_max == cli.CLOSED_LOOP_HEADING == 0.15
    assert args.lateral_hold == predict.LATERAL_HOLD == 2.0
    for extra, match in (
        (["--duration", "inf"], "--duration"),
        (["--densities", ","], "at least"),
        (["--safety-margin", "-1"], "--safety-margin must be a finite number"),
        (["--heading-max", "2"], "--heading-max must be in"),
        (["--lateral-hold", "-1"], "--lateral-hold must be a finite number"),
    ):
        with pytest.raises(SystemExit) as exit_:
            cosim_bench.parse(["--out", str(tmp_path), "--cache", str(tmp_path), *extra])
        assert exit_.value.code == 2 and match in capsys.readouterr().err


def test_an_int_seed_is_a_key_and_other_keys_are_named():
    sc = stgjax.make_scenario([0.0, 0.0, 15.0, 0.0])

    np.testing.assert_array_equal(
        jax.random.key_data(checks.default_key(3)), jax.random.key_data(jax.random.key(3))
    )
    for bad in (-1, 2**32, "zero", 1.5):
        with pytest.raises(ValueError, match="key"):
            stgjax.plan(sc, stgjax.PlannerConfig(), bad)


def test_evaluate_names_positions_and_horizon_mismatches():
    sc = stgjax.make_scenario([0.0, 0.0, 15.0, 0.0])
    good = jnp.zeros((51, 2))
    with pytest.raises(ValueError, match="positions"):
        stgjax.evaluate(good[:50], sc, stgjax.PlannerConfig())
    with pytest.raises(ValueError, match="horizon"):
        stgjax.evaluate(good, sc, stgjax.PlannerConfig(horizon=40))


def test_replan_names_a_warm_start_that_does_not_fit():
    from conftest import SMALL

    sc = stgjax.make_scenario([0.0, 0.0, 15.0, 0.0])
    params, opt_state = stgjax.init(sc, SMALL, jax.random.key(0))
    wide = SMALL.replace(model=stgjax.ModelConfig(n_virtual=5, width=32, heads=2, mlp_hidden=32))
    with pytest.raises(ValueError, match="ModelConfig"):
        stgjax.replan(sc, wide, params, opt_state)
    with pytest.raises(ValueError, match="swapped"):
        stgjax.replan(sc, SMALL, opt_state, params)
    with pytest.raises(ValueError, match="params is None"):
        stgjax.replan(sc, SMALL, None, opt_state)
    # weights do not depend on the padding: a scenario with more slots accepts them
    more = stgjax.make_scenario([0.0, 0.0, 15.0, 0.0], max_actors=32)
    assert stgjax.replan(more, SMALL.replace(iters=2), params, opt_state).positions.shape == (51, 2)
    # a scenario of host numpy arrays (as the bench keeps them) is checked the same way
    host = jax.tree.map(np.asarray, sc)
    assert stgjax.replan(host, SMALL.replace(iters=2), params, opt_state).positions.shape == (51, 2)
