"""CommonRoad scenarios read, planned, written and checked by CommonRoad's tools.

Golden values come from the files themselves (their initial states, time
steps and speed signs) and from commonroad-io reading them, not from stgjax."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SMALL

from stgjax import commonroad as cr
from stgjax.commonroad import __main__ as cr_cli
from stgjax.core import frenet

DATA = __import__("pathlib").Path(__file__).parent / "data" / "commonroad"
FILES = sorted(DATA.glob("*.xml"))


@pytest.fixture(scope="module")
def read_all():
    return {f.stem: cr.read(f) for f in FILES}


def test_the_shipped_files_and_their_licence():
    assert [f.stem for f in FILES] == ["DEU_A9-3_1_T-1", "USA_US101-3_3_T-1", "USA_US101-4_1_T-1"]
    assert "BSD 3-Clause" in (DATA / "LICENSE.txt").read_text()


def test_the_ego_starts_where_and_as_fast_as_the_problem_says(read_all):
    for name, (sc, problem) in read_all.items():
        init = problem.planning_problems.planning_problem_dict[problem.planning_problem_id]
        init = init.initial_state
        # the speed is kept, turned into the path's frame; the centre maps back onto the start
        assert float(jnp.hypot(sc.ego[2], sc.ego[3])) == pytest.approx(init.velocity, rel=1e-5)
        back = frenet.to_cartesian(sc.ego[:2], sc.reference_path)
        np.testing.assert_allclose(np.asarray(back), init.position, atol=0.05, err_msg=name)
        assert bool(sc.instantaneous)
        # on its lane: the path is the centre line of the ego's own lanelet
        assert abs(float(sc.ego[1])) < float(sc.lane_width) / 2, name


def test_lanes_and_the_speed_sign(read_all):
    sc, problem = read_all["USA_US101-3_3_T-1"]
    centres = np.asarray(sc.lane_centers)[np.asarray(sc.lane_valid)]
    # US-101 here: the ego's lane and five to its right, 3.4-3.5 m apart
    assert len(centres) == 6 and np.all(np.diff(centres) > 3.0) and np.all(np.diff(centres) < 4.0)
    assert problem.v_max is None  # no speed sign: Limits' default
    sc, problem = read_all["DEU_A9-3_1_T-1"]
    # the A9 file's MAX_SPEED signs say 27.78 m/s; its ego starts at 28.2656 m/s, above it
    assert problem.v_max == pytest.approx(27.78)
    assert float(sc.limits.v_max) == pytest.approx(27.78)
    assert any("above the limit" in n for n in problem.notes)


def test_a_recording_at_another_time_step_is_resampled(read_all):
    sc, problem = read_all["DEU_A9-3_1_T-1"]
    assert problem.scenario.dt == pytest.approx(0.2)  # the file's step, twice the planner's
    # an odd planner step lies halfway between two recorded steps (linear)
    valid = np.asarray(sc.actor_valid)
    both = valid[0:-2:2] & valid[1:-1:2] & valid[2::2]
    actors = np.asarray(sc.actors)
    mid = 0.5 * (actors[0:-2:2] + actors[2::2])
    assert both.sum() > 20
    np.testing.assert_allclose(actors[1:-1:2][both], mid[both], atol=0.05)


def test_the_solution_starts_at_the_problem_and_follows_the_plan(read_all):
    sc, problem = read_all["DEU_A9-3_1_T-1"]
    positions = cr.plan(sc, "MFP", SMALL)
    sol = cr.solution(positions, sc, problem)
    states = sol.planning_problem_solutions[0].trajectory.state_list
    init = problem.planning_problems.planning_problem_dict[problem.planning_problem_id]
    init = init.initial_state
    assert states[0].time_step == init.time_step
    np.testing.assert_allclose(states[0].position, init.position)
    assert states[0].velocity == init.velocity and states[0].orientation == init.orientation
    # at the file's 0.2 s: every second plan step, 26 states for the 5 s horizon
    xy = np.asarray(frenet.to_cartesian(jnp.asarray(positions, jnp.float32), sc.reference_path))
    assert len(states) == 26
    np.testing.assert_allclose([s.position for s in states[1:]], xy[2::2], atol=1e-3)


def test_collision_verdicts_agree_on_a_constant_velocity_control(read_all):
    # the ego keeps its lane offset and its speed along s: stgjax's rectangle
    # test and CommonRoad's collision checker give the same verdict
    t = np.arange(51) * 0.1
    for name, (sc, problem) in read_all.items():
        s0, d0, v = (float(x) for x in sc.ego[:3])
        positions = np.stack([s0 + v * t, np.full_like(t, d0)], -1)
        mine = cr.verdict(positions, sc, SMALL)
        theirs = cr.check(cr.solution(positions, sc, problem), problem)
        stg_collides = mine["why"] == "collision"
        assert stg_collides == (not theirs["collision_free"]), name


@pytest.mark.slow
def test_the_command_writes_solutions_and_results(tmp_path):
    f = DATA / "DEU_A9-3_1_T-1.xml"
    assert cr_cli.main([str(f), "--planners", "MFP,STG", "--out", str(tmp_path)]) == 0
    records = json.loads((tmp_path / "results.json").read_text())
    assert [r["planner"] for r in records] == ["MFP", "STG"]
    for r in records:
        assert r["error"] is None and r["scenario"] == "DEU_A9-3_1_T-1"
        assert set(r["commonroad"]) == {"collision_free", "kinematic", "on_road"}
        assert r["feasible"] == (r["why"] is None)
        from commonroad.common.solution import CommonRoadSolutionReader

        sol = CommonRoadSolutionReader.open(str(tmp_path / r["solution"]))
        assert len(sol.planning_problem_solutions[0].trajectory.state_list) == 26
    table = (tmp_path / "results.md").read_text()
    assert table.count("DEU_A9-3_1_T-1") == 2


def test_the_command_names_bad_input(tmp_path, capsys):
    for argv, match in (
        ([str(tmp_path / "none.xml")], "no such file"),
        ([str(FILES[0]), "--planners", "XYZ"], "--planners"),
    ):
        with pytest.raises(SystemExit):
            cr_cli.parse([*argv, "--out", str(tmp_path)])
        assert match in capsys.readouterr().err
