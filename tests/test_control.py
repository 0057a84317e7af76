"""The receding-horizon controller (``stgjax.core.control``): the fail-safe checked at
every step, its state a pytree, and the scene builder for live worlds."""

import dataclasses

import jax
import numpy as np
import pytest
from conftest import SMALL, T

import stgjax
from stgjax.core import control, failsafe, predict, scenes
from stgjax.worlds import base

DT, N = 0.1, SMALL.horizon
LENGTH = 4.5  # make_scenario's default car length [m]


def _keep_speed(scene):
    """A planner that keeps the ego's speed and lateral offset."""
    s0, d0, v0, _ = np.asarray(scene.ego, np.float64)
    return np.stack([s0 + v0 * T, np.full_like(T, d0)], -1)


@dataclasses.dataclass
class LeadBrakes:
    """A ``control.World`` of one lead in the ego's lane, scripted: it drives at
    20 m/s and brakes at 8 m/s^2 to a stop from step ``at``; the scene predicts
    it at constant velocity (as a live simulator's observation would)."""

    s: np.ndarray  # (K,) the lead's centre at each step [m]
    v: np.ndarray  # (K,) its speed [m/s]
    k: int = 0

    @classmethod
    def create(cls, s0: float, at: int, steps: int = 40) -> "LeadBrakes":
        v = np.maximum(20.0 - 8.0 * DT * np.maximum(np.arange(steps) - at, 0), 0.0)
        s = s0 + np.concatenate([[0.0], np.cumsum(DT * (v[1:] + v[:-1]) / 2)])
        return cls(s, v)

    def scene(self, ego, ego_accel):
        actors, speed = self.s[self.k] + self.v[self.k] * T, np.full(N + 1, self.v[self.k])
        # SUMO-like: the ego's speed is the last step's mean
        positions = actors[:, None, None] * [1.0, 0.0]
        return stgjax.make_scenario(ego, positions, speed[:, None], instantaneous=False)

    def advance(self, command):
        self.k += 1
        return True


def _critical_by_hand(gap, v, v_lead):
    """Critical with default limits: inside the zero-response RSS distance
    (s_stop 3 m, a_brake = a_brake_lead = 8 m/s^2), or stopping behind the
    lead's stop, a standing ego's safe distance (3 + 3 * 0.5^2 / 2 + 1.5^2 / 16
    m) left, needs more than 2 * 3 m/s^2."""
    inside = gap < 3.0 + v**2 / 16 - v_lead**2 / 16
    hold = 3.0 + 0.375 + 1.5**2 / 16
    decel = v**2 / (2 * max(gap - hold + v_lead**2 / 16, 0.1))
    return inside or decel > 6.0, decel


def test_a_lead_braking_between_replans_is_met_at_the_next_step():
    world = LeadBrakes.create(s0=20.0 + LENGTH, at=2)  # 20 m apart
    ctrl = control.Controller(_keep_speed, SMALL, execute=10)
    trace = control.loop(world, ctrl, [0.0, 0.0, 20.0, 0.0], [0.0, 0.0], steps=12)
    first = trace.decisions[0]
    assert trace.steps[0] == 0 and first.feasible and not first.failsafe
    # the ego keeps 20 m/s until the first step the hand formula calls critical
    ego_s = 20.0 * DT * np.arange(12)
    flags = [_critical_by_hand(world.s[k] - ego_s[k] - LENGTH, 20.0, world.v[k]) for k in range(12)]
    k_star = next(k for k, (crit, _) in enumerate(flags) if crit)
    assert 2 < k_star < 10  # between two replans
    assert list(trace.steps[:2]) == [0, k_star]
    met = trace.decisions[1]
    assert met.critical and met.failsafe and not met.feasible
    # the fail-safe brakes from that step at the stopping deceleration, clipped to
    # [3, 8]: the step's speed is 20 - a dt, and the next step brakes from it
    a = np.clip(flags[k_star][1], 3.0, 8.0)
    want = ego_s[k_star] + (20.0 - a * DT) * DT
    np.testing.assert_allclose(trace.commands[k_star].target, [want, 0.0], atol=1e-3)
    np.testing.assert_allclose(trace.commands[k_star].velocity[0], 20.0 - a * DT, atol=1e-3)
    # still critical next step: braking goes on from the reached speed, at least as hard
    then = trace.commands[k_star + 1]
    assert trace.steps[2] == k_star + 1 and then.critical
    assert then.velocity[0] <= 20.0 - 2 * a * DT + 1e-3


def test_without_a_critical_step_the_controller_replans_every_execute_steps():
    world = LeadBrakes.create(s0=80.0, at=1000)  # the lead never brakes
    ctrl = control.Controller(_keep_speed, SMALL, execute=4)
    trace = control.loop(world, ctrl, [0.0, 0.0, 20.0, 0.0], [0.0, 0.0], steps=10)
    assert list(trace.steps) == [0, 4, 8] and not trace.field("failsafe").any()
    targets = np.asarray([c.target for c in trace.commands])
    np.testing.assert_allclose(targets[:, 0], 2.0 * np.arange(1, 11), atol=1e-4)


def test_the_controller_state_is_a_pytree_and_a_step_is_pure():
    ctrl = control.Controller(_keep_speed, SMALL, execute=5)
    scene = LeadBrakes.create(s0=80.0, at=1000).scene([0.0, 0.0, 20.0, 0.0], [0.0, 0.0])
    state = ctrl.init(3)
    one, a = ctrl.step(state, scene)
    two, b = ctrl.step(state, scene)  # the same state again: the same answer
    np.testing.assert_array_equal(a.target, b.target)
    assert one.age == two.age == 1 and state.age == 0 and state.plan is None
    leaves = jax.tree.leaves(one)
    assert any(x.shape == (N + 1, 2) for x in leaves)  # the plan is a leaf
    flat, tree = jax.tree.flatten(one)
    again = jax.tree.unflatten(tree, flat)
    moved = scene.replace(ego=scene.ego.at[:2].set(one.plan[1]))  # the ego where it was sent
    _, c = ctrl.step(again, moved)
    np.testing.assert_allclose(c.target, one.plan[2], atol=1e-5)  # the plan's next step


def test_controller_arguments_are_named():
    with pytest.raises(ValueError, match="planner="):
        control.Controller("SL2015")
    with pytest.raises(ValueError, match="Controller.execute"):
        control.Controller("MFP", SMALL, execute=0)
    with pytest.raises(ValueError, match="exceeds the horizon"):
        control.Controller("MFP", SMALL, execute=N + 1)


def test_scene_at_keeps_the_nearest_actors_and_names_bad_input():
    template = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    a = template.max_actors
    rng = np.random.default_rng(0)
    n = a + 5
    sd = np.stack([rng.uniform(-200, 200, n), rng.choice([-3.2, 0.0, 3.2], n)], -1)
    speed, accel = rng.uniform(10, 20, n), np.zeros(n)
    size = np.tile([4.5, 1.8], (n, 1))
    # a stopped plan's round-off: -1e-7 m/s is taken as standing
    sc = scenes.scene_at(template, [5.0, 0.0, -1e-7, 0.0], [0, 0], sd, speed, accel, size)
    assert float(sc.ego[2]) == 0.0
    nearest = np.sort(np.abs(sd[:, 0] - 5.0))[:a]
    kept = np.sort(np.abs(np.asarray(sc.actors[0, :, 0]) - 5.0))
    np.testing.assert_allclose(kept, nearest, atol=1e-4)
    assert bool(np.asarray(sc.actor_valid).all())
    # constant velocity by default: s(t) = s0 + v t
    np.testing.assert_allclose(
        np.asarray(sc.actors[-1, :, 0] - sc.actors[0, :, 0]),
        np.asarray(sc.actor_speed[0]) * N * DT,
        rtol=1e-4,
    )
    few = scenes.scene_at(
        template, [5.0, 0.0, 20.0, 0.0], [0, 0], sd[:3], speed[:3], accel[:3], size[:3]
    )
    assert int(np.asarray(few.actor_valid[0]).sum()) == 3
    empty = scenes.scene_at(
        template, [5.0, 0.0, 20.0, 0.0], [0, 0], np.zeros((0, 2)), [], [], np.zeros((0, 2))
    )
    assert not bool(np.asarray(empty.actor_valid).any())
    with pytest.raises(ValueError, match="speed has shape"):
        scenes.scene_at(template, [0, 0, 20, 0], [0, 0], sd, speed[:-1], accel, size)
    with pytest.raises(ValueError, match="ego has shape"):
        scenes.scene_at(template, [0, 0, 20], [0, 0], sd, speed, accel, size)
    with pytest.raises(ValueError, match="must return"):
        scenes.scene_at(
            template, [0, 0, 20, 0], [0, 0], sd, speed, accel, size, lambda *a: np.zeros((3, 2))
        )
    braking = scenes.scene_at(
        template, [0, 0, 20, 0], [0, 0], sd[:1], [10.0], [0.0], size[:1], predict.braking(8.0)
    )
    # 10 m/s braking at 8 m/s^2 stops 10^2 / 16 m on
    np.testing.assert_allclose(
        float(braking.actors[-1, 0, 0] - braking.actors[0, 0, 0]), 6.25, atol=1e-4
    )


def test_scene_at_holds_the_lateral_speed_and_names_bad_input():
    template = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    sd, size = np.array([[10.0, -3.2], [-20.0, 3.2]]), np.tile([4.5, 1.8], (2, 1))  # nearest first
    speed, accel, lateral = np.array([15.0, 18.0]), np.zeros(2), np.array([1.0, -0.5])
    ego = [0.0, 0.0, 20.0, 0.0]
    sc = scenes.scene_at(
        template, ego, [0, 0], sd, speed, accel, size, lateral_speed=lateral, lateral_hold=2.0
    )
    # by hand: d(t) = d0 + v_lat min(t, 2 s); s at constant velocity as without it
    t = np.minimum(np.arange(N + 1) * DT, 2.0)[:, None]
    np.testing.assert_allclose(np.asarray(sc.actors[:, :2, 1]), sd[:, 1] + t * lateral, atol=1e-5)
    flat = scenes.scene_at(template, ego, [0, 0], sd, speed, accel, size)
    np.testing.assert_allclose(np.asarray(sc.actors[..., 0]), np.asarray(flat.actors[..., 0]))
    np.testing.assert_allclose(np.asarray(sc.actor_speed), np.asarray(flat.actor_speed))
    none = scenes.scene_at(
        template, ego, [0, 0], sd, speed, accel, size, lateral_speed=lateral, lateral_hold=0.0
    )
    np.testing.assert_array_equal(np.asarray(none.actors), np.asarray(flat.actors))
    with pytest.raises(ValueError, match="lateral_speed has shape"):
        scenes.scene_at(template, ego, [0, 0], sd, speed, accel, size, lateral_speed=[1.0])
    with pytest.raises(ValueError, match="lateral_hold=-1"):
        scenes.scene_at(template, ego, [0, 0], sd, speed, accel, size, lateral_hold=-1.0)


def test_the_lateral_speed_is_the_change_of_d_over_the_window():
    def obs(k, ids, d):
        n = len(ids)
        sd = np.stack([np.full(n, 10.0 * k), d], -1)
        z = np.zeros(n)
        return base.Observation(np.zeros(2), 0.0, ids, sd, z, z, np.tile([4.5, 1.8], (n, 1)))

    w = base.ACCEL_WINDOW
    # "a" moves 0.08 m a step toward d = 0 (0.8 m/s); "b" appears at the last step
    seen = [obs(k, ["a"], np.array([-3.2 + 0.08 * k])) for k in range(w + 1)]
    now = obs(w + 1, ["a", "b"], np.array([-3.2 + 0.08 * (w + 1), 3.2]))
    seen.append(now)
    np.testing.assert_allclose(base.measured_lateral(seen, now, 0.1), [0.8, 0.0], atol=1e-9)
    # too short a history: no lateral speed yet
    np.testing.assert_array_equal(base.measured_lateral(seen[:w], seen[w - 1], 0.1), [0.0])


def test_a_car_moving_into_the_lane_is_a_lead_within_the_horizon():
    """A car one lane over (3.2 m), 10 m ahead, moving toward the ego at 1 m/s.
    By hand: it is a lead once |dd| < (1.8 + 1.8) / 2 + 0.6 = 2.4 m, after
    0.8 s: from step 9 on (at step 8, |dd| = 2.4 exactly, it is not)."""
    from stgjax.core import behavior, metrics

    template = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    sd, size = np.array([[14.5, -3.2]]), np.array([[4.5, 1.8]])
    ego = [0.0, 0.0, 20.0, 0.0]

    def scene(hold):
        return scenes.scene_at(
            template, ego, [0, 0], sd, [15.0], [0.0], size, lateral_speed=[1.0], lateral_hold=hold
        )

    def first_lead(sc):
        for k in range(N + 1):
            ego_k = np.array([20.0 * k * DT, 0.0])
            s_lead, *_ = behavior.lead_and_rear(
                ego_k, sc.ego_size, sc.actors[k], sc.actor_speed[k], sc.actor_valid[k],
                sc.actor_size,
            )  # fmt: skip
            if float(s_lead) < behavior.NO_ACTOR_GAP:
                return k
        return None

    moving, kept = scene(2.0), scene(0.0)
    assert first_lead(moving) == 9
    assert first_lead(kept) is None
    # keeping 20 m/s behind it breaks the safe distance only where it is predicted to cut in
    plan = jax.numpy.asarray(_keep_speed(moving), jax.numpy.float32)
    assert not bool(metrics.is_feasible(plan, moving, SMALL))
    assert bool(metrics.is_feasible(plan, kept, SMALL))


def test_a_car_predicted_to_move_into_the_lane_is_the_fail_safes_lead():
    """A car one lane over (3.2 m), 20 m ahead bumper to bumper at 15 m/s,
    moving toward the ego's lane at 1 m/s; the ego at 20 m/s. By hand (default limits, as in
    ``_critical_by_hand``): stopping behind its stop needs 20^2 / (2 (20 -
    3.515625 + 15^2 / 16)) = 6.548 m/s^2 > 2 * 3: critical. Kept in its lane,
    it is nobody's lead: the comfort 3 m/s^2, not critical."""
    template = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    sd, size = np.array([[24.5, -3.2]]), np.array([[4.5, 1.8]])

    def scene(hold):
        return scenes.scene_at(
            template,
            [0, 0, 20, 0],
            [0, 0],
            sd,
            [15.0],
            [0.0],
            size,
            lateral_speed=[1.0],
            lateral_hold=hold,
        )

    want = 400.0 / (2 * (20.0 - 3.515625 + 225.0 / 16))
    assert bool(failsafe.critical(scene(2.0)))
    np.testing.assert_allclose(float(failsafe.fail_safe_decel(scene(2.0))), want, rtol=1e-5)
    assert not bool(failsafe.critical(scene(0.0)))
    np.testing.assert_allclose(float(failsafe.fail_safe_decel(scene(0.0))), 3.0, rtol=1e-6)
