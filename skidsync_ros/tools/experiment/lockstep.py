"""
The lockstep participant the experiment's drivers share: readiness, the clock, the ack.

The simulation in lockstep pacing (``docs/design.md``, the lockstep protocol) publishes
``/clock`` t_k and every robot's pose and odometry of t_k, then waits for one
``lockstep_ack`` stamped t_k from each participant named in its ``lockstep_participants``.
:class:`LockstepParticipant` is the part of such a participant that does not depend on
what it does at an instant:

- **readiness**: :meth:`nodes_ready` (the coordinator's services, the trackers' and the
  monitor's publishers and subscriptions) and :meth:`simulation_ready` (its ``/clock``,
  poses, odometry and its ``lockstep_ack`` subscription), both lists of what is missing;
- **the clock**: :meth:`_take_clock` counts each new instant and its wall time;
- **the instant**: :meth:`_instant_complete` (every robot's command, pose and odometry
  of t_k, one tracker status per instant, the monitor's round or its
  :data:`MONITOR_WAIT`), :meth:`_held` (a plan or a tracker's confirmation of a start);
- **the ack**: :meth:`arm` creates the ``lockstep_ack`` publisher (the simulation starts
  when it sees it), :meth:`_acknowledge` publishes the ack of t_k once that publisher has
  matched the simulation's subscription (an ack published earlier would be lost and the
  simulation would wait for it until its ``lockstep_timeout``).

Two subclasses: :class:`~skidsync_ros.tools.experiment.driver.Driver` (the paper's
experiment: one request per robot, every topic recorded) and
:class:`~skidsync_ros.tools.experiment.routes_run.RouteDriver` (route mode: tasks given at
run time). They create the node and its subscriptions and call these methods from their
callbacks and their ``advance``.
"""

from __future__ import annotations

import time
from typing import Any, Optional, Sequence

from rclpy.node import Node
from std_msgs.msg import Header

from skidsync_ros.nodes.rosconv import nanoseconds_from_seconds, stamp_from_nanoseconds

#: The participant's node name (the simulation's ``lockstep_participants``).
DRIVER = 'driver'
#: Wall seconds the driver waits for the monitor's round of one instant before it counts
#: the round as lost (the run itself does not depend on the monitor).
MONITOR_WAIT = 5.0
#: Wall seconds the driver waits for a tracker to confirm a new plan (then it notes it).
CONFIRM_WAIT = 10.0
#: The per-robot topics whose stamp of t_k completes an instant.
STEP_KINDS = ('cmd_vel', 'pose', 'odom')
#: Subscriptions of every <robot>/odom: the tracker and the driver.
ODOM_SUBSCRIBERS = 2


def plan_start_nanoseconds(text: str) -> Optional[int]:
    """Return ``tracker_status``'s ``plan_start`` (s, 9 decimals) in ns; None when empty."""
    try:
        return nanoseconds_from_seconds(float(text)) if text else None
    except ValueError:
        return None


class LockstepParticipant:
    """
    What a lockstep participant does whatever it does at an instant (module docstring).

    A subclass sets :attr:`node`, :attr:`robots`, :attr:`clients` (robot ->
    ``request_start`` client) and the class attributes below, and calls
    :meth:`_init_lockstep` before it subscribes.

    Attributes
    ----------
    FLEET_PUBLISHERS
        fleet topics (root-namespace names) whose publisher must be up before the start.
    ROBOT_PUBLISHERS
        per-robot topic kinds whose publisher must be up before the start.
    POSE_SUBSCRIBERS
        subscriptions every ``<robot>/pose`` must have (the monitor's and the driver's).

    """

    FLEET_PUBLISHERS: tuple[str, ...] = ()
    ROBOT_PUBLISHERS: tuple[str, ...] = ('cmd_vel', 'tracker_status', 'plan')
    POSE_SUBSCRIBERS = 2

    node: Node
    robots: list[str]
    clients: dict[str, Any]

    def _init_lockstep(self, sampling_time: float) -> None:
        """Set the lockstep state: no instant yet, nothing acknowledged, not armed."""
        self.period_ns = int(round(sampling_time * 1e9))
        self.failure: Optional[str] = None
        self.finished = False
        self.tick: Optional[int] = None
        self.ticks = 0
        self.acked: Optional[int] = None
        self.tick_wall = time.monotonic()
        self.first_wall: Optional[float] = None
        self.monitor_missed = 0
        self.plans: dict[str, list[int]] = {r: [] for r in self.robots}
        #: Granted starts (ns) each tracker reported holding (``plan_start``).
        self.confirmed: dict[str, list[int]] = {r: [] for r in self.robots}
        self._last: dict[tuple[str, str], int] = {}
        self._status_count = {robot: 0 for robot in self.robots}
        self._ack_pub: Any = None

    # -------------------------------------------------------------- hooks

    def note(self, text: str) -> None:
        """Record a note of the run (the subclass says where)."""
        raise NotImplementedError

    def _matched(self, topic: str) -> bool:
        """Return whether ``topic`` (a root-namespace name) has a publisher."""
        return self.node.count_publishers(topic) > 0

    def _monitor_rounds(self) -> int:
        """Return how many of the monitor's rounds have arrived."""
        raise NotImplementedError

    def _missing_subscriptions(self) -> list[str]:
        """List the subscriptions of the other nodes to this one's topics still missing."""
        return []

    # -------------------------------------------------------------- readiness

    def nodes_ready(self) -> list[str]:
        """List what is missing before the simulation may be started (empty: ready)."""
        missing = [f'service {r}/request_start' for r, c in self.clients.items()
                   if not c.service_is_ready()]
        missing += [f'publisher {topic}' for topic in self.FLEET_PUBLISHERS
                    if not self._matched(topic)]
        missing += self._missing_subscriptions()
        for robot in self.robots:
            missing += [f'publisher /{robot}/{kind}' for kind in self.ROBOT_PUBLISHERS
                        if not self._matched(f'/{robot}/{kind}')]
            if self.node.count_subscribers(f'{robot}/pose') < self.POSE_SUBSCRIBERS:
                missing.append(f'monitor subscription /{robot}/pose')
            if self.node.count_subscribers(f'{robot}/odom') < ODOM_SUBSCRIBERS:
                missing.append(f'tracker subscription /{robot}/odom')
        return missing

    def simulation_ready(self) -> list[str]:
        """List what of the simulation is still missing (empty: ready)."""
        missing = [topic for topic in ['/clock'] + [f'/{r}/{k}' for r in self.robots
                                                    for k in ('pose', 'odom')]
                   if not self._matched(topic)]
        if self.node.count_subscribers('lockstep_ack') < 1:
            missing.append('subscription lockstep_ack')
        return missing

    def arm(self) -> None:
        """Create the lockstep_ack publisher: the simulation starts once it sees it."""
        self._ack_pub = self.node.create_publisher(Header, 'lockstep_ack', 10)

    # -------------------------------------------------------------- the instant

    def _take_clock(self, t: int) -> None:
        """Take a ``/clock`` value (ns): a later one is the next instant."""
        if self.tick is None or t > self.tick:
            self.tick = t
            self.ticks += 1
            self.tick_wall = time.monotonic()
            if self.first_wall is None:
                self.first_wall = self.tick_wall

    def _take_step(self, kind: str, robot: str, t: int) -> None:
        """Take the stamp (ns) of a robot's command, pose or odometry."""
        self._last[(kind, robot)] = t

    def _may_advance(self) -> bool:
        """Return whether the current instant has anything left to do."""
        return not (self.tick is None or self.acked == self.tick or self.finished
                    or self.failure or self._ack_pub is None)

    def _instant_complete(self, tick: int) -> bool:
        """
        Return whether everything of instant ``tick`` has arrived.

        Every robot's command, pose and odometry stamped ``tick``, one tracker status per
        instant, and the monitor's round: a round that does not come within
        :data:`MONITOR_WAIT` wall seconds is counted lost (noted), since the run does not
        depend on the monitor.
        """
        for robot in self.robots:
            for kind in STEP_KINDS:
                if self._last.get((kind, robot)) != tick:
                    return False
            if self._status_count[robot] < self.ticks:
                return False
        if self._monitor_rounds() >= self.ticks - self.monitor_missed:
            return True
        if time.monotonic() - self.tick_wall > MONITOR_WAIT:
            self.monitor_missed += 1
            self.note(f'the monitor\'s round of t = {tick * 1e-9:.1f} s did not arrive '
                      f'within {MONITOR_WAIT:g} s')
            return True
        return False

    @staticmethod
    def _held(starts: Sequence[int], start_ns: int) -> bool:
        """Return whether ``start_ns`` is among ``starts`` (within 1 ns)."""
        return any(abs(start - start_ns) <= 1 for start in starts)

    def _take_plan_start(self, robot: str, text: str) -> Optional[int]:
        """Record a tracker status's ``plan_start``; return it in ns (None when empty)."""
        start = plan_start_nanoseconds(text)
        if start is not None and start not in self.confirmed[robot]:
            self.confirmed[robot].append(start)
        return start

    def _acknowledge(self, tick: int) -> None:
        """Publish the ack of ``tick`` once the simulation's subscription has matched."""
        if self._ack_pub.get_subscription_count() < 1:
            # Not matched yet: an ack published now would be lost and the simulation would
            # wait for it until its lockstep_timeout. The spin loop calls advance() again.
            return
        self._ack_pub.publish(Header(stamp=stamp_from_nanoseconds(tick), frame_id=DRIVER))
        self.acked = tick

    def _missing_steps(self) -> list[str]:
        """List the commands, poses, odometry and statuses the current instant waits for."""
        missing = [f'{kind} of {robot}' for robot in self.robots for kind in STEP_KINDS
                   if self._last.get((kind, robot)) != self.tick]
        return missing + [f'tracker_status of {robot}' for robot in self.robots
                          if self._status_count[robot] < self.ticks]

    def destroy(self) -> None:
        """Destroy the node."""
        self.node.destroy_node()
