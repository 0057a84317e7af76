"""Data contracts of stgjax: scenario pytrees, plans, metrics and frozen configs.

Arrays are float32 and shapes are given for one scenario; a batch adds a
leading axis to every array leaf. Positions are Frenet (s, d) in metres of the
scenario's reference path (d positive to the left), speeds m/s, time step
``PlannerConfig.dt`` seconds, ``N = PlannerConfig.horizon`` steps.

Validation happens here, on the host, before anything is traced: every bad
input raises ``ValueError`` naming the field and what to do about it.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from stgjax import frenet

DTT = 0  # driving through traffic
FSPS = 1  # follow a specific path and speed
TASKS = {"DTT": DTT, "FSPS": FSPS}

DEFAULT_MAX_ACTORS = 24
MIN_MAX_ACTORS = 20
DEFAULT_MAX_LANES = 6


# --------------------------------------------------------------------------- configs


def _positive(obj: Any, name: str, minimum: float | None = None) -> None:
    value = getattr(obj, name)
    ok = np.isfinite(value) and (value >= minimum if minimum is not None else value > 0)
    if not ok:
        bound = f">= {minimum}" if minimum is not None else "> 0"
        raise ValueError(f"{type(obj).__name__}.{name}={value} must be {bound}")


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
    width: int = 32
    heads: int = 2
    layers: int = 2
    mlp_hidden: int = 64
    attention: str = "dense"
    logit_norm: float | None = 3.0

    def __post_init__(self):
        _positive(self, "n_virtual", minimum=2)
        _positive(self, "width")
        _positive(self, "heads")
        _positive(self, "layers")
        _positive(self, "mlp_hidden")
        if self.width % self.heads:
            raise ValueError(
                f"ModelConfig.width={self.width} must be divisible by heads={self.heads}"
            )
        if self.logit_norm is not None and not (
            np.isfinite(self.logit_norm) and self.logit_norm > 0
        ):
            raise ValueError(f"ModelConfig.logit_norm={self.logit_norm} must be > 0 or None")
        if self.attention not in ("dense", "segment"):
            raise ValueError(f"ModelConfig.attention={self.attention!r}: use 'dense' or 'segment'")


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
            _positive(self, name)
        if self.c2 <= self.eps2:
            raise ValueError(
                f"PotentialConfig.c2={self.c2} must exceed eps2={self.eps2}: otherwise U_v "
                "rewards a slow ego on an empty road"
            )


@dataclasses.dataclass(frozen=True)
class OptimiserConfig:
    """Online optimisation of the network weights for one scenario.

    Attributes:
      iters: K, Adam steps inside the jitted plan.
      learning_rate: Adam step size.
      clip_norm: global gradient-norm clip applied before Adam.
      restarts: when no iterate is feasible, re-initialise the weights (from
        ``fold_in(key, r)``) and optimise again, at most this many times.
      starts: initialisations always optimised, the best plan kept: the
        random weights of the key and (from 2) the neutral plan. One start
        leaves the plan to the luck of the key (median high-density U_total
        125-141 over four keys on 30 SUMO scenarios of seed 7).
      patience, tol: early stop: an attempt ends once its best objective
        (feasible first) has fallen by less than ``tol`` (relative) over
        ``patience`` consecutive steps; ``patience >= iters`` never stops early.
    """

    iters: int = 30
    learning_rate: float = 3e-3
    clip_norm: float = 10.0
    restarts: int = 2
    starts: int = 2
    patience: int = 10
    tol: float = 1e-3

    def __post_init__(self):
        for name in ("iters", "patience"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"OptimiserConfig.{name}={value!r} must be an int >= 1")
        if (
            isinstance(self.starts, bool)
            or not isinstance(self.starts, numbers.Integral)
            or self.starts < 1
        ):
            raise ValueError(f"OptimiserConfig.starts={self.starts!r} must be an int >= 1")
        if not isinstance(self.restarts, int) or self.restarts < 0:
            raise ValueError(f"OptimiserConfig.restarts={self.restarts} must be an int >= 0")
        _positive(self, "learning_rate")
        _positive(self, "clip_norm")
        _positive(self, "tol", minimum=0.0)


@dataclasses.dataclass(frozen=True)
class Tolerance:
    """Slack of the feasibility checks in ``metrics.evaluate`` (float32 rounding).

    Attributes:
      speed: m/s on the speed window.
      accel: m/s^2 on the acceleration limits.
      road: m on the road bounds.
    """

    speed: float = 1e-2
    accel: float = 5e-2
    road: float = 1e-2

    def __post_init__(self):
        for name in ("speed", "accel", "road"):
            _positive(self, name, minimum=0.0)  # NaN would switch a check off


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
        a firm brake within the horizon, so the comfort term is used instead
        (measured in ``benchmarks/RESULTS.md``).
      comfort: weight of the comfort term added to U_total in the planner's
        objective, ``comfort * sum_k |J_k|^2`` [s^6/m^2] (the jerk J by finite
        differences from the initial acceleration); 0 for the paper's loss alone.
      path_weight: in FSPS (follow a path), weight of the lateral offset from
        the path added to the objective, ``path_weight * sum_k d_k^2`` [1/m^2]:
        without it U_lat pushes the ego to the edge of its lane, away from the
        actors in the next lanes. DTT has no path to follow and ignores it.
      model, potential, optimiser, tolerance: nested settings.
    """

    horizon: int = 50
    dt: float = 0.1
    virtual_nodes: str = "kinematic"
    jerk_max: float | None = None
    comfort: float = 1e-3
    path_weight: float = 0.5
    model: ModelConfig = ModelConfig()
    potential: PotentialConfig = PotentialConfig()
    optimiser: OptimiserConfig = OptimiserConfig()
    tolerance: Tolerance = Tolerance()

    def __post_init__(self):
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, numbers.Integral):
            raise ValueError(f"PlannerConfig.horizon={self.horizon!r} must be an int (steps)")
        _positive(self, "horizon")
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
        _positive(self, "comfort", minimum=0.0)
        _positive(self, "path_weight", minimum=0.0)
        if self.jerk_max is not None and not (np.isfinite(self.jerk_max) and self.jerk_max > 0):
            raise ValueError(f"PlannerConfig.jerk_max={self.jerk_max} must be > 0 m/s^3 or None")
        if self.virtual_nodes not in ("kinematic", "paper"):
            raise ValueError(
                f"PlannerConfig.virtual_nodes={self.virtual_nodes!r}: use 'kinematic' or 'paper'"
            )

    def replace(self, **changes: Any) -> PlannerConfig:
        """A copy with top-level fields changed; ``iters=`` sets the optimiser's K."""
        if "iters" in changes:
            iters = changes.pop("iters")
            changes["optimiser"] = dataclasses.replace(self.optimiser, iters=iters)
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------- pytrees


@flax.struct.dataclass
class Limits:
    """Safety, comfort and road-regulation parameters of Routine 1 (scalars, float32).

    Attributes:
      v_max, v_min: road speed limits [m/s].
      v_rec: recommended speed [m/s] (the FSPS target).
      a_max_long, a_max_lat: comfort accelerations [m/s^2].
      s_safe: safety gap to the lead / rear actor, bumper to bumper [m].
    """

    v_max: jax.Array
    v_min: jax.Array
    v_rec: jax.Array
    a_max_long: jax.Array
    a_max_lat: jax.Array
    s_safe: jax.Array

    @classmethod
    def create(
        cls,
        v_max: float = 80 / 3.6,
        v_min: float = 0.0,
        v_rec: float | None = None,
        a_max_long: float = 3.0,
        a_max_lat: float = 1.5,
        s_safe: float = 10.0,
    ) -> Limits:
        """Validated limits; ``v_rec`` defaults to ``v_max``."""
        v_rec = v_max if v_rec is None else v_rec
        values = dict(
            v_max=v_max,
            v_min=v_min,
            v_rec=v_rec,
            a_max_long=a_max_long,
            a_max_lat=a_max_lat,
            s_safe=s_safe,
        )
        for name, value in values.items():
            if not np.isfinite(value):
                raise ValueError(f"limits.{name}={value} must be finite")
            if value < 0:
                raise ValueError(f"limits.{name}={value} must be >= 0")
        for name in ("v_max", "a_max_long", "a_max_lat"):
            if values[name] <= 0:
                raise ValueError(f"limits.{name}={values[name]} must be > 0")
        if v_min > v_max:
            raise ValueError(f"limits.v_min={v_min} exceeds limits.v_max={v_max}: swap them")
        return cls(**{k: jnp.float32(v) for k, v in values.items()})


@flax.struct.dataclass
class Scenario:
    """One planning problem in the Frenet frame of ``reference_path``.

    Attributes:
      ego: (4,) (s, d, s_dot, d_dot) at k = 0 [m, m, m/s, m/s].
      ego_accel: (2,) (s_ddot, d_ddot) at k = 0 [m/s^2].
      ego_size: (2,) (length, width) [m].
      actors: (N+1, A, 2) (s, d) of each actor slot's centre at k = 0..N [m].
      actor_speed: (N+1, A) longitudinal speed [m/s].
      actor_valid: (N+1, A) bool, the slot holds a real actor at that step.
      actor_size: (A, 2) (length, width) [m].
      d_lower, d_upper: () bounds of the ego centre's d, so that its body stays
        on the road [m].
      lane_width: () [m].
      lane_centers: (L,) d of each lane centre [m]; lane_valid: (L,) bool.
      limits: Routine 1 parameters.
      task: () int32, ``DTT`` (0) or ``FSPS`` (1).
      reference_path: the Frenet frame's polyline.
      sl2015: (N+1, 2) the ego's own SUMO (SL2015) trajectory [m];
        sl2015_valid: () bool, False when the scenario has none.
      meta: host-side description (density, seed, SUMO ids, net file), a tuple
        of (key, value) pairs; not a pytree leaf.
    """

    ego: jax.Array
    ego_accel: jax.Array
    ego_size: jax.Array
    actors: jax.Array
    actor_speed: jax.Array
    actor_valid: jax.Array
    actor_size: jax.Array
    d_lower: jax.Array
    d_upper: jax.Array
    lane_width: jax.Array
    lane_centers: jax.Array
    lane_valid: jax.Array
    limits: Limits
    task: jax.Array
    reference_path: frenet.ReferencePath
    sl2015: jax.Array
    sl2015_valid: jax.Array
    meta: tuple = flax.struct.field(pytree_node=False, default=())

    @property
    def horizon(self) -> int:
        """N, the number of planning steps the actor arrays cover."""
        return self.actors.shape[-3] - 1

    @property
    def max_actors(self) -> int:
        """A, the padding budget of actor slots."""
        return self.actors.shape[-2]

    @property
    def info(self) -> dict:
        """``meta`` as a dict."""
        return dict(self.meta)

    def validate(self) -> Scenario:
        """Checks shapes, finiteness and sizes on the host; returns self.

        Works for one scenario and for a batch (any leading axes).

        Raises:
          ValueError: naming the field at fault.
        """
        lead = self.ego.shape[:-1]
        n1 = self.actors.shape[-3] if self.actors.ndim >= 3 else None
        if n1 is None or n1 < 2:
            raise ValueError(f"Scenario.actors must be (N+1, A, 2), got {self.actors.shape}")
        a = self.actors.shape[-2]
        path_p = self.reference_path.xy.shape[-2]
        lanes = self.lane_centers.shape[-1]
        expected = {
            "ego": lead + (4,),
            "ego_accel": lead + (2,),
            "ego_size": lead + (2,),
            "actors": lead + (n1, a, 2),
            "actor_speed": lead + (n1, a),
            "actor_valid": lead + (n1, a),
            "actor_size": lead + (a, 2),
            "d_lower": lead,
            "d_upper": lead,
            "lane_width": lead,
            "lane_centers": lead + (lanes,),
            "lane_valid": lead + (lanes,),
            "task": lead,
            "sl2015": lead + (n1, 2),
            "sl2015_valid": lead,
        }
        for name, shape in expected.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"Scenario.{name} has shape {got}, expected {shape}")
        for name in ("v_max", "v_min", "v_rec", "a_max_long", "a_max_lat", "s_safe"):
            got = np.shape(getattr(self.limits, name))
            if got != lead:
                raise ValueError(f"Scenario.limits.{name} has shape {got}, expected {lead}")
        if np.shape(self.reference_path.xy) != lead + (path_p, 2):
            raise ValueError(
                f"Scenario.reference_path.xy has shape {np.shape(self.reference_path.xy)}, "
                f"expected {lead + (path_p, 2)}"
            )
        if a < MIN_MAX_ACTORS:
            raise ValueError(
                f"Scenario.actors has {a} slots; the padding budget must be >= {MIN_MAX_ACTORS}"
            )
        if np.asarray(self.actor_valid).dtype != np.bool_:
            raise TypeError(
                f"Scenario.actor_valid has dtype {np.asarray(self.actor_valid).dtype}; it is a "
                "mask and must be bool (e.g. np.isfinite(x) or an explicit .astype(bool))"
            )
        valid = np.asarray(self.actor_valid, bool)
        for name in (
            "ego",
            "ego_accel",
            "ego_size",
            "actor_speed",
            "actor_size",
            "d_lower",
            "d_upper",
            "lane_width",
            "sl2015",
        ):
            value = np.asarray(getattr(self, name))
            if name == "actor_speed":
                value = np.where(valid, value, 0.0)
            if not np.all(np.isfinite(value)):
                raise ValueError(f"Scenario.{name} contains NaN or inf")
        if not np.all(np.isfinite(np.where(valid[..., None], np.asarray(self.actors), 0.0))):
            raise ValueError("Scenario.actors contains NaN or inf in a valid slot")
        if np.any(np.asarray(self.ego_size) <= 0):
            raise ValueError("Scenario.ego_size must be positive (length, width) in m")
        used = valid.any(axis=-2)
        if np.any(np.where(used[..., None], np.asarray(self.actor_size), 1.0) <= 0):
            raise ValueError("Scenario.actor_size must be positive for every used actor slot")
        if np.any(np.asarray(self.lane_width) <= 0):
            raise ValueError("Scenario.lane_width must be > 0 m")
        if np.any(np.asarray(self.d_lower) > np.asarray(self.d_upper)):
            raise ValueError("Scenario.d_lower exceeds d_upper: the road is narrower than the ego")
        ego = np.asarray(self.ego)
        if np.any(ego[..., 2] < 0):
            raise ValueError(
                f"Scenario.ego speed s_dot={ego[..., 2].min():.3g} m/s is negative: the planner "
                "drives forwards along the reference path; reverse the path or give speed >= 0"
            )
        half_width = np.asarray(self.ego_size)[..., 1] / 2
        off = (ego[..., 1] < np.asarray(self.d_lower) - half_width) | (
            ego[..., 1] > np.asarray(self.d_upper) + half_width
        )
        if np.any(off):
            raise ValueError(
                f"Scenario.ego d={ego[..., 1][off].ravel()[0]:.3g} m puts the ego's centre off "
                "the road (outside its lanes); start it on a lane or widen lane_centers"
            )
        lim = jax.tree.map(np.asarray, self.limits)
        if np.any(lim.v_min > lim.v_max):
            raise ValueError("Scenario.limits.v_min exceeds limits.v_max: swap them")
        for name in ("v_max", "v_min", "v_rec", "a_max_long", "a_max_lat", "s_safe"):
            value = getattr(lim, name)
            if not np.all(np.isfinite(value)) or np.any(value < 0):
                raise ValueError(f"Scenario.limits.{name} must be finite and >= 0")
        if not np.all(np.isin(np.asarray(self.task), list(TASKS.values()))):
            raise ValueError("Scenario.task must be 0 (DTT) or 1 (FSPS)")
        return self


@flax.struct.dataclass
class Plan:
    """A planned trajectory of the ego.

    Attributes:
      positions: (N+1, 2) (s, d), k = 0 is the ego's start [m].
      velocities: (N+1, 2) (s_dot, d_dot) [m/s], by finite differences.
      accelerations: (N+1, 2) [m/s^2]; jerk: (N+1, 2) [m/s^3].
      attention: (N, A) ego<-actor attention coefficients (last layer, mean
        over heads), 0 on empty slots.
      loss: () U_total of the returned plan (eq. 21).
      objective: () what the optimiser minimised for it: U_total plus the
        comfort term (``PlannerConfig.comfort``).
      loss_history: (K,) the objective at each optimiser step of the attempt
        the plan comes from; NaN after an early stop.
      feasible: () bool, the returned plan passed ``metrics.evaluate``.
      best_iter: () int32, the optimiser step the plan comes from (``steps``
        of its attempt = the final weights).
      steps: () int32, optimiser steps taken, over all attempts.
      params: the network weights that produced the plan (for warm starts).
      opt_state: the optimiser state after the last step (for warm starts).
      attempts: () int32, initialisations tried (``starts`` + restarts used).
    """

    positions: jax.Array
    velocities: jax.Array
    accelerations: jax.Array
    jerk: jax.Array
    attention: jax.Array
    loss: jax.Array
    objective: jax.Array
    loss_history: jax.Array
    feasible: jax.Array
    best_iter: jax.Array
    steps: jax.Array
    params: Any
    opt_state: Any
    attempts: jax.Array


@flax.struct.dataclass
class Metrics:
    """Scores of one trajectory (paper §IV-C and DESIGN.md §choices 5-6).

    Attributes:
      risk: time mean of U_o over k = 1..N.
      discomfort: time mean of |J| [m/s^3].
      distance: s_N - s_0 [m].
      collision: bool, a rectangle overlap with a valid actor at some k >= 1.
      kinematic_ok: bool, speed window, accelerations and road bounds hold.
      feasible: bool, no collision and kinematic_ok.
      ttc_min: smallest time-to-collision with an actor ahead in the ego's
        path [s] (inf when never closing).
      max_accel_long, max_accel_lat: max |s_ddot|, |d_ddot| [m/s^2].
      max_jerk: max |J| [m/s^3].
    """

    risk: jax.Array
    discomfort: jax.Array
    distance: jax.Array
    collision: jax.Array
    kinematic_ok: jax.Array
    feasible: jax.Array
    ttc_min: jax.Array
    max_accel_long: jax.Array
    max_accel_lat: jax.Array
    max_jerk: jax.Array


# --------------------------------------------------------------------------- host helpers


def _array(name: str, value: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be numeric: {err}") from None
    if shape is not None and out.shape != shape:
        raise ValueError(f"{name} has shape {out.shape}, expected {shape}")
    return out


def make_scenario(
    ego: Sequence[float],
    actors: np.ndarray | None = None,
    actor_speed: np.ndarray | None = None,
    actor_size: np.ndarray | None = None,
    *,
    actor_valid: np.ndarray | None = None,
    ego_accel: Sequence[float] = (0.0, 0.0),
    ego_size: Sequence[float] = (4.5, 1.8),
    lane_centers: Sequence[float] = (-3.2, 0.0, 3.2),
    lane_width: float = 3.2,
    limits: Limits | None = None,
    task: str | int = "DTT",
    reference_path: frenet.ReferencePath | np.ndarray | None = None,
    sl2015: np.ndarray | None = None,
    horizon: int = 50,
    max_actors: int = DEFAULT_MAX_ACTORS,
    max_lanes: int = DEFAULT_MAX_LANES,
    meta: Mapping[str, Any] | None = None,
) -> Scenario:
    """Builds a padded, validated ``Scenario`` from plain arrays, on the host.

    Args:
      ego: (4,) (s, d, s_dot, d_dot) [m, m, m/s, m/s].
      actors: (N+1, n, 2) actor centres (s, d) over the horizon, or None.
      actor_speed: (N+1, n) longitudinal speeds [m/s]; by default the finite
        difference of ``actors[..., 0]``.
      actor_size: (n, 2) (length, width) [m]; default 4.5 x 1.8 m.
      actor_valid: (N+1, n) bool; default: all True.
      ego_accel: (2,) initial (s_ddot, d_ddot) [m/s^2].
      ego_size: (2,) (length, width) [m].
      lane_centers: d of every lane centre [m]; the road spans the lanes'
        outer edges.
      lane_width: [m].
      limits: Routine 1 parameters; ``Limits.create()`` by default.
      task: "DTT" / "FSPS" or 0 / 1.
      reference_path: a ``frenet.ReferencePath`` or a (P, 2) Cartesian
        polyline; default a straight line along x through the origin.
      sl2015: (N+1, 2) the ego's SUMO trajectory, if there is one.
      horizon: N.
      max_actors: A, the padding budget (>= 20).
      max_lanes: L, the lane padding budget.
      meta: host-side description kept in ``Scenario.meta``.

    Returns:
      A ``Scenario`` with A actor slots, empty slots masked.

    Raises:
      ValueError: naming the field at fault.
    """
    if not isinstance(horizon, int | np.integer) or horizon <= 0:
        raise ValueError(f"horizon={horizon} must be a positive int")
    if max_actors < MIN_MAX_ACTORS:
        raise ValueError(f"max_actors={max_actors} must be >= {MIN_MAX_ACTORS}")
    n1 = horizon + 1
    ego = _array("ego", ego, (4,))
    if actors is None:
        actors = np.zeros((n1, 0, 2))
    actors = _array("actors", actors)
    if actors.ndim != 3 or actors.shape[0] != n1 or actors.shape[2] != 2:
        raise ValueError(f"actors has shape {actors.shape}, expected ({n1}, n_actors, 2)")
    n = actors.shape[1]
    if n > max_actors:
        raise ValueError(
            f"actors holds {n} actors, more than the padding budget max_actors={max_actors}: "
            "raise max_actors or drop distant actors"
        )
    if actor_valid is None:
        actor_valid = np.ones((n1, n), bool)
    actor_valid = np.asarray(actor_valid)
    if actor_valid.dtype != np.bool_:
        raise TypeError(
            f"actor_valid has dtype {actor_valid.dtype}; it is a mask and must be bool "
            "(e.g. np.isfinite(x) or an explicit .astype(bool))"
        )
    if actor_valid.shape != (n1, n):
        raise ValueError(f"actor_valid has shape {actor_valid.shape}, expected {(n1, n)}")
    if actor_speed is None:
        actor_speed = np.gradient(actors[..., 0], axis=0) / 0.1 if n1 > 1 else np.zeros((n1, n))
    actor_speed = _array("actor_speed", actor_speed, (n1, n))
    if actor_size is None:
        actor_size = np.tile([4.5, 1.8], (n, 1))
    actor_size = _array("actor_size", actor_size, (n, 2))
    ego_accel = _array("ego_accel", ego_accel, (2,))
    ego_size = _array("ego_size", ego_size, (2,))
    lane_centers = _array("lane_centers", lane_centers)
    if lane_centers.ndim != 1 or not 1 <= lane_centers.size <= max_lanes:
        raise ValueError(f"lane_centers must hold 1..{max_lanes} lane centres [m]")
    if not (np.isfinite(lane_width) and lane_width > 0):
        raise ValueError(f"lane_width={lane_width} must be > 0 m")
    for name, value in dict(ego=ego, ego_accel=ego_accel, lane_centers=lane_centers).items():
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{name} contains NaN or inf")
    if not np.all(np.isfinite(actors[actor_valid])):
        raise ValueError("actors contains NaN or inf in a valid slot")
    if not np.all(np.isfinite(actor_speed[actor_valid])):
        raise ValueError("actor_speed contains NaN or inf in a valid slot")
    if np.any(ego_size <= 0) or not np.all(np.isfinite(ego_size)):
        raise ValueError(f"ego_size={ego_size.tolist()} must be positive (length, width) in m")
    if np.any(actor_size <= 0) or not np.all(np.isfinite(actor_size)):
        raise ValueError("actor_size must be positive (length, width) in m for every actor")
    if limits is None:
        limits = Limits.create()
    if isinstance(task, str):
        if task not in TASKS:
            raise ValueError(f"task={task!r}: use one of {sorted(TASKS)}")
        task = TASKS[task]
    if task not in TASKS.values():
        raise ValueError(f"task={task}: use 0 (DTT) or 1 (FSPS)")
    if reference_path is None:
        reference_path = np.array([[-500.0, 0.0], [2000.0, 0.0]])
    if not isinstance(reference_path, frenet.ReferencePath):
        reference_path = frenet.ReferencePath.from_polyline(reference_path)
    if sl2015 is None:
        sl2015_arr, sl2015_valid = np.repeat(ego[None, :2], n1, axis=0), False
    else:
        sl2015_arr, sl2015_valid = _array("sl2015", sl2015, (n1, 2)), True

    half = lane_width / 2
    d_lower = lane_centers.min() - half + ego_size[1] / 2
    d_upper = lane_centers.max() + half - ego_size[1] / 2

    pad = max_actors - n
    actors_p = np.concatenate([actors, np.zeros((n1, pad, 2))], axis=1)
    actors_p = np.where(np.pad(actor_valid, ((0, 0), (0, pad)))[..., None], actors_p, 0.0)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    scenario = Scenario(
        ego=f32(ego),
        ego_accel=f32(ego_accel),
        ego_size=f32(ego_size),
        actors=f32(actors_p),
        actor_speed=f32(np.pad(np.where(actor_valid, actor_speed, 0.0), ((0, 0), (0, pad)))),
        actor_valid=jnp.asarray(np.pad(actor_valid, ((0, 0), (0, pad)))),
        actor_size=f32(np.concatenate([actor_size, np.tile([4.5, 1.8], (pad, 1))])),
        d_lower=f32(d_lower),
        d_upper=f32(d_upper),
        lane_width=f32(lane_width),
        lane_centers=f32(np.pad(lane_centers, (0, max_lanes - lane_centers.size))),
        lane_valid=jnp.asarray(np.arange(max_lanes) < lane_centers.size),
        limits=limits,
        task=jnp.int32(task),
        reference_path=reference_path,
        sl2015=f32(sl2015_arr),
        sl2015_valid=jnp.asarray(sl2015_valid),
        meta=tuple(sorted((meta or {}).items())),
    )
    return scenario.validate()


def stack(scenarios: Sequence[Scenario], meta: Mapping[str, Any] | None = None) -> Scenario:
    """Stacks scenarios of one padding into a batch with a leading axis.

    Their ``meta`` are kept as ``("items", (meta_0, meta_1, ...))``, next to ``meta``.
    """
    if not scenarios:
        raise ValueError("stack needs at least one scenario")
    stripped = [s.replace(meta=()) for s in scenarios]
    first = jax.tree_util.tree_flatten_with_path(stripped[0])[0]
    for i, other in enumerate(stripped[1:], 1):
        for (path, a), b in zip(first, jax.tree.leaves(other), strict=True):
            if np.shape(a) != np.shape(b):
                raise ValueError(
                    f"stack: scenario {i} has Scenario{jax.tree_util.keystr(path)} of shape "
                    f"{np.shape(b)}, scenario 0 {np.shape(a)}; build them with the same "
                    "horizon, max_actors, max_lanes and reference-path max_points"
                )
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *stripped)
    items = tuple(s.meta for s in scenarios)
    return batch.replace(meta=tuple(sorted((meta or {}).items())) + (("items", items),))


def index(batch: Scenario, i: int) -> Scenario:
    """Scenario ``i`` of a batch (its own ``meta`` restored when the batch has them)."""
    one = jax.tree.map(lambda x: x[i], batch.replace(meta=()))
    items = dict(batch.meta).get("items")
    return one.replace(meta=items[i] if items is not None else ())
