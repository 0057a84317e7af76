"""The bench's studies of the start and the draw, beside Table II: the
default start against the paper's random start (``starts``), the gap of each
to a reference with ~10x the compute, and the spread of STG's U_total over
planner keys, start seeds and start weights files (``spread``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from stgjax.bench import plan as bench_plan
from stgjax.bench import stats


def starts(
    bc, batches, all_sc, cfg, key, devices, clock, default, per_all, phase
) -> tuple[dict, str]:
    """The default start beside the paper's random start (``random_start``)
    and, with ``reference``, both plans' U_total gap to the reference
    (``bench_plan.reference_u``), per density."""
    rows = {"default": default}
    if bc.random_start:
        clock.done(phase, "STG from the paper's random start (a compile)", "random_start")
        rc = bench_plan.random_start(cfg)
        p, timing, _ = bench_plan.plan_stg(all_sc, rc, key, devices, clock)
        rows["random start"] = (bench_plan.metrics_table(p.positions, all_sc, cfg), p, timing)
        phase = "random_start"
    ref = None
    if bc.reference:
        draws = ", ".join(map(str, bench_plan.REFERENCE_DRAWS))
        clock.done(
            phase,
            f"the reference: K = {bench_plan.REFERENCE_ITERS} with no early stop from start seeds "
            f"{draws}",
            "reference",
        )
        ref, phase = bench_plan.reference_u(all_sc, cfg, devices, clock), "reference"
    out: dict = {"densities": {}, "gaps": {}}
    mfp = per_all["MFP"]
    begin = 0
    for density, b in batches.items():
        sl = slice(begin, begin + b.ego.shape[0])
        begin = sl.stop
        per = out["densities"][density] = {}
        for name, (m, *_) in rows.items():
            ok, u = m["feasible"][sl], m["u_total"][sl]
            per[name] = {
                "feasible": int(np.sum(ok)),
                "u_total_median": float(np.median(u[ok])) if ok.any() else None,
                "better_than_mfp": stats.better_share(
                    u, ok, mfp["u_total"][sl], mfp["feasible"][sl]
                ),
            }
            if ref is not None:
                g = bench_plan.gap(u, ok, ref[sl])
                per[name]["gap"] = bench_plan.gap_summary(g)
                out["gaps"].setdefault(name, {})[density] = g.tolist()
    for name, (_, p, timing) in rows.items():
        steps = np.asarray(p.steps)
        out[name] = {
            "steps_median": float(np.median(steps)),
            "steps_mean": float(np.mean(steps)),
            "stg_wall_s": timing["stg_wall_s"],
        }
    return out, phase


def seeded(cfg, seed: int):
    """``cfg`` with ``OptimiserConfig.start_seed = seed``."""
    return cfg.replace(optimiser=dataclasses.replace(cfg.optimiser, start_seed=seed))


SHIPPED = "shipped"  # the package's weights file, in ``--weights``


def weights_file(weights: str) -> str | None:
    """The ``OptimiserConfig.weights`` of a ``--weights`` entry (``SHIPPED``:
    None, the package's file)."""
    return None if weights == SHIPPED else weights


def weighted(cfg, weights: str):
    """``cfg`` starting from the weights file ``weights`` (``weights_file``)."""
    return cfg.replace(optimiser=dataclasses.replace(cfg.optimiser, weights=weights_file(weights)))


def spreads(bc, batches, all_sc, cfg, key, again, per_all, clock) -> tuple[dict, str]:
    """STG planned again with each further draw the command names, and the
    spread of U_total per density (``spread``): ``key_spread`` over
    ``--keys`` (``again(key)``: the restarts' key), ``start_seed_spread``
    over ``--start-seeds`` and ``weights_spread`` over ``--weights`` (None
    where the command names one value); and the last phase."""
    import jax

    from stgjax.core import parallel

    def planned(configured):  # STG's plans of every scenario with another config
        return lambda v: parallel.plan_batch(all_sc, configured(cfg, v), key)

    out, phase = {}, "metrics"
    for name, tag, values, words, replanned in (
        ("key_spread", "keys", bc.keys or (), "keys", lambda k: again(jax.random.key(k))),
        ("start_seed_spread", "start_seeds", bc.start_seeds or (), "start seeds",
         planned(seeded)),
        ("weights_spread", "weights", bc.weights or (), "the starts of", planned(weighted)),
    ):  # fmt: skip
        out[name] = None
        if len(values) > 1:
            again_with = ", ".join(map(str, values[1:]))
            clock.done(phase, f"STG: planning again with {words} {again_with}", tag)
            positions = [replanned(v).positions for v in values[1:]]
            out[name], phase = spread(batches, all_sc, cfg, per_all, positions), tag
    return out, phase


def spread(batches, all_sc, cfg, per_all, positions: list) -> dict:
    """``stats.key_spread`` per density: Table II's STG plans and STG planned
    again with each of ``positions`` ((n, N+1, 2) [m] each: another key or
    start seed)."""
    u, ok = [per_all["STG"]["u_total"]], [per_all["STG"]["feasible"]]
    for p in positions:
        m = bench_plan.metrics_table(p, all_sc, cfg)
        u.append(m["u_total"])
        ok.append(m["feasible"])
    u, ok = np.stack(u), np.stack(ok)
    out, start = {}, 0
    for density, b in batches.items():
        sl = slice(start, start + b.ego.shape[0])
        mfp = per_all["MFP"]
        out[density] = stats.key_spread(
            u[:, sl], ok[:, sl], mfp["u_total"][sl], mfp["feasible"][sl]
        )
        start = sl.stop
    return out
