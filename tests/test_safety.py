"""The safe distance, the lead definition, the predictors and the fail-safe,
against hand-computed values and as properties."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SMALL, T, constant_speed_actors

import stgjax
from stgjax.core import behavior, failsafe, metrics, predict, safety
from stgjax.core.types import DTT, Limits

LIM = Limits.create(s_stop=2.5)  # rho 0.5 s, a_acc 3, a_brake = a_brake_lead = 8 m/s^2


@pytest.mark.parametrize(
    "v, v_lead, want",
    [
        # 2.5 + 20 * 0.5 + 3 * 0.5^2 / 2 + 21.5^2 / 16 - 20^2 / 16
        (20.0, 20.0, 2.5 + 10.0 + 0.375 + 28.890625 - 25.0),
        # a standing lead: 2.5 + 10 + 0.375 + 21.5^2 / 16
        (20.0, 0.0, 2.5 + 10.0 + 0.375 + 28.890625),
        # a much faster lead: the formula is negative, the standstill gap remains
        (0.0, 20.0, 2.5),
        # 2.5 + 5 + 0.375 + 11.5^2 / 16 - 5^2 / 16
        (10.0, 5.0, 2.5 + 5.0 + 0.375 + 8.265625 - 1.5625),
    ],
)
def test_rss_safe_distance_by_hand(v, v_lead, want):
    got = jax.jit(safety.safe_distance)(v, v_lead, LIM)
    np.testing.assert_allclose(float(got), want, rtol=1e-6)
    assert float(safety.safe_distance(v, v_lead, LIM, "paper")) == 10.0  # the paper's s_safe


def test_safe_speed_inverts_the_safe_distance():
    rng = np.random.default_rng(0)
    v = rng.uniform(0.0, 35.0, 500).astype(np.float32)
    v_lead = rng.uniform(0.0, 35.0, 500).astype(np.float32)
    d = safety.safe_distance(v, v_lead, LIM)
    back = safety.rss_speed(d, v_lead, LIM)
    above = np.asarray(d) > 2.5 + 1e-3  # where the distance is not at its floor
    np.testing.assert_allclose(np.asarray(back)[above], v[above], atol=2e-3)
    # 1 cm less gap: just inside; 1 cm more: outside
    assert np.all(np.asarray(safety.inside(d - 0.01, v, v_lead, LIM))[above])
    assert not np.any(np.asarray(safety.inside(d + 0.01, v, v_lead, LIM)))
    assert float(safety.rss_speed(2.0, 10.0, LIM)) == 0.0  # below s_stop nothing is safe
    # the planner's cap is below it, and by hand: behind a lead at 10 m/s the hold
    # distance is 2.5 + 5 + 0.375 + 11.5^2 / 16 - 100 / 16 = 9.890625 m; 20 m
    # ahead the approach speed is 10 + sqrt(2 * 3 * 10.109375) = 17.788 m/s
    cap = safety.safe_speed(d, v_lead, LIM)
    assert np.all(np.asarray(cap) <= np.asarray(back) + 1e-5)
    np.testing.assert_allclose(
        float(safety.safe_speed(20.0, 10.0, LIM)),
        min(float(safety.rss_speed(20.0, 10.0, LIM)), 10 + np.sqrt(6 * 10.109375)),
        rtol=1e-6,
    )


def test_routine1_rss_doubles_braking_inside_the_safe_distance():
    rss = functools.partial(behavior.routine1, limits=LIM, task=jnp.int32(DTT))
    # lead 16 m ahead at 20 m/s, the ego at 20 m/s: 16 < 16.77 m, inside (line 7)
    c = rss(16.0, 1e6, 20.0, 0.0, v_ego=20.0)
    assert float(c.s_ddot_dec_max) == 6.0 and float(c.s_dot_max) == 20.0
    # 17.5 m: outside, comfort limits (lines 1-6); v_gap is the safe speed of the gap
    c = rss(17.5, 1e6, 20.0, 0.0, v_ego=20.0)
    assert float(c.s_ddot_dec_max) == 3.0
    np.testing.assert_allclose(float(c.v_gap), float(safety.safe_speed(17.5, 20.0, LIM)))
    assert float(c.v_gap) > 20.0
    # a fast rear inside its own safe distance does not raise the floor past the
    # lead's safe speed (the lead outranks the rear)
    c = rss(8.0, 3.0, 10.0, 25.0, v_ego=15.0)
    assert float(c.s_dot_min) <= float(c.v_gap) + 1e-6


def test_one_lead_definition_planner_and_score_agree():
    # a 10 x 2.5 m truck in the next lane whose body overlaps the ego's width
    # widened by the 0.6 m margin: |dd| = 2.6 < (1.8 + 2.5) / 2 + 0.6 = 2.75
    sizes = jnp.array([[10.0, 2.5]] + [[4.5, 1.8]] * 2)
    actors = jnp.array([[20.0, 2.6], [40.0, 3.2], [-30.0, 9.0]])
    valid = jnp.array([True, True, True])
    s_lead, v_lead, _, _ = behavior.lead_and_rear(
        jnp.array([0.0, 0.0]), jnp.array([4.5, 1.8]), actors, jnp.full(3, 15.0), valid, sizes
    )
    # bumper gap 20 - (4.5 + 10) / 2 = 12.75 m; the car at d = 3.2 (|dd| 3.2 > 2.4) is no lead
    np.testing.assert_allclose(float(s_lead), 12.75)
    lead, gap = safety.leads(jnp.array([0.0, 0.0]), jnp.array([4.5, 1.8]), actors, sizes, valid)
    assert np.asarray(lead).tolist() == [True, False, False]
    np.testing.assert_allclose(float(gap[0]), 12.75)


def test_predictors_by_hand():
    sd = jnp.array([[100.0, 1.0], [50.0, -3.2]])
    speed = jnp.array([10.0, 20.0])
    accel = jnp.array([-5.0, 1.0])
    cv = predict.constant_velocity(sd, speed, accel, 50, 0.1)
    np.testing.assert_allclose(cv[-1, :, 0], [150.0, 150.0], rtol=1e-6)
    ca = predict.constant_acceleration(sd, speed, accel, 50, 0.1)
    # 10 m/s braking at 5 stops after 2 s and 10 m; 20 m/s at +1 for 5 s: 112.5 m
    np.testing.assert_allclose(ca[-1, :, 0], [110.0, 162.5], rtol=1e-6)
    np.testing.assert_allclose(ca[30, 0, 0], 110.0, rtol=1e-6)
    br = predict.braking(8.0)(sd, speed, accel, 50, 0.1)
    # 10^2 / 16 = 6.25 m and 20^2 / 16 = 25 m to a stop
    np.testing.assert_allclose(br[-1, :, 0], [106.25, 75.0], rtol=1e-6)
    np.testing.assert_array_equal(br[..., 1], np.broadcast_to(sd[:, 1], (51, 2)))
    both = [predict.constant_velocity, predict.constant_acceleration]
    assert predict.futures(both, sd, speed, accel, 50, 0.1).shape == (2, 51, 2, 2)


def test_every_feasible_trajectory_ends_outside_the_safe_distance():
    # a lead at constant speed; trajectories that close in at constant deceleration
    # from 20 m/s: whatever the feasibility test accepts ends outside the RSS distance
    cfg = stgjax.PlannerConfig()
    rng = np.random.default_rng(1)
    for _ in range(20):
        s0, v_lead = rng.uniform(25.0, 90.0), rng.uniform(5.0, 18.0)
        actors, speed = constant_speed_actors([s0], [0.0], [v_lead])
        sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], actors, speed, lane_centers=(0.0,))
        a = rng.uniform(0.0, 3.0)
        v = np.maximum(20 - a * T, v_lead * rng.uniform(0.8, 1.2))
        s = np.concatenate([[0.0], np.cumsum(v[1:] * 0.1)])
        pos = jnp.asarray(np.stack([s, 0 * T], 1), jnp.float32)
        gap0 = s0 - 4.5
        if gap0 < float(safety.safe_distance(20.0, v_lead, sc.limits)):
            continue  # starts inside: only braking is allowed, tested elsewhere
        if bool(metrics.is_feasible(pos, sc, cfg)):
            gap_n = s0 + v_lead * 5.0 - float(pos[-1, 0]) - 4.5
            v_n = float(pos[-1, 0] - pos[-2, 0]) / 0.1
            assert gap_n >= float(safety.safe_distance(v_n, v_lead, sc.limits)) - 0.05


@pytest.mark.parametrize("margin", [0.0, 2.0])
def test_stg_plans_end_outside_the_safe_distance_of_a_constant_velocity_lead(margin):
    # with PlannerConfig.safety_margin the plans end that much farther out
    cfg = SMALL.replace(safety_margin=margin)
    rng = np.random.default_rng(2)
    scenes = []
    for _ in range(4):
        v_lead = rng.uniform(8.0, 16.0)
        # far enough that comfort braking keeps the ego outside: the approach speed
        hold = margin + float(safety.safe_distance(v_lead, v_lead, stgjax.Limits.create()))
        s0 = hold + (20.0 - v_lead) ** 2 / 6.0 + 4.5 + rng.uniform(1.0, 30.0)
        actors, speed = constant_speed_actors([s0], [0.0], [v_lead])
        # one lane: the ego cannot leave the lead's lane
        one_lane = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], actors, speed, lane_centers=(0.0,))
        scenes.append(one_lane)
    batch = stgjax.stack(scenes)
    plans = stgjax.plan_batch(batch, cfg, jax.random.key(0))
    for i, sc in enumerate(scenes):
        pos = np.asarray(plans.positions[i])
        assert bool(plans.feasible[i])
        lead = np.asarray(sc.actors[-1, 0, 0])
        v_lead = float(sc.actor_speed[0, 0])
        gap_n = lead - pos[-1, 0] - 4.5
        v_n = (pos[-1, 0] - pos[-2, 0]) / 0.1
        want = margin + float(safety.safe_distance(v_n, v_lead, sc.limits))
        assert gap_n >= want - 0.05, (i, gap_n, want)


def test_the_fail_safe_brakes_in_lane_when_no_plan_is_feasible():
    # a stopped car 5 m (bumper gap) ahead in every lane, the ego at 20 m/s:
    # nothing avoids it, the planner's plan is infeasible
    actors, speed = constant_speed_actors([9.5, 9.5, 9.5], [-3.2, 0.0, 3.2], [0.0, 0.0, 0.0])
    # from a step-mean speed (SUMO's): a full a dt per step (test_kinematics: instantaneous)
    sc = stgjax.make_scenario([0.0, 0.3, 20.0, 0.0], actors, speed, instantaneous=False)
    p = stgjax.plan(sc, SMALL)
    assert not bool(p.feasible)
    pos, braked = failsafe.safeguard(p.positions, p.feasible, sc, SMALL)
    assert bool(braked)
    # stopping within 5 m less a standing ego's safe distance needs > 8 m/s^2: the
    # emergency 8 m/s^2, step speeds v_k = 20 - 0.8 k to a stop at k = 25, and
    # s_k = 0.1 sum_{i<=k} v_i = 2 k - 0.04 k (k + 1): 24 m on at the stop
    k = np.minimum(np.arange(len(T)), 25)
    np.testing.assert_allclose(np.asarray(pos[:, 0]), 2 * k - 0.04 * k * (k + 1), atol=1e-4)
    # the speeds the positions give (backward differences) fall by the full 0.8 m/s a step
    speeds = np.diff(np.asarray(pos[:, 0])) / 0.1
    np.testing.assert_allclose(speeds[:3], [19.2, 18.4, 17.6], atol=1e-3)
    np.testing.assert_allclose(np.asarray(pos[:, 1]), 0.3, atol=1e-6)  # in lane
    assert bool(failsafe.critical(sc))


def test_the_fail_safe_passes_a_feasible_plan_through():
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    p = stgjax.plan(sc, SMALL)
    pos, braked = failsafe.safeguard(p.positions, p.feasible, sc, SMALL)
    assert bool(p.feasible) and not bool(braked)
    np.testing.assert_array_equal(np.asarray(pos), np.asarray(p.positions))
    # a NaN plan is never executed
    nan = jnp.full_like(p.positions, jnp.nan)
    pos, braked = failsafe.safeguard(nan, jnp.bool_(True), sc, SMALL)
    assert bool(braked) and np.all(np.isfinite(np.asarray(pos)))
    # without a lead the fail-safe brakes at the comfort 3 m/s^2
    np.testing.assert_allclose(float(failsafe.fail_safe_decel(sc)), 3.0)


def test_a_lane_change_into_a_leads_safe_distance_is_infeasible():
    # the ego at 20 m/s in the left lane (d = 3.2), a car at 20 m/s in the middle
    # lane 15 m ahead (bumper gap 10.5 m, well inside its 17.27 m RSS distance at
    # equal speeds: 3 + 10 + 0.375 + 21.5^2 / 16 - 20^2 / 16); moving over into
    # its lane takes the ego into that distance, keeping the lane does not
    actors, speed = constant_speed_actors([15.0], [0.0], [20.0])
    sc = stgjax.make_scenario([0.0, 3.2, 20.0, 0.0], actors, speed)
    cfg = stgjax.PlannerConfig()
    s = 20.0 * T
    keep = jnp.asarray(np.stack([s, np.full_like(s, 3.2)], 1), jnp.float32)
    # a smooth lateral move at <= 1.5 m/s^2: a cosine from 3.2 to 0 over the 5 s
    d = 1.6 + 1.6 * np.cos(np.pi * T / 5.0)
    move = jnp.asarray(np.stack([s, d], 1), jnp.float32)
    assert bool(metrics.is_feasible(keep, sc, cfg))
    assert not np.any(np.asarray(metrics.distance_violations(keep, sc, cfg)))
    assert not bool(metrics.is_feasible(move, sc, cfg))
    bad = np.flatnonzero(np.asarray(metrics.distance_violations(move, sc, cfg)))
    # the car becomes a lead once |dd| < 1.8 + 0.6 = 2.4 m: d(t) < 2.4 from t = 1.67 s
    assert bad.size and 16 <= bad[0] + 1 <= 18
    m = stgjax.evaluate(move, sc, cfg)
    assert not bool(m.keeps_distance) and not bool(m.feasible)


def test_a_lane_change_in_front_of_a_close_follower_is_infeasible():
    # the ego at 20 m/s in the left lane (d = 3.2); a car at 21 m/s in the middle
    # lane 20 m behind (bumper gap 15.5 m). Its RSS distance behind the ego, by
    # hand: 3 + 21 * 0.5 + 0.375 + 22.5^2 / 16 - 20^2 / 16 = 20.515625 m
    actors, speed = constant_speed_actors([-20.0], [0.0], [21.0])
    sc = stgjax.make_scenario([0.0, 3.2, 20.0, 0.0], actors, speed)
    lim = sc.limits
    need = float(safety.safe_distance(jnp.float32(21.0), jnp.float32(20.0), lim))
    assert need == pytest.approx(20.515625, abs=1e-4)
    behind = safety.follower_shortfall(
        jnp.zeros(2), jnp.float32(20.0), sc.ego_size, jnp.array([[-20.0, 0.0]]),
        jnp.array([21.0]), jnp.array([True]), sc.actor_size[:1], lim,
    )  # fmt: skip
    assert float(behind) == pytest.approx(20.515625 - 15.5, abs=1e-4)
    cfg = stgjax.PlannerConfig()
    s = 20.0 * T
    keep = jnp.asarray(np.stack([s, np.full_like(s, 3.2)], 1), jnp.float32)
    d = 1.6 + 1.6 * np.cos(np.pi * T / 5.0)  # the lead test's lateral move
    move = jnp.asarray(np.stack([s, d], 1), jnp.float32)
    assert not np.any(np.asarray(metrics.distance_violations(keep, sc, cfg)))
    bad = np.flatnonzero(np.asarray(metrics.distance_violations(move, sc, cfg)))
    # the car becomes a follower once |dd| < 2.4 m, from t = 1.67 s, 13.8 m behind
    assert bad.size and 16 <= bad[0] + 1 <= 18
    assert not bool(metrics.is_feasible(move, sc, cfg))
    # the same car already behind the ego in its lane, closing in: its driver's to
    # keep; the lane-keeping plan stays free of distance violations
    own, speed = constant_speed_actors([-20.0], [3.2], [21.0])
    tail = stgjax.make_scenario([0.0, 3.2, 20.0, 0.0], own, speed)
    assert not np.any(np.asarray(metrics.distance_violations(keep, tail, cfg)))
    # nor a car that changes from the middle lane into the ego's behind it
    merging = actors.copy()
    merging[..., 1] = np.clip(0.0 + 3.2 * T / 2.0, 0.0, 3.2)[:, None]  # over 2 s
    joins = stgjax.make_scenario([0.0, 3.2, 20.0, 0.0], merging, speed)
    assert not np.any(np.asarray(metrics.distance_violations(keep, joins, cfg)))


def test_held_acceleration_by_hand():
    sd = jnp.array([[0.0, 0.0], [0.0, 3.2]])
    speed, accel = jnp.array([10.0, 20.0]), jnp.array([-2.0, 1.0])
    p = predict.held_acceleration(2.0)(sd, speed, accel, 50, 0.1)
    # 10 m/s at -2 for 2 s: 16 m, then 6 m/s for 3 s: 18 m; 20 m/s at +1 for 2 s:
    # 42 m, then 22 m/s for 3 s: 66 m
    np.testing.assert_allclose(p[-1, :, 0], [34.0, 108.0], rtol=1e-6)
    # an actor that stops within the hold stays stopped: 10 m/s at -8 stops in 6.25 m
    stop = predict.held_acceleration(2.0)(sd[:1], speed[:1], jnp.array([-8.0]), 50, 0.1)
    np.testing.assert_allclose(stop[-1, 0, 0], 6.25, rtol=1e-6)


def test_feasibility_keeps_either_sides_limits_at_the_edge_of_a_safe_distance():
    # Routine 1's window jumps where a gap crosses the safe distance (inside, the
    # lead's speed caps it): an ego 2.5 cm inside, within tolerance.gap = 5 cm,
    # may brake at the outside's comfort rate, which the inside's window forbids
    from stgjax.core import graph

    cfg = stgjax.PlannerConfig()
    lim = Limits.create()
    v_lead, gap = 14.0, 25.0
    v = float(safety.rss_speed(gap + cfg.tolerance.gap / 2, v_lead, lim))  # d_safe = gap + 2.5 cm
    assert float(safety.safe_distance(v, v_lead, lim)) > gap
    actors, speed = constant_speed_actors([gap + 4.5], [0.0], [v_lead])  # bumper gap 25 m
    # the windows over a full step: the speed is the last step's mean
    sc = stgjax.make_scenario([0.0, 0.0, v, 0.0], actors, speed, instantaneous=False)

    def window(slack):
        c = behavior.constraints_at(
            sc.ego[:2], sc.actors[0], sc.actor_speed[0], sc.actor_valid[0], sc,
            ego_speed=jnp.float32(v), slack=slack,
        )  # fmt: skip
        return [float(x) for x in graph.longitudinal_window(jnp.float32(v), c, sc.task, cfg.dt)]

    (_, hi_in), (lo_out, hi_out) = window(0.0), window(cfg.tolerance.gap)
    v_next = min(v - 0.2, hi_out - 0.005)  # braking at <= 2 m/s^2 ...
    assert lo_out <= v_next <= hi_out  # ... inside the outside's window
    assert v_next > hi_in + cfg.tolerance.speed  # and above the inside's cap
    s = np.concatenate([[0.0], v_next * T[1:]])
    positions = jnp.asarray(np.stack([s, np.zeros_like(s)], 1), jnp.float32)
    assert not bool(metrics.kinematic_violations(positions, sc, cfg)[0])
    # 10 cm inside (beyond the tolerance) the inside's window holds
    deeper = sc.replace(actors=sc.actors.at[..., 0].add(-0.1))
    assert bool(metrics.kinematic_violations(positions, deeper, cfg)[0])

    # the mirror case (seed 0 high #58: the planner's float32 gap put the ego
    # inside, the scorer's 2 cm outside): an ego 2.5 cm outside may brake at the
    # inside's doubled rate, which the outside's comfort rate forbids
    v = float(safety.rss_speed(gap - cfg.tolerance.gap / 2, v_lead, lim))  # d_safe = gap - 2.5 cm
    assert float(safety.safe_distance(v, v_lead, lim)) < gap
    sc = stgjax.make_scenario([0.0, 0.0, v, 0.0], actors, speed, instantaneous=False)
    (lo_out, _), (lo_in, hi_in) = window(0.0), window(-cfg.tolerance.gap)
    v_next = lo_in  # braking at 6 m/s^2, the inside's floor ...
    assert v_next <= hi_in + 1e-6  # ... inside the inside's window
    assert v_next < lo_out - cfg.tolerance.speed  # and below the outside's floor
    s = np.concatenate([[0.0], v_next * T[1:]])
    positions = jnp.asarray(np.stack([s, np.zeros_like(s)], 1), jnp.float32)
    assert not bool(metrics.kinematic_violations(positions, sc, cfg)[0])
    # 10 cm outside (beyond the tolerance) the outside's floor holds
    farther = sc.replace(actors=sc.actors.at[..., 0].add(0.1))
    assert bool(metrics.kinematic_violations(positions, farther, cfg)[0])


def test_critical_once_stopping_needs_more_than_the_planners_braking():
    # the traced stress case: the ego at 16 m/s, its lead 20.1 m (bumper gap)
    # ahead at 5.73 m/s and braking. A standing ego's safe distance is
    # 3 + 3 * 0.5^2 / 2 + (3 * 0.5)^2 / 16 = 3.515625 m; stopping that far behind
    # where the lead stops at 8 m/s^2 needs 16^2 / (2 (20.1 - 3.515625 + 5.73^2 /
    # 16)) = 6.87 m/s^2, more than Routine 1's 6: critical, though outside the
    # zero-response RSS distance (3 + 16^2 / 16 - 5.73^2 / 16 = 16.95 m < 20.1 m)
    actors, speed = constant_speed_actors([20.1 + 4.5], [0.0], [5.73])
    sc = stgjax.make_scenario([0.0, 0.0, 16.0, 0.0], actors, speed)
    want = 16.0**2 / (2 * (20.1 - 3.515625 + 5.73**2 / 16))
    np.testing.assert_allclose(float(failsafe.stopping_decel(sc)), want, rtol=1e-5)
    np.testing.assert_allclose(float(failsafe.fail_safe_decel(sc)), want, rtol=1e-5)
    assert bool(failsafe.critical(sc))
    # 5 m farther back stopping needs 16^2 / (2 * 23.64) = 5.42 m/s^2: the planner's
    far = sc.replace(actors=sc.actors.at[..., 0].add(5.0))
    assert not bool(failsafe.critical(far))


def test_the_heading_bound_by_hand():
    from stgjax.core import graph

    # tan(atan(0.1)) = 0.1: 1 m/s of lateral speed at 10 m/s, none standing
    assert float(graph.heading_bound(jnp.float32(10.0), float(np.arctan(0.1)))) == pytest.approx(
        1.0
    )
    assert float(graph.heading_bound(jnp.float32(-1.0), 0.15)) == 0.0
    # creeping at 0.5 m/s while moving 1.6 m sideways (a cosine over 5 s: up to
    # 0.8 pi / 5 = 0.50 m/s lateral, 0.32 m/s^2): allowed without a heading bound,
    # not with 0.15 rad (0.5 tan 0.15 = 0.076 m/s)
    sc = stgjax.make_scenario([0.0, 0.0, 0.5, 0.0])
    s = 0.5 * T
    d = 0.8 - 0.8 * np.cos(np.pi * T / 5.0)
    slide = jnp.asarray(np.stack([s, d], 1), jnp.float32)
    free, bound = stgjax.PlannerConfig(heading_max=None), stgjax.PlannerConfig(heading_max=0.15)
    assert not np.any(np.asarray(metrics.kinematic_violations(slide, sc, free)))
    bad = np.flatnonzero(np.asarray(metrics.kinematic_violations(slide, sc, bound)))
    # the lateral speed passes 0.076 m/s (+ the 0.05 m/s tolerance) at t = 0.5 s
    assert bad.size and 3 <= bad[0] <= 7
    # the planner under the bound keeps every step's lateral speed within it
    plan = stgjax.plan(sc, SMALL.replace(heading_max=0.15))
    vel = np.diff(np.asarray(plan.positions), axis=0) / 0.1
    cap = np.maximum(np.concatenate([[0.5], vel[:-1, 0]]), 0) * np.tan(0.15)
    assert np.all(np.abs(vel[:, 1]) <= cap + 1e-4)
