"""Virtual nodes (eqs. 5-10) and the padded spatial-temporal graph G_k of one step.

Node layout (fixed by the padding budget A and N_V, so shapes never depend on
data): index 0 the ego E_k, 1..A the actors A_{i,k+1}, then N_V longitudinal
virtual nodes V_s, then N_V lateral virtual nodes V_d.

Edge relations (``REL_*``), in this order in the edge arrays:
actor -> ego and ego -> actor (feature: Euclidean distance), ego -> V_s and
ego -> V_d (feature: t_s), V_s <-> V_s and V_d <-> V_d neighbours (feature:
spacing). Self connections are a per-node-type root weight in the model.

Not for: graphs of other layouts; ``model`` relies on this one.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jraph
import numpy as np

from stgjax.core.behavior import Constraints, speed_window
from stgjax.core.config import PlannerConfig
from stgjax.core.road import start_beyond_road
from stgjax.core.types import FSPS, Limits, Scenario

REL_ACTOR_EGO, REL_EGO_ACTOR, REL_EGO_VS, REL_EGO_VD, REL_VS_VS, REL_VD_VD = range(6)
N_RELATIONS = 6
TYPE_EGO, TYPE_ACTOR, TYPE_VS, TYPE_VD = range(4)
N_NODE_TYPES = 4
NODE_FEATURES = 4  # padded width of the node-feature matrix (the ego has 4)

# Feature scales: network inputs are O(1).
S_SCALE = 10.0  # m, longitudinal offsets
D_SCALE = 1.0  # m, lateral offsets
V_SCALE = 10.0  # m/s, longitudinal speeds
DIST_SCALE = 10.0  # m, ego-actor edge distances


# --------------------------------------------------------------------------- windows


def longitudinal_window(
    s_dot: jax.Array, c: Constraints, task: jax.Array, dt: jax.Array | float
) -> tuple[jax.Array, jax.Array]:
    """Reachable speed window of the next step, ``"kinematic"`` mode.

    [max(s_dot_min, s_dot - a_dec dt), min(s_dot_max, v_gap, s_dot + a_acc dt)]
    (``v_gap``: the safety-gap rule of ``behavior.routine1``, which yields to
    s_dot_min when a rear actor forces a higher speed); when that is
    empty the acceleration bound is kept and the speed moves as far towards
    the window as it allows (a single speed).

    Args:
      s_dot: () current speed [m/s]; c: Routine 1 output; task: () int;
      dt: () the time the change of speed acts over [s]: the step, or half
        of it from an instantaneous initial speed (``types.step_intervals``).

    Returns:
      (lo, hi) [m/s], lo <= hi.
    """
    w_lo, w_hi = speed_window(c, task)
    # the safety-gap speed caps the window but, as Routine 1's lines 19-20 do for
    # a lead and a rear both inside the gap, never below the speed floor
    w_hi = jnp.maximum(jnp.minimum(w_hi, c.v_gap), jnp.minimum(w_lo, w_hi))
    r_lo = s_dot - c.s_ddot_dec_max * dt
    r_hi = s_dot + c.s_ddot_acc_max * dt
    lo, hi = jnp.maximum(w_lo, r_lo), jnp.minimum(w_hi, r_hi)
    toward = jnp.clip(jnp.where(s_dot > w_hi, w_hi, w_lo), r_lo, r_hi)
    empty = lo > hi
    return jnp.where(empty, toward, lo), jnp.where(empty, toward, hi)


def _stopping_speed(gap: jax.Array, a: jax.Array, reach: jax.Array | float) -> jax.Array:
    """Largest speed towards a bound ``gap`` metres away from which braking at
    ``a`` stops in time: reach v + v^2 / (2 a) <= gap (negative when past it);
    ``reach`` [s] is the step, plus the body's swing (``lateral_window``)."""
    safe_gap = jnp.maximum(gap, 0.0)
    v = a * (jnp.sqrt(reach**2 + 2.0 * safe_gap / a) - reach)
    return jnp.where(gap >= 0, v, gap / reach)


def heading_bound(s_dot: jax.Array, heading_max: float) -> jax.Array:
    """() the fastest lateral speed [m/s] at forward speed ``s_dot`` [m/s]:
    max(s_dot, 0) tan(heading_max)."""
    return jnp.maximum(s_dot, 0.0) * jnp.tan(heading_max)


# m/s: the forward speed below which the body's swing is counted as at this speed
SWING_FLOOR = 0.5


def lateral_window(
    d: jax.Array,
    d_dot: jax.Array,
    c: Constraints,
    scenario: Scenario,
    dt: float,
    cap: jax.Array | None = None,
    *,
    reach_dt: jax.Array | float | None = None,
    forward: jax.Array | None = None,
    margin: jax.Array | float = 0.0,
) -> tuple[jax.Array, jax.Array]:
    """Reachable lateral-speed window of the next step, ``"kinematic"`` mode.

    [d_dot - d_ddot_max reach_dt, d_dot + d_ddot_max reach_dt], intersected
    with the speeds from which the ego can still stop (at the comfort
    a_max_lat) before d_lower / d_upper (less ``margin``), which keeps the
    road bounds for the whole horizon once they hold at k = 0, and with
    ``cap`` (``heading_bound``) with |d_dot| <= cap. When empty, the
    acceleration bound is kept (the ego moves towards the window at the full
    rate).

    With ``forward`` (the slowest forward speed of the next step [m/s]) the
    bounds hold for the turned body (``road.body_extent``): at lateral speed v its
    corners reach at most c |v| farther, c = (L/2) / forward (|sin| <= |tan|),
    so moving towards an edge needs dt v + c v + v^2 / (2 a) <= gap, and
    moving away from it (the rear corner swings towards it) |v| (c - dt) <=
    gap.

    Args:
      d, d_dot: () [m], [m/s]; c: Routine 1 at this step; dt: the step [s];
      reach_dt: the time the change of lateral speed acts over [s] (default
        ``dt``; ``types.step_intervals``).

    Returns:
      (lo, hi) [m/s].
    """
    reach_dt = dt if reach_dt is None else reach_dt
    a_lat = scenario.limits.a_max_lat
    r_lo = d_dot - c.d_ddot_max * reach_dt
    r_hi = d_dot + c.d_ddot_max * reach_dt
    # a start with its body over an edge may keep its depth (metrics.off_road)
    over_down, over_up = start_beyond_road(scenario)
    gap_up = scenario.d_upper + over_up - margin - d
    gap_down = d - scenario.d_lower + over_down - margin
    swing = 0.0
    if forward is not None:
        swing = 0.5 * scenario.ego_size[0] / jnp.maximum(forward, SWING_FLOOR)
    v_up = _stopping_speed(gap_up, a_lat, dt + swing)
    v_down = -_stopping_speed(gap_down, a_lat, dt + swing)
    if forward is not None:
        # moving away from an edge swings the rear corners towards it (allowed
        # from a start over an edge, which could not turn back otherwise)
        away = jnp.maximum(swing - dt, 1e-6)
        from_up, from_down = (swing > dt) & (over_up <= 0.0), (swing > dt) & (over_down <= 0.0)
        v_down = jnp.where(from_up, jnp.maximum(v_down, -jnp.maximum(gap_up, 0.0) / away), v_down)
        v_up = jnp.where(from_down, jnp.minimum(v_up, jnp.maximum(gap_down, 0.0) / away), v_up)
    if cap is not None:
        v_up, v_down = jnp.minimum(v_up, cap), jnp.maximum(v_down, -cap)
    lo, hi = jnp.maximum(r_lo, v_down), jnp.minimum(r_hi, v_up)
    toward = jnp.clip(jnp.where(d_dot > v_up, v_up, v_down), r_lo, r_hi)
    empty = lo > hi
    return jnp.where(empty, toward, lo), jnp.where(empty, toward, hi)


def steering_jerk(s_dot: jax.Array, limits: Limits) -> jax.Array:
    """The lateral jerk the vehicle's steering allows at forward speed
    ``s_dot`` [m/s^3]: v^2 ``limits.curvature_rate_max`` (a path's curvature
    kappa gives lateral acceleration v^2 kappa; at a steady speed its rate is
    v^2 dkappa/dt), with v at least ``SWING_FLOOR``; inf without a bound."""
    v = jnp.maximum(s_dot, SWING_FLOOR)
    bounded = jnp.isfinite(limits.curvature_rate_max)
    rate = jnp.where(bounded, limits.curvature_rate_max, 0.0)  # no inf * 0 in the gradient
    return jnp.where(bounded, v * v * rate, jnp.inf)


def jerk_limited(
    lo: jax.Array,
    hi: jax.Array,
    v: jax.Array,
    a: jax.Array,
    jerk_max: jax.Array,
    dt: float,
    reach_dt: jax.Array | float | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Narrows a speed window [lo, hi] to the speeds reachable with |jerk| <=
    ``jerk_max`` from acceleration ``a``: the acceleration moves by j dt and
    acts over ``reach_dt`` (default dt; ``types.step_intervals``), so
    [v + (a - j dt) reach_dt, v + (a + j dt) reach_dt], clipped into [lo, hi]
    (so when they miss, the nearest end of [lo, hi])."""
    reach = dt if reach_dt is None else reach_dt
    j_lo = v + (a - jerk_max * dt) * reach
    j_hi = v + (a + jerk_max * dt) * reach
    return jnp.clip(j_lo, lo, hi), jnp.clip(j_hi, lo, hi)


def virtual_nodes(
    state: jax.Array,
    c: Constraints,
    scenario: Scenario,
    cfg: PlannerConfig,
    reach_dt: jax.Array | float | None = None,
) -> tuple[jax.Array, jax.Array]:
    """V_{s,k+1} and V_{d,k+1}, each (N_V,), from the ego state at step k.

    ``cfg.virtual_nodes == "paper"``: eqs. (5)-(10) literally,
    d in [max(d_lower, d - d_ddot_max t_s^2), min(d_upper, d + d_ddot_max t_s^2)],
    s in [s + s_dot_min t_s, s + s_dot_max t_s].
    ``"kinematic"``: s + t_s [lo, hi] of ``longitudinal_window`` and
    d + t_s [lo, hi] of ``lateral_window``, narrowed by ``jerk_limited`` to
    ``cfg.jerk_max`` in DTT (doubled while Routine 1 has doubled a limit, an
    actor being inside the safety gap); the jerk bound is a comfort preference,
    never allowed to break a speed, acceleration or road limit. The lateral
    window is also narrowed to the steering's jerk (``steering_jerk``) in
    every task.

    Args:
      state: (6,) (s, d, s_dot, d_dot, s_ddot, d_ddot) at step k [m, m/s, m/s^2];
        a (4,) state means zero acceleration.
      c: Routine 1 at step k.
      reach_dt: the time this step's change of speed acts over [s]
        (``types.step_intervals``; default ``cfg.dt``).

    Returns:
      (V_s, V_d), equally spaced from the minimum to the maximum [m].
    """
    s, d, s_dot, d_dot = state[:4]
    s_ddot, d_ddot = (state[4], state[5]) if state.shape[0] > 4 else (0.0 * s, 0.0 * s)
    dt = cfg.dt
    n_v = cfg.model.n_virtual
    if cfg.virtual_nodes == "paper":
        d_dot_max = c.d_ddot_max * dt  # eq. (5)
        d_max = jnp.minimum(scenario.d_upper, d + d_dot_max * dt)  # eq. (6)
        d_min = jnp.maximum(scenario.d_lower, d - d_dot_max * dt)
        v_lo, v_hi = speed_window(c, scenario.task)
        s_max, s_min = s + v_hi * dt, s + v_lo * dt  # eq. (8)
    else:
        reach = dt if reach_dt is None else reach_dt
        v_lo, v_hi = longitudinal_window(s_dot, c, scenario.task, reach)
        cap = None if cfg.heading_max is None else heading_bound(s_dot, cfg.heading_max)
        vd_lo, vd_hi = lateral_window(
            d, d_dot, c, scenario, dt, cap, reach_dt=reach, forward=v_lo, margin=cfg.road_margin
        )
        if cfg.jerk_max is not None:
            lim = scenario.limits
            danger = (c.s_ddot_dec_max > lim.a_max_long) | (c.s_ddot_acc_max > lim.a_max_long)
            jerk = jnp.where(danger, 2.0 * cfg.jerk_max, cfg.jerk_max)  # doubled as in Routine 1
            # FSPS caps the speed at v_rec, a window the ego often starts outside;
            # reaching it at full rate and then easing off at a bounded jerk would
            # overshoot, so FSPS plans have no jerk bound.
            jerk = jnp.where(scenario.task == FSPS, jnp.inf, jerk)
            v_lo, v_hi = jerk_limited(v_lo, v_hi, s_dot, s_ddot, jerk, dt, reach)
        else:
            jerk = jnp.inf
        # the steering's bound applies in every task
        jerk_d = jnp.minimum(jerk, steering_jerk(s_dot, scenario.limits))
        vd_lo, vd_hi = jerk_limited(vd_lo, vd_hi, d_dot, d_ddot, jerk_d, dt, reach)
        s_min, s_max = s + v_lo * dt, s + v_hi * dt
        d_min, d_max = d + vd_lo * dt, d + vd_hi * dt
    frac = jnp.linspace(0.0, 1.0, n_v)  # eqs. (7), (9), (10): equal spacing
    return s_min + frac * (s_max - s_min), d_min + frac * (d_max - d_min)


# --------------------------------------------------------------------------- graph


@functools.cache
def layout(n_actors: int, n_virtual: int) -> dict[str, np.ndarray]:
    """Static node / edge structure of G_k (host numpy, cached).

    Returns:
      dict with ``senders``, ``receivers``, ``edge_type`` (E,), ``node_type``
      (n,), and ``edge_actor`` (E,), the actor slot an edge touches (-1 if none).
    """
    a, v = n_actors, n_virtual
    ego, actors = 0, np.arange(1, a + 1)
    vs, vd = np.arange(a + 1, a + 1 + v), np.arange(a + 1 + v, a + 1 + 2 * v)
    send, recv, rel, slot = [], [], [], []

    def add(s, r, t, k):
        send.append(np.asarray(s)), recv.append(np.asarray(r))
        rel.append(np.full(len(s), t)), slot.append(np.asarray(k))

    add(actors, np.full(a, ego), REL_ACTOR_EGO, np.arange(a))
    add(np.full(a, ego), actors, REL_EGO_ACTOR, np.arange(a))
    add(np.full(v, ego), vs, REL_EGO_VS, np.full(v, -1))
    add(np.full(v, ego), vd, REL_EGO_VD, np.full(v, -1))
    for nodes, t in ((vs, REL_VS_VS), (vd, REL_VD_VD)):
        s = np.concatenate([nodes[:-1], nodes[1:]])
        r = np.concatenate([nodes[1:], nodes[:-1]])
        add(s, r, t, np.full(len(s), -1))
    node_type = np.concatenate(
        [[TYPE_EGO], np.full(a, TYPE_ACTOR), np.full(v, TYPE_VS), np.full(v, TYPE_VD)]
    )
    out = dict(
        senders=np.concatenate(send).astype(np.int32),
        receivers=np.concatenate(recv).astype(np.int32),
        edge_type=np.concatenate(rel).astype(np.int32),
        edge_actor=np.concatenate(slot).astype(np.int32),
        node_type=node_type.astype(np.int32),
    )
    for value in out.values():
        value.setflags(write=False)
    return out


def build_graph(
    state: jax.Array,
    actors_next: jax.Array,
    valid_next: jax.Array,
    v_s: jax.Array,
    v_d: jax.Array,
    dt: float,
) -> jraph.GraphsTuple:
    """The padded, typed ``jraph.GraphsTuple`` G_k.

    Features are in the ego-shifted frame (paper §II-B): the ego node is
    (0, d, s_dot, d_dot), an actor (s_i - s, d_i - d) at step k+1, a virtual
    node its offset from the ego expressed as the speed that reaches it. All
    are divided by the ``*_SCALE`` constants.

    Args:
      state: (4,) ego (s, d, s_dot, d_dot) at step k.
      actors_next: (A, 2) actor centres at k+1; valid_next: (A,) bool.
      v_s, v_d: (N_V,) virtual nodes [m]; dt: t_s [s].

    Returns:
      GraphsTuple with ``nodes = {"x": (n, 4), "type": (n,), "mask": (n,)}``,
      ``edges = {"x": (E, 1), "type": (E,), "mask": (E,)}``, one graph.
    """
    a, n_v = actors_next.shape[0], v_s.shape[0]
    lay = layout(a, n_v)
    s, d, s_dot, d_dot = state
    rel = actors_next - jnp.stack([s, d])
    rel = jnp.where(valid_next[:, None], rel, 0.0)
    zeros = jnp.zeros((a, NODE_FEATURES - 2))
    x_ego = jnp.stack([0.0 * s, d / D_SCALE, s_dot / V_SCALE, d_dot])[None]
    x_act = jnp.concatenate([rel / jnp.array([S_SCALE, D_SCALE]), zeros], axis=1)
    off_s = (v_s - s) / (dt * V_SCALE)
    off_d = (v_d - d) / dt
    pad_v = jnp.zeros((n_v, NODE_FEATURES - 1))
    x = jnp.concatenate(
        [
            x_ego,
            x_act,
            jnp.concatenate([off_s[:, None], pad_v], 1),
            jnp.concatenate([off_d[:, None], pad_v], 1),
        ]
    )
    dist = jnp.sqrt(jnp.sum(rel**2, -1) + 1e-12) / DIST_SCALE
    dist = jnp.where(valid_next, dist, 0.0)
    space_s = jnp.diff(off_s)
    space_d = jnp.diff(off_d)
    e = jnp.concatenate(
        [
            dist,
            dist,
            jnp.ones(2 * n_v),  # t_s, in units of t_s
            jnp.abs(jnp.concatenate([space_s, space_s])),
            jnp.abs(jnp.concatenate([space_d, space_d])),
        ]
    )
    edge_actor = jnp.asarray(lay["edge_actor"])
    edge_mask = jnp.where(edge_actor >= 0, valid_next[jnp.maximum(edge_actor, 0)], True)
    node_mask = jnp.concatenate([jnp.ones(1, bool), valid_next, jnp.ones(2 * n_v, bool)])
    n, n_e = x.shape[0], e.shape[0]
    return jraph.GraphsTuple(
        nodes={"x": x, "type": jnp.asarray(lay["node_type"]), "mask": node_mask},
        edges={"x": e[:, None], "type": jnp.asarray(lay["edge_type"]), "mask": edge_mask},
        senders=jnp.asarray(lay["senders"]),
        receivers=jnp.asarray(lay["receivers"]),
        globals=None,
        n_node=jnp.array([n]),
        n_edge=jnp.array([n_e]),
    )
