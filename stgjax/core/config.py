"""Frozen configurations of the planner: the network, the potentials, the
optimiser, the feasibility tolerances and the ``PlannerConfig`` that holds them.

Every field is checked on construction (``ValueError`` / ``TypeError`` naming
the field); configs are hashable, so they are static arguments of jit.

Static structure and traced numbers: the fields in ``NUMBERS`` (the potential
constants, the tolerances, the learning rate, clip norm and convergence
tolerance, the comfort, path and lane weights) never change the program. The planner
passes them as traced arguments (``PlannerConfig.numbers``) and compiles on
the rest (``PlannerConfig.static``) once any number is an array or a tracer
(``planner.split``; plain Python numbers stay compile-time constants, so the
default program is unchanged to the bit): a number may then hold one value
per scenario of a batch (a sweep in one compiled call), configs that differ
only in such numbers share one compiled function, and ``jax.grad`` of a plan
metric with respect to a number works through ``replan(...,
differentiable=True)``.
Values that are arrays or tracers are checked where concrete and passed
through otherwise.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any, Literal

import numpy as np

from stgjax.core import fields


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The STG network (paper §III-C).

    Attributes:
      n_virtual: N_V, virtual nodes per direction (eqs. 7, 10).
      width: r, node-embedding size of each GAT layer (eq. 11).
      heads: attention heads per layer; ``width`` is split between them.
      layers: GAT layers.
      mlp_hidden: hidden width of the two-layer MLP decoder (eq. 14).
      attention: ``"dense"`` (block-dense masked attention on the fixed STG
        layout, the default, fastest on CPU) or ``"segment"`` (jraph-style
        segment softmax over the GraphsTuple's edge list; works on any graph).
      logit_norm: the output logits of each softmax (eq. 15) are centred and
        scaled to this root-mean-square, z <- logit_norm z / sqrt(mean(z^2) + 1),
        which bounds how sharply the softmax can pick one virtual node (at 3.0
        a single node can still take > 0.999 of the weight) and keeps its
        gradient alive; None: the raw logits of eq. (14), which Adam drives
        into saturation within a few steps.
    """

    n_virtual: int = 9
    width: int = 16
    heads: int = 2
    layers: int = 1
    mlp_hidden: int = 64
    attention: Literal["dense", "segment"] = "dense"
    logit_norm: float | None = 3.0

    def __post_init__(self):
        fields.positive(self, "n_virtual", minimum=2)
        for name in ("width", "heads", "layers", "mlp_hidden"):
            fields.positive(self, name)
        if self.width % self.heads:
            raise ValueError(f"ModelConfig.width={self.width} is no multiple of heads={self.heads}")
        if self.logit_norm is not None:
            fields.positive(self, "logit_norm")  # or None
        fields.choice(self, "attention", ("dense", "segment"))


@dataclasses.dataclass(frozen=True)
class PotentialConfig:
    """Constants of the potential functions, eqs. (17)-(21).

    The paper gives none; these defaults serve STG, MFP and every metric.

    Attributes:
      b1, b2, eps1: U_long = b1 / (b2 |ds| + eps1)^2 (eq. 17); b1 [-], b2 [1/m].
      b3, b4: U_lat = b3 U_long / (b4 |dd| + eps1)^2 (eq. 18); b4 [1/m].
      c1, c2, eps2: U_v = c1 (c2 / (U_o + eps2))^(s_dot_max / s_dot) (eq. 20).
        c2 > eps2, so a slow ego costs more when the risk is low.
      speed_floor: s_dot in the exponent of U_v is clamped to at least this
        [m/s], so that a standing ego gives a large but finite potential.
    """

    b1: float = 100.0
    b2: float = 1.0
    b3: float = 1.0
    b4: float = 1.0
    eps1: float = 1.0
    c1: float = 1.0
    c2: float = 2.0
    eps2: float = 1.0
    speed_floor: float = 2.0

    def __post_init__(self):
        for name in ("b1", "b2", "b3", "b4", "eps1", "c1", "c2", "eps2", "speed_floor"):
            fields.positive(self, name)
        c2, eps2 = fields.concrete(self.c2), fields.concrete(self.eps2)
        if c2 is not None and eps2 is not None and np.any(c2 <= eps2):
            raise ValueError(
                f"PotentialConfig.c2={self.c2} must exceed eps2={self.eps2}: otherwise U_v "
                "rewards a slow ego on an empty road"
            )


@dataclasses.dataclass(frozen=True)
class MFPConfig:
    """The candidate grids of the Frenet baseline (``baselines.mfp``).

    Attributes:
      lateral_offsets: offsets around every lane centre [m].
      n_speeds: terminal speeds, evenly from ``limits.v_min`` to ``limits.v_max``.
      times: terminal times T [s], each <= horizon * dt.
    """

    lateral_offsets: tuple[float, ...] = (-0.5, 0.0, 0.5)
    n_speeds: int = 8
    times: tuple[float, ...] = (2.0, 3.0, 4.0, 5.0)

    def __post_init__(self):
        if not self.lateral_offsets:
            raise ValueError("MFPConfig.lateral_offsets must not be empty")
        if self.n_speeds < 1:
            raise ValueError(f"MFPConfig.n_speeds={self.n_speeds} must be >= 1")
        if not self.times or min(self.times) <= 0:
            raise ValueError(f"MFPConfig.times={self.times} must be positive")


@dataclasses.dataclass(frozen=True)
class OptimiserConfig:
    """Online optimisation of the network weights for one scenario.

    Attributes:
      start: ``"trained"`` (default): the first start is the amortised start
        (``stgjax.core.start``), weights trained offline on this objective across
        SUMO scenarios (``python -m stgjax.train``), so the online steps only
        refine it and no draw moves it; ``"random"``: the paper's, a freshly
        drawn network (from ``start_seed``).
      weights: the trained start's file (None: the one shipped with the
        package, ``start.SHIPPED``); its ``ModelConfig`` must be the
        planner's (``start.WeightsError`` otherwise).
      iters: K, the most Adam steps of an attempt inside the jitted plan.
        The defaults (K = 7, patience 10, two starts: the trained start and
        the neutral plan) take 14 network steps per plan, and ``polish``
        then refines the plan (how they were chosen: ``docs/design.md``).
      learning_rate: Adam step size.
      clip_norm: global gradient-norm clip applied before Adam.
      restarts: while no plan is feasible, optimise again from random weights
        drawn from ``fold_in(key, r)`` (the caller's key), at most this many
        times.
      starts: initialisations always optimised, the best plan kept: (1) the
        first start (``start``; with ``pull > 0`` the neutral plan pulled
        toward MFP's), (2) the neutral plan (``optimise.neutral``; with the
        trained start that network's, so the default draws nothing), (3 on)
        random weights from ``fold_in(key(start_seed), r)``, not from the
        caller's key.
      start_seed: the seed of the random starts' weights (default 0).
      pull: > 0 [1/m^2]: the first start's steps also descend this weight,
        fading linearly to 0 over ``pull_steps`` steps, times the squared
        distance [m^2] summed over the horizon between the rollout and the
        best MFP candidate (``baselines.mfp``), judged on the plain
        objective. Default 0: no MFP in the program (the claim is STG
        against MFP).
      pull_steps: the steps over which the pull fades (default 25); the
        early stop waits for them.
      pull_grid: the MFP candidate grid of that start (``MFPConfig``; MFP's
        own by default).
      patience, tol: early stop: an attempt ends once its best objective
        (feasible first) has fallen by less than ``tol`` (relative) over
        ``patience`` consecutive steps; ``patience >= iters`` never stops early.
      polish, polish_rate: the best attempt's plan is then refined in position
        space (``stgjax.core.polish``): this many Adam steps at this rate
        [m/s^2] from each of 9 candidate manoeuvres; 0 (or a ``safety_margin``): none.
      polish_comfort: the refinement's own price on sum_k |J_k|^2 over steps
        2..N [s^6/m^2], on top of the objective's: a manoeuvre must gain more.
    """

    start: Literal["trained", "random"] = "trained"
    weights: str | None = None
    iters: int = 7
    learning_rate: float = 3e-3
    clip_norm: float = 10.0
    restarts: int = 2
    starts: int = 2
    start_seed: int = 0
    pull: float = 0.0
    pull_steps: int = 25
    pull_grid: MFPConfig = MFPConfig()
    patience: int = 10
    tol: float = 1e-3
    polish: int = 100
    polish_rate: float = 0.05
    polish_comfort: float = 0.02

    def __post_init__(self):
        for name in ("iters", "patience", "pull_steps", "starts", "restarts", "polish"):
            fields.integer(self, name, 0 if name in ("restarts", "polish") else 1)
        fields.integer(self, "start_seed", 0, below=2**32)
        if self.start not in ("trained", "random"):
            raise ValueError(
                f"OptimiserConfig.start={self.start!r}: use 'trained' (the shipped weights) "
                "or 'random' (a drawn network, the paper's)"
            )
        if self.weights is not None and not isinstance(self.weights, str):
            raise ValueError(
                f"OptimiserConfig.weights={self.weights!r} must be a file path (str) or None"
            )
        if not isinstance(self.pull_grid, MFPConfig):
            raise ValueError(
                f"OptimiserConfig.pull_grid must be a stgjax.baselines.MFPConfig, got "
                f"{type(self.pull_grid).__name__}"
            )
        for name in ("learning_rate", "clip_norm", "polish_rate"):
            fields.positive(self, name)
        for name in ("tol", "polish_comfort"):
            fields.positive(self, name, minimum=0.0)
        if isinstance(self.pull, bool) or not isinstance(self.pull, numbers.Real):
            raise ValueError(f"OptimiserConfig.pull={self.pull!r} must be a float >= 0")
        fields.positive(self, "pull", minimum=0.0)


@dataclasses.dataclass(frozen=True)
class Tolerance:
    """Slack of the feasibility checks in ``metrics.evaluate`` (float32 rounding).

    Attributes:
      speed: m/s on the speed window.
      accel: m/s^2 on the acceleration limits.
      road: m on the road bounds.
      gap: m by which a step may take the ego deeper into a lead's safe
        distance (``metrics.distance_violations``), and the band either side
        of a safe distance's edge in which a step keeps either side's
        Routine 1 limits (``metrics.kinematic_violations``).
    """

    speed: float = 1e-2
    accel: float = 5e-2
    road: float = 1e-2
    gap: float = 5e-2

    def __post_init__(self):
        for name in ("speed", "accel", "road", "gap"):
            fields.positive(self, name, minimum=0.0)  # NaN would switch a check off


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Everything static about a plan; hashable, so usable as a jit static argument.

    Attributes:
      horizon: N, planning steps (5 s at dt = 0.1 s).
      dt: t_s, sampling period [s].
      virtual_nodes: ``"kinematic"`` (default: windows that respect the speed,
        acceleration and road limits by construction) or ``"paper"`` (eqs.
        (5)-(10) read literally).
      jerk_max: a hard comfort jerk bound on the kinematic windows [m/s^3],
        doubled while an actor is inside the safety gap; None (default) for no
        bound: a bound that keeps plans comfortable also forbids a lane change or
        a firm brake within the horizon, so the comfort term is used instead.
      comfort: weight of the comfort term added to U_total in the planner's
        objective, ``comfort * sum_k |J_k|^2`` [s^6/m^2] (the jerk J by finite
        differences from the initial acceleration); 0 for the paper's loss alone.
      path_weight: in FSPS (follow a path), weight of the lateral offset from
        the path added to the objective, ``path_weight * sum_k d_k^2`` [1/m^2]:
        without it U_lat pushes the ego to the edge of its lane, away from the
        actors in the next lanes. DTT has no path to follow and ignores it.
      lane_weight: in DTT, weight of the lateral offset from the nearest lane
        centre added to the objective, ``lane_weight * sum_k min_l (d_k -
        c_l)^2`` [1/m^2]: the ego keeps a lane and changes lanes as a
        decision, instead of riding where U_lat pushes it. FSPS ignores it
        (``path_weight``). Default 0.5, the FSPS path's weight
        (``docs/design.md``).
      edge_weight: in DTT, the weight of the offset beyond the outermost
        lane centres, toward a road edge, added on top of ``lane_weight``:
        ``edge_weight * sum_k e_k^2`` [1/m^2]. No lane lies there to change
        into, yet a car alongside pushes the ego there through U_lat.
        Default 2.0 (``docs/design.md``).
      safety: the safe distance to a lead (``stgjax.core.safety``): ``"rss"``
        (default: the RSS distance with a response time and braking margins)
        or ``"paper"`` (Routine 1's constant s_safe).
      heading_max: [rad] a bound on the heading in the Frenet frame, |d_dot|
        <= s_dot tan(heading_max) on every step: a car moves sideways only
        as it moves forward (a kinematic single-track model cannot turn at a
        standstill). Default 0.15 rad, the closed loop's setting (a lane
        change at highway speed needs well under it); None: no bound.
      road_margin: [m] the planner keeps its turned body this much inside the
        road edges (``graph.lateral_window``); the feasibility test keeps the
        plain edges. Default 0.
      safety_margin: [m] the planner's Routine 1 sees every gap (to the lead
        and to the follower) this much shorter, so its plans keep the margin
        beyond the safe distance; the feasibility test and the scores keep
        the plain distance. 0 (default): the rule as it is; the closed loop
        plans with 1 m (``control.closed_loop_config``), where the
        prediction is not the actors' future.
      smooth: the plan's accelerations after step 1 averaged over this many
        centred steps where the plan stays feasible (``metrics.smoothed``; the
        objective stays the rollout's). 5 (default); 0: the rollout; else odd >= 3.
      model, potential, optimiser, tolerance: nested settings.
    """

    horizon: int = 50
    dt: float = 0.1
    virtual_nodes: Literal["kinematic", "paper"] = "kinematic"
    jerk_max: float | None = None
    heading_max: float | None = 0.15
    road_margin: float = 0.0
    comfort: float = 2e-3
    path_weight: float = 0.5
    lane_weight: float = 0.5
    edge_weight: float = 2.0
    safety: Literal["rss", "paper"] = "rss"
    safety_margin: float = 0.0
    smooth: int = 5
    model: ModelConfig = ModelConfig()
    potential: PotentialConfig = PotentialConfig()
    optimiser: OptimiserConfig = OptimiserConfig()
    tolerance: Tolerance = Tolerance()

    def __post_init__(self):
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, numbers.Integral):
            raise ValueError(f"PlannerConfig.horizon={self.horizon!r} must be an int (steps)")
        fields.positive(self, "horizon")
        for name, kind in (
            ("model", ModelConfig),
            ("potential", PotentialConfig),
            ("optimiser", OptimiserConfig),
            ("tolerance", Tolerance),
        ):
            if not isinstance(getattr(self, name), kind):
                raise TypeError(
                    f"PlannerConfig.{name}={getattr(self, name)!r} must be a stgjax.{kind.__name__}"
                )
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"PlannerConfig.dt={self.dt} must be a positive time step in s")
        for name in ("comfort", "path_weight", "lane_weight", "edge_weight", "road_margin"):
            fields.positive(self, name, minimum=0.0)
        fields.positive(self, "safety_margin", minimum=0.0)
        fields.integer(self, "smooth", 0)
        if self.smooth == 1 or (self.smooth > 0 and self.smooth % 2 == 0):
            raise ValueError(f"PlannerConfig.smooth={self.smooth} must be 0 (off) or odd >= 3")
        if self.heading_max is not None and not (0 < self.heading_max < np.pi / 2):
            raise ValueError(
                f"PlannerConfig.heading_max={self.heading_max} must be in (0, pi/2) rad or None"
            )
        if self.jerk_max is not None and not (np.isfinite(self.jerk_max) and self.jerk_max > 0):
            raise ValueError(f"PlannerConfig.jerk_max={self.jerk_max} must be > 0 m/s^3 or None")
        fields.choice(self, "safety", ("rss", "paper"))
        fields.choice(self, "virtual_nodes", ("kinematic", "paper"))

    def replace(self, **changes: Any) -> PlannerConfig:
        """A copy with top-level fields changed; ``iters=`` sets the optimiser's K."""
        if "iters" in changes:  # (on the given optimiser, if one is given too)
            o = changes.get("optimiser", self.optimiser)
            changes["optimiser"] = dataclasses.replace(o, iters=changes.pop("iters"))
        return dataclasses.replace(self, **changes)

    def numbers(self) -> dict[str, Any]:
        """The traced numbers (``NUMBERS``), by dotted name: a pytree."""
        return {name: _get(self, name) for name in NUMBERS}

    def static(self) -> PlannerConfig:
        """This config with every number at its default: what is compiled on."""
        return self.with_numbers({name: _get(_DEFAULT, name) for name in NUMBERS})

    def with_numbers(self, values: dict[str, Any]) -> PlannerConfig:
        """A copy with the numbers of ``values`` (dotted names) set; values
        may be tracers (inside a traced function) or arrays."""
        unknown = set(values) - set(NUMBERS)
        if unknown:
            raise ValueError(f"not numbers of PlannerConfig: {sorted(unknown)}; use {NUMBERS}")
        top = {k: v for k, v in values.items() if "." not in k}
        nested: dict[str, dict[str, Any]] = {}
        for k, v in values.items():
            if "." in k:
                outer, inner = k.split(".")
                nested.setdefault(outer, {})[inner] = v
        for outer, given in nested.items():
            top[outer] = dataclasses.replace(getattr(self, outer), **given)
        return dataclasses.replace(self, **top)


NUMBERS = (
    *(f"potential.{f.name}" for f in dataclasses.fields(PotentialConfig)),
    *(f"tolerance.{f.name}" for f in dataclasses.fields(Tolerance)),
    *(f"optimiser.{name}" for name in ("learning_rate", "clip_norm", "tol")),
    *("comfort", "path_weight", "lane_weight", "edge_weight"),
)


def _get(cfg: PlannerConfig, name: str) -> Any:
    for part in name.split("."):
        cfg = getattr(cfg, part)
    return cfg


_DEFAULT = PlannerConfig()
