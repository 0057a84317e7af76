"""Shared scenario builders and a small planner config (one compile per session)."""

import os

# The tests compile many planner variants and run each briefly: with XLA's
# backend optimisation off they compile about a quarter faster (and run about
# twice as slow), measured on the 2-core development machine. Set before jax
# starts its backend; subprocesses that the tests start inherit it.
os.environ["XLA_FLAGS"] = " ".join(
    [os.environ.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0"]
).strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import stgjax  # noqa: E402

# No persistent compilation cache in the tests: writing and reading its entries
# (serialising executables) crashed worker processes that had compiled many
# programs. Each test file's compiled programs are dropped when it ends, so a
# worker's memory does not grow with the files it runs.


@pytest.fixture(autouse=True, scope="module")
def _drop_compiled_programs():
    yield
    jax.clear_caches()


N = 50
DT = 0.1
T = np.arange(N + 1) * DT

# Small but complete: every test that plans shares this config, so it compiles once.
# One start, the key's draw, without the default's MFP start (test_optimiser plans
# with it).
# No position-space refinement (polish=0): it adds to every program's compile time;
# test_polish plans with it.
SMALL = stgjax.PlannerConfig(
    model=stgjax.ModelConfig(n_virtual=5, width=16, heads=2, mlp_hidden=32),
    optimiser=stgjax.OptimiserConfig(
        start="random", iters=15, learning_rate=1e-2, starts=1, pull=0.0, polish=0
    ),
)


def constant_speed_actors(s0, d, v):
    """(N+1, n, 2) centres and (N+1, n) speeds of actors driving at constant speed."""
    s0, d, v = (np.atleast_1d(np.asarray(x, float)) for x in (s0, d, v))
    s = s0[None] + v[None] * T[:, None]
    return np.stack([s, np.broadcast_to(d, s.shape)], -1), np.broadcast_to(v, s.shape).copy()


def traffic_scenario(seed, n_actors=None, **kw):
    """A random straight 3-lane scenario with constant-speed actors off the ego."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 20)) if n_actors is None else n_actors
    lane = rng.choice([-3.2, 0.0, 3.2], n)
    s0 = rng.uniform(-80, 120, n)
    s0 = np.where(np.abs(s0) < 15, s0 + 30 * np.sign(s0 + 1e-3), s0)
    v = rng.uniform(14, 22, n)
    actors, speed = constant_speed_actors(s0, lane, v)
    return stgjax.make_scenario([0.0, 0.0, rng.uniform(15, 22), 0.0], actors, speed, **kw)


@pytest.fixture
def small_cfg():
    return SMALL
