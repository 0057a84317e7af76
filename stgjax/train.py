"""python -m stgjax.train: trains the amortised start that ships with the package.

One network is fitted, by Adam on minibatches, to the mean of the planner's
own objective (``objective.rollout``'s loss: U_total plus the comfort, lane
and edge terms; unsupervised, no labels) over SUMO driving-through-traffic
scenarios of seeds that no benchmark, test or tuning run uses (301 and 302 by
default). The planner's online steps then start from these weights
(``OptimiserConfig.start="trained"``, ``stgjax.start``).

Seeded and on CPU: the same arguments give the same file. Writes the weights
(``--out``, default the shipped file), and a loss-curve figure and the curve as
JSON next to ``--figure``.

Not for: planning (``stgjax.plan``); the online optimisation (``planner``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from stgjax import atomic, objective, planner, start
from stgjax.config import PlannerConfig
from stgjax.types import Scenario

DENSITIES = ("low", "medium", "high")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Attributes:
    seeds: SUMO scenario seeds to train on (none of the benchmarks' or tests').
    n_per_density: scenarios per density and seed.
    steps: Adam steps; batch: scenarios per step.
    learning_rate: the peak rate (cosine decay to a tenth of it).
    seed: the network's initialisation and the minibatch order.
    validation: the share of scenarios held out for the validation curve.
    eval_every: steps between validation losses.
    """

    seeds: tuple[int, ...] = (301, 302)
    n_per_density: int = 100
    steps: int = 1500
    batch: int = 16
    learning_rate: float = 1e-3
    seed: int = 0
    validation: float = 0.1
    eval_every: int = 50

    def __post_init__(self):
        for name in ("n_per_density", "steps", "batch", "eval_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"TrainConfig.{name}={value!r} must be an int >= 1")
        if not 0.0 <= self.validation < 1.0:
            raise ValueError(f"TrainConfig.validation={self.validation} must be in [0, 1)")
        if not self.learning_rate > 0:
            raise ValueError(f"TrainConfig.learning_rate={self.learning_rate} must be > 0")


def planner_config(cfg: PlannerConfig | None = None) -> PlannerConfig:
    """The objective trained on: ``cfg``'s (default ``PlannerConfig()``),
    whatever its start (training needs no weights file)."""
    cfg = PlannerConfig() if cfg is None else cfg
    return cfg.replace(optimiser=dataclasses.replace(cfg.optimiser, start="random"))


def batch_loss_and_grad(variables: Any, batch: Scenario, cfg: PlannerConfig):
    """(mean loss (), its gradient) over a batch (B, ...) of scenarios:
    ``objective.loss_and_grad`` per scenario, vmapped. Traceable."""
    losses, grads = jax.vmap(objective.loss_and_grad, in_axes=(None, 0, None))(
        variables, batch, cfg
    )
    return jnp.mean(losses), jax.tree.map(lambda g: jnp.mean(g, 0), grads)


def batch_loss(variables: Any, batch: Scenario, cfg: PlannerConfig) -> jax.Array:
    """(B,) each scenario's objective from ``variables`` with no online step."""

    def one(sc):
        shifted, _ = objective.shift(sc)
        return objective.rollout(variables, shifted, cfg).loss

    return jax.lax.map(one, batch)


def _index(batch: Scenario, idx: np.ndarray) -> Scenario:
    return jax.tree.map(lambda x: x[idx], batch)


def fit(
    data: Scenario,
    tc: TrainConfig,
    cfg: PlannerConfig | None = None,
    progress: bool = False,
) -> tuple[Any, dict[str, Any]]:
    """Trains the start on ``data`` (a batch of scenarios, no ``meta``).

    Returns:
      (variables ``{"params": ...}``, the curve: ``step``, ``train`` (the
      minibatch loss per step), ``eval_step`` and ``validation`` (the held-out
      scenarios' mean objective), ``seconds``).
    """
    cfg = planner_config(cfg)
    n = data.ego.shape[0]
    rng = np.random.default_rng(tc.seed)
    order = rng.permutation(n)
    n_val = int(round(tc.validation * n))
    val_idx, train_idx = np.sort(order[:n_val]), order[n_val:]
    if len(train_idx) < tc.batch:
        raise ValueError(
            f"TrainConfig.batch={tc.batch} is more than the {len(train_idx)} training scenarios"
        )
    one = _index(data, np.arange(1))
    single = jax.tree.map(lambda x: x[0], one)
    variables, _ = planner.init(single, cfg, jax.random.key(tc.seed))
    variables = planner.neutral(variables, True)  # training starts from the neutral plan

    schedule = optax.cosine_decay_schedule(tc.learning_rate, tc.steps, alpha=0.1)
    tx = optax.chain(optax.clip_by_global_norm(cfg.optimiser.clip_norm), optax.adam(schedule))
    opt_state = tx.init(variables)

    @jax.jit
    def step(v, s, batch):
        loss, grads = batch_loss_and_grad(v, batch, cfg)
        updates, s = tx.update(grads, s, v)
        return optax.apply_updates(v, updates), s, loss

    evaluate = jax.jit(lambda v, b: jnp.mean(batch_loss(v, b, cfg)))
    val = _index(data, val_idx) if n_val else None
    curve: dict[str, list] = {"step": [], "train": [], "eval_step": [], "validation": []}
    bar = _bar(tc.steps, progress)
    begin = time.perf_counter()
    perm, at = rng.permutation(train_idx), 0
    for k in range(tc.steps):
        if at + tc.batch > len(perm):
            perm, at = rng.permutation(train_idx), 0
        idx = np.sort(perm[at : at + tc.batch])
        at += tc.batch
        if val is not None and k % tc.eval_every == 0:
            curve["eval_step"].append(k)
            curve["validation"].append(float(evaluate(variables, val)))
        variables, opt_state, loss = step(variables, opt_state, _index(data, idx))
        curve["step"].append(k)
        curve["train"].append(float(loss))
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss):.1f}")
    bar.close()
    if val is not None:
        curve["eval_step"].append(tc.steps)
        curve["validation"].append(float(evaluate(variables, val)))
    curve["seconds"] = time.perf_counter() - begin
    return jax.tree.map(np.asarray, variables), curve


def _bar(total: int, on: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="train", unit="step", disable=not on)


def load_data(tc: TrainConfig, cache: str | None = None) -> Scenario:
    """The training scenarios: every density of every seed (SUMO simulates
    what the cache lacks), as one batch without ``meta``."""
    from stgjax import scenarios

    parts = [
        scenarios.traffic(d, tc.n_per_density, seed=s, cache_path=cache).replace(meta=())
        for s in tc.seeds
        for d in DENSITIES
    ]
    return jax.tree.map(lambda *x: np.concatenate(x), *parts)


def figure(curve: dict[str, Any], path: Path) -> Path:
    """The loss curves (minibatch, smoothed, and validation) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    train = np.asarray(curve["train"])
    w = max(1, len(train) // 50)
    smooth = np.convolve(train, np.ones(w) / w, mode="valid")
    ax.plot(curve["step"], train, color="0.8", lw=0.6, label="minibatch")
    ax.plot(np.asarray(curve["step"])[w - 1 :], smooth, label=f"minibatch, mean of {w}")
    if curve["validation"]:
        ax.plot(curve["eval_step"], curve["validation"], "o-", ms=3, label="held-out scenarios")
    ax.set_xlabel("Adam step")
    ax.set_ylabel("mean objective (no online step)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    with atomic.replacing(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    return path


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    d = TrainConfig()
    p = argparse.ArgumentParser(
        prog="python -m stgjax.train",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--seeds", default=",".join(map(str, d.seeds)), help="SUMO seeds, comma list")
    p.add_argument("--n", type=int, default=d.n_per_density, help="scenarios per density and seed")
    p.add_argument("--steps", type=int, default=d.steps, help="Adam steps")
    p.add_argument("--batch", type=int, default=d.batch, help="scenarios per step")
    p.add_argument("--lr", type=float, default=d.learning_rate, help="peak learning rate")
    p.add_argument("--seed", type=int, default=d.seed, help="initialisation and batch order")
    p.add_argument("--out", default=str(start.SHIPPED), help="the weights file to write")
    p.add_argument(
        "--figure", default="benchmarks/figures/train_loss.png", help="the loss curve (PNG)"
    )
    p.add_argument("--cache", default=None, help="scenario cache (None: the default)")
    args = p.parse_args(argv)
    try:
        args.seeds = tuple(int(x) for x in args.seeds.split(",") if x.strip())
    except ValueError:
        p.error(f"--seeds={args.seeds!r}: give a comma list of ints, e.g. 301,302")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    tc = TrainConfig(
        seeds=args.seeds,
        n_per_density=args.n,
        steps=args.steps,
        batch=args.batch,
        learning_rate=args.lr,
        seed=args.seed,
    )
    for path in (args.out, args.figure):
        why = atomic.unwritable(Path(path).parent)
        if why:
            raise SystemExit(f"cannot write {path}: {why}")
    data = load_data(tc, args.cache)
    cfg = planner_config()
    variables, curve = fit(data, tc, cfg, progress=True)
    info = {
        "train": {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(tc).items()
        },
        "scenarios": int(data.ego.shape[0]),
        "final_validation": curve["validation"][-1] if curve["validation"] else None,
        "first_validation": curve["validation"][0] if curve["validation"] else None,
        "seconds": round(curve["seconds"], 1),
    }
    start.save(args.out, variables, cfg.model, info)
    fig = figure(curve, Path(args.figure))
    atomic.write_text(Path(args.figure).with_suffix(".json"), json.dumps(curve) + "\n")
    print(
        f"wrote {args.out} ({Path(args.out).stat().st_size / 1024:.0f} KiB) and {fig}: "
        f"held-out objective {info['first_validation']:.1f} -> {info['final_validation']:.1f} "
        f"in {curve['seconds']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
