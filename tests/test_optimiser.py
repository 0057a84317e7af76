"""The online optimisation optimises: bounded logits, a loss that falls with K, the
comfort term, early stopping and the safety-gap rule (one rule for every planner)."""

import dataclasses
import functools

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import SMALL, T, constant_speed_actors, traffic_scenario

import stgjax
from stgjax.core import behavior, metrics, objective, optimise, planner, potentials
from stgjax.core.model import STGNet
from stgjax.core.types import DTT, Limits


def _net_grad_norm(cfg, scale):
    """Gradient norm of the first step's lateral output w.r.t. the weights,
    with every weight multiplied by ``scale`` (large: logits far from 0)."""
    sc = traffic_scenario(3)
    params, _ = planner.init(sc, cfg, jax.random.key(0))
    params = jax.tree.map(lambda x: scale * x, params)
    shifted, _ = objective.shift(sc)

    def first_y(p):
        return objective.rollout(p, shifted, cfg).positions[1, 1]

    return float(jnp.sqrt(sum(jnp.sum(g**2) for g in jax.tree.leaves(jax.grad(first_y)(params)))))


def test_normalised_logits_keep_the_gradient_of_large_weights():
    # raw logits (eq. 14 as printed): weights 30x their initial scale saturate the
    # softmax and the gradient vanishes; normalised logits keep it of order 1e-2+
    raw = dataclasses.replace(SMALL, model=dataclasses.replace(SMALL.model, logit_norm=None))
    assert _net_grad_norm(raw, 30.0) < 1e-6
    assert _net_grad_norm(SMALL, 30.0) > 1e-3


def test_normalised_logits_bound_the_softmax_but_reach_the_window_ends():
    # a one-hot logit 1e4 among 5: centred (0.8, -0.2 x 4) x 1e4, RMS 0.4e4, so
    # z -> 3 z / sqrt(mean(z^2) + 1) = (6, -1.5 x 4) and the weight is, by hand,
    # e^6 / (e^6 + 4 e^-1.5) = 0.99777: sharp enough to reach a window's end
    cfg = SMALL.model
    assert cfg.logit_norm == 3.0 and cfg.n_virtual == 5
    net = STGNet(cfg)
    sc = traffic_scenario(3)
    params, _ = planner.init(sc, SMALL, jax.random.key(0))
    head = params["params"]["mlp1"]
    # the output layer's bias alone sets the logits: a one-hot pattern on node 0
    # of the longitudinal softmax and a uniform lateral one
    bias = jnp.zeros(10).at[0].set(1e4)
    forced = {
        **params,
        "params": {
            **params["params"],
            "mlp1": {"kernel": jnp.zeros_like(head["kernel"]), "bias": bias},
        },
    }
    v_s = jnp.arange(5.0)  # node j at j metres
    v_d = jnp.zeros(5)
    g = stgjax.core.graph.build_graph(sc.ego, sc.actors[1], sc.actor_valid[1], v_s, v_d, 0.1)
    y, _ = net.apply(forced, g, v_s, v_d)
    w0 = np.exp(6.0) / (np.exp(6.0) + 4 * np.exp(-1.5))
    want = (1 - w0) / 4 * (1 + 2 + 3 + 4)  # the other nodes share the rest
    np.testing.assert_allclose(float(y[0]), want, rtol=1e-4)
    assert 0.99 < w0 < 1.0


SCENARIOS = [traffic_scenario(s, n_actors=14) for s in range(40, 48)]


def _plans(iters):
    no_stop = dataclasses.replace(SMALL.optimiser, iters=iters, patience=1000)
    return stgjax.plan_batch(stgjax.stack(SCENARIOS), dataclasses.replace(SMALL, optimiser=no_stop))


@pytest.fixture(scope="module")
def long_plans():
    return _plans(30)


def test_the_loss_after_k_steps_is_below_the_first(long_plans):
    history = np.asarray(long_plans.loss_history)
    assert np.all(np.isfinite(history))
    # every attempt takes all 30 steps (a restart only where none was feasible)
    np.testing.assert_array_equal(long_plans.steps, 30 * np.asarray(long_plans.attempts))
    # the loss falls below the initial weights' in most scenarios (the loss, not
    # the returned plan: the plan is the best *feasible* iterate, which under the
    # safe-distance rule may cost more than an infeasible first iterate)
    best = np.min(history, axis=1)
    assert np.all(best <= history[:, 0] * (1 + 1e-5))
    # by more than 1% in 3 of the 8 with the lane-keeping term (5 without it): the
    # first iterate, kept in its lane, is already the best in more of them
    assert np.sum(best < 0.99 * history[:, 0]) >= 3


def test_more_steps_give_a_better_plan(long_plans):
    # K = 5 and K = 30 share their first 5 steps; before the logits were
    # normalised, K = 5, 30 and 100 gave identical plans
    short = _plans(5)
    # the lowest loss reached (the returned plan is the best feasible iterate)
    ratio = np.min(np.asarray(long_plans.loss_history), 1) / np.min(
        np.asarray(short.loss_history), 1
    )
    assert np.all(ratio <= 1 + 1e-4)  # float32: separately compiled programs
    # some of the 8 scenarios improve after step 5 (measured: 3 with the actor
    # slots in canonical order, 4 before, 5 or more with the paper's constant
    # gap); the others reach their lowest loss within 5 steps
    assert np.sum(ratio < 0.999) >= 2


def test_early_stop_ends_a_converged_attempt():
    # on an empty road the neutral-ish plan converges fast: patience 3 stops it
    sc = stgjax.make_scenario([0.0, 0.0, 22.0, 0.0])
    opt = dataclasses.replace(SMALL.optimiser, iters=40, patience=3, tol=1e-2)
    p = stgjax.plan(sc, dataclasses.replace(SMALL, optimiser=opt))
    steps = int(p.steps)
    assert int(p.attempts) == 1 and 3 <= steps < 40
    history = np.asarray(p.loss_history)
    assert np.all(np.isfinite(history[:steps])) and np.all(np.isnan(history[steps:]))
    assert int(p.best_iter) <= steps


def test_the_starts_keep_the_best_of_the_random_the_neutral_and_a_second_random_plan():
    # without the MFP start (pull = 0, as in SMALL) attempt 0 is the key's draw
    sc = SCENARIOS[1]
    two = SMALL.replace(optimiser=dataclasses.replace(SMALL.optimiser, starts=2, restarts=0))
    one = SMALL.replace(optimiser=dataclasses.replace(SMALL.optimiser, restarts=0))
    best, random = stgjax.plan(sc, two), stgjax.plan(sc, one)
    assert int(best.attempts) == 2 and int(random.attempts) == 1
    assert int(best.steps) > int(random.steps)  # both attempts' steps counted
    # the neutral attempt alone: the same function with the neutral weights
    params, opt_state = optimise.init_params(
        sc, two, jax.random.fold_in(jax.random.key(0), 1), True
    )
    neutral = stgjax.replan(sc, two, params, opt_state)
    want = min(float(random.objective), float(neutral.objective))
    np.testing.assert_allclose(float(best.objective), want, rtol=1e-3)
    # a third start (the default before the MFP start): the random weights of
    # fold_in(key, 2), the best of the three kept (all three feasible here, so
    # the lowest objective)
    three = SMALL.replace(optimiser=dataclasses.replace(SMALL.optimiser, starts=3, restarts=0))
    params, opt_state = optimise.init_params(sc, three, jax.random.fold_in(jax.random.key(0), 2))
    third = stgjax.replan(sc, three, params, opt_state)
    got = stgjax.plan(sc, three)
    assert int(got.attempts) == 3
    assert all(bool(p.feasible) for p in (random, neutral, third, got))
    want = min(want, float(third.objective))
    np.testing.assert_allclose(float(got.objective), want, rtol=1e-3)
    assert int(got.steps) == int(best.steps) + int(third.steps)


# two starts, the neutral plan pulled toward MFP's and the neutral plan
# (the pull fades over 8 of the 15 steps; a patience of 3 shows the early stop waiting;
# no edge term: the step counts below were measured on the objective without it)
PULL = SMALL.replace(
    edge_weight=0.0,
    optimiser=dataclasses.replace(
        SMALL.optimiser, starts=2, restarts=0, pull=1.0, pull_steps=8, patience=3
    ),
)


@functools.partial(jax.jit, static_argnames=("cfg", "pulled"))
def _attempt(r, sc, cfg, key, pulled):
    """Attempt ``r`` of ``plan`` alone, its pull on or off."""
    params, opt_state = optimise.attempt_start(r, sc, cfg, key)
    pull = optimise.pull_target(r, sc, cfg) if pulled else None
    return optimise.optimise(params, opt_state, sc, cfg, pull=pull)


def test_the_pull_takes_the_first_start_toward_the_best_mfp_candidate():
    from stgjax.baselines import mfp

    sc = SCENARIOS[2]
    key = jax.random.key(3)
    shifted, s0 = objective.shift(sc)
    target = mfp.best_candidate(shifted, PULL).positions.at[:, 0].add(s0)
    weight, got_target = optimise.pull_target(jnp.int32(0), sc, PULL)
    assert float(weight) == 1.0
    np.testing.assert_allclose(got_target[:, 0] + s0, target[:, 0], atol=1e-4)
    # only attempt 0 is pulled
    assert float(optimise.pull_target(jnp.int32(1), sc, PULL)[0]) == 0.0
    # attempt 0 starts from the neutral plan of its weights, those of the start
    # seed (0), whatever the key
    seeded = jax.random.fold_in(jax.random.key(0), 0)
    neutral = optimise.neutral(optimise.init_params(sc, PULL, seeded)[0], True)
    start, opt_state = optimise.attempt_start(jnp.int32(0), sc, PULL, key)
    for a, b in zip(jax.tree.leaves(start), jax.tree.leaves(neutral), strict=True):
        np.testing.assert_array_equal(a, b)
    # its first step descends the objective plus the pull: Adam's first moment
    # after one step is (1 - b1) times the clipped gradient, against plain
    # autodiff of loss + weight * squared distance
    one = optimise.optimise(start, opt_state, sc, PULL, budget=1, pull=(weight, got_target))

    def pulled_loss(p):
        out = objective.rollout(p, shifted, PULL)
        return out.loss + weight * jnp.sum((out.positions - got_target) ** 2)

    def direction(tree):
        flat = jax.flatten_util.ravel_pytree(tree)[0]
        return flat / jnp.linalg.norm(flat)

    mu = optax.tree_utils.tree_get(one.opt_state, "mu")
    want = direction(jax.grad(pulled_loss)(start))
    np.testing.assert_allclose(direction(mu), want, atol=1e-4)
    plain = direction(jax.grad(lambda p: objective.rollout(p, shifted, PULL).loss)(start))
    assert float(jnp.dot(plain, want)) < 0.99  # the pull changes the step
    # kept and reported on the plain objective: its weights' rollout gives it back
    pulled = _attempt(jnp.int32(0), sc, PULL, key, True)
    again = objective.rollout(pulled.params, shifted, PULL)
    np.testing.assert_allclose(float(pulled.objective), float(again.loss), rtol=1e-5)
    # the early stop (patience 3) waits for the pull to fade (8 steps); the
    # same start unpulled stops before (measured on this scenario: 5 steps; the
    # pulled one 10)
    assert int(pulled.steps) >= 8, int(pulled.steps)
    assert int(_attempt(jnp.int32(0), sc, PULL, key, False).steps) < 8
    # no pull: attempt 0 is the start seed's random draw, as without the MFP start
    draw, _ = optimise.attempt_start(jnp.int32(0), sc, SMALL, key)
    want, _ = optimise.init_params(sc, SMALL, seeded)
    for a, b in zip(jax.tree.leaves(draw), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_starts_keep_the_better_of_the_pulled_start_and_the_neutral_plan():
    sc = SCENARIOS[2]
    key = jax.random.key(0)
    # the attempts' plans, without the refinement of the best one after them
    pull = PULL.replace(optimiser=dataclasses.replace(PULL.optimiser, polish=0))
    got = stgjax.plan(sc, pull, key)
    assert int(got.attempts) == 2
    singles = [_attempt(jnp.int32(r), sc, pull, key, True) for r in (0, 1)]
    assert all(bool(p.feasible) for p in (got, *singles))
    want = min(float(p.objective) for p in singles)
    np.testing.assert_allclose(float(got.objective), want, rtol=1e-3)
    assert int(got.steps) == sum(int(p.steps) for p in singles)
    # the slot order still changes nothing (MFP's plan is found in the
    # planner's frame, objective.shift)
    perm = np.random.default_rng(1).permutation(sc.max_actors)
    permuted = sc.replace(
        actors=sc.actors[:, perm],
        actor_speed=sc.actor_speed[:, perm],
        actor_valid=sc.actor_valid[:, perm],
        actor_size=sc.actor_size[perm],
    )
    again = stgjax.plan(permuted, pull, key)
    np.testing.assert_allclose(again.positions, got.positions, rtol=0, atol=1e-6)


def test_the_starts_draw_from_the_start_seed_and_the_restarts_from_the_key():
    # SMALL: one start and two restarts; a feasible plan is the same to the bit
    # for any key (its start's weights come from key(start_seed))
    sc = SCENARIOS[1]
    a, b = stgjax.plan(sc, SMALL, jax.random.key(0)), stgjax.plan(sc, SMALL, jax.random.key(5))
    assert bool(a.feasible) and int(a.attempts) == 1
    np.testing.assert_array_equal(a.positions, b.positions)

    def data(r, cfg, key):
        return jax.random.key_data(optimise.attempt_key(jnp.int32(r), cfg, key))

    def want(seed, r):
        return jax.random.key_data(jax.random.fold_in(jax.random.key(seed), r))

    seven = SMALL.replace(optimiser=dataclasses.replace(SMALL.optimiser, start_seed=7))
    key = jax.random.key(5)
    np.testing.assert_array_equal(data(0, SMALL, key), want(0, 0))
    np.testing.assert_array_equal(data(0, seven, key), want(7, 0))
    # the restarts (r >= starts) and the starts beyond the first with starts = 2
    np.testing.assert_array_equal(data(1, SMALL, key), want(5, 1))
    np.testing.assert_array_equal(data(2, seven, key), want(5, 2))
    two = SMALL.replace(optimiser=dataclasses.replace(SMALL.optimiser, starts=2))
    np.testing.assert_array_equal(data(1, two, key), want(0, 1))
    np.testing.assert_array_equal(data(2, two, key), want(5, 2))


def test_objective_is_u_total_plus_the_comfort_term():
    sc = traffic_scenario(5)
    cfg = SMALL.replace(comfort=0.01)
    params, _ = planner.init(sc, cfg, jax.random.key(2))
    shifted, _ = objective.shift(sc)
    out = objective.rollout(params, shifted, cfg)
    # independent: the jerk of the positions by backward differences (metrics)
    _, _, jerk = metrics.kinematics(out.positions, shifted, cfg.dt)
    u_total = stgjax.core.potentials.u_total(out.positions, shifted, cfg)
    np.testing.assert_allclose(out.u_total, u_total, rtol=1e-4)
    comfort = 0.01 * np.sum(np.asarray(jerk[1:]) ** 2)
    lane = _lane_terms(out.positions[1:, 1], sc, cfg)
    np.testing.assert_allclose(out.loss, u_total + comfort + lane, rtol=1e-3)


def _lane_offset(d, sc):
    """(N,) |d - the nearest lane centre| [m], in numpy (independent of objective)."""
    centres = np.asarray(sc.lane_centers)[np.asarray(sc.lane_valid)]
    return np.min(np.abs(np.asarray(d)[:, None] - centres[None]), axis=1)


def _lane_terms(d, sc, cfg):
    """DTT's lane terms in numpy: lane_weight sum off^2 + edge_weight sum e^2,
    e the distance beyond the outermost lane centres (independent of objective)."""
    centres = np.asarray(sc.lane_centers)[np.asarray(sc.lane_valid)]
    d = np.asarray(d)
    beyond = np.maximum(d - centres.max(), 0) + np.maximum(centres.min() - d, 0)
    return cfg.lane_weight * np.sum(_lane_offset(d, sc) ** 2) + cfg.edge_weight * np.sum(beyond**2)


def test_dtt_objective_adds_the_offset_from_the_nearest_lane_centre():
    # one step by hand: lanes at -3.2, 0, 3.2; d = 1.0 is 1.0 m from the centre 0,
    # d = 2.0 is 1.2 m from 3.2: lane_weight (1 + 1.44) = 0.5 * 2.44
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    np.testing.assert_allclose(
        np.asarray(objective.lane_offset(jnp.asarray([1.0, 2.0, -3.2]), sc)), [1.0, 1.2, 0.0],
        atol=1e-6,
    )  # fmt: skip
    params, _ = planner.init(sc, SMALL, jax.random.key(3))
    shifted, _ = objective.shift(sc)
    on = objective.rollout(params, shifted, SMALL.replace(lane_weight=2.0, edge_weight=0.0))
    off = objective.rollout(params, shifted, SMALL.replace(lane_weight=0.0, edge_weight=0.0))
    np.testing.assert_allclose(on.positions, off.positions)  # the term only costs
    want = 2.0 * np.sum(_lane_offset(on.positions[1:, 1], sc) ** 2)
    np.testing.assert_allclose(float(on.loss - off.loss), want, rtol=1e-4, atol=1e-6)


def test_dtt_objective_adds_the_offset_beyond_the_outermost_lane_centres():
    # by hand: lanes at -3.2, 0, 3.2; d = 4.0 is 0.8 m beyond 3.2, d = -3.5 is
    # 0.3 m beyond -3.2, d = 1.0 lies between the centres
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    got = objective.beyond_lanes(jnp.asarray([4.0, -3.5, 1.0, 3.2]), sc)
    np.testing.assert_allclose(np.asarray(got), [0.8, 0.3, 0.0, 0.0], atol=1e-6)
    # the ego pushed toward the upper edge: the term costs edge_weight sum e^2
    ego = stgjax.make_scenario([0.0, 3.6, 20.0, 0.4], lane_width=4.0)
    params, _ = planner.init(ego, SMALL, jax.random.key(3))
    shifted, _ = objective.shift(ego)
    on = objective.rollout(params, shifted, SMALL.replace(edge_weight=3.0))
    off = objective.rollout(params, shifted, SMALL.replace(edge_weight=0.0))
    d = np.asarray(on.positions[1:, 1])
    want = 3.0 * np.sum(np.maximum(d - 3.2, 0.0) ** 2)
    assert want > 0.1  # the rollout does go beyond the outer centre
    np.testing.assert_allclose(float(on.loss - off.loss), want, rtol=1e-4, atol=1e-6)


# ------------------------------------------------------------------ the safety gap

LIM = Limits.create(v_max=25.0, v_min=0.0, a_max_long=2.0, s_safe=10.0)


@pytest.mark.parametrize(
    "s_lead, v_lead, want",
    [
        (28.0, 12.0, 12.0 + np.sqrt(2 * 2.0 * 18.0)),  # (v - v_lead)^2 <= 2 a (gap - s_safe)
        (10.0, 12.0, 12.0),  # at the gap: no closing in
        (4.0, 12.0, 12.0),  # inside: Routine 1's line 9 speed, v_lead
    ],
)
def test_gap_speed_by_hand(s_lead, v_lead, want):
    c = behavior.routine1(s_lead, 1e6, v_lead, 0.0, LIM, jnp.int32(DTT), rule="paper")
    np.testing.assert_allclose(float(c.v_gap), want, rtol=1e-6)
    g = jax.grad(
        lambda s: behavior.routine1(s, 1e6, v_lead, 0.0, LIM, jnp.int32(DTT), rule="paper").v_gap
    )
    assert np.isfinite(float(g(jnp.float32(s_lead))))


def test_closing_in_on_a_lead_is_infeasible_for_any_trajectory_paper_rule():
    # a lead 40 m ahead (bumper gap 35.5 m, 25.5 m beyond s_safe) at 10 m/s; the
    # same test scores every planner. Matching its speed from 20 m/s at a
    # constant deceleration a closes in by 10^2 / (2 a): 35.7 m at 1.4 m/s^2
    # (into the safety gap: infeasible), 17.9 m at 2.8 m/s^2 (outside: feasible)
    actors, speed = constant_speed_actors([40.0], [0.0], [10.0])
    # speeds by step means from the last step's mean (the speeds v_k below)
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], actors, speed, instantaneous=False)
    cfg = stgjax.PlannerConfig(safety="paper")
    fast = jnp.asarray(np.stack([20 * T, 0 * T], 1), jnp.float32)
    assert not bool(metrics.is_feasible(fast, sc, cfg))
    for a, ok in ((1.4, False), (2.8, True)):
        v = np.maximum(20 - a * T, 10.0)
        s = np.concatenate([[0.0], np.cumsum(v[1:] * 0.1)])
        pos = jnp.asarray(np.stack([s, 0 * T], 1), jnp.float32)
        assert bool(metrics.is_feasible(pos, sc, cfg)) is ok, a


def test_non_finite_trajectories_are_infeasible():
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    nan = jnp.full((51, 2), jnp.nan)
    m = stgjax.evaluate(nan, sc, stgjax.PlannerConfig())
    assert not bool(m.feasible)
    assert not bool(metrics.is_feasible(nan, sc, stgjax.PlannerConfig()))


def test_fsps_objective_adds_the_offset_from_the_path():
    sc = traffic_scenario(6, task="FSPS")
    cfg = SMALL.replace(comfort=0.01, path_weight=0.5)
    params, _ = planner.init(sc, cfg, jax.random.key(3))
    shifted, _ = objective.shift(sc)
    out = objective.rollout(params, shifted, cfg)
    _, _, jerk = metrics.kinematics(out.positions, shifted, cfg.dt)
    want = (
        float(out.u_total)
        + 0.01 * np.sum(np.asarray(jerk[1:]) ** 2)
        + 0.5 * np.sum(np.asarray(out.positions[1:, 1]) ** 2)
    )
    np.testing.assert_allclose(out.loss, want, rtol=1e-3)
    # DTT has no path to follow: the same weights, the lane term instead of the path's
    dtt = objective.rollout(params, shifted.replace(task=jnp.int32(DTT)), cfg)
    _, _, jerk = metrics.kinematics(dtt.positions, shifted, cfg.dt)
    comfort = 0.01 * np.sum(np.asarray(jerk[1:]) ** 2)
    lane = _lane_terms(dtt.positions[1:, 1], sc, cfg)
    np.testing.assert_allclose(dtt.loss, float(dtt.u_total) + comfort + lane, rtol=1e-3)


def test_fsps_plan_returns_to_the_path():
    # an empty road, the ego 1 m left of the path it must follow
    sc = stgjax.make_scenario([0.0, 1.0, 15.0, 0.0], task="FSPS")
    p = stgjax.plan(sc, SMALL)
    assert bool(p.feasible)
    assert abs(float(p.positions[-1, 1])) < 0.3


def test_gap_speed_yields_to_a_faster_rear_and_the_window_is_continuous():
    # lead 10.5 m ahead at 12 m/s (v_gap = 12 + sqrt(2 * 2 * 0.5) = 13.414), rear
    # inside the gap at 15 m/s: Routine 1's speed floor 15 wins over the gap cap
    # (as its lines 19-20 for a lead and a rear both inside), and the window does
    # not jump as the speed crosses v_gap
    c = behavior.routine1(10.5, 5.0, 12.0, 15.0, LIM, jnp.int32(DTT), rule="paper")
    np.testing.assert_allclose(float(c.v_gap), 12 + np.sqrt(2.0), rtol=1e-6)
    windows = [
        [float(x) for x in stgjax.core.graph.longitudinal_window(v, c, jnp.int32(DTT), 0.1)]
        for v in (float(c.v_gap) - 1e-3, float(c.v_gap) + 1e-3)
    ]
    np.testing.assert_allclose(windows[0], windows[1], atol=2e-3)
    # from 13.4 m/s the ego speeds up towards the floor at the doubled rate 4 m/s^2
    np.testing.assert_allclose(windows[0], [13.4136 + 0.4] * 2, atol=1e-3)


def test_a_smoothed_plan_is_its_weights_rollout_smoothed():
    cfg = SMALL.replace(smooth=5)
    sc = traffic_scenario(3)
    params, opt_state = optimise.init_params(sc, cfg, jax.random.key(0))
    plan = optimise.optimise(params, opt_state, sc, cfg)
    shifted, s0 = objective.shift(sc)
    raw = objective.rollout(plan.params, shifted, cfg)  # the returned weights' own plan
    smooth = metrics.smoothed(raw.positions, shifted, cfg.dt, 5)
    assert bool(plan.feasible) and bool(metrics.is_feasible(smooth, shifted, cfg))
    np.testing.assert_allclose(plan.positions, smooth.at[:, 0].add(s0), atol=1e-3)
    # U_total and the kinematics are the returned plan's, the objective the rollout's
    np.testing.assert_allclose(plan.loss, potentials.u_total(smooth, shifted, cfg), rtol=1e-5)
    np.testing.assert_allclose(plan.objective, raw.loss, rtol=1e-5)
    np.testing.assert_allclose(plan.jerk, metrics.kinematics(plan.positions, sc, cfg.dt)[2])
    rough = stgjax.evaluate(raw.positions, shifted, cfg).discomfort
    assert float(stgjax.evaluate(plan.positions, sc, cfg).discomfort) < float(rough)
    # an infeasible plan is returned as the rollout made it
    best = optimise.Best(
        plan.params, raw.positions, raw.attention, raw.loss, raw.u_total, jnp.bool_(False), 0
    )
    np.testing.assert_array_equal(optimise.smoothed(best, shifted, cfg).positions, raw.positions)
