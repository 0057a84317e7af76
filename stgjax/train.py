"""python -m stgjax.train: trains the amortised start that ships with the package.

M networks (4 by default) are fitted together, by Adam on minibatches, to
the mean of log(the planner's own objective) (``objective.rollout``'s loss:
U_total plus the comfort, lane and edge terms; unsupervised, no labels),
each scenario's loss that of its best network (multiple choice, so that the
networks learn different manoeuvres), over SUMO driving-through-traffic
scenarios of seeds that no benchmark, test or tuning run uses (301, 302 and
304-307 by default; 303 is the tuning seed of the online steps). The
planner's online steps then start from these weights
(``OptimiserConfig.start="trained"``, ``stgjax.core.start``).

Seeded (the initialisation and the minibatch order) and on CPU. Writes the weights
(``--out``, default the shipped file), and a loss-curve figure and the curve as
JSON next to ``--figure``.

Not for: planning (``stgjax.plan``); the online optimisation (``planner``).
"""

from __future__ import annotations

from stgjax import extras

extras.need("sumo", "python -m stgjax.train (it trains on SUMO scenarios)")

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

from stgjax.core import atomic, objective, optimise, planner, start
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Scenario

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
    loss: ``"log"`` (default) the mean of log(objective), each scenario's
      relative improvement weighted alike; ``"mean"`` the mean objective,
      which the few dense scenes with the largest objectives dominate.
    starts: M networks trained as multiple choice: a scenario's loss is its
      best network's, so each learns the scenes (the manoeuvres) it serves
      best; ``share`` of the gradient goes to the others, so none is left
      untrained. Network 0 starts from the neutral plan, the others from
      drawn weights.
    """

    seeds: tuple[int, ...] = (301, 302, 304, 305, 306, 307)
    n_per_density: int = 100
    steps: int = 3000
    batch: int = 16
    learning_rate: float = 1e-3
    seed: int = 0
    validation: float = 0.1
    eval_every: int = 50
    loss: str = "log"
    starts: int = 4
    share: float = 0.05

    def __post_init__(self):
        for name in ("n_per_density", "steps", "batch", "eval_every", "starts"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"TrainConfig.{name}={value!r} must be an int >= 1")
        if not 0.0 <= self.validation < 1.0:
            raise ValueError(f"TrainConfig.validation={self.validation} must be in [0, 1)")
        if self.loss not in ("log", "mean"):
            raise ValueError(f"TrainConfig.loss={self.loss!r}: use 'log' or 'mean'")
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"TrainConfig.share={self.share} must be in [0, 1]")
        if not self.learning_rate > 0:
            raise ValueError(f"TrainConfig.learning_rate={self.learning_rate} must be > 0")


def planner_config(cfg: PlannerConfig | None = None) -> PlannerConfig:
    """The objective trained on: ``cfg``'s (default ``PlannerConfig()``),
    whatever its start (training needs no weights file)."""
    cfg = PlannerConfig() if cfg is None else cfg
    return cfg.replace(optimiser=dataclasses.replace(cfg.optimiser, start="random"))


def batch_loss_and_grad(
    stacked: Any, batch: Scenario, cfg: PlannerConfig, log: bool = True, share: float = 0.05
):
    """(the mean of each scenario's best objective (), the gradient of the
    training loss) for M networks ``stacked`` (each array (M, ...)) over a
    batch (B, ...) of scenarios. ``objective.loss_and_grad`` per network and
    scenario; a scenario weighs 1 - share on its best network and share / (M
    - 1) on each other (all on the one network when M = 1); with ``log`` the
    loss is log(objective), so a scenario's gradient is divided by its
    objective (> 0: the potentials are). Traceable."""
    per = jax.vmap(objective.loss_and_grad, in_axes=(None, 0, None))
    losses, grads = jax.vmap(per, in_axes=(0, None, None))(stacked, batch, cfg)  # (M, B)
    m = losses.shape[0]
    best = jax.nn.one_hot(jnp.argmin(losses, axis=0), m, axis=0)  # (M, B)
    w = best if m == 1 else (1.0 - share) * best + share / (m - 1) * (1.0 - best)
    if log:
        w = w / jnp.maximum(losses, 1e-3)
    b = losses.shape[1]
    grads = jax.tree.map(lambda g: jnp.einsum("mb,mb...->m...", w, g) / b, grads)
    return jnp.mean(jnp.min(losses, axis=0)), grads


def batch_loss(stacked: Any, batch: Scenario, cfg: PlannerConfig) -> jax.Array:
    """(B,) each scenario's objective from its best of the M networks
    ``stacked`` (each array (M, ...)), with no online step."""

    def one(sc):
        shifted, _ = objective.shift(sc)
        losses = jax.vmap(lambda v: objective.rollout(v, shifted, cfg).loss)(stacked)
        return jnp.min(losses)

    return jax.lax.map(one, batch)


def init_starts(single: Scenario, cfg: PlannerConfig, tc: TrainConfig) -> Any:
    """(M, ...) the networks' initial variables: network 0 the neutral plan
    (``optimise.neutral``), network m > 0 drawn from ``fold_in(key(seed), m)``."""
    key = jax.random.key(tc.seed)
    nets = [planner.init(single, cfg, jax.random.fold_in(key, m))[0] for m in range(tc.starts)]
    nets[0] = optimise.neutral(nets[0], True)
    return jax.tree.map(lambda *x: jnp.stack(x), *nets)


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
      (variables ``{"params": ...}``, each array (M, ...), and the curve:
      ``step``, ``train`` (the minibatch's mean best objective per step),
      ``eval_step`` and ``validation`` (the held-out scenarios' mean best
      objective), ``seconds``).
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
    variables = init_starts(single, cfg, tc)

    schedule = optax.cosine_decay_schedule(tc.learning_rate, tc.steps, alpha=0.1)
    tx = optax.chain(optax.clip_by_global_norm(cfg.optimiser.clip_norm), optax.adam(schedule))
    opt_state = tx.init(variables)

    @jax.jit
    def step(v, s, batch):
        loss, grads = batch_loss_and_grad(v, batch, cfg, tc.loss == "log", tc.share)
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
    p.add_argument("--loss", choices=("log", "mean"), default=d.loss, help="the training loss")
    p.add_argument("--starts", type=int, default=d.starts, help="networks (multiple choice)")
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
        loss=args.loss,
        starts=args.starts,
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
