"""The jitted planner: transformations agree, padding is invisible, plans are feasible
and drive sensibly."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SMALL, constant_speed_actors, traffic_scenario

import stgjax
from stgjax.core import behavior, graph, metrics, objective, optimise, planner


def assert_plans_close(a, b, atol=1e-4, loss_rtol=1e-4):
    np.testing.assert_allclose(a.positions, b.positions, rtol=1e-4, atol=atol)
    np.testing.assert_allclose(a.loss_history, b.loss_history, rtol=loss_rtol)


def test_rollout_jit_equals_eager():
    sc = traffic_scenario(1)
    params, _ = stgjax.init(sc, SMALL, jax.random.key(0))
    with jax.disable_jit():
        eager = objective.rollout(params, sc, SMALL)
    jitted = jax.jit(objective.rollout, static_argnums=2)(params, sc, SMALL)
    # float32 reassociation under jit, amplified over 50 steps by the windows'
    # clips: the last positions agree to 1e-3 relative, the first ten to 1e-5
    np.testing.assert_allclose(eager.positions[:10], jitted.positions[:10], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(eager.positions, jitted.positions, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(eager.loss, jitted.loss, rtol=1e-3)


@pytest.mark.parametrize("attention", ["dense", "segment"])
def test_deferred_weight_gradient_equals_autodiff(attention):
    # objective.value_and_grad computes each weight matrix's gradient after the
    # scan from the sown inputs and the perturbations' gradients; it must equal
    # jax.value_and_grad of the same loss (the segment kernel defers only the
    # input projection and the MLP)
    cfg = SMALL.replace(model=dataclasses.replace(SMALL.model, attention=attention))
    sc, _ = objective.shift(traffic_scenario(1))
    params, _ = stgjax.init(sc, cfg, jax.random.key(3))

    def loss_fn(p, probes):
        out, sown = objective.rollout_sown(p, sc, cfg, probes)
        return out.loss, (out.u_total, sown)

    (loss, (u_total, _)), deferred = jax.jit(
        lambda p: objective.value_and_grad(loss_fn, p, sc, cfg)
    )(params)
    plain_loss, plain = jax.jit(jax.value_and_grad(lambda p: objective.rollout(p, sc, cfg).loss))(
        params
    )
    np.testing.assert_allclose(loss, plain_loss, rtol=1e-6)
    assert jax.tree.structure(deferred) == jax.tree.structure(plain)
    for a, b in zip(jax.tree.leaves(deferred), jax.tree.leaves(plain), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(b))))
    # the public step, objective.loss_and_grad, is the same computation, compiled
    # as another program (the scenario an argument, not a constant): separately
    # compiled programs of one function round differently through the 50 chained
    # steps, seen up to 6.3e-3 of a leaf's largest entry (plain autodiff, jit
    # against eager; the safe distance's branches and square roots round more
    # than the constant gap did; the segment kernel in a worker that loaded
    # programs from the persistent cache), so the bound is 1e-2 of it; a wrong
    # term would be O(1)
    step_loss, step_grads = jax.jit(objective.loss_and_grad, static_argnums=2)(params, sc, cfg)
    np.testing.assert_allclose(step_loss, plain_loss, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(step_grads), jax.tree.leaves(plain), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-2 * float(jnp.max(jnp.abs(b))))
    # and the deferred path really took the weight matrices out of the scan
    probes = objective.make_probes(sc, cfg)
    assert {"w_in", "mlp0", "mlp1"} <= set(probes)
    assert ("gat0" in probes) == (attention == "dense")


def test_second_scenario_does_not_recompile():
    a, b = traffic_scenario(2), traffic_scenario(3)
    stgjax.plan(a, SMALL)
    compiled = planner.single_device(SMALL)
    before = compiled._cache_size()
    stgjax.plan(b, SMALL)
    stgjax.plan(b.replace(meta=(("density", "high"),)), SMALL)  # host metadata is stripped
    assert compiled._cache_size() == before  # no new entry for b (shapes equal a)


def test_plan_batch_equals_a_loop_of_plan():
    scenarios = [traffic_scenario(s) for s in (4, 5, 6)]
    batch = stgjax.stack(scenarios)
    key = jax.random.key(7)
    batched = stgjax.plan_batch(batch, SMALL, key)
    vmapped = stgjax.plan_batch(batch, SMALL, key, mode="vmap")
    for i, sc in enumerate(scenarios):
        one = stgjax.plan(sc, SMALL, key)
        assert_plans_close(jax.tree.map(lambda x, i=i: x[i], batched), one, atol=1e-6)
        # vmap compiles batched kernels: float32 differences, amplified by Adam's
        # normalised steps, may pick another iterate; plans stay feasible alike
        # and their losses agree to a few percent (measured: up to 5.4% here)
        v = jax.tree.map(lambda x, i=i: x[i], vmapped)
        assert bool(v.feasible) == bool(one.feasible)
        np.testing.assert_allclose(v.loss, one.loss, rtol=0.1)


def test_slot_order_and_empty_slots_change_nothing():
    sc = traffic_scenario(8, n_actors=6)
    base = stgjax.plan(sc, SMALL)
    rng = np.random.default_rng(0)
    perm = rng.permutation(sc.max_actors)
    permuted = sc.replace(
        actors=sc.actors[:, perm],
        actor_speed=sc.actor_speed[:, perm],
        actor_valid=sc.actor_valid[:, perm],
        actor_size=sc.actor_size[perm],
    )
    # a permutation reorders float32 sums over the slots: the same rollout, and
    # the same loss and gradient, to float32 rounding (measured: positions to
    # 1.1e-5 relative, the loss to 7e-6, each gradient leaf to 1.9e-3 of its
    # largest entry)
    params, _ = stgjax.init(sc, SMALL, jax.random.key(0))
    rollout = jax.jit(objective.rollout, static_argnums=2)
    np.testing.assert_allclose(
        rollout(params, permuted, SMALL).positions,
        rollout(params, sc, SMALL).positions,
        rtol=1e-4,
        atol=1e-4,
    )
    step = jax.jit(objective.loss_and_grad, static_argnums=2)
    (loss, grads), (loss_p, grads_p) = step(params, sc, SMALL), step(params, permuted, SMALL)
    np.testing.assert_allclose(loss_p, loss, rtol=1e-4)
    for a, b in zip(jax.tree.leaves(grads_p), jax.tree.leaves(grads), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-2 * float(jnp.max(jnp.abs(b))))
    # Adam's normalised steps would turn those roundings into other iterates
    # after a step or two; the planner sorts the slots (objective.actor_order)
    # before it sums over them, so a permuted scene is planned as the same
    # problem: the same plan to 1e-6 m, attention permuted with the slots
    again = stgjax.plan(permuted, SMALL)
    np.testing.assert_allclose(again.positions, base.positions, rtol=0, atol=1e-6)
    np.testing.assert_allclose(again.attention, base.attention[:, perm], rtol=0, atol=1e-6)
    assert bool(again.feasible) and bool(base.feasible)
    # garbage in the empty slots changes nothing
    junk = ~sc.actor_valid
    noisy = sc.replace(
        actors=jnp.where(
            junk[..., None], 1e3 * jax.random.normal(jax.random.key(1), sc.actors.shape), sc.actors
        ),
        actor_speed=jnp.where(junk, 55.0, sc.actor_speed),
    )
    assert_plans_close(stgjax.plan(noisy, SMALL), base)
    attention = np.asarray(base.attention)
    assert np.all(attention[:, ~np.asarray(sc.actor_valid[1])] == 0)


def test_empty_road_keeps_speed_up_to_v_max():
    sc = stgjax.make_scenario([0.0, 0.0, 15.0, 0.0])
    p = stgjax.plan(sc, SMALL)
    v_max = float(sc.limits.v_max)
    assert bool(p.feasible)
    assert float(p.velocities[-1, 0]) > 0.97 * v_max
    assert np.all(np.asarray(p.velocities[:, 0]) <= v_max + 1e-2)
    # and it stays within the road
    assert np.all(np.abs(np.asarray(p.positions[:, 1])) <= float(sc.d_upper) + 1e-3)


def test_fsps_follows_the_recommended_speed():
    limits = stgjax.Limits.create(v_rec=15.0)
    sc = stgjax.make_scenario([0.0, 0.0, 18.0, 0.0], limits=limits, task="FSPS")
    p = stgjax.plan(sc, SMALL)
    assert bool(p.feasible)
    assert np.all(np.asarray(p.velocities[1:, 0]) <= 18.0 + 1e-3)
    np.testing.assert_allclose(p.velocities[-1, 0], 15.0, atol=0.3)


@pytest.mark.parametrize("seed", [0, 1])
def test_slow_lead_is_followed_or_passed_without_collision(seed):
    # a lead 25 m ahead at 12 m/s; ego at 20 m/s; the next lanes are free
    actors, speed = constant_speed_actors([25.0], [0.0], [12.0])
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], actors, speed)
    p = stgjax.plan(sc, SMALL, jax.random.key(seed))
    m = stgjax.evaluate(p.positions, sc, SMALL)
    assert bool(p.feasible) and bool(m.feasible) and not bool(m.collision)
    lead_end = np.asarray(sc.actors[-1, 0])
    ego_end = np.asarray(p.positions[-1])
    changed_lane = abs(ego_end[1]) > 1.6
    assert changed_lane or ego_end[0] < lead_end[0] - 4.5


def test_returned_plans_are_feasible_per_evaluate():
    batch = stgjax.stack([traffic_scenario(s) for s in range(10, 16)])
    plans = stgjax.plan_batch(batch, SMALL)
    m = jax.vmap(stgjax.evaluate, in_axes=(0, 0, None))(
        plans.positions, batch.replace(meta=()), SMALL
    )
    np.testing.assert_array_equal(m.feasible, plans.feasible)
    assert np.all(np.asarray(plans.feasible))
    np.testing.assert_allclose(plans.positions[:, 0], batch.ego[:, :2], atol=1e-5)


def test_warm_replan_continues_from_the_weights():
    # the network's plan, without the position-space refinement after it (its
    # positions are then not the weights' rollout; test_polish checks it)
    cfg = SMALL.replace(optimiser=dataclasses.replace(SMALL.optimiser, polish=0))
    sc = traffic_scenario(20)
    first = stgjax.plan(sc, cfg)
    few = cfg.replace(iters=3)
    again = stgjax.replan(sc, few, first.params, first.opt_state)
    assert again.loss_history.shape == (3,)
    # it starts from the best weights: its first iterate is the first plan's,
    # and the plan it keeps is at least as good on the objective the optimiser
    # minimises (U_total plus the comfort term; U_total alone may rise)
    np.testing.assert_allclose(again.loss_history[0], first.objective, rtol=1e-5)
    assert float(again.objective) <= float(first.objective) * (1 + 1e-5)


def test_plan_warm_is_replan_then_plan_in_one_compiled_program():
    from stgjax.core import replanning

    key = jax.random.key(1)
    sc = traffic_scenario(1)
    # no warm start: plan's attempts from the key (the same program body: equal
    # plans, to float32 rounding of the two compilations)
    cold = stgjax.plan_warm(sc, SMALL, key)
    ref = stgjax.plan(sc, SMALL, key)
    assert bool(ref.feasible) and int(cold.attempts) == int(ref.attempts) >= 1
    np.testing.assert_allclose(cold.positions, ref.positions, atol=1e-5)
    # a feasible warm start: 3 steps of replan, and no attempt from scratch
    warm = stgjax.plan_warm(sc, SMALL, key, ref.params, ref.opt_state, iters=3)
    few = stgjax.replan(sc, SMALL.replace(iters=3), ref.params, ref.opt_state)
    assert bool(few.feasible) and int(warm.attempts) == 0 and int(warm.steps) == 3
    np.testing.assert_allclose(warm.positions, few.positions, atol=1e-5)
    # an infeasible warm start (the weights of a plan that found nothing feasible)
    # is followed by plan's attempts from scratch: at least one, and their steps
    # counted after the warm attempt's 3
    hard, key2 = traffic_scenario(2), jax.random.key(2)
    stuck = stgjax.plan(hard, SMALL, key2)
    assert not bool(stuck.feasible)
    again = stgjax.plan_warm(hard, SMALL, key2, stuck.params, stuck.opt_state, iters=3)
    assert int(again.attempts) >= 1 and int(again.steps) > 3
    # warm or cold, one compiled function for this config and padding
    assert replanning.warm_program(SMALL)._cache_size() == 1
    with pytest.raises(ValueError, match="iters=0 must be an int in 1..15"):
        stgjax.plan_warm(sc, SMALL, key, ref.params, ref.opt_state, iters=0)
    with pytest.raises(ValueError, match="replan_iters=16 exceeds cfg.optimiser.iters=15"):
        stgjax.core.control.Controller("STG", SMALL, replan_iters=16)


def test_drive_replans_along_a_longer_recording():
    # 12 s of a slow lead in the lane and a car in the left lane, driven in closed loop
    t = np.arange(121) * 0.1
    actors = np.stack(
        [np.stack([40 + 14 * t, 0 * t], -1), np.stack([-30 + 20 * t, 3.2 + 0 * t], -1)], 1
    )
    speed = np.stack([14 + 0 * t, 20 + 0 * t], 1)
    task = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], actors, speed, horizon=120)
    d = stgjax.drive(task, SMALL, execute=10, replan_iters=3)
    steps = d.positions.shape[0] - 1
    # a step at k needs the window k..k+50 of the 120-step recording: k = 0..70,
    # replans at k = 0, 10, ..., 70 (no step was critical: 8 decisions)
    assert steps == 71 and d.feasible.shape == (8,) and d.attention.shape == (71, task.max_actors)
    executed = task.replace(
        actors=task.actors[: steps + 1], actor_valid=task.actor_valid[: steps + 1]
    )
    assert not np.any(np.asarray(metrics.collisions(d.positions, executed)))
    speeds = np.diff(np.asarray(d.positions[:, 0])) / 0.1
    assert np.all(speeds <= float(task.limits.v_max) + 1e-2)


def test_neutral_start_takes_the_middle_of_every_window():
    # the restart from a zeroed output layer (eq. 14): uniform softmax weights, so
    # each step is the mean of its virtual nodes; on an empty road from the middle
    # lane the lateral window is symmetric and the ego keeps its lane
    sc = stgjax.make_scenario([0.0, 0.0, 18.0, 0.0])
    params, _ = optimise.init_params(sc, SMALL, jax.random.key(1), centred=True)
    out = objective.rollout(params, sc, SMALL)
    np.testing.assert_allclose(np.asarray(out.positions[:, 1]), 0.0, atol=1e-6)
    state = jnp.concatenate([sc.ego, sc.ego_accel])
    c = behavior.constraints_at(
        sc.ego[:2], sc.actors[0], sc.actor_speed[0], sc.actor_valid[0], sc, ego_speed=sc.ego[2]
    )
    v_s, v_d = graph.virtual_nodes(state, c, sc, SMALL)
    np.testing.assert_allclose(
        np.asarray(out.positions[1]), [float(v_s.mean()), float(v_d.mean())], atol=1e-5
    )
    random, _ = optimise.init_params(sc, SMALL, jax.random.key(1))
    assert not np.allclose(objective.rollout(random, sc, SMALL).positions, out.positions)
