"""Sharding over forced host devices and over ``jax.distributed`` processes: the same
plans as one device (a file of its own, so that a second test worker runs it beside the
bench's end-to-end runs)."""

import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import SMALL, traffic_scenario

import stgjax

# conftest's XLA flags, and two host devices
FORCE_TWO = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"

SHARD_SCRIPT = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {tests!r})
    import jax, numpy as np, stgjax
    from conftest import SMALL, traffic_scenario
    assert len(jax.devices()) == 2, jax.devices()
    batch = stgjax.stack([traffic_scenario(s) for s in range(60, 65)])  # 5: padded to 6
    one = stgjax.plan_batch(batch, SMALL, devices=1)
    two = stgjax.plan_batch(batch, SMALL, devices=2)
    np.testing.assert_allclose(one.positions, two.positions, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(one.feasible, two.feasible)
    print("ok")
    """
)


@pytest.mark.slow
def test_two_forced_host_devices_give_the_same_plans():
    env = dict(os.environ, XLA_FLAGS=FORCE_TWO)
    script = SHARD_SCRIPT.format(tests=str(Path(__file__).parent))
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=900
    )
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-3000:]


DIST_SCRIPT = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {tests!r})
    import jax
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize("127.0.0.1:{port}", num_processes=2, process_id={pid})
    import numpy as np, stgjax
    from conftest import SMALL, traffic_scenario
    assert jax.process_count() == 2 and len(jax.devices()) == 4, jax.devices()
    batch = stgjax.stack([traffic_scenario(s) for s in range(60, 65)])  # 5: padded to 8
    plans = stgjax.plan_batch(batch, SMALL, jax.random.key(3))
    np.savez({out!r}, positions=plans.positions, feasible=plans.feasible, loss=plans.loss)
    """
)


@pytest.mark.slow
def test_two_jax_distributed_processes_give_the_same_plans(tmp_path):
    # two processes of 2 forced host devices each: the 5 scenarios are split over
    # all 4 devices, and both processes receive all 5 plans
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, XLA_FLAGS=FORCE_TWO)
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-c",
                DIST_SCRIPT.format(
                    tests=str(Path(__file__).parent),
                    port=port,
                    pid=pid,
                    out=str(tmp_path / f"p{pid}.npz"),
                ),
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for pid in (0, 1)
    ]
    for p in procs:
        _, err = p.communicate(timeout=900)
        assert p.returncode == 0, err[-3000:]
    batch = stgjax.stack([traffic_scenario(s) for s in range(60, 65)])
    ref = stgjax.plan_batch(batch, SMALL, jax.random.key(3), devices=1)
    for pid in (0, 1):
        got = np.load(tmp_path / f"p{pid}.npz")
        np.testing.assert_allclose(got["positions"], ref.positions, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(got["feasible"], ref.feasible)
        np.testing.assert_allclose(got["loss"], ref.loss, rtol=1e-5)
