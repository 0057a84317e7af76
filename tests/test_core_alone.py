"""The core installs and runs without SUMO or any extra: ``import stgjax``,
``make_scenario``, ``plan`` and ``evaluate`` in a process where the extras'
packages cannot be imported."""

import subprocess
import sys
import textwrap

import pytest

# scipy is not here: jax itself depends on it
EXTRAS = ("libsumo", "sumolib", "traci", "highway_env", "gymnasium", "matplotlib", "tqdm")


def _blocked(code: str) -> subprocess.CompletedProcess:
    """Runs ``code`` in a fresh interpreter in which every package of ``EXTRAS``
    raises ImportError, as in a venv with only the core dependencies."""
    guard = textwrap.dedent(
        f"""
        import importlib.abc, sys
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in {EXTRAS!r}:
                    raise ImportError(f"{{name}} is an extra's, not the core's")
        sys.meta_path.insert(0, Block())
        """
    )
    return subprocess.run(
        [sys.executable, "-c", guard + textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_the_block_works():
    # the guard itself: an extra's import fails in the child
    out = _blocked("import matplotlib")
    assert out.returncode != 0 and "an extra's, not the core's" in out.stderr


def test_plan_and_evaluate_without_sumo_or_extras():
    out = _blocked(
        """
        import jax, numpy as np
        import stgjax
        from stgjax.baselines import mfp_plan
        from stgjax.worlds import replay, scores
        cfg = stgjax.PlannerConfig().replace(iters=3)
        # a car 30 m ahead at 10 m/s in the ego's lane, the ego at 15 m/s
        t = np.arange(51) * 0.1
        actors = np.stack([30.0 + 10.0 * t, 0.0 * t], -1)[:, None]
        sc = stgjax.make_scenario([0.0, 0.0, 15.0, 0.0], actors)
        p = stgjax.plan(sc, cfg, jax.random.key(0))
        m = stgjax.evaluate(p.positions, sc, cfg)
        ref = mfp_plan(sc, cfg)
        loaded = sorted(k for k in sys.modules if k.split(".")[0] in EXTRAS)
        print(p.positions.shape, bool(np.isfinite(float(m.risk))), bool(ref.found), loaded)
        """.replace("EXTRAS", repr(EXTRAS))
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["(51,", "2)", "True", "True", "[]"], out.stdout


@pytest.mark.parametrize(
    "module, extra",
    [
        ("stgjax.scenarios", "sumo"),
        ("stgjax.worlds.sumo_drive", "sumo"),
        ("stgjax.viz", "plot"),
        ("stgjax.commonroad", "commonroad"),
    ],
)
def test_an_extras_module_says_which_extra(module, extra):
    out = _blocked(f"import {module}")
    assert out.returncode != 0
    assert f'pip install -e ".[{extra}]"' in out.stderr, out.stderr[-2000:]
