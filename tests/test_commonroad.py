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
from stgjax.core import frenet, metrics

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
        stg_collides = bool(metrics.collisions(jnp.asarray(positions, jnp.float32), sc).any())
        theirs = cr.check(cr.solution(positions, sc, problem), problem)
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
    assert (tmp_path / "DEU_A9-3_1_T-1.png").stat().st_size > 10_000  # the figure


def test_the_command_names_bad_input(tmp_path, capsys):
    for argv, match in (
        ([str(tmp_path / "none.xml")], "no such file"),
        ([str(FILES[0]), "--planners", "XYZ"], "--planners"),
    ):
        with pytest.raises(SystemExit):
            cr_cli.parse([*argv, "--out", str(tmp_path)])
        assert match in capsys.readouterr().err


def test_the_rear_axle_on_a_circle():
    # a KS vehicle on a steady circle: its rear axle runs on radius r, its
    # centre (b ahead) on R = sqrt(r^2 + b^2); the heading is the rear axle's
    # tangent, asin(b / R) inside the centre's, and the rear axle's speed is
    # the centre's times r / R (by hand: the rigid body turns about the circle's
    # centre, the rear axle's velocity is along the heading)
    from stgjax.commonroad import solve

    b, r, w = 1.5, 40.0, 0.2  # m, m, rad/s
    big = np.hypot(r, b)
    t = np.arange(51) * 0.1
    phase = w * t  # the centre's angle on its circle
    xy = big * np.stack([np.cos(phase), np.sin(phase)], -1)
    yaw0 = np.pi / 2 - np.arcsin(b / big)  # the centre's tangent, turned inward
    yaw, speed = solve.rear_axle(xy, 0.1, yaw0, b)
    np.testing.assert_allclose(yaw - phase, yaw0, atol=2e-3)
    chord = 2 * big * np.sin(w * 0.1 / 2) / 0.1  # the centre's step-mean speed
    np.testing.assert_allclose(speed[1:-1], chord * r / big, rtol=1e-3)


def test_an_obstacle_that_is_the_egos_own_recording_is_removed(tmp_path):
    # some files keep the recorded vehicle the planning problem replaced; a
    # copy of the A9 file with such an obstacle reads as the file itself
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
    from commonroad.geometry.shape import Rectangle
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.state import InitialState, KSState
    from commonroad.scenario.trajectory import Trajectory

    f = DATA / "DEU_A9-3_1_T-1.xml"
    scenario, problems = CommonRoadFileReader(str(f)).open()
    init = next(iter(problems.planning_problem_dict.values())).initial_state
    states = [
        KSState(time_step=init.time_step + k, position=init.position + [init.velocity * 0.2 * k, 0],
                orientation=init.orientation, velocity=init.velocity, steering_angle=0.0)
        for k in range(1, 10)
    ]  # fmt: skip
    own = DynamicObstacle(
        scenario.generate_object_id(), ObstacleType.CAR, Rectangle(4.5, 1.8),
        InitialState(time_step=init.time_step, position=init.position, orientation=init.orientation,
                     velocity=init.velocity, acceleration=0.0, yaw_rate=0.0, slip_angle=0.0),
        TrajectoryPrediction(Trajectory(init.time_step + 1, states), Rectangle(4.5, 1.8)),
    )  # fmt: skip
    scenario.add_objects(own)
    copy = tmp_path / f.name
    CommonRoadFileWriter(scenario, problems).write_to_file(str(copy), OverwriteExistingFile.ALWAYS)
    sc, problem = cr.read(copy)
    want, _ = cr.read(f)
    assert any(f"obstacle {own.obstacle_id} is the ego's own recording" in n for n in problem.notes)
    assert problem.scenario.obstacle_by_id(own.obstacle_id) is None  # nor in CommonRoad's checks
    np.testing.assert_array_equal(np.asarray(sc.actor_valid), np.asarray(want.actor_valid))


def test_the_road_edges_are_the_outer_lanelets_bounds(read_all):
    # the left edge of US-101's leftmost lane, from its lanelet's left bound:
    # the ego's body is inside it, and the edges enclose every lane centre
    for name, (sc, _) in read_all.items():
        half = float(sc.ego_size[1]) / 2
        right, left = float(sc.d_lower) - half, float(sc.d_upper) + half
        centres = np.asarray(sc.lane_centers)[np.asarray(sc.lane_valid)]
        assert right < centres.min() - 1.0 and left > centres.max() + 1.0, name
        assert right - 1e-6 <= float(sc.ego[1]) - half and float(sc.ego[1]) + half <= left + 1e-6


@pytest.mark.slow
def test_every_plan_stgjax_calls_feasible_passes_commonroads_checks(read_all):
    # the claim of the CommonRoad comparison, on the shipped files: stgjax's
    # "feasible" implies collision-free, KS-feasible (BMW 320i) and on the road
    feasible = 0
    for name, (sc, problem) in read_all.items():
        for planner in ("STG", "MFP"):
            positions = cr.plan(sc, planner, SMALL)
            if cr.verdict(positions, sc, SMALL)["feasible"]:
                feasible += 1
                theirs = cr.check(cr.solution(positions, sc, problem), problem)
                assert all(theirs.values()), (name, planner, theirs)
    assert feasible >= 2  # not vacuous


def test_collisions_tell_a_recorded_follower_from_the_egos_own(read_all):
    # US-101 4_1 is congested: an ego that stops where it starts is run into
    # by the recorded car behind it (which followed the recorded ego); one that
    # drives at three times its speed runs into the car ahead
    from stgjax.commonroad.drive import collisions

    sc, problem = read_all["USA_US101-4_1_T-1"]
    s0, d0, v = (float(x) for x in sc.ego[:3])
    t = np.arange(51) * 0.1
    stopped = np.stack([np.full_like(t, s0), np.full_like(t, d0)], -1)
    found = collisions(cr.solution(stopped, sc, problem), problem)
    assert found and all(c["behind"] for c in found)
    fast = np.stack([s0 + 3 * v * t, np.full_like(t, d0)], -1)
    found = collisions(cr.solution(fast, sc, problem), problem)
    assert found and not found[0]["behind"]
    assert [c["time_step"] for c in found] == sorted(c["time_step"] for c in found)


@pytest.mark.slow
def test_a_closed_loop_along_a_recording():
    f = DATA / "DEU_A9-3_1_T-1.xml"
    sc, problem = cr.read(f, duration=3.0)
    d = cr.drive(sc, problem, "MFP", duration=3.0)
    run = d.run
    assert len(run.positions) == 31  # 3 s at the planner's 0.1 s
    np.testing.assert_allclose(run.positions[0], np.asarray(sc.ego[:2]), atol=1e-6)
    # the file's step is 0.2 s: decisions every 0.4 s, where a solution step starts
    assert run.replans.tolist() == list(range(0, 30, 4))
    states = d.solution.planning_problem_solutions[0].trajectory.state_list
    assert len(states) == 16  # 3 s at the file's 0.2 s, and the start
    assert d.commonroad["kinematic"] and not d.ego_caused
    assert d.commonroad["collision_free"] == (not d.collisions)
