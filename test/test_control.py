"""Tests of the tracker's control law (core/online/control.py): eqs. 3, 6-8 and the states."""

from __future__ import annotations

import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from support.fixtures import make_delays
from skidsync_ros.core.online.control import (ARRIVED, MISSED_DEPARTURE, TRACKING,
                                              TrackingController, WAITING, saturate,
                                              tracking_error, trajectory_from_stamps)
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.trajectory import TimedTrajectory


def controller_for(points: list[list[float]], delay_steps: int = 4,
                   tolerance: float = 1.0) -> TrackingController:
    data = make_delays({'robot1': points, 'robot2': [[50.0, 50.0], [60.0, 50.0]]},
                       delay_steps=delay_steps)
    return TrackingController(data, 'robot1', tolerance)


def started(points: list[list[float]], start: float = 10.0, delay_steps: int = 4,
            tolerance: float = 1.0) -> TrackingController:
    controller = controller_for(points, delay_steps, tolerance)
    controller.set_reference(controller._data.trajectories['robot1'], start)
    return controller


# ---------------------------------------------------------------- error (eqs. 6-7)

def test_error_on_axis_aligned_segment() -> None:
    controller = started([[0.0, 0.0], [4.0, 0.0]], start=10.0)
    assert controller.step(10.0, (0.0, 0.0, 0.0)).state == TRACKING
    out = controller.step(12.0, (0.3, 0.1, 0.2))      # tau = 2 s: reference at (0.4, 0)
    assert out.state == TRACKING
    assert out.error == pytest.approx((-0.1, 0.1, 0.2), abs=1e-12)
    assert out.segment == 0
    assert out.progress_lag == pytest.approx(0.1, abs=1e-12)
    assert out.tau == pytest.approx(2.0)


def test_error_on_non_axis_aligned_segment() -> None:
    # Heading atan2(4, 3): cos = 0.6, sin = 0.8. At tau = 5 s the reference is 1 m along,
    # at (1.6, 2.8). Offset (0.1, -0.2) in the world: ex = 0.6*0.1 + 0.8*(-0.2) = -0.10,
    # ey = -0.8*0.1 + 0.6*(-0.2) = -0.20.
    controller = started([[1.0, 2.0], [4.0, 6.0]], start=4.5)
    heading = math.atan2(4.0, 3.0)
    controller.step(4.5, (1.0, 2.0, heading))
    out = controller.step(9.5, (1.7, 2.6, heading + 0.3 + 2.0 * math.pi))
    assert out.error == pytest.approx((-0.10, -0.20, 0.3), abs=1e-12)


def test_error_after_a_corner_uses_the_new_segment_frame() -> None:
    # (0,0) -> (2,0) -> (2,2): waypoint 1 at t = 10 s, heading blend over [5, 15] s. At
    # tau = 16 s the reference is (2, 1.2) heading +90 deg. World offset (0.1, 0.1) gives
    # ex = 0.1, ey = -0.1.
    controller = started([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]], start=-15.5)
    controller.step(-15.5, (0.0, 0.0, 0.0))
    out = controller.step(0.5, (2.1, 1.3, math.pi / 2.0 - 0.1))
    assert out.segment == 1
    assert out.error == pytest.approx((0.1, -0.1, -0.1), abs=1e-12)


def test_error_at_a_corner_uses_the_blended_heading() -> None:
    # Same corner: the heading turns at pi/20 rad/s over [5, 15] s, so it is pi/4 at the
    # waypoint (tau = 10 s, reference (2, 0), segment 1) and pi/8 at tau = 7.5 s
    # (reference (1.5, 0), segment 0). World offset (0.1, -0.1) at pi/4:
    # ex = (0.1 - 0.1) / sqrt 2 = 0, ey = (-0.1 - 0.1) / sqrt 2.
    controller = started([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]], start=0.0)
    controller.step(0.0, (0.0, 0.0, 0.0))
    out = controller.step(10.0, (2.1, -0.1, math.pi / 4.0 + 0.05))
    assert out.segment == 1
    assert out.error == pytest.approx((0.0, -0.2 / math.sqrt(2.0), 0.05), abs=1e-12)
    # World offset (0, 0.2) at pi/8: ex = 0.2 sin(pi/8), ey = 0.2 cos(pi/8).
    out = controller.step(7.5, (1.5, 0.2, 0.0))
    assert out.segment == 0
    assert out.error == pytest.approx((0.2 * math.sin(math.pi / 8.0),
                                       0.2 * math.cos(math.pi / 8.0), -math.pi / 8.0),
                                      abs=1e-12)
    # Outside the blend the heading is the segment's: at tau = 4.9 s it is 0.
    out = controller.step(4.9, (0.98, 0.1, 0.0))
    assert out.error == pytest.approx((0.0, 0.1, 0.0), abs=1e-12)


@settings(derandomize=True, max_examples=100, deadline=None)
@given(heading=st.floats(-math.pi, math.pi), dx=st.floats(-1, 1), dy=st.floats(-1, 1),
       tau=st.floats(0.0, 40.0))
def test_error_rotates_back_to_the_world_offset(heading: float, dx: float, dy: float,
                                                tau: float) -> None:
    start = np.array([1.0, -2.0])
    goal = start + 10.0 * np.array([math.cos(heading), math.sin(heading)])
    trajectory = TimedTrajectory.from_waypoints(np.array([start, goal]), 0.2)
    reference, _, _ = trajectory.reference_at(tau)
    error, segment = tracking_error(trajectory, tau, (reference[0] + dx, reference[1] + dy,
                                                      heading))
    c, s = math.cos(heading), math.sin(heading)
    world = np.array([[c, -s], [s, c]]) @ error[:2]
    assert world == pytest.approx([dx, dy], abs=1e-9)
    assert abs(error[2]) < 1e-9 and segment == 0


# ---------------------------------------------------------------- du = K xi with history

def history_gain(delay_steps: int) -> np.ndarray:
    """Return the gain of dv = -ex + 0.5 dv_{k-1} and dw = -ey - 0.25 dw_{k-2}."""
    gain = np.zeros((2, 3 + 2 * delay_steps))
    gain[0, 0] = -1.0
    gain[0, 3] = 0.5
    gain[1, 1] = -1.0
    gain[1, 6] = -0.25
    return gain


def test_gain_acts_on_error_and_stored_commands() -> None:
    controller = started([[0.0, 0.0], [10.0, 0.0]], start=0.0, delay_steps=2)
    controller._gain = history_gain(2)
    # ex = -0.1, ey = 0.05; the history starts at the zero commands [-vD, 0]:
    # k=0: dv = 0.1 + 0.5 (-0.2) = 0,     dw = -0.05 - 0.25 * 0     = -0.05
    # k=1: dv = 0.1 + 0.5 * 0 = 0.1,      dw = -0.05 - 0.25 * 0     = -0.05
    # k=2: dv = 0.1 + 0.5 * 0.1 = 0.15,   dw = -0.05 - 0.25 (-0.05) = -0.0375
    # k=3: dv = 0.1 + 0.5 * 0.15 = 0.175, dw = -0.05 - 0.25 (-0.05) = -0.0375
    expected = [(0.2, -0.05), (0.3, -0.05), (0.35, -0.0375), (0.375, -0.0375)]
    for k, (v, w) in enumerate(expected):
        t = 0.1 * k
        out = controller.step(t, (0.2 * t - 0.1, 0.05, 0.0))   # ex = -0.1, ey = 0.05
        assert (out.v, out.w) == pytest.approx((v, w), abs=1e-12)
    # History holds the deviations from [vD, w_D] (w_D = 0 here), newest first.
    assert controller.history == pytest.approx(np.array([[0.175, -0.0375],
                                                         [0.15, -0.0375]]), abs=1e-12)


def test_history_at_departure_is_the_zero_commands() -> None:
    # Before departure the robot was sent u_hat = 0, i.e. du = [-vD, 0] in every slot.
    controller = started([[0.0, 0.0], [10.0, 0.0]], start=1.0, delay_steps=3)
    expected = np.array([[-0.2, 0.0]] * 3)
    assert controller.history == pytest.approx(expected, abs=0.0)
    assert controller.step(0.5, (0.0, 0.0, 0.0)).state == WAITING
    assert controller.history == pytest.approx(expected, abs=0.0)
    # A gain on the oldest stored command only: du = [0.5 dv_{k-3}, 0.25 dv_{k-3}].
    gain = np.zeros((2, 9))
    gain[0, 7] = 0.5
    gain[1, 7] = 0.25
    controller._gain = gain
    out = controller.step(1.0, (0.0, 0.0, 0.0))
    assert out.state == TRACKING
    assert (out.v, out.w) == pytest.approx((0.2 - 0.1, -0.05), abs=1e-12)
    assert controller.history == pytest.approx(np.array([[-0.1, -0.05], [-0.2, 0.0],
                                                         [-0.2, 0.0]]), abs=1e-12)
    # A new plan (and clearing it) restores the departure history.
    controller.set_reference(controller.trajectory, 5.0)
    assert controller.history == pytest.approx(expected, abs=0.0)
    controller.step(1.1, (0.0, 0.0, 0.0))
    controller.clear_reference()
    assert controller.history == pytest.approx(expected, abs=0.0)


# An arc: 5 s straight east, three 1 s chords turning 10 deg each, then 5 s straight at
# 30 deg. Each vertex blends over +-0.5 s, so the reference turns at 10 deg/s on
# [4.5, 7.5) s and not at all elsewhere.
ARC_RATE = math.radians(10.0)


def arc_points() -> list[list[float]]:
    points = [np.array([0.0, 0.0]), np.array([1.0, 0.0])]
    for heading_deg, length in ((10.0, 0.2), (20.0, 0.2), (30.0, 0.2), (30.0, 1.0)):
        heading = math.radians(heading_deg)
        points.append(points[-1] + length * np.array([math.cos(heading), math.sin(heading)]))
    return [p.tolist() for p in points]


def on_reference(controller: TrackingController, tau: float) -> tuple[float, float, float]:
    reference, heading, _ = controller.trajectory.reference_at(tau)
    return float(reference[0]), float(reference[1]), heading


def test_feed_forward_yaw_rate_on_an_arc() -> None:
    controller = started(arc_points(), start=0.0)
    controller._gain = np.zeros_like(controller._gain)     # u_hat = [vD, w_D] exactly
    controller.step(0.0, (0.0, 0.0, 0.0))
    for tau, rate in ((4.4, 0.0), (4.5, ARC_RATE), (5.0, ARC_RATE), (6.2, ARC_RATE),
                      (7.4, ARC_RATE), (7.5, 0.0), (9.0, 0.0)):
        out = controller.step(tau, on_reference(controller, tau))
        assert out.state == TRACKING
        assert (out.v, out.w) == pytest.approx((0.2, rate), abs=1e-12)
        assert out.error == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    # Blended heading: 15 deg in the middle of the second chord's blend (tau = 6 s).
    _, heading, segment = controller.trajectory.reference_at(6.0)
    assert heading == pytest.approx(math.radians(15.0), abs=1e-12) and segment == 2


def test_history_stores_the_deviation_from_the_feed_forward() -> None:
    # dv = -ex + 0.5 dv_{k-1}, dw = -ey - 0.25 dw_{k-2}, on the reference (e = 0). If the
    # history stored w instead of w - w_D, dw would become -0.25 w_D on the arc.
    controller = started(arc_points(), start=0.0, delay_steps=2)
    controller._gain = history_gain(2)
    controller.step(0.0, (0.0, 0.0, 0.0))                  # departure: dv = -0.1
    dv = -0.1
    for k in range(8):
        tau = 4.6 + 0.1 * k
        dv *= 0.5
        out = controller.step(tau, on_reference(controller, tau))
        assert (out.v, out.w) == pytest.approx((0.2 + dv, ARC_RATE), abs=1e-12)
    assert controller.history == pytest.approx(np.array([[dv, 0.0], [2.0 * dv, 0.0]]),
                                               abs=1e-12)


def test_history_is_not_rotated_when_the_heading_turns() -> None:
    controller = started([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]], start=9.8, delay_steps=2)
    assert controller.step(9.8, (0.0, 0.0, 0.0)).state == TRACKING
    assert controller.step(19.7, (1.85, -0.1, 0.9)).segment == 0
    before = controller.history[0].copy()
    assert np.all(np.abs(before) > 0.01)
    out = controller.step(19.8, (1.9, -0.1, 0.9))
    assert out.state == TRACKING and out.segment == 1
    assert controller.history[1] == pytest.approx(before, abs=0.0)


def test_saturation_and_applied_commands_stored() -> None:
    controller = started([[0.0, 0.0], [10.0, 0.0]], start=0.0, delay_steps=2)
    controller._gain = history_gain(2)
    out = controller.step(0.0, (-0.5, 0.0, 0.0))       # dv = 0.5: v = 0.7 -> 0.4
    assert out.v == pytest.approx(0.4)
    assert controller.history[0] == pytest.approx([0.2, 0.0])   # applied, not 0.5
    out = controller.step(0.1, (0.02 - 0.1, 0.0, 0.0))  # dv = 0.1 + 0.5 * 0.2
    assert out.v == pytest.approx(0.2 + 0.2)
    out = controller.step(0.2, (0.04 + 0.5, 2.0, 0.0))  # dv < -vD and dw << -w_max
    assert out.v == pytest.approx(0.0)
    assert out.w == pytest.approx(-math.radians(35.0))
    assert controller.history[0] == pytest.approx([-0.2, -math.radians(35.0)])


def test_saturate_box() -> None:
    assert saturate(0.5, 1.0, 0.0, 0.4, 0.6) == (0.4, 0.6)
    assert saturate(-0.1, -1.0, 0.0, 0.4, 0.6) == (0.0, -0.6)
    assert saturate(0.1, 0.2, 0.0, 0.4, 0.6) == (0.1, 0.2)


def test_motor_speeds_invert_eq_3() -> None:
    controller = started([[0.0, 0.0], [10.0, 0.0]], start=0.0)
    out = controller.step(1.0, (0.1, 0.2, -0.1))
    r, g = 0.08, 0.45
    drive = np.array([[r / 2, r / 2], [r / g, -r / g]])
    assert drive @ np.array(out.motor_speeds) == pytest.approx([out.v, out.w], abs=1e-12)
    assert out.w != 0.0 and out.motor_speeds[0] != out.motor_speeds[1]


# ---------------------------------------------------------------- states

def test_no_plan_holds_still() -> None:
    controller = controller_for([[0.0, 0.0], [4.0, 0.0]])
    out = controller.step(3.0, (0.0, 0.0, 0.0))
    assert out.state == WAITING and (out.v, out.w) == (0.0, 0.0)
    assert out.segment == -1 and math.isnan(out.tube_level) and not out.has_reference
    assert out.motor_speeds == (0.0, 0.0)


def test_waiting_before_start_then_tracking_then_arrived() -> None:
    controller = started([[0.0, 0.0], [0.4, 0.0]], start=10.0)   # duration 2 s
    out = controller.step(9.9, (0.0, 0.0, 0.0))
    assert out.state == WAITING and (out.v, out.w) == (0.0, 0.0)
    assert out.has_reference and out.error == pytest.approx((0.0, 0.0, 0.0))
    out = controller.step(10.0, (0.0, 0.0, 0.0))
    assert out.state == TRACKING and out.v == pytest.approx(0.2)
    out = controller.step(11.9, (0.38, 0.0, 0.0))
    assert out.state == TRACKING
    out = controller.step(12.0, (0.39, 0.0, 0.0))
    assert out.state == ARRIVED and (out.v, out.w) == (0.0, 0.0)
    assert out.progress_lag == pytest.approx(0.01)
    assert controller.step(20.0, (0.39, 0.0, 0.0)).state == ARRIVED


def test_missed_departure_when_first_step_is_too_late() -> None:
    controller = started([[0.0, 0.0], [4.0, 0.0]], start=10.0, tolerance=0.5)
    assert controller.step(9.9, (0.0, 0.0, 0.0)).state == WAITING
    out = controller.step(10.6, (0.0, 0.0, 0.0))       # odometry gap over the start
    assert out.state == MISSED_DEPARTURE and (out.v, out.w) == (0.0, 0.0)
    assert out.progress_lag == pytest.approx(0.12)      # the timed reference moved on
    assert controller.step(10.7, (0.0, 0.0, 0.0)).state == MISSED_DEPARTURE
    controller.set_reference(controller.trajectory, 20.0)
    assert controller.step(10.8, (0.0, 0.0, 0.0)).state == WAITING
    assert controller.step(20.05, (0.0, 0.0, 0.0)).state == TRACKING
    assert controller.step(30.0, (0.0, 0.0, 0.0)).state == TRACKING   # late steps later: fine


def test_departure_at_the_tolerance_is_allowed() -> None:
    controller = started([[0.0, 0.0], [4.0, 0.0]], start=10.0, tolerance=0.5)
    assert controller.step(10.5, (0.0, 0.0, 0.0)).state == TRACKING
    strict = started([[0.0, 0.0], [4.0, 0.0]], start=10.0, tolerance=0.0)
    assert strict.step(10.01, (0.0, 0.0, 0.0)).state == MISSED_DEPARTURE


def test_clear_reference_returns_to_waiting() -> None:
    controller = started([[0.0, 0.0], [4.0, 0.0]], start=0.0)
    assert controller.step(0.0, (0.0, 0.0, 0.0)).state == TRACKING
    controller.clear_reference()
    assert controller.step(0.1, (0.0, 0.0, 0.0)).state == WAITING
    assert controller.trajectory is None and math.isnan(controller.start_time)


# ---------------------------------------------------------------- tube level

def test_tube_level_normalised_by_the_level_schedule() -> None:
    controller = started([[0.0, 0.0], [10.0, 0.0]], start=0.0, delay_steps=1)
    controller._data.tube_levels['robot1'] = np.array([[0.0, 1.0], [5.0, 4.0]])
    # P = diag(25, 11.1, 4, 25, 25): e = (-0.1, 0.15, 0.25) gives 0.25 + 0.25 + 0.25, and
    # the departure history [-vD, 0] adds 25 * 0.2^2 = 1.
    out = controller.step(1.0, (0.2 - 0.1, 0.15, 0.25))
    assert out.tube_level == pytest.approx(1.75)
    # The stored command (dv, dw) = K xi replaces it: 25 dv^2 + 25 dw^2.
    dv, dw = out.v - 0.2, out.w
    out = controller.step(6.0, (1.2 - 0.1, 0.15, 0.25))
    assert out.tube_level == pytest.approx((0.75 + 25 * dv ** 2 + 25 * dw ** 2) / 4.0)


# ---------------------------------------------------------------- validation and plans

def test_bad_inputs_are_refused() -> None:
    data = make_delays({'robot1': [[0.0, 0.0], [4.0, 0.0]]})
    with pytest.raises(InputError, match="robot 'robot9'"):
        TrackingController(data, 'robot9')
    with pytest.raises(InputError, match='departure_tolerance'):
        TrackingController(data, 'robot1', departure_tolerance=-0.1)
    controller = TrackingController(data, 'robot1')
    with pytest.raises(InputError, match='finite pose'):
        controller.step(0.0, (0.0, math.nan, 0.0))
    with pytest.raises(InputError, match='finite start'):
        controller.set_reference(data.trajectories['robot1'], math.inf)


def test_trajectory_from_stamps() -> None:
    points = [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0)]
    trajectory = trajectory_from_stamps(points, [0.0, 10.0, 15.0], 0.2)
    expected = TimedTrajectory.from_waypoints(np.array(points), 0.2)
    assert trajectory.times == pytest.approx(expected.times)
    assert trajectory.headings == pytest.approx(expected.headings)
    with pytest.raises(InputError, match='strictly increasing'):
        trajectory_from_stamps(points, [0.0, 10.0, 10.0])
    with pytest.raises(InputError, match='pose 2 repeats pose 1'):
        trajectory_from_stamps([(0.0, 0.0), (2.0, 0.0), (2.0, 0.0)], [0.0, 10.0, 12.0])
    with pytest.raises(InputError, match='first pose stamp'):
        trajectory_from_stamps(points, [0.5, 10.0, 15.0])
    with pytest.raises(InputError, match='segment 1 is timed for 0.100000 m/s'):
        trajectory_from_stamps(points, [0.0, 10.0, 20.0], 0.2)
    with pytest.raises(InputError, match='at least two poses'):
        trajectory_from_stamps([(0.0, 0.0)], [0.0])


# ---------------------------------------------------------------- closed loop

def unicycle_run(mu_right: float, mu_left: float, initial: tuple[float, float, float],
                 duration: float) -> tuple[list[np.ndarray], np.ndarray]:
    """Run the controller on the nonlinear unicycle (eqs. 1, 5) in closed loop, no delay."""
    heading = math.radians(30.0)
    start = np.array([1.0, 2.0])
    goal = start + 40.0 * np.array([math.cos(heading), math.sin(heading)])
    data = make_delays({'robot1': [start.tolist(), goal.tolist()]}, delay_steps=0)
    controller = TrackingController(data, 'robot1')
    controller.set_reference(data.trajectories['robot1'], 0.0)
    r, g = data.gear_radius, data.track_gauge
    drive = np.array([[r / 2, r / 2], [r / g, -r / g]])
    slip = drive @ np.diag([mu_right, mu_left]) @ np.linalg.inv(drive)     # eq. 5
    rot = np.array([[math.cos(heading), -math.sin(heading)],
                    [math.sin(heading), math.cos(heading)]])
    x, y = start + rot @ np.array(initial[:2])
    theta = heading + initial[2]
    errors = []
    substeps = 10
    dt = data.sampling_time / substeps
    for k in range(int(round(duration / data.sampling_time))):
        out = controller.step(k * data.sampling_time, (x, y, theta))
        errors.append(np.array(out.error))
        v, w = slip @ np.array([out.v, out.w])
        for _ in range(substeps):
            x += dt * v * math.cos(theta)
            y += dt * v * math.sin(theta)
            theta += dt * w
    return errors, slip


def test_closed_loop_converges_without_slip() -> None:
    errors, _ = unicycle_run(1.0, 1.0, (-0.2, 0.3, 0.3), 150.0)
    box = np.array([0.35, 0.45, math.radians(60.0)])
    assert all(np.all(np.abs(e) <= box) for e in errors)
    assert np.abs(errors[-1]) == pytest.approx(np.zeros(3), abs=1e-4)
    assert np.linalg.norm(errors[-1]) < 1e-3 * np.linalg.norm(errors[0])


def test_closed_loop_settles_at_the_slip_equilibrium() -> None:
    # Constant slip, proportional gain: the error settles where the robot drives straight
    # at vD: w = 0, v = vD, eth = 0. With u = S u_hat (eq. 5) and the fixture law
    # v_hat = vD - kx ex, w_hat = -ky ey, that is S [v_hat, w_hat] = [vD, 0].
    errors, slip = unicycle_run(0.85, 0.95, (0.1, -0.2, -0.2), 150.0)
    v_hat, w_hat = np.linalg.solve(slip, [0.2, 0.0])
    equilibrium = np.array([(0.2 - v_hat) / 0.5, -w_hat / 0.4, 0.0])
    assert abs(equilibrium[0]) > 0.01 and abs(equilibrium[1]) > 0.01   # slip matters
    assert errors[-1] == pytest.approx(equilibrium, abs=1e-4)


def test_departure_acknowledgement_follows_the_state() -> None:
    """``departed``/``departure_time``: set at the departure step, cleared by a new plan."""
    controller = started([[0.0, 0.0], [0.4, 0.0]], start=10.0, tolerance=0.5)
    assert not controller.departed and math.isnan(controller.departure_time)
    controller.step(9.9, (0.0, 0.0, 0.0))
    assert not controller.departed
    assert controller.step(10.3, (0.0, 0.0, 0.0)).state == TRACKING     # 0.3 s late
    assert controller.departed and controller.departure_time == 10.3
    assert controller.step(13.0, (0.4, 0.0, 0.0)).state == ARRIVED
    assert controller.departed and controller.departure_time == 10.3
    controller.set_reference(controller.trajectory, 20.0)
    assert not controller.departed and math.isnan(controller.departure_time)
    assert controller.step(20.6, (0.0, 0.0, 0.0)).state == MISSED_DEPARTURE
    assert not controller.departed                       # a missed departure never departs
    controller.clear_reference()
    assert not controller.departed
