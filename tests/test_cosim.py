"""Closed loop in SUMO with reactive traffic: real libsumo on the highway network."""

import dataclasses

import numpy as np
import pytest
from conftest import SMALL

import stgjax.scenarios
from stgjax.scenarios import networks
from stgjax.worlds import base, scores
from stgjax.worlds import sumo_drive as cosim

SHORT = cosim.CosimConfig(duration=2.0, execute=10, replan_iters=2)
# one GAT layer: the loop, not the network, is under test here (compiles faster)
CFG = SMALL.replace(
    iters=5, model=stgjax.ModelConfig(n_virtual=5, width=8, heads=1, layers=1, mlp_hidden=16)
)


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cosim-cache")
    return stgjax.scenarios.traffic("medium", 25, seed=5, cache_path=cache, progress=False)


def _follower(scenario):
    """Slot and id of the nearest same-lane actor behind the ego at k = 0."""
    ids = dict(scenario.meta)["actor_ids"].split(",")
    a = np.asarray(scenario.actors[0])
    valid = np.asarray(scenario.actor_valid[0])
    ego = np.asarray(scenario.ego)
    behind = valid & (a[:, 0] < ego[0]) & (np.abs(a[:, 1] - ego[1]) < 1.0)
    if not behind.any():
        return None
    slot = int(np.argmax(np.where(behind, a[:, 0], -np.inf)))
    return slot, ids[slot], float(ego[0] - a[slot, 0])


@pytest.mark.slow
def test_the_ego_follows_the_executed_plan_within_10_cm(batch):
    r = cosim.drive(stgjax.index(batch, 0), "STG", CFG, SHORT)
    assert r.positions.shape == r.commanded.shape == (21, 2)
    assert np.abs(r.positions - r.commanded).max() < 0.1
    assert len(r.replans) == 2 and r.cold[0]  # the first plan is from scratch


@pytest.mark.slow
def test_the_same_seed_gives_the_same_run(batch):
    one, two = (cosim.drive(stgjax.index(batch, 1), "MFP", CFG, SHORT) for _ in range(2))
    np.testing.assert_array_equal(one.positions, two.positions)
    np.testing.assert_array_equal(one.actors, two.actors)


@pytest.mark.slow
def test_reactive_traffic_differs_from_replay_a_follower_brakes(batch):
    # the scenario with the closest same-lane follower
    found = [(f[2], i, f) for i in range(25) if (f := _follower(stgjax.index(batch, i)))]
    gap, i, (slot, follower, _) = min(found)
    assert gap < 40.0
    scenario = stgjax.index(batch, i)

    def brake(scene):  # -4 m/s^2 to a stop, in lane
        t = np.arange(51) * 0.1
        v0 = float(scene.ego[2])
        t_stop = v0 / 4.0
        tt = np.minimum(t, t_stop)
        s = float(scene.ego[0]) + v0 * tt - 2.0 * tt**2
        return np.stack([s, np.full_like(s, float(scene.ego[1]))], -1)

    cc = dataclasses.replace(SHORT, duration=4.0)
    r = cosim.drive(scenario, brake, CFG, cc)
    m = r.actor_ids.index(follower)
    k = 40  # 4 s
    recorded = np.asarray(scenario.actors[k, slot, 0])  # the replay: SUMO without the ego braking
    closed = r.actors[k, m, 0]
    assert np.isfinite(closed)
    assert closed < recorded - 1.0, (closed, recorded)  # it braked behind the ego


@pytest.mark.slow
def test_bad_input_is_named(tmp_path, batch):
    with pytest.raises(ValueError, match="meta lacks"):
        cosim.drive(stgjax.make_scenario([0.0, 0.0, 20.0, 0.0]), "STG", CFG, SHORT)
    one = stgjax.index(batch, 0)
    with pytest.raises(ValueError, match="planner"):
        cosim.drive(one, "PID", CFG, SHORT)
    with pytest.raises(ValueError, match="lateral_hold=nan"):
        cosim.drive(one, "MFP", CFG, SHORT, lateral_hold=float("nan"))
    with pytest.raises(ValueError, match="CosimConfig.execute"):
        cosim.CosimConfig(execute=0)
    short_net = networks.highway(tmp_path, length=100.0)
    wrong = one.replace(meta=tuple(sorted({**dict(one.meta), "net_file": str(short_net)}.items())))
    with pytest.raises(ValueError, match="drivable"):
        cosim.drive(wrong, "STG", CFG, SHORT)


@pytest.mark.slow
def test_an_ego_id_that_is_not_in_the_simulation_is_named(batch):
    one = stgjax.index(batch, 0)
    wrong = one.replace(meta=tuple(sorted({**dict(one.meta), "ego_id": "nobody"}.items())))
    with pytest.raises(ValueError, match="ego_id='nobody'"):
        cosim.drive(wrong, "MFP", CFG, SHORT)


def test_scores_by_hand():
    # the ego at 10 m/s on the middle lane (d = 0) for 1 s, a lead 15.05 m ahead
    # (bumper gap 15.05 - 4.5 = 10.55 m) at 5 m/s, an actor alongside in the next lane
    t = np.arange(11) * 0.1
    pos = np.stack([10.0 * t, np.zeros(11)], -1)
    lead = np.stack([15.05 + 5.0 * t, np.zeros(11)], -1)
    side = np.stack([10.0 * t, np.full(11, 3.2)], -1)
    r = base.Run(
        planner="hand", positions=pos, commanded=pos, actors=np.stack([lead, side], 1),
        actor_ids=("lead", "side"), actor_size=np.array([[4.5, 1.8], [4.5, 1.8]]),
        actor_speed=np.stack([np.full(11, 5.0), np.full(11, 10.0)], 1),
        sim_collision=np.zeros(10, bool), replans=np.array([0, 5]), cold=np.array([True, True]),
        feasible=np.array([True, True]), replan_ms=np.array([1.0, 1.0]),
        conflict=np.array([False, True]), failsafe=np.array([False, True]),
        plans=np.zeros((2, 51, 2)), predicted=np.zeros((2, 51, 24, 2)),
        ego_speed=np.full(11, 10.0), events=(), dt=0.1, ended="duration",
    )  # fmt: skip
    scenario = stgjax.make_scenario([0.0, 0.0, 10.0, 0.0])  # lanes at -3.2, 0, 3.2
    m = scores.score(r, scenario, rule="paper")
    assert m["progress"] == pytest.approx(10.0)
    assert not m["collision"] and m["lane_changes"] == 0 and m["lane_offset"] == 0.0
    # the gap closes by 5 m/s from 10.55 m: TTC = 2.11 - t, 1.11 s at k = 10
    assert m["ttc_min"] == pytest.approx(1.11, abs=1e-6)
    # TTC < 1.5 s for t > 0.61 s: k = 7..10, 4 steps
    assert m["time_ttc_below_1_5_s"] == pytest.approx(0.4)
    # inside the 10 m safety gap for 10.55 - 5 t < 10, t > 0.11 s: k = 2..10
    assert m["time_in_safety_gap"] == pytest.approx(0.9)
    assert m["discomfort"] == pytest.approx(0.0, abs=1e-6)
    assert m["fallbacks"] == 1 and m["conflicts"] == 1 and m["failsafes"] == 1
    assert m["emergency_steps"] == 0
    # the RSS distance of a follower at 10 m/s behind a lead at 5 m/s (rho 0.5 s,
    # a_acc 3, both brakes 8 m/s^2, s_stop 3 m): 3 + 5 + 0.375 + 11.5^2 / 16
    # - 5^2 / 16 = 15.078 m, more than the 10.55 m gap: inside at all 11 steps
    assert scores.score(r, scenario)["time_in_safety_gap"] == pytest.approx(1.1)


@pytest.mark.slow
def test_sumo_driving_its_own_ego_replays_the_recording(batch):
    # SL2015 in closed loop is the recorded run: the same seed, nobody else in control
    one = stgjax.index(batch, 2)
    r = cosim.drive(one, "SL2015", CFG, cosim.CosimConfig(duration=5.0))
    np.testing.assert_allclose(r.positions, np.asarray(one.recorded), atol=1e-3)


def _lead_of_ego(scenario):
    """Bumper gap to the nearest actor ahead in the ego's lane at k = 0, or None."""
    a = np.asarray(scenario.actors[0])
    valid = np.asarray(scenario.actor_valid[0])
    ego = np.asarray(scenario.ego)
    ahead = valid & (a[:, 0] > ego[0]) & (np.abs(a[:, 1] - ego[1]) < 1.0)
    return float(np.min(np.where(ahead, a[:, 0] - ego[0], np.inf))) if ahead.any() else None


@pytest.mark.slow
def test_a_scripted_event_makes_a_real_sumo_lead_brake(batch):
    # the scenario whose ego has the nearest lead; SUMO drives its own ego
    found = [(g, i) for i in range(25) if (g := _lead_of_ego(stgjax.index(batch, i)))]
    gap, i = min(found)
    scenario = stgjax.index(batch, i)
    event = base.Event(time=0.5, kind="brake", decel=8.0)
    r = cosim.drive(scenario, "SL2015", CFG, cosim.CosimConfig(duration=2.0), events=(event,))
    (rec,) = r.events
    assert rec["actor"] is not None and rec["step"] == 5
    m = r.actor_ids.index(rec["actor"])
    v0 = rec["v_actor"]
    # braking at 8 m/s^2 from step 5: 0.8 m/s per step, down to 0 and held
    want = np.maximum(v0 - 0.8 * np.arange(1, 11), 0.0)
    np.testing.assert_allclose(r.actor_speed[6:16, m], want, atol=0.05)
    # avoidability by hand: braking at 8 m/s^2 from then stops the ego behind the lead
    need = rec["v_ego"] ** 2 / 16 - v0**2 / 16
    assert rec["avoidable"] == (rec["gap"] > need)


@pytest.mark.slow
def test_a_run_shorter_than_a_step_and_a_bad_predictor_are_named(batch):
    one = stgjax.index(batch, 0)
    with pytest.raises(ValueError, match="shorter than one step"):
        cosim.drive(one, "MFP", CFG, cosim.CosimConfig(duration=0.04))

    def flat(sd, speed, accel, horizon, dt):  # (n, 2): no time axis
        return sd

    with pytest.raises(ValueError, match="predictor flat returned shape"):
        cosim.drive(one, "MFP", CFG, cosim.CosimConfig(duration=0.5), predictor=flat)
