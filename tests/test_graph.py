"""Virtual nodes (eqs. 5-10) by hand, the padded graph's fixed layout, and the
kinematic mode's feasibility by construction."""

import dataclasses

import chex
import flax.linen
import jax
import jax.numpy as jnp
import numpy as np
from conftest import SMALL, traffic_scenario
from hypothesis import given, settings
from hypothesis import strategies as st

import stgjax
from stgjax.core import behavior, graph, metrics, model, objective, planner
from stgjax.core.model import STGNet

LIM = stgjax.Limits.create(v_max=22.0, v_min=5.0, a_max_long=3.0, a_max_lat=1.5, s_safe=10.0)


def scenario_with_road(d_lower, d_upper):
    sc = stgjax.make_scenario([10.0, 0.5, 20.0, 0.1], limits=LIM)
    return sc.replace(d_lower=jnp.float32(d_lower), d_upper=jnp.float32(d_upper))


def free_constraints(sc):
    return behavior.routine1(1e6, 1e6, 0.0, 0.0, sc.limits, sc.task)


def nodes(state, sc, mode, jerk_max=None):
    cfg = dataclasses.replace(SMALL, virtual_nodes=mode, jerk_max=jerk_max)  # N_V = 5, dt = 0.1
    c = free_constraints(sc)
    return jax.jit(graph.virtual_nodes, static_argnums=3)(jnp.asarray(state), c, sc, cfg)


def test_paper_virtual_nodes_by_hand():
    sc = scenario_with_road(-4.0, 4.0)
    v_s, v_d = nodes([10.0, 0.5, 20.0, 0.1], sc, "paper")
    # eq. (5): d_dot_max = 1.5 * 0.1 = 0.15; eq. (6): d in 0.5 -/+ 0.015
    np.testing.assert_allclose(v_d, [0.485, 0.4925, 0.5, 0.5075, 0.515], rtol=1e-6)
    # eq. (8): s in [10 + 5 * 0.1, 10 + 22 * 0.1] = [10.5, 12.2], eq. (9)-(10) spacing 0.425
    np.testing.assert_allclose(v_s, [10.5, 10.925, 11.35, 11.775, 12.2], rtol=1e-6)


def test_paper_virtual_nodes_clip_at_the_road():
    sc = scenario_with_road(-4.0, 0.51)
    _, v_d = nodes([10.0, 0.5, 20.0, 0.1], sc, "paper")
    np.testing.assert_allclose([v_d[0], v_d[-1]], [0.485, 0.51], rtol=1e-6)  # min(d_upper, ...)


def test_kinematic_virtual_nodes_by_hand():
    sc = scenario_with_road(-4.0, 4.0)
    v_s, v_d = nodes([10.0, 0.5, 20.0, 0.1], sc, "kinematic")
    # speed in [max(5, 20 - 0.3), min(22, 20 + 0.3)] = [19.7, 20.3]; s = 10 + 0.1 v
    np.testing.assert_allclose(v_s, [11.97, 11.985, 12.0, 12.015, 12.03], rtol=1e-6)
    # lateral speed in [0.1 - 0.15, 0.1 + 0.15]; d = 0.5 + 0.1 d_dot
    np.testing.assert_allclose(v_d, [0.495, 0.5025, 0.51, 0.5175, 0.525], rtol=1e-6)


def test_jerk_bound_narrows_the_kinematic_windows():
    sc = scenario_with_road(-4.0, 4.0)
    # accelerating at 1 m/s^2 with |jerk| <= 2: next acceleration in [0.8, 1.2]
    v_s, v_d = nodes([10.0, 0.5, 20.0, 0.1, 1.0, 0.0], sc, "kinematic", jerk_max=2.0)
    np.testing.assert_allclose([v_s[0], v_s[-1]], [10 + 0.1 * 20.08, 10 + 0.1 * 20.12], rtol=1e-6)
    np.testing.assert_allclose([v_d[0], v_d[-1]], [0.5 + 0.1 * 0.08, 0.5 + 0.1 * 0.12], rtol=1e-5)
    # a jerk window outside the speed window collapses onto its nearest end
    v_s, _ = nodes([10.0, 0.5, 21.95, 0.0, 3.0, 0.0], sc, "kinematic", jerk_max=2.0)
    np.testing.assert_allclose(v_s, np.full(5, 10 + 0.1 * 22.0), rtol=1e-6)


def test_kinematic_speed_window_capped_by_routine():
    sc = scenario_with_road(-4.0, 4.0)
    v_s, _ = nodes([10.0, 0.5, 21.9, 0.0], sc, "kinematic")
    # [21.6, min(22, 22.2)] = [21.6, 22.0]
    np.testing.assert_allclose([v_s[0], v_s[-1]], [10 + 2.16, 10 + 2.2], rtol=1e-6)


def test_kinematic_window_falls_back_to_full_braking():
    # 30 m/s above v_max = 22: the window is out of reach; brake at a_dec = 3
    sc = scenario_with_road(-4.0, 4.0)
    v_s, _ = nodes([10.0, 0.5, 30.0, 0.0], sc, "kinematic")
    np.testing.assert_allclose(v_s, np.full(5, 10 + 0.1 * 29.7), rtol=1e-6)


def test_lateral_window_stops_before_the_road_edge():
    sc = scenario_with_road(-4.0, 4.0)
    d, d_dot = 3.95, 0.3
    lo, hi = graph.lateral_window(jnp.float32(d), jnp.float32(d_dot), free_constraints(sc), sc, 0.1)
    # hi is the speed from which braking at a_max_lat = 1.5 stops exactly at the edge:
    # dt v + v^2 / (2 a) = d_upper - d = 0.05
    assert float(hi) < d_dot + 0.15
    np.testing.assert_allclose(0.1 * hi + hi**2 / 3.0, 0.05, rtol=1e-5)
    np.testing.assert_allclose(lo, d_dot - 0.15, rtol=1e-6)


def test_graph_layout_is_fixed_by_the_budget():
    sc = traffic_scenario(0)
    state = sc.ego
    c = free_constraints(sc)
    v_s, v_d = graph.virtual_nodes(state, c, sc, SMALL)
    a, n_v = sc.max_actors, SMALL.model.n_virtual
    for valid in (sc.actor_valid[1], jnp.zeros_like(sc.actor_valid[1])):
        g = graph.build_graph(state, sc.actors[1], valid, v_s, v_d, 0.1)
        n_edges = 2 * a + 2 * n_v + 4 * (n_v - 1)  # actor<->ego, ego->V, V<->V neighbours
        chex.assert_shape(g.nodes["x"], (1 + a + 2 * n_v, graph.NODE_FEATURES))
        chex.assert_shape(
            [g.senders, g.receivers, g.edges["x"]], [(n_edges,), (n_edges,), (n_edges, 1)]
        )
        assert int(g.n_node[0]) == 1 + a + 2 * n_v
        # masks follow the actor slots
        assert int(g.edges["mask"].sum()) == 2 * int(valid.sum()) + 2 * n_v + 4 * (n_v - 1)
    types = graph.layout(a, n_v)["edge_type"]
    assert np.bincount(types).tolist() == [a, a, n_v, n_v, 2 * (n_v - 1), 2 * (n_v - 1)]


def test_dense_and_segment_kernels_agree():
    sc = traffic_scenario(3)
    state = sc.ego
    c = behavior.constraints_at(
        state[:2], sc.actors[0], sc.actor_speed[0], sc.actor_valid[0], sc, ego_speed=state[2]
    )
    v_s, v_d = graph.virtual_nodes(state, c, sc, SMALL)
    g = graph.build_graph(state, sc.actors[1], sc.actor_valid[1], v_s, v_d, 0.1)
    dense = STGNet(SMALL.model)
    segment = STGNet(dataclasses.replace(SMALL.model, attention="segment"))
    params = dense.init(jax.random.key(1), g, v_s, v_d)
    y1, a1 = jax.jit(dense.apply)(params, g, v_s, v_d)
    y2, a2 = jax.jit(segment.apply)(params, g, v_s, v_d)
    np.testing.assert_allclose(y1, y2, rtol=1e-5)
    np.testing.assert_allclose(a1, a2, atol=1e-6)
    assert abs(float(a1.sum()) - 1.0) < 1e-5  # softmax over the valid actors
    assert np.all(np.asarray(a1)[~np.asarray(sc.actor_valid[1])] == 0)


def test_elu_differentiated_from_its_output_equals_elu():
    # model.elu's derivative is taken from y = elu(x) (1 for y > 0, else y + 1);
    # it must equal d/dx of flax's elu, exp(x) below 0, including x = 0 and tails
    x = jnp.concatenate([jnp.linspace(-20.0, 5.0, 1001), jnp.array([0.0, -1e-7, 1e-7])])
    np.testing.assert_array_equal(model.elu(x), flax.linen.elu(x))
    mine = jax.vmap(jax.grad(model.elu))(x)
    want = jax.vmap(jax.grad(flax.linen.elu))(x)
    np.testing.assert_allclose(mine, want, rtol=1e-6, atol=1e-7)
    jitted = jax.jit(jax.vmap(jax.grad(model.elu)))(x)  # as the planner runs it
    np.testing.assert_allclose(jitted, want, rtol=1e-6, atol=1e-7)


def test_plain_init_creates_only_the_weights():
    sc = traffic_scenario(3)
    c = behavior.constraints_at(
        sc.ego[:2], sc.actors[0], sc.actor_speed[0], sc.actor_valid[0], sc, ego_speed=sc.ego[2]
    )
    v_s, v_d = graph.virtual_nodes(sc.ego, c, sc, SMALL)
    g = graph.build_graph(sc.ego, sc.actors[1], sc.actor_valid[1], v_s, v_d, 0.1)
    assert set(STGNet(SMALL.model).init(jax.random.key(1), g, v_s, v_d)) == {"params"}


_rollout = jax.jit(objective.rollout, static_argnums=2)
_violations = jax.jit(metrics.kinematic_violations, static_argnums=2)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), key=st.integers(0, 10_000), d0=st.floats(-3.0, 3.0))
def test_kinematic_rollouts_are_feasible_by_construction(seed, key, d0):
    """Any weights: speeds, accelerations and road bounds hold at every step."""
    sc = traffic_scenario(seed)
    sc = sc.replace(ego=sc.ego.at[1].set(d0))
    params, _ = planner.init(sc, SMALL, jax.random.key(key))
    # scale the weights up so the softmaxes saturate at the window edges
    params = jax.tree.map(lambda x: 5.0 * x, params)
    out = _rollout(params, sc, SMALL)
    assert not np.any(np.asarray(_violations(out.positions, sc, SMALL)))
    d = np.asarray(out.positions[:, 1])
    assert np.all(d >= float(sc.d_lower) - 1e-4) and np.all(d <= float(sc.d_upper) + 1e-4)


def test_the_steering_narrows_the_lateral_virtual_nodes():
    # 5 m/s with curvature rate 0.1 / (m s): lateral jerk <= 5^2 * 0.1 = 2.5 m/s^3;
    # from rest sideways (d_dot = d_ddot = 0) the next d lies within
    # dt * (0 +- 2.5 dt * dt) = +-0.0025 m (by hand, jerk_limited's formula)
    limits = stgjax.Limits.create(curvature_rate_max=0.1)
    sc = stgjax.make_scenario([0.0, 0.0, 5.0, 0.0], limits=limits)
    state = jnp.asarray([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])
    _, v_d = graph.virtual_nodes(state, free_constraints(sc), sc, SMALL)
    np.testing.assert_allclose([v_d.min(), v_d.max()], [-0.0025, 0.0025], rtol=1e-4)
    free = stgjax.make_scenario([0.0, 0.0, 5.0, 0.0])  # no bound: the acceleration's window
    _, v_d = graph.virtual_nodes(state, free_constraints(free), free, SMALL)
    assert float(v_d.max()) > 0.01
