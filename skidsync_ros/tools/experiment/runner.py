"""
The runs of an experiment: the delays file, the request draws, the nodes, the run loop.

- :func:`prepare_delays`: the offline phase (Sect. III.A), reused when the delays file's
  ``scenario_digest`` is the scenario's SHA-256, else computed by :func:`run_offline`;
- :func:`draw_request_times`, :func:`quantise`, :func:`simulation_seed`: the requests of
  Sect. IV (robot 1 at t = 0; the others from a truncated Gaussian, rounded up to the next
  control instant) and the simulation's seed, all from the master seed and the run;
- :func:`predict_grants`: the grants the coordinator will give, from its own
  :class:`GrantBook`, which fix the end of the run;
- :class:`Experiment`: starts the nodes of a run (each in its own process, in the run's
  domain), hosts the :class:`~skidsync_ros.tools.experiment.driver.Driver`, spins it to the
  end of the run, writes the run's bag from what the driver recorded and reads the arrays
  of the report back from that bag.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import math
import os
from pathlib import Path
import signal
import sys
import time
from typing import Any, Callable, Optional, Sequence

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from scipy.stats import truncnorm

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.bagio import (BagTopic, plain_json, read_bag, Recording,
                                        write_raw_bag)
from skidsync_ros.core.io.delays import DelaysData, load_delays, write_delays
from skidsync_ros.core.io.fileio import atomic_write_text
from skidsync_ros.core.io.scenario import Scenario
from skidsync_ros.core.offline.pipeline import run_offline
from skidsync_ros.core.online.grants import GrantBook
from skidsync_ros.core.online.scheduler import NoFeasibleStartError, SchedulerError
from skidsync_ros.core.report.metrics import GrantRecord
from skidsync_ros.nodes.runtime import events_executor_class
from skidsync_ros.tools.experiment.driver import DRIVER, Driver, request_order
from skidsync_ros.tools.experiment.processes import (claim_domain, NodeProcess,
                                                     parse_domain_ids, RunError, stop_all)

#: Wall seconds to let every node match the simulation's endpoints before it may start.
SETTLE_SECONDS = 2.0
#: Wall seconds to collect the last tracker messages after the final instant.
DRAIN_SECONDS = 5.0
PROGRESS_PERIOD = 2.0
#: /clock subscriptions besides the trackers' (one each): coordinator, monitor, driver.
CLOCK_SUBSCRIBERS_BESIDES_TRACKERS = 3
#: Subscriptions of every <robot>/pose: the monitor and the driver.
POSE_SUBSCRIBERS = 2


# ------------------------------------------------------------------------ requests


def draw_request_times(robots: Sequence[str], run: int, seed: int, mean: float, sd: float,
                       high: float) -> dict[str, float]:
    """
    Draw the request times of one run (Sect. IV): robot 1 at 0, the others random.

    Robots 2..N: Gaussian(mean, sd) truncated to [0, high] (scipy's truncnorm, so the
    bounds carry no point mass), from ``default_rng([seed, run])``; the same seed and run
    give the same times.
    """
    rng = np.random.default_rng([seed, run])
    times = {robots[0]: 0.0}
    if len(robots) < 2:
        return times
    if high <= 0.0:
        return {robot: 0.0 for robot in robots}
    draws = truncnorm.rvs((0.0 - mean) / sd, (high - mean) / sd, loc=mean, scale=sd,
                          size=len(robots) - 1, random_state=rng)
    times.update({robot: float(min(max(value, 0.0), high))
                  for robot, value in zip(robots[1:], np.atleast_1d(draws))})
    return times


def quantise(seconds: float, period_ns: int) -> int:
    """Return the first control instant (ns) at or after ``seconds``."""
    steps = math.ceil(round(seconds * 1e9) / period_ns)
    return int(steps) * period_ns


def simulation_seed(seed: int, run: int) -> int:
    """Return the simulation seed of ``run``: a 32-bit draw of SeedSequence([seed, run])."""
    return int(np.random.SeedSequence([seed, run]).generate_state(1)[0])


def predict_grants(data: DelaysData, mode: str,
                   requests_ns: dict[str, int]) -> dict[str, tuple[float, float]]:
    """
    Predict the coordinator's grants: robot -> (request, start), seconds.

    The requests are made in time order (ties in the delays file's order) on the
    coordinator's own :class:`GrantBook`, with the same clock values (ns * 1e-9).
    """
    book = GrantBook.from_delays(data, mode)
    result = {}
    for robot in request_order(data.robots, requests_ns):
        grant = book.request(robot, requests_ns[robot] * 1e-9).grant
        result[robot] = (grant.request_time, grant.start_time)
    return result


# ------------------------------------------------------------------------ delays file


def default_delays_path(scenario_path: Path) -> Path:
    """Map ``X_scenario.yaml`` to ``X_delays.yaml`` (``X.yaml`` to ``X_delays.yaml``)."""
    name = scenario_path.name
    if 'scenario' in name:
        return scenario_path.with_name(name.replace('scenario', 'delays'))
    return scenario_path.with_name(f'{scenario_path.stem}_delays{scenario_path.suffix}')


def prepare_delays(scenario: Scenario, scenario_path: Path, explicit: Optional[str],
                   out_dir: Path, jobs: int, say: Callable[[str], None]
                   ) -> tuple[Path, DelaysData, str]:
    """
    Put the experiment's delays file in ``out_dir``: reused if current, else computed.

    Returns (path, data, how it was obtained).

    Raises
    ------
    InputError
        an explicit ``--delays`` that cannot be read, or an offline failure.

    """
    candidate = Path(explicit) if explicit else default_delays_path(scenario_path)
    target = out_dir / 'delays.yaml'
    if candidate.is_file():
        try:
            data = load_delays(candidate)
        except InputError as error:
            if explicit:
                raise
            say(f'{candidate} unreadable ({error}); regenerating')
        else:
            if data.scenario_digest == scenario.digest:
                atomic_write_text(target, candidate.read_text(encoding='utf-8'))
                say(f'reusing {candidate} (scenario digest {scenario.digest[:12]} matches)')
                return target, load_delays(target), f'reused {candidate}'
            say(f'{candidate} was computed for scenario digest {data.scenario_digest[:12]}, '
                f'not {scenario.digest[:12]}: stale, regenerating')
    elif explicit:
        raise InputError('no such delays file', file=str(candidate))
    say(f'offline phase for {scenario_path} (this can take a minute)')
    started = time.monotonic()
    result = run_offline(scenario, method='exact', jobs=jobs,
                         progress=lambda message: say(f'offline: {message}'))
    data = result.delays_data()
    header = (f'Delays file written by: experiment --scenario {scenario_path}\n'
              f'Scenario sha256: {scenario.digest}\n'
              'Layout: docs/delays-file.md. Do not edit by hand: regenerate.')
    write_delays(target, data, header=header)
    say(f'offline phase done in {time.monotonic() - started:.1f} s')
    return target, load_delays(target), 'generated by run_offline'


# ------------------------------------------------------------------------ one run


@dataclass
class RunPlan:
    """Everything fixed before a run starts."""

    run: int
    domain: int
    sim_seed: int
    drawn: dict[str, float]
    requests_ns: dict[str, int]
    predicted: dict[str, tuple[float, float]]
    end_ns: int


@dataclass
class RunOutcome:
    """A completed run: the arrays are read back from its bag (``bag``)."""

    plan: RunPlan
    recording: Recording
    grants: list[GrantRecord]
    notes: list[str]
    alarms: int
    wall_time: float
    bag: Path


@dataclass
class _Captured:
    """What the driver recorded and decided in one run, before the bag is written."""

    topics: list[BagTopic]
    messages: list[tuple[int, str, bytes]]
    info: dict[str, Any]
    grants: list[GrantRecord]
    notes: list[str]
    alarms: int


class Experiment:
    """The runs of one experiment (``docs/experiment.md``)."""

    def __init__(self, args: argparse.Namespace, scenario: Scenario, data: DelaysData,
                 delays_path: Path, scenario_path: Path, out_dir: Path,
                 say: Callable[[str], None]) -> None:
        """Keep the settings; nothing is started yet."""
        self.args = args
        self.scenario = scenario
        self.data = data
        self.delays_path = delays_path
        self.scenario_path = scenario_path
        self.out_dir = out_dir
        self.say = say
        self.period_ns = int(round(data.sampling_time * 1e9))
        self.domains = parse_domain_ids(args.domain_ids)
        self.started = time.monotonic()

    def plan(self, run: int) -> RunPlan:
        """Draw the requests, predict the grants and fix the end of run ``run``."""
        args = self.args
        drawn = draw_request_times(self.data.robots, run, args.seed, args.request_mean,
                                   args.request_sd, args.request_max)
        requests_ns = {robot: quantise(t, self.period_ns) for robot, t in drawn.items()}
        try:
            predicted = predict_grants(self.data, args.windows, requests_ns)
        except (NoFeasibleStartError, SchedulerError) as error:
            raise RunError(f'run {run}: no schedule for these requests: {error}') from None
        finish = max(start + self.data.trajectories[robot].duration
                     for robot, (_, start) in predicted.items())
        # + Ts: a robot departs up to one period after its start (the driver's protocol)
        end_ns = quantise(finish + self.data.sampling_time + args.tail, self.period_ns)
        return RunPlan(run=run, domain=self.domains[(run - 1) % len(self.domains)],
                       sim_seed=simulation_seed(args.seed, run), drawn=drawn,
                       requests_ns=requests_ns, predicted=predicted, end_ns=end_ns)

    def _env(self, domain: int) -> dict[str, str]:
        env = dict(os.environ)
        env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                   PYTHONUNBUFFERED='1', RCUTILS_COLORIZED_OUTPUT='0')
        env.pop('ROS_LOCALHOST_ONLY', None)
        return env

    def _command(self, module: str, *ros_args: str) -> list[str]:
        return [sys.executable, '-m', f'skidsync_ros.nodes.{module}', '--ros-args',
                *ros_args]

    def _start_nodes(self, plan: RunPlan, logs: Path) -> list[NodeProcess]:
        env = self._env(plan.domain)
        delays = str(self.delays_path)
        sim_time = ['-p', 'use_sim_time:=true']
        started = [NodeProcess('coordinator', self._command(
            'coordinator', '--params-file', delays, *sim_time, '-p',
            f'windows_mode:={self.args.windows}'), env, logs / 'coordinator.log')]
        started.append(NodeProcess('monitor', self._command(
            'monitor', '--params-file', delays, *sim_time, '-p', 'cmd_vel_stamped:=true',
            '-p', f'safety_stop:={"true" if self.args.safety_stop else "false"}'),
            env, logs / 'monitor.log'))
        for robot in self.data.robots:
            started.append(NodeProcess(f'tracker_{robot}', self._command(
                'tracker', '-r', f'__ns:=/{robot}', '--params-file', delays, *sim_time,
                '-p', 'cmd_vel_stamped:=true'), env, logs / f'tracker_{robot}.log'))
        return started

    def _start_simulation(self, plan: RunPlan, logs: Path) -> NodeProcess:
        args = self.args
        timeout = max(args.stall_timeout * 2.0, 10.0)
        clock_subscribers = len(self.data.robots) + CLOCK_SUBSCRIBERS_BESIDES_TRACKERS
        return NodeProcess('simulation', self._command(
            'simulation', '--params-file', str(self.delays_path),
            '-p', f'scenario_file:={self.scenario_path}', '-p', f'seed:={plan.sim_seed}',
            '-p', 'pacing:=lockstep', '-p', f'lockstep_participants:=[{DRIVER}]',
            '-p', f'lockstep_timeout:={timeout:.1f}',
            '-p', f'startup_wait:={args.startup_timeout:.1f}',
            '-p', f'clock_subscribers:={clock_subscribers}',
            '-p', f'pose_subscribers:={POSE_SUBSCRIBERS}',
            '-p', f'end_time:={(plan.end_ns + self.period_ns) * 1e-9:.9f}',
            '-p', 'cmd_vel_stamped:=true',
            '-p', f'slip_mode:={args.slip_mode}', '-p', f'delay_mode:={args.delay_mode}'),
            self._env(plan.domain), logs / 'simulation.log')

    def execute(self, plan: RunPlan, done: int) -> RunOutcome:
        """
        Run the nodes of one run to its end, write its bag and read the arrays back.

        The bag (``bags/run_NN``) holds the messages as the driver received them; the
        returned recording is read back from it, so the report describes the bag.

        Raises
        ------
        RunError
            a node exited early, the run stalled, or a request was refused.

        """
        wall = time.monotonic()
        logs = self.out_dir / 'logs' / f'run_{plan.run:02d}'
        plan.domain, claim = claim_domain(self.domains, self.domains.index(plan.domain),
                                          wall + self.args.startup_timeout)
        try:
            captured = self._execute(plan, logs, wall, done)
        finally:
            claim.close()
        bag = self.out_dir / 'bags' / f'run_{plan.run:02d}'
        write_raw_bag(bag, captured.topics, captured.messages, captured.info,
                      storage=self.args.storage)
        recording = read_bag(bag)
        return RunOutcome(plan=plan, recording=recording, grants=captured.grants,
                          notes=captured.notes, alarms=captured.alarms,
                          wall_time=time.monotonic() - wall, bag=bag)

    def _execute(self, plan: RunPlan, logs: Path, wall: float, done: int) -> _Captured:
        context = Context()
        # No rclpy signal handlers: Ctrl-C and SIGTERM raise KeyboardInterrupt here, and the
        # finally clause below stops the nodes.
        rclpy.init(context=context, domain_id=plan.domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        processes: list[NodeProcess] = []
        driver: Optional[Driver] = None
        executor = None
        interrupted: list[int] = []

        def note_signal(signum: int, frame: Any) -> None:
            # not raised inside a callback: the spin loop raises KeyboardInterrupt
            interrupted.append(signum)

        previous = {sig: signal.signal(sig, note_signal)
                    for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            requests = {r: (plan.requests_ns[r], plan.drawn[r]) for r in self.data.robots}
            driver = Driver(context, self.data, requests, plan.end_ns)
            events = events_executor_class()
            executor = (events(context=context) if events is not None
                        else SingleThreadedExecutor(context=context))
            executor.add_node(driver.node)
            processes = self._start_nodes(plan, logs)

            def spin() -> None:
                executor.spin_once(timeout_sec=0.05)
                if interrupted:
                    raise KeyboardInterrupt

            def spin_until(ready: Callable[[], list[str]], what: str) -> None:
                deadline = time.monotonic() + self.args.startup_timeout
                while True:
                    missing = ready()
                    if not missing:
                        return
                    self._check_processes(processes, plan.run)
                    if time.monotonic() > deadline:
                        raise RunError(f'run {plan.run}: {what} not up within '
                                       f'{self.args.startup_timeout:g} s; missing: '
                                       f'{", ".join(missing[:4])}')
                    spin()

            spin_until(driver.nodes_ready, 'the coordinator, monitor and trackers')
            processes.append(self._start_simulation(plan, logs))
            spin_until(driver.simulation_ready, 'the simulation')
            settle = time.monotonic() + SETTLE_SECONDS
            while time.monotonic() < settle:
                spin()
            driver.recorder.note_publishers()
            driver.arm()
            driver.tick_wall = time.monotonic()
            last_progress = time.monotonic()
            while not driver.finished:
                spin()
                driver.advance()
                if driver.failure:
                    raise RunError(f'run {plan.run}: {driver.failure}')
                if not driver.finished:
                    self._check_processes(processes, plan.run, allow=('simulation',))
                now = time.monotonic()
                limit = (self.args.startup_timeout if driver.tick is None
                         else self.args.stall_timeout)
                if now - driver.tick_wall > limit:
                    at = 'before t = 0' if driver.tick is None else (
                        f'at t = {driver.tick * 1e-9:.1f} s')
                    raise RunError(f'run {plan.run}: no progress for {limit:g} s {at}, '
                                   f'waiting for {driver.waiting_for()}')
                if now - last_progress >= PROGRESS_PERIOD:
                    last_progress = now
                    self._progress(plan, driver, done)
            drain = time.monotonic() + DRAIN_SECONDS
            while not driver.drained() and time.monotonic() < drain:
                spin()
            self._progress(plan, driver, done)
            topics, messages = driver.finish()
            for robot, grant in driver.state.grants.items():
                predicted = plan.predicted.get(robot)
                if predicted is not None and abs(predicted[1] - grant.start_time) > 1e-6:
                    driver.state.notes.append(
                        f'{robot}: granted start {grant.start_time:.3f} s differs from the '
                        f'predicted {predicted[1]:.3f} s')
            self._check_schedule(driver)
            grants = [driver.state.grants[r] for r in self.data.robots
                      if r in driver.state.grants]
            return _Captured(topics=topics, messages=messages,
                             info=self._run_info(plan, driver), grants=grants,
                             notes=list(driver.state.notes), alarms=driver.state.alarms)
        finally:
            # the signal handlers stay in place: a second Ctrl-C cannot cut the clean-up
            try:
                stop_all(list(reversed(processes)))
                if executor is not None:
                    executor.shutdown(timeout_sec=1.0)
                if driver is not None:
                    driver.destroy()
                context.try_shutdown()
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
                if interrupted:       # a signal after the last spin: honour it now
                    raise KeyboardInterrupt

    @staticmethod
    def _check_schedule(driver: Driver) -> None:
        """Note grants the driver did not ask for (a tracker asking again, say)."""
        if not driver.schedule:
            return
        for status in driver.schedule[-1].statuses:
            grant = driver.state.grants.get(status.name)
            start = status.values.get('start_time', '')
            if grant is None or not start:
                continue
            if abs(float(start) - grant.start_time) > 1e-6:
                driver.state.notes.append(
                    f'{status.name}: the coordinator\'s last /schedule has start {start} s, '
                    f'not the driver\'s grant {grant.start_time:.9f} s (a second request?)')

    def _run_info(self, plan: RunPlan, driver: Driver) -> dict[str, Any]:
        return {'run': plan.run, 'seed': self.args.seed, 'simulation_seed': plan.sim_seed,
                'domain_id': plan.domain, 'windows_mode': self.args.windows,
                'end_time': plan.end_ns * 1e-9, 'drawn_request_times': plan.drawn,
                'grants': [plain_json(vars(g)) for g in driver.state.grants.values()],
                'scenario_digest': self.scenario.digest}

    def _check_processes(self, processes: Sequence[NodeProcess], run: int,
                         allow: Sequence[str] = ()) -> None:
        """Raise RunError for a node that exited (a clean exit of ``allow`` is fine)."""
        for process in processes:
            status = process.exited()
            if status is not None and not (status == 0 and process.name in allow):
                raise RunError(f'run {run}: {process.name} exited with status {status}: '
                               f'{process.last_line() or "no output"} (log {process.log_path})')

    def _progress(self, plan: RunPlan, driver: Driver, done: int) -> None:
        if driver.tick is None or driver.first_wall is None:
            return
        elapsed = max(time.monotonic() - driver.first_wall, 1e-9)
        sim = driver.tick * 1e-9
        self.say(f'run {plan.run}/{self.args.runs} (domain {plan.domain}): sim '
                 f'{sim:.1f}/{plan.end_ns * 1e-9:.1f} s, real-time factor '
                 f'{sim / elapsed:.1f}x; {done} of {self.args.runs} runs done')
