"""The planner's network and loss in PyTorch: a peer figure for stgjax's speed.

    pip install torch          # for this script only; stgjax does not depend on it
    python benchmarks/torch_peer.py [--n 3] [--batch 30] [--no-compile]

A line-by-line port, for the bench's driving-through-traffic (DTT) scenarios
and the default ``PlannerConfig`` (kinematic virtual nodes, no jerk bound,
dense attention, normalised logits), of one rollout's objective: Routine 1,
the virtual nodes, the step graph's features, ``STGNet`` and the loss
(U_total, eq. 21, plus the comfort term). On SUMO scenarios of a tuning seed
it first checks that, from the same weights, the loss and its gradient equal
stgjax's. Then it times side by side, in one run:

- one value-and-grad of the 50-step rollout: stgjax (jit), PyTorch eager and
  with the step ``torch.compile``d (the Python loop over the 50 steps calls
  it; compiling the unrolled rollout whole did not finish in 10 minutes);
- a plan: stgjax's ``plan`` at batch 1, and in PyTorch the same number of
  Adam steps (gradient clipping, Adam 3e-3) as stgjax's plan took, from the
  same weights (no feasibility bookkeeping, which stgjax's steps include);
- stgjax's time per plan inside a batch of ``--batch`` scenarios.

Both run on the CPU with their default threads.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# stgjax's constants (graph.*_SCALE, potentials.FAR / GAP_SOFTNESS, model.LEAKY_SLOPE)
S_SCALE, D_SCALE, V_SCALE, DIST_SCALE = 10.0, 1.0, 10.0, 10.0
FAR, GAP_SOFTNESS, LEAKY_SLOPE, NO_ACTOR_GAP = 1e3, 0.5, 0.2, 1e6


def torch_problem(scenario, cfg):
    """The scenario, shifted to s_0 = 0 (as the planner does), as torch tensors."""
    import torch

    def t(x):
        return torch.as_tensor(np.array(x))

    if int(scenario.task) != 0:
        raise ValueError("the port covers DTT scenarios (Scenario.task == DTT) only")
    if cfg.jerk_max is not None or cfg.virtual_nodes != "kinematic":
        raise ValueError("the port covers kinematic virtual nodes without a jerk bound only")
    if cfg.model.attention != "dense" or cfg.model.logit_norm is None:
        raise ValueError("the port covers the dense kernel with normalised logits only")
    s0 = float(scenario.ego[0])
    ego = np.asarray(scenario.ego).copy()
    ego[0] = 0.0
    actors = np.asarray(scenario.actors).copy()
    actors[..., 0] -= s0
    lim = scenario.limits
    return dict(
        state0=torch.cat([t(ego), t(scenario.ego_accel)]),
        actors=t(actors),
        speed=t(scenario.actor_speed),
        valid=t(scenario.actor_valid),
        reach=t((scenario.ego_size[0] + scenario.actor_size[:, 0]) / 2),
        ego_length=float(scenario.ego_size[0]),
        actor_length=t(scenario.actor_size[:, 0]),
        lane_width=float(scenario.lane_width),
        d_lower=float(scenario.d_lower),
        d_upper=float(scenario.d_upper),
        **{k: float(getattr(lim, k)) for k in ("v_max", "v_min", "a_max_long", "a_max_lat")},
        s_safe=float(lim.s_safe),
    )


def torch_params(params) -> dict:
    """stgjax's weights as a flat dict of leaf tensors that require grad."""
    import flax.traverse_util
    import torch

    flat = flax.traverse_util.flatten_dict(params["params"], sep="/")
    return {k: torch.tensor(np.asarray(v), requires_grad=True) for k, v in flat.items()}


def make_objective(pr: dict, cfg):
    """objective(weights) -> the rollout's loss, a scalar tensor (U_total plus
    the comfort term, as ``objective.rollout``'s loss in DTT)."""
    import torch
    import torch.nn.functional as F

    dt, n_v, pot = cfg.dt, cfg.model.n_virtual, cfg.potential
    width, n_h = cfg.model.width, cfg.model.heads
    a = pr["actors"].shape[1]
    frac = torch.linspace(0.0, 1.0, n_v)
    mx, mn = torch.maximum, torch.minimum

    def clip(x, lo, hi):
        return mn(mx(x, lo), hi)

    def constraints(sd, act, spd, val):
        ds = act[:, 0] - sd[0]
        in_lane = val & (torch.abs(act[:, 1] - sd[1]) < pr["lane_width"] / 2)
        gap = torch.abs(ds) - (pr["ego_length"] + pr["actor_length"]) / 2
        ahead, behind = in_lane & (ds > 0), in_lane & (ds <= 0)
        gap_lead = torch.where(ahead, gap, torch.tensor(NO_ACTOR_GAP))
        gap_rear = torch.where(behind, gap, torch.tensor(NO_ACTOR_GAP))
        # one-hot selections instead of indexing with a tensor: torch.compile keeps one graph
        first_lead = F.one_hot(torch.argmin(gap_lead), a).to(gap.dtype)
        first_rear = F.one_hot(torch.argmin(gap_rear), a).to(gap.dtype)
        has_lead, has_rear = ahead.any(), behind.any()
        s_lead = torch.where(has_lead, (gap_lead * first_lead).sum(), NO_ACTOR_GAP)
        v_lead = torch.where(has_lead, (spd * first_lead).sum(), 0.0)
        s_rear = torch.where(has_rear, (gap_rear * first_rear).sum(), NO_ACTOR_GAP)
        v_rear = torch.where(has_rear, (spd * first_rear).sum(), 0.0)
        a_long, a_lat = pr["a_max_long"], pr["a_max_lat"]  # Routine 1, DTT
        lead, rear = s_lead < pr["s_safe"], s_rear < pr["s_safe"]
        dec = torch.where(lead, 2 * a_long, a_long)
        s_dot_max = torch.where(lead, v_lead, pr["v_max"])
        acc = torch.where(rear, 2 * a_long, a_long)
        s_dot_min = torch.where(rear, v_rear, pr["v_min"])
        both = lead & rear
        d_ddot_max = torch.where(both, 2 * a_lat, a_lat)
        s_dot_max = torch.where(both & (s_dot_min > s_dot_max), s_dot_min, s_dot_max)
        room = s_lead - pr["s_safe"]
        safe_room = torch.where(room > 0, room, 1.0)
        v_gap = v_lead + torch.where(room > 0, torch.sqrt(2.0 * a_long * safe_room), 0.0)
        return dec, acc, s_dot_max, s_dot_min, d_ddot_max, v_gap

    def stopping_speed(gap, acc):
        v = acc * (torch.sqrt(dt**2 + 2.0 * torch.clamp(gap, min=0.0) / acc) - dt)
        return torch.where(gap >= 0, v, gap / dt)

    def virtual_nodes(state, c):
        s, d, s_dot, d_dot = state[0], state[1], state[2], state[3]
        dec, acc, w_hi, w_lo, d_ddot_max, v_gap = c
        w_hi = mx(mn(w_hi, v_gap), mn(w_lo, w_hi))
        r_lo, r_hi = s_dot - dec * dt, s_dot + acc * dt
        lo, hi = mx(w_lo, r_lo), mn(w_hi, r_hi)
        toward = clip(torch.where(s_dot > w_hi, w_hi, w_lo), r_lo, r_hi)
        empty = lo > hi
        v_lo, v_hi = torch.where(empty, toward, lo), torch.where(empty, toward, hi)
        r_lo, r_hi = d_dot - d_ddot_max * dt, d_dot + d_ddot_max * dt
        v_up = stopping_speed(pr["d_upper"] - d, pr["a_max_lat"])
        v_down = -stopping_speed(d - pr["d_lower"], pr["a_max_lat"])
        lo, hi = mx(r_lo, v_down), mn(r_hi, v_up)
        toward = clip(torch.where(d_dot > v_up, v_up, v_down), r_lo, r_hi)
        empty = lo > hi
        vd_lo, vd_hi = torch.where(empty, toward, lo), torch.where(empty, toward, hi)
        s_min, s_max, d_min, d_max = s + v_lo * dt, s + v_hi * dt, d + vd_lo * dt, d + vd_hi * dt
        return s_min + frac * (s_max - s_min), d_min + frac * (d_max - d_min)

    def features(state, act_next, val_next, v_s, v_d):
        s, d, s_dot, d_dot = state[0], state[1], state[2], state[3]
        rel = torch.where(val_next[:, None], act_next - torch.stack([s, d]), 0.0)
        x_ego = torch.stack([0.0 * s, d / D_SCALE, s_dot / V_SCALE, d_dot])[None]
        x_act = torch.cat([rel / torch.tensor([S_SCALE, D_SCALE]), torch.zeros(a, 2)], 1)
        off_s, off_d = (v_s - s) / (dt * V_SCALE), (v_d - d) / dt
        pad = torch.zeros(n_v, 3)
        x = torch.cat([x_ego, x_act, torch.cat([off_s[:, None], pad], 1),
                       torch.cat([off_d[:, None], pad], 1)])  # fmt: skip
        dist = torch.sqrt((rel**2).sum(-1) + 1e-12) / DIST_SCALE
        dist = torch.where(val_next, dist, 0.0)
        return x, dist, torch.abs(torch.diff(off_s)), torch.abs(torch.diff(off_d))

    def masked_softmax(logits, mask, dim):
        logits = torch.where(mask, logits, torch.finfo(logits.dtype).min)
        return torch.where(mask, torch.softmax(logits, dim), 0.0)

    def gat(w, i, h, dist, sp_s, sp_d, val_next):
        p = {k: w[f"gat{i}/{k}"] for k in ("ego", "actor", "vs", "vd", "bias", "c_edge")}
        f = width // n_h
        c = p["c_edge"]

        def heads(x):
            return x.reshape(*x.shape[:-1], n_h, f)

        def att(x):
            return F.leaky_relu(x, LEAKY_SLOPE)

        ego_dst, to_act, to_vs, to_vd, ego_root = torch.split(
            h[0] @ p["ego"], [n_h, width, width, width, width]
        )
        w_act, act_src, act_root = torch.split(h[1 : a + 1] @ p["actor"], [width, n_h, width], -1)
        alpha = masked_softmax(att(act_src + ego_dst + c[0] * dist[:, None]), val_next[:, None], 0)
        msg_ego = torch.einsum("ah,ahf->hf", alpha, heads(w_act)).reshape(-1)

        def chain(h_v, weight, rel, spacing):
            w_v, src, dst, root = torch.split(h_v @ weight, [width, n_h, n_h, width], -1)
            zw, zh, ze = torch.zeros(1, width), torch.zeros(1, n_h), torch.zeros(1)
            w_left, w_right = torch.cat([zw, w_v[:-1]]), torch.cat([w_v[1:], zw])
            src_left, src_right = torch.cat([zh, src[:-1]]), torch.cat([src[1:], zh])
            e_left, e_right = torch.cat([ze, spacing])[:, None], torch.cat([spacing, ze])[:, None]
            logits = torch.stack(
                [att(src_left + dst + c[rel] * e_left), att(src_right + dst + c[rel] * e_right)], 1
            )
            idx = torch.arange(n_v)
            mask = torch.stack([idx > 0, idx < n_v - 1], 1)[..., None]
            coef = masked_softmax(logits, mask, 1)
            msg = coef[:, 0, :, None] * heads(w_left) + coef[:, 1, :, None] * heads(w_right)
            return root + msg.reshape(n_v, width)

        b = p["bias"]
        vs, vd = h[a + 1 : a + 1 + n_v], h[a + 1 + n_v :]
        return torch.cat([
            (ego_root + msg_ego + b[0])[None],
            act_root + to_act + b[1],
            chain(vs, p["vs"], 4, sp_s) + to_vs + b[2],
            chain(vd, p["vd"], 5, sp_d) + to_vd + b[3],
        ])  # fmt: skip

    def net(w, x, dist, sp_s, sp_d, val_next, v_s, v_d):
        lifted = (x @ w["w_in"] + w["b_in"]).reshape(-1, 4, width)
        by_type = [lifted[:1, 0], lifted[1 : a + 1, 1], lifted[a + 1 : a + 1 + n_v, 2],
                   lifted[a + 1 + n_v :, 3]]  # fmt: skip
        h = F.elu(torch.cat(by_type))
        for i in range(cfg.model.layers):
            h = F.elu(gat(w, i, h, dist, sp_s, sp_d, val_next))
        pooled = torch.where(val_next[:, None], h[1 : a + 1], 0.0).sum(0)
        phi = torch.cat([h[0], pooled, h[a + 1 : a + 1 + n_v].reshape(-1),
                         h[a + 1 + n_v :].reshape(-1)])  # fmt: skip
        z = F.elu(phi @ w["mlp0/kernel"] + w["mlp0/bias"])
        z = (z @ w["mlp1/kernel"] + w["mlp1/bias"]).reshape(2, n_v)
        z = z - z.mean(-1, keepdim=True)
        z = cfg.model.logit_norm * z / torch.sqrt((z**2).mean(-1, keepdim=True) + 1.0)
        w_s, w_d = torch.softmax(z[0], 0), torch.softmax(z[1], 0)
        return torch.stack([w_s @ v_s, w_d @ v_d])

    def potentials(y, s_dot, s_dot_max, act_next, val_next):
        delta = torch.where(val_next[:, None], act_next - y, FAR)
        x = torch.abs(delta[:, 0]) - pr["reach"]
        gap = 0.5 * (x + torch.sqrt(x**2 + GAP_SOFTNESS**2))
        u_long = pot.b1 / (pot.b2 * torch.abs(gap) + pot.eps1) ** 2
        u_lat = pot.b3 * u_long / (pot.b4 * torch.abs(delta[:, 1]) + pot.eps1) ** 2
        u_o = torch.where(val_next, u_lat, 0.0).sum()
        exponent = s_dot_max / torch.clamp(s_dot, min=pot.speed_floor)
        return u_o, pot.c1 * (pot.c2 / (u_o + pot.eps2)) ** exponent

    def step(w, state, act, spd, val, act_next, val_next):
        c = constraints(state[:2], act, spd, val)
        v_s, v_d = virtual_nodes(state, c)
        x, dist, sp_s, sp_d = features(state, act_next, val_next, v_s, v_d)
        y = net(w, x, dist, sp_s, sp_d, val_next, v_s, v_d)
        vel = (y - state[:2]) / dt
        acc = (vel - state[2:4]) / dt
        u_o, u_v = potentials(y, vel[0], c[2], act_next, val_next)
        jerk2 = (((acc - state[4:]) / dt) ** 2).sum()
        return torch.cat([y, vel, acc]), u_o + u_v + cfg.comfort * jerk2

    def objective(w, step=step):
        """The loss of the rollout; ``step`` may be ``torch.compile(step)``."""
        state, total = pr["state0"], 0.0
        for k in range(cfg.horizon):
            state, cost = step(w, state, pr["actors"][k], pr["speed"][k], pr["valid"][k],
                               pr["actors"][k + 1], pr["valid"][k + 1])  # fmt: skip
            total = total + cost
        return total

    objective.step = step
    return objective


def median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--seed", type=int, default=7, help="SUMO seed of the scenarios (medium)")
    ap.add_argument("--n", type=int, default=3, help="scenarios checked and timed at batch 1")
    ap.add_argument("--batch", type=int, default=30, help="stgjax's batch for the per-plan time")
    ap.add_argument("--no-compile", action="store_true", help="skip torch.compile")
    args = ap.parse_args(argv)
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        jax.config.update("jax_num_cpu_devices", 2)
    try:
        import torch
    except ImportError:
        print("this script needs PyTorch: pip install torch", file=sys.stderr)
        return 2
    import flax.traverse_util

    import stgjax.scenarios
    from stgjax.core import objective

    cfg = stgjax.PlannerConfig()
    o = cfg.optimiser
    batch = stgjax.scenarios.traffic("medium", max(args.n, args.batch), seed=args.seed)
    print(f"torch {torch.__version__} ({torch.get_num_threads()} threads), jax {jax.__version__}, "
          f"{os.cpu_count()} CPUs; SUMO medium density, seed {args.seed}\n")  # fmt: skip
    print("| scenario | loss stgjax | loss torch | gradient rel. error | steps "
          "| stgjax value+grad [ms] | torch eager [ms] | torch.compile [ms] "
          "| stgjax plan [ms] | torch plan, eager [ms] |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    ratios = {"step_eager": [], "step_compiled": [], "plan": []}
    eager_s = []
    compile_s = None
    vg = jax.jit(objective.loss_and_grad, static_argnums=2)  # one compile for every scenario
    for i in range(args.n):
        sc = stgjax.index(batch, i).replace(meta=())
        params, _ = stgjax.init(sc, cfg, jax.random.key(0))
        loss_j, grads_j = jax.block_until_ready(vg(params, sc, cfg))
        t_jax = median_s(lambda p=params, sc=sc: jax.block_until_ready(vg(p, sc, cfg)), 20)

        objective = make_objective(torch_problem(sc, cfg), cfg)
        w = torch_params(params)

        def torch_vg(w=w, objective=objective):
            loss = objective(w)
            return loss, torch.autograd.grad(loss, list(w.values()))

        loss_t, grads_t = torch_vg()
        flat_j = flax.traverse_util.flatten_dict(grads_j["params"], sep="/")
        g_j = np.concatenate([np.ravel(flat_j[k]) for k in w])
        g_t = np.concatenate([g.detach().numpy().ravel() for g in grads_t])
        rel = float(np.linalg.norm(g_j - g_t) / np.linalg.norm(g_j))
        t_eager = median_s(torch_vg, 5)
        t_comp = float("nan")
        if not args.no_compile:
            compiled_step = torch.compile(objective.step)

            def compiled_vg(w=w, objective=objective, compiled_step=compiled_step):
                loss = objective(w, compiled_step)
                return loss, torch.autograd.grad(loss, list(w.values()))

            t0 = time.perf_counter()
            compiled_vg()
            compile_s = compile_s or time.perf_counter() - t0
            t_comp = median_s(compiled_vg, 5)

        plan = jax.block_until_ready(stgjax.plan(sc, cfg))
        steps = int(plan.steps)
        t_plan = median_s(lambda sc=sc: jax.block_until_ready(stgjax.plan(sc, cfg).positions), 3)

        def torch_plan(params=params, objective=objective, steps=steps):
            wp = torch_params(params)
            opt = torch.optim.Adam(list(wp.values()), lr=o.learning_rate)
            for _ in range(steps):
                opt.zero_grad()
                objective(wp).backward()
                torch.nn.utils.clip_grad_norm_(list(wp.values()), o.clip_norm)
                opt.step()

        t_torch_plan = median_s(torch_plan, 1)
        eager_s.append(t_eager)
        ratios["step_eager"].append(t_eager / t_jax)
        ratios["step_compiled"].append(t_comp / t_jax)
        ratios["plan"].append(t_torch_plan / t_plan)
        print(f"| {i} | {float(loss_j):.4f} | {float(loss_t.detach()):.4f} | {rel:.1e} | {steps} "
              f"| {1e3 * t_jax:.1f} | {1e3 * t_eager:.1f} | {1e3 * t_comp:.1f} "
              f"| {1e3 * t_plan:.0f} | {1e3 * t_torch_plan:.0f} |", flush=True)  # fmt: skip

    from stgjax.core import parallel

    many = jax.tree.map(lambda x: x[: args.batch], batch.replace(meta=()))
    fn, fargs, finish = parallel.prepare(many, cfg, jax.random.key(0), None, "map")
    compiled = fn.lower(*fargs).compile()
    t0 = time.perf_counter()
    plans = jax.block_until_ready(finish(compiled(*fargs)))
    per_plan = (time.perf_counter() - t0) / args.batch
    mean_steps = float(np.mean(np.asarray(plans.steps)))
    torch_per_step = float(np.median(eager_s))
    print(f"\nstgjax: {1e3 * per_plan:.0f} ms per plan inside a batch of {args.batch} "
          f"({jax.device_count()} devices, {mean_steps:.1f} steps per plan)")  # fmt: skip
    print(f"torch eager / stgjax, value+grad: {np.median(ratios['step_eager']):.1f}x; "
          f"plan at batch 1: {np.median(ratios['plan']):.1f}x; "
          f"against stgjax's per-plan time in the batch: "
          f"{torch_per_step * mean_steps / per_plan:.1f}x")  # fmt: skip
    if compile_s is not None:
        print(f"torch.compile / stgjax, value+grad: {np.median(ratios['step_compiled']):.1f}x "
              f"(first call, compile included: {compile_s:.0f} s)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
