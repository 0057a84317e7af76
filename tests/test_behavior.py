"""Routine 1 (paper appendix), every branch of both tasks, against hand-worked values."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stgjax.core import behavior
from stgjax.core.types import DTT, FSPS, Limits

LIM = Limits.create(v_max=25.0, v_min=5.0, v_rec=15.0, a_max_long=2.0, a_max_lat=1.0, s_safe=10.0)
FAR = 100.0
routine = jax.jit(functools.partial(behavior.routine1, rule="paper"))


def run(s_lead, s_rear, v_lead, v_rear, task):
    c = routine(s_lead, s_rear, v_lead, v_rear, LIM, jnp.int32(task))
    return {k: float(v) for k, v in vars(c).items()}


# (s_lead, s_rear, v_lead, v_rear, task) -> dec, acc, s_dot_max, s_dot_min, d_ddot_max, v_rec
CASES = {
    "lines 1-6: nobody close": ((FAR, FAR, 20, 20, DTT), (2, 2, 25, 5, 1, 15)),
    "lines 7-9: lead close (DTT)": ((5, FAR, 12, 0, DTT), (4, 2, 12, 5, 1, 15)),
    "lines 10-11: lead close (FSPS)": ((5, FAR, 12, 0, FSPS), (4, 2, 12, 5, 1, 12)),
    "lines 12-14: rear close (DTT)": ((FAR, 5, 0, 18, DTT), (2, 4, 25, 18, 1, 15)),
    "lines 15-16: rear close, v_rec < v_rear (FSPS)": (
        (FAR, 5, 0, 18, FSPS),
        (2, 4, 25, 18, 1, 18),
    ),
    "line 15 false: v_rec >= v_rear (FSPS)": ((FAR, 5, 0, 10, FSPS), (2, 4, 25, 10, 1, 15)),
    "lines 17-20: both close, rear faster": ((5, 5, 12, 18, DTT), (4, 4, 18, 18, 2, 15)),
    "line 19 false: both close, lead faster": ((5, 5, 20, 8, DTT), (4, 4, 20, 8, 2, 15)),
    "both close (FSPS)": ((5, 5, 12, 18, FSPS), (4, 4, 18, 18, 2, 18)),
    "exactly s_safe is not inside": ((10, 10, 12, 18, DTT), (2, 2, 25, 5, 1, 15)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_routine1_branches(name):
    args, want = CASES[name]
    got = run(*args)
    keys = ["s_ddot_dec_max", "s_ddot_acc_max", "s_dot_max", "s_dot_min", "d_ddot_max", "v_rec"]
    np.testing.assert_allclose([got[k] for k in keys], want, rtol=1e-6, err_msg=name)


def test_speed_window_per_task():
    dtt = behavior.routine1(5.0, FAR, 12.0, 0.0, LIM, jnp.int32(DTT), rule="paper")
    assert [float(x) for x in behavior.speed_window(dtt, jnp.int32(DTT))] == [5.0, 12.0]
    fsps = behavior.routine1(FAR, FAR, 0.0, 0.0, LIM, jnp.int32(FSPS), rule="paper")
    # FSPS drives at most v_rec = 15
    assert [float(x) for x in behavior.speed_window(fsps, jnp.int32(FSPS))] == [5.0, 15.0]


def test_lead_and_rear_detection():
    # a lead overlaps the ego's width plus the 0.6 m lateral margin: |dd| < 1.8 + 0.6
    ego = jnp.array([100.0, 0.2])
    actors = jnp.array(
        [
            [120.0, 0.0],  # lead candidate, gap 20 - 4.5 = 15.5
            [110.0, 2.3],  # nearer, |dd| = 2.1 < 2.4: the lead, gap 5.5
            [105.0, 2.9],  # |dd| = 2.7: the next lane, ignored
            [101.0, 0.0],  # empty slot: ignored
            [90.0, -0.5],  # rear, gap 10 - 4.5 = 5.5
            [70.0, 0.0],  # further behind
        ]
    )
    speed = jnp.array([20.0, 15.0, 30.0, 0.0, 18.0, 10.0])
    valid = jnp.array([True, True, True, False, True, True])
    sizes = jnp.tile(jnp.array([4.5, 1.8]), (6, 1))
    s_lead, v_lead, s_rear, v_rear = jax.jit(behavior.lead_and_rear)(
        ego, jnp.array([4.5, 1.8]), actors, speed, valid, sizes
    )
    np.testing.assert_allclose([s_lead, v_lead, s_rear, v_rear], [5.5, 15.0, 5.5, 18.0], rtol=1e-6)


def test_no_actor_gives_far_gap():
    out = behavior.lead_and_rear(
        jnp.zeros(2),
        jnp.array([4.5, 1.8]),
        jnp.zeros((3, 2)),
        jnp.zeros(3),
        jnp.zeros(3, bool),
        jnp.tile(jnp.array([4.5, 1.8]), (3, 1)),
    )
    assert float(out[0]) == behavior.NO_ACTOR_GAP and float(out[2]) == behavior.NO_ACTOR_GAP


def test_the_drive_caps_the_doubled_acceleration_at_speed():
    # power 84 m^2/s^3 (the BMW 320i's a_max v_switch): at 25 m/s at most
    # 84 / 25 = 3.36 m/s^2, so Routine 1's doubled 2 * 3 = 6 (a follower inside
    # the safety gap, line 13) becomes 3.36 and the comfort 3 stays (by hand)
    lim = Limits.create(a_max_long=3.0, accel_power=84.0)
    kw = dict(rule="paper", v_ego=25.0)
    rear = behavior.routine1(FAR, 5.0, 0.0, 25.0, lim, jnp.int32(DTT), **kw)
    np.testing.assert_allclose(rear.s_ddot_acc_max, 3.36, rtol=1e-6)
    free = behavior.routine1(FAR, FAR, 0.0, 0.0, lim, jnp.int32(DTT), **kw)
    np.testing.assert_allclose(free.s_ddot_acc_max, 3.0, rtol=1e-6)
    # without a bound (the default) the doubling stands
    unbounded = Limits.create(a_max_long=3.0)
    rear = behavior.routine1(FAR, 5.0, 0.0, 25.0, unbounded, jnp.int32(DTT), **kw)
    np.testing.assert_allclose(rear.s_ddot_acc_max, 6.0, rtol=1e-6)
