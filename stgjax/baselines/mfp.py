"""The Frenet polynomial baseline ("MFP"), after MATLAB's ``trajectoryOptimalFrenet``.

Candidates relative to the reference path: a lateral quintic in time from the
ego's (d, d_dot, d_ddot) to (d_T, 0, 0) and a longitudinal quartic (velocity
keeping) from (s, s_dot, s_ddot) to (s_dot_T, 0), over a grid of terminal
offsets, speeds and times, held at the terminal state after T. They are pruned
with exactly STG's feasibility test (``metrics.is_feasible``: Routine 1 at each
step, the same rectangles) and ranked by the paper's cost, U_total (eq. 21)
with the same potential constants. All candidates are arrays: one vmapped
evaluation, no Python loop over candidates or steps.

Default grids (``MFPConfig``): terminal lateral positions every lane centre
plus offsets (-0.5, 0, 0.5) m; 8 terminal speeds from v_min to v_max; terminal
times 2, 3, 4, 5 s: 6 x 3 x 8 x 4 = 576 candidates on the padded lane budget
(masked lanes are never chosen). MATLAB's defaults sample lateral deviations
-2:1:2 m and times up to 7 s; PythonRobotics samples about 140 candidates. Our
horizon is 5 s, so times stop there.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from stgjax.core import metrics, potentials
from stgjax.core.config import MFPConfig, PlannerConfig
from stgjax.core.types import Scenario

TIE_BREAK = 1e-4


@flax.struct.dataclass
class MFPPlan:
    """The chosen candidate.

    Attributes:
      positions: (N+1, 2) (s, d) [m]; velocities: (N+1, 2) [m/s].
      found: () bool, some candidate is feasible (else positions are the
        cheapest infeasible candidate, and the paper counts a failure).
      n_feasible: () int32 surviving candidates; n_candidates: () int32.
      cost: () U_total of the chosen candidate.
      terminal: (3,) its (d_T, s_dot_T, T).
    """

    positions: jax.Array
    velocities: jax.Array
    found: jax.Array
    n_feasible: jax.Array
    n_candidates: jax.Array
    cost: jax.Array
    terminal: jax.Array


def quintic_coeffs(x0, v0, a0, x_t, v_t, a_t, t_end):
    """(6,) coefficients c_0..c_5 of x(t) = sum c_i t^i meeting position,
    velocity and acceleration at 0 and ``t_end``."""
    t = t_end
    m = jnp.array(
        [[t**3, t**4, t**5], [3 * t**2, 4 * t**3, 5 * t**4], [6 * t, 12 * t**2, 20 * t**3]]
    )
    rhs = jnp.array([x_t - (x0 + v0 * t + a0 / 2 * t**2), v_t - (v0 + a0 * t), a_t - a0])
    c345 = jnp.linalg.solve(m, rhs)
    return jnp.concatenate([jnp.stack([x0, v0, a0 / 2]), c345])


def quartic_coeffs(x0, v0, a0, v_t, t_end):
    """(6,) coefficients (c_5 = 0) of the velocity-keeping quartic: x(0) = x0,
    x'(0) = v0, x''(0) = a0, x'(T) = v_t, x''(T) = 0."""
    t = t_end
    c4 = (v0 + a0 * t / 2 - v_t) / (2 * t**3)
    c3 = -(a0 + 12 * c4 * t**2) / (6 * t)
    return jnp.stack([x0, v0, a0 / 2, c3, c4, 0.0 * x0])


def poly_eval(coeffs: jax.Array, t: jax.Array, derivative: int = 0) -> jax.Array:
    """Value (or 1st / 2nd derivative) of sum c_i t^i at ``t``."""
    c = coeffs
    for _ in range(derivative):
        c = c[..., 1:] * jnp.arange(1, c.shape[-1])
    return jnp.sum(c * t[..., None] ** jnp.arange(c.shape[-1]), axis=-1)


def _sample(coeffs: jax.Array, t_end: jax.Array, t: jax.Array, hold_velocity: bool) -> jax.Array:
    """Samples at ``t``; after ``t_end`` the terminal state is held (position
    for lateral, speed for longitudinal)."""
    inside = poly_eval(coeffs, jnp.minimum(t, t_end))
    if hold_velocity:
        v_end = poly_eval(coeffs, t_end, 1)
        return inside + jnp.where(t > t_end, (t - t_end) * v_end, 0.0)
    return inside


def candidates(scenario: Scenario, cfg: PlannerConfig, mfp: MFPConfig = MFPConfig()):
    """All candidate trajectories of one scenario.

    Returns:
      positions: (C, N+1, 2) [m]; valid: (C,) bool (False on padded lanes);
      terminal: (C, 3) (d_T, s_dot_T, T).
    """
    n1 = cfg.horizon + 1
    t = jnp.arange(n1) * cfg.dt
    s0, d0, v0, dv0 = scenario.ego
    a0, da0 = scenario.ego_accel
    offsets = jnp.asarray(mfp.lateral_offsets)
    d_t = (scenario.lane_centers[:, None] + offsets[None]).reshape(-1)
    lane_ok = jnp.repeat(scenario.lane_valid, offsets.shape[0])
    d_t_ok = lane_ok & (d_t >= scenario.d_lower) & (d_t <= scenario.d_upper)
    lim = scenario.limits
    speeds = jnp.linspace(lim.v_min, lim.v_max, mfp.n_speeds)
    times = jnp.minimum(jnp.asarray(mfp.times), cfg.horizon * cfg.dt)
    dd, vv, tt = jnp.meshgrid(d_t, speeds, times, indexing="ij")
    ok = jnp.broadcast_to(d_t_ok[:, None, None], dd.shape).reshape(-1)
    dd, vv, tt = dd.reshape(-1), vv.reshape(-1), tt.reshape(-1)

    def one(d_end, v_end, t_end):
        lat = quintic_coeffs(d0, dv0, da0, d_end, 0.0, 0.0, t_end)
        lon = quartic_coeffs(s0, v0, a0, v_end, t_end)
        return jnp.stack(
            [_sample(lon, t_end, t, hold_velocity=True), _sample(lat, t_end, t, False)], -1
        )

    positions = jax.vmap(one)(dd, vv, tt)
    return positions, ok, jnp.stack([dd, vv, tt], -1)


@jax.named_scope("mfp_plan")
def mfp_plan(
    scenario: Scenario, cfg: PlannerConfig | None = None, mfp: MFPConfig = MFPConfig()
) -> MFPPlan:
    """MFP for one scenario; jit-compiled, vmap it (or use ``mfp_plan_batch``).

    Returns:
      ``MFPPlan``: the cheapest feasible candidate (``found``), else the
      cheapest candidate with ``found = False``.
    """
    cfg = PlannerConfig() if cfg is None else cfg
    return _mfp_plan_jit(scenario.replace(meta=()), cfg, mfp)


def best_candidate(scenario: Scenario, cfg: PlannerConfig, mfp: MFPConfig = MFPConfig()) -> MFPPlan:
    """``mfp_plan`` traceable (no jit): also STG's first start (``optimise.attempt_start``)."""
    positions, ok, terminal = candidates(scenario, cfg, mfp)
    feasible = jax.vmap(metrics.is_feasible, in_axes=(0, None, None))(positions, scenario, cfg)
    feasible = feasible & ok
    cost = jax.vmap(potentials.u_total, in_axes=(0, None, None))(positions, scenario, cfg)
    # eq. (21) does not see lateral position on an empty road; ties go to the
    # candidate that stays nearest its lane and is smoothest (MATLAB's cost has
    # such deviation and jerk terms). 1e-4 is far below any real cost difference.
    _, _, jerk = jax.vmap(metrics.kinematics, in_axes=(0, None, None))(positions, scenario, cfg.dt)
    tie = jnp.abs(terminal[:, 0] - scenario.ego[1]) + jnp.mean(jnp.linalg.norm(jerk, axis=-1), -1)
    score = cost + TIE_BREAK * tie
    big = jnp.finfo(cost.dtype).max
    ranked = jnp.where(feasible, score, big)
    fallback = jnp.where(ok, score, big)
    found = jnp.any(feasible)
    best = jnp.where(found, jnp.argmin(ranked), jnp.argmin(fallback))
    chosen = positions[best]
    vel, _, _ = metrics.kinematics(chosen, scenario, cfg.dt)
    return MFPPlan(
        positions=chosen,
        velocities=vel,
        found=found,
        n_feasible=jnp.sum(feasible).astype(jnp.int32),
        n_candidates=jnp.sum(ok).astype(jnp.int32),
        cost=cost[best],
        terminal=terminal[best],
    )


_mfp_plan_jit = jax.jit(best_candidate, static_argnames=("cfg", "mfp"))
_frenet_batch_jit = jax.jit(
    jax.vmap(best_candidate, in_axes=(0, None, None)), static_argnames=("cfg", "mfp")
)


def mfp_plan_batch(
    scenarios: Scenario, cfg: PlannerConfig | None = None, mfp: MFPConfig = MFPConfig()
) -> MFPPlan:
    """MFP for a batch (leading axis) in one vmapped, jit-compiled call."""
    cfg = PlannerConfig() if cfg is None else cfg
    return _frenet_batch_jit(scenarios.replace(meta=()), cfg, mfp)
