"""The plan refined in position space: a search over a few candidate
manoeuvres after the network's steps (``OptimiserConfig.polish``).

The network's steps move every step's choice at once, through shared
weights; in dense traffic they stop in a basin that the objective's own
gradient in position space leads out of (a different moment to pass the
next lane's cars, an offset within the lane). ``polish`` takes the plan's
accelerations after step 1 (step 1, Routine 1's first reach, is kept, as
``metrics.smoothed`` keeps it), adds each of ``candidates`` (the plan
itself, speed ramps either way, lateral shifts either way), and runs Adam
on a piecewise-linear correction of those accelerations (``basis``: knots
every ``KNOT_SPACING`` steps) from each, on the refinement's objective:
the rollout's, computed from the positions
(``objective.loss_of_positions``), plus ``OptimiserConfig.polish_comfort``
on the jerk of steps 2..N (without it the refinement buys gains of tenths
with manoeuvres whose jerk the objective prices at hundredths). Each
candidate keeps its best iterate (feasible first, then the lower
refinement's objective) and the best candidate is returned; the plan itself
is the first candidate's start, so the result is never worse than it by
that objective. Every iterate is checked by ``metrics.is_feasible``:
nothing here is feasible by construction.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from stgjax.core import metrics, objective
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Scenario

KNOT_SPACING = 5  # steps between the correction's knots (0.5 s at dt = 0.1 s)
SPEED_RAMPS = (-1.0, -0.5, 0.5, 1.0)  # m/s^2 for RAMP seconds, then as long the other way
RAMP = 2.0  # s
LATERAL_SHIFTS = (-2.0, -1.0, 1.0, 2.0)  # m/s^2 for SHIFT seconds, then as long back
SHIFT = 0.5  # s: a shift of a SHIFT^2 to the side (0.25 m per m/s^2), then held
# steps the refined plan's accelerations are averaged over (``optimise.polished``): the
# refinement's manoeuvres turn at its knots, which a 5-step average leaves rough
SMOOTH = 9


def candidates(horizon: int, dt: float) -> np.ndarray:
    """(C, N-1, 2) the candidates' changes to the accelerations of steps
    2..N [m/s^2]: none (the plan itself); ``SPEED_RAMPS`` a for ``RAMP``
    seconds from step 2 and -a for as long (back to the plan's speed);
    ``LATERAL_SHIFTS`` a for ``SHIFT`` seconds and -a for as long (a
    SHIFT^2 metres to the side, then held). C = 9."""
    t = np.arange(1, horizon) * dt  # time since step 2 began, at the end of steps 2..N [s]
    out = [np.zeros((horizon - 1, 2))]
    for axis, scales, length in ((0, SPEED_RAMPS, RAMP), (1, LATERAL_SHIFTS, SHIFT)):
        first = t <= length + 1e-6
        then = ~first & (t <= 2 * length + 1e-6)
        for a in scales:
            c = np.zeros((horizon - 1, 2))
            c[:, axis] = a * first - a * then
            out.append(c)
    return np.stack(out)


def basis(horizon: int) -> np.ndarray:
    """(N-1, M) hat functions over steps 2..N on M evenly spread knots about
    ``KNOT_SPACING`` steps apart (both ends included): a correction
    ``basis @ z`` is piecewise linear in time, so it adds no step-to-step
    wobble."""
    n = horizon - 1
    m = max(2, -(-(n - 1) // KNOT_SPACING) + 1)
    t = np.arange(n) / max(n - 1, 1) * (m - 1)
    return np.maximum(0.0, 1.0 - np.abs(t[:, None] - np.arange(m)[None]))


def polish(
    positions: jax.Array, scenario: Scenario, cfg: PlannerConfig
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The best of the candidates, each refined by ``cfg.optimiser.polish``
    Adam steps at ``polish_rate`` [m/s^2] (all candidates in one ``vmap``).

    Args:
      positions: (N+1, 2) the plan [m] in the planner's frame
        (``objective.shift``: s from the ego); ``scenario`` in that frame.

    Returns:
      (positions (N+1, 2), the refinement's objective (), objective (),
      U_total (), feasible ()) of the best candidate's best iterate (by the
      refinement's objective: the plan's plus ``polish_comfort`` on its jerk).
    """
    vel, acc, _ = metrics.kinematics(positions, scenario, cfg.dt)
    hats = jnp.asarray(basis(cfg.horizon), positions.dtype)

    def path(x):  # the accelerations of steps 2..N (N-1, 2) -> positions (N+1, 2)
        a = jnp.concatenate([acc[1:2], x])
        return metrics.integrated(a, positions[0], vel[0], scenario, cfg.dt)

    def score(x):  # the refinement's objective: the plan's, plus a price on its jerk
        p = path(x)
        loss, u_total, jerk = objective.loss_of_positions(p, scenario, cfg)
        rough = cfg.optimiser.polish_comfort * jnp.sum(jerk[2:] ** 2)
        return loss + rough, (loss, u_total, metrics.is_feasible(p, scenario, cfg))

    tx = optax.adam(cfg.optimiser.polish_rate)

    def refine(start):
        grad = jax.value_and_grad(lambda z: score(start + hats @ z), has_aux=True)

        def step(carry, _):
            z, state, best = carry
            (value, aux), g = grad(z)
            take = metrics.better(aux[2], value, best[1][2], best[0])
            best = jax.tree.map(lambda a, b: jnp.where(take, a, b), (value, aux, z), best)
            updates, state = tx.update(g, state, z)
            return (optax.apply_updates(z, updates), state, best), None

        z0 = jnp.zeros((hats.shape[1], 2), positions.dtype)
        carry = (z0, tx.init(z0), (*score(start), z0))
        (_, _, (value, aux, z)), _ = jax.lax.scan(step, carry, None, length=cfg.optimiser.polish)
        return start + hats @ z, value, aux

    starts = acc[2:] + jnp.asarray(candidates(cfg.horizon, cfg.dt), positions.dtype)
    x, value, (loss, u_total, ok) = jax.vmap(refine)(starts)
    i = jnp.where(jnp.any(ok), jnp.argmin(jnp.where(ok, value, jnp.inf)), jnp.argmin(value))
    return path(x[i]), value[i], loss[i], u_total[i], ok[i]
