"""
Adversarial check of a tube on the exact nonlinear one-period step (paper eqs. 1-7).

The LMIs of :mod:`skidsync_ros.core.offline.tube` are written for a model of the error
dynamics; this module does not trust that model. It integrates the plant itself over one
control period and searches, by optimisation, for the state on a level set
``{xi' P xi = c}`` and the admissible uncertainty that push ``xi+' P xi+`` highest.

The plant over one period ``[t_k, t_k + Ts]`` (paper eqs. 1, 4-7):

- the reference starts at the origin with heading 0 and moves at ``vD`` with the constant
  yaw rate ``w_D`` (0 on a straight segment, ``|w_D| <= tube.max_turn_rate`` on the arcs
  of filleted corners); the robot starts at the true error ``[ex, ey, eth]`` from it;
- the actuator applies the newest command that has arrived (newest-command-wins):
  ``u_{k-j}`` arrives at ``tau_j - j Ts`` with ``tau_j in [0, tau_max]`` its own delay;
  the command sent at ``t_k`` is ``u_D + K xi + nu`` with the odometry-noise part ``nu``
  in the box the LMIs assumed (``model.input_noise``), the stored commands are
  ``u_D + xi[history]``;
- the sliding coefficients are piecewise constant on a grid of ``slip_step`` seconds with
  an arbitrary phase (what :class:`skidsync_ros.core.sim.physics.FleetSimulator` does with its
  10 ms grid, whose cells need not line up with the control period), each cell's
  ``(mu_r, mu_l)`` anywhere in ``[1 - beta, 1 + beta]^2``;
- between breakpoints (arrivals, slip cells) ``[v, w] = S(mu) u_hat`` (eq. 5) is constant
  and the unicycle moves on an exact circular arc (:func:`arc_step`); at the end the
  error is expressed in the reference frame at ``t_k + Ts``:
  ``e = R(theta_D)' (p - p_D)``, ``eth = theta - theta_D``. Nothing is linearised.

:func:`adversarial_check` maximises ``xi+' P xi+`` over the boundary of a level (the state
as ``xi = sqrt(c) P^-1/2 z / ||z||``), the arrival times, every slip cell, the slip grid
phase, the command noise and w_D with L-BFGS-B (scipy), from seeded random starts plus
starts at the worst case of the exact *linear* step (:func:`linear_worst_start`).
Gradients are forward differences computed in one vectorised batch. The result is a lower
bound of the true maximum (a found counterexample is real; finding none is evidence, not
proof). The tube's claim at level c is the contraction ``V+ <= 1 + lam (c - 1)`` (the
*promise*, on which the level schedule after departure and corners relies).

``python -m skidsync_ros.core.offline.nonlinear_check SCENARIO --delays FILE [--levels C ...]``
searches the K, P, lambda stored in a delays file and prints one line per level.
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
import math
import time
from typing import Callable, Optional, Sequence

import numpy as np
from scipy.optimize import minimize

from skidsync_ros.core.offline.pools import pool_context
from skidsync_ros.core.offline.tube import heartbeat, Tube
from skidsync_ros.core.offline.verification import random_arrivals, step_map, tube_from_delays

#: Slip grid of the simulator (:class:`skidsync_ros.core.sim.physics.FleetSimulator`), s.
SIMULATOR_SLIP_STEP = 0.01

Progress = Callable[[str], None]


@dataclass(frozen=True)
class PlantBounds:
    """
    The uncertainty box of the one-period search.

    Attributes
    ----------
    sampling_time
        Ts, s.
    speed
        vD, m/s.
    track_gauge
        G, m.
    delay_steps
        Nbar: stored commands in xi.
    max_delay
        tau_max, s (at most ``Nbar Ts``).
    slip_band
        beta: ``|mu - 1| <= beta`` per track.
    noise
        bound of the command noise ``|nu_v|, |nu_w|``.
    turn_rate
        largest ``|w_D|``, rad/s.
    slip_step
        the slip grid, s.

    """

    sampling_time: float
    speed: float
    track_gauge: float
    delay_steps: int
    max_delay: float
    slip_band: float
    noise: tuple[float, float]
    turn_rate: float
    slip_step: float = SIMULATOR_SLIP_STEP

    @property
    def state_dim(self) -> int:
        """Dimension of xi."""
        return 3 + 2 * self.delay_steps

    @property
    def slip_cells(self) -> int:
        """Count the slip cells that can meet one period (grid with arbitrary phase)."""
        return int(math.ceil(self.sampling_time / self.slip_step - 1e-9)) + 1


def tube_bounds(tube: Tube, max_delay: Optional[float] = None,
                slip_step: float = SIMULATOR_SLIP_STEP) -> PlantBounds:
    """Return the box of a tube's model (tau_max defaults to ``Nbar Ts``)."""
    model = tube.model
    tau = model.delay_steps * model.sampling_time if max_delay is None else float(max_delay)
    return PlantBounds(sampling_time=model.sampling_time, speed=model.speed,
                       track_gauge=model.track_gauge, delay_steps=model.delay_steps,
                       max_delay=tau, slip_band=model.slip_band,
                       noise=(float(model.input_noise[0]), float(model.input_noise[1])),
                       turn_rate=model.turn_rate, slip_step=slip_step)


def arc_step(x: np.ndarray, y: np.ndarray, theta: np.ndarray, v: np.ndarray, w: np.ndarray,
             h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move the unicycle exactly (eq. 1) for constant [v, w] over h, vectorised."""
    half = 0.5 * w * h
    small = np.abs(half) < 1e-7
    safe = np.where(small, 1.0, half)
    sinc = np.where(small, 1.0 - half * half / 6.0, np.sin(safe) / safe)
    chord = v * h * sinc
    mid = theta + half
    return x + chord * np.cos(mid), y + chord * np.sin(mid), theta + w * h


def nonlinear_step(bounds: PlantBounds, xi: np.ndarray, command: np.ndarray,
                   arrival: np.ndarray, slip_right: np.ndarray, slip_left: np.ndarray,
                   phase: np.ndarray, turn_rate: np.ndarray) -> np.ndarray:
    """
    Return the exact one-period step of the module docstring for a batch of realisations.

    Parameters
    ----------
    bounds
        Ts, vD, G, Nbar and the slip grid.
    xi
        (B, n) true augmented states ``[e; du_{k-1}; ...; du_{k-Nbar}]``.
    command
        (B, 2) the deviation ``du_k`` sent at t_k (noise included).
    arrival
        (B, Nbar + 1) arrival times of ``du_k, ..., du_{k-Nbar}`` relative to t_k.
    slip_right
        (B, cells) ``mu_r`` of each slip cell.
    slip_left
        (B, cells) ``mu_l`` of each slip cell.
    phase
        (B,) start of the second cell in ``[0, slip_step)``: cell 0 is ``[0, phase)``,
            cell i ``[phase + (i - 1) step, phase + i step)``.
    turn_rate
        (B,) w_D of the reference during the period.

    Returns
    -------
        (B, n) next true augmented states.

    """
    xi = np.atleast_2d(np.asarray(xi, dtype=float))
    count = xi.shape[0]
    nbar = bounds.delay_steps
    ts = bounds.sampling_time
    step = bounds.slip_step
    cells = slip_right.shape[1]
    inputs = np.stack([command] + [xi[:, 3 + 2 * j:5 + 2 * j] for j in range(nbar)], axis=1)
    boundaries = phase[:, None] + step * np.arange(cells - 1)[None, :]
    events = np.concatenate([np.zeros((count, 1)), np.full((count, 1), ts),
                             np.clip(arrival, 0.0, ts), np.clip(boundaries, 0.0, ts)], axis=1)
    events = np.sort(events, axis=1)
    x = xi[:, 0].copy()
    y = xi[:, 1].copy()
    theta = xi[:, 2].copy()
    rows = np.arange(count)
    gauge = bounds.track_gauge
    for piece in range(events.shape[1] - 1):
        start, stop = events[:, piece], events[:, piece + 1]
        h = stop - start
        if not np.any(h > 0.0):
            continue
        middle = 0.5 * (start + stop)
        arrived = arrival <= middle[:, None]
        newest = np.where(arrived.any(axis=1), np.argmax(arrived, axis=1), nbar)
        du = inputs[rows, newest]
        cell = np.clip(np.floor((middle - phase) / step).astype(int) + 1, 0, cells - 1)
        mu_r, mu_l = slip_right[rows, cell], slip_left[rows, cell]
        v_hat = bounds.speed + du[:, 0]
        w_hat = turn_rate + du[:, 1]
        mean, diff = 0.5 * (mu_r + mu_l), mu_r - mu_l
        v = mean * v_hat + gauge * diff * w_hat / 4.0
        w = diff * v_hat / gauge + mean * w_hat
        x, y, theta = arc_step(x, y, theta, v, w, h)
    # The reference after one period, from the origin at heading 0.
    ref_x, ref_y, ref_theta = arc_step(np.zeros(count), np.zeros(count), np.zeros(count),
                                       np.full(count, bounds.speed), turn_rate,
                                       np.full(count, ts))
    c, s = np.cos(ref_theta), np.sin(ref_theta)
    dx, dy = x - ref_x, y - ref_y
    out = np.zeros_like(xi)
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    out[:, 2] = theta - ref_theta
    if nbar:
        out[:, 3:5] = command
        out[:, 5:] = xi[:, 3:3 + 2 * (nbar - 1)]
    return out


def rk4_step(bounds: PlantBounds, xi: np.ndarray, command: np.ndarray, arrival: np.ndarray,
             mu_right: float, mu_left: float, turn_rate: float = 0.0,
             substeps: int = 1000) -> np.ndarray:
    """
    Integrate one period of the error ODE in the reference frame by RK4 (slip constant).

    ``ex' = v cos(eth) - vD + w_D ey``, ``ey' = v sin(eth) - w_D ex``, ``eth' = w - w_D``:
    an independent integration of the same plant, for cross-checks of
    :func:`nonlinear_step`.
    """
    nbar = bounds.delay_steps
    ts = bounds.sampling_time
    inputs = [np.asarray(command, dtype=float)] + [np.asarray(xi[3 + 2 * j:5 + 2 * j])
                                                   for j in range(nbar)]
    gauge = bounds.track_gauge
    mean, diff = 0.5 * (mu_right + mu_left), mu_right - mu_left

    def field(t: float, e: np.ndarray) -> np.ndarray:
        arrived = [j for j in range(nbar + 1) if arrival[j] <= t]
        du = inputs[min(arrived) if arrived else nbar]
        v_hat, w_hat = bounds.speed + du[0], turn_rate + du[1]
        v = mean * v_hat + gauge * diff * w_hat / 4.0
        w = diff * v_hat / gauge + mean * w_hat
        return np.array([v * math.cos(e[2]) - bounds.speed + turn_rate * e[1],
                         v * math.sin(e[2]) - turn_rate * e[0], w - turn_rate])

    # Integrate piece by piece so that no RK4 stage straddles an arrival.
    events = sorted({0.0, ts} | {float(a) for a in arrival if 0.0 < a < ts})
    e = np.asarray(xi[:3], dtype=float).copy()
    for start, stop in zip(events[:-1], events[1:]):
        pieces = max(1, int(round(substeps * (stop - start) / ts)))
        h = (stop - start) / pieces
        t = start
        for _ in range(pieces):
            mid = t + 0.5 * h
            k1 = field(mid, e)
            k2 = field(mid, e + 0.5 * h * k1)
            k3 = field(mid, e + 0.5 * h * k2)
            k4 = field(mid, e + h * k3)
            e = e + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += h
    out = np.zeros_like(np.asarray(xi, dtype=float))
    out[:3] = e
    if nbar:
        out[3:5] = command
        out[5:] = xi[3:3 + 2 * (nbar - 1)]
    return out


# --------------------------------------------------------------------------- the search

class _Layout:
    """Packing of one realisation into the optimisation vector, with its box bounds."""

    def __init__(self, bounds: PlantBounds) -> None:
        self.bounds = bounds
        n, nbar, cells = bounds.state_dim, bounds.delay_steps, bounds.slip_cells
        sizes = [('z', n), ('nu', 2), ('tau', nbar + 1), ('mu_r', cells), ('mu_l', cells),
                 ('phase', 1), ('w_d', 1)]
        self.slices: dict[str, slice] = {}
        start = 0
        for name, size in sizes:
            self.slices[name] = slice(start, start + size)
            start += size
        self.size = start
        beta = bounds.slip_band
        box: list[tuple[Optional[float], Optional[float]]] = [(None, None)] * n
        box += [(-bounds.noise[0], bounds.noise[0]), (-bounds.noise[1], bounds.noise[1])]
        box += [(0.0, bounds.max_delay)] * (nbar + 1)
        box += [(1.0 - beta, 1.0 + beta)] * (2 * cells)
        box += [(0.0, bounds.slip_step), (-bounds.turn_rate, bounds.turn_rate)]
        self.box = box

    def random(self, rng: np.random.Generator) -> np.ndarray:
        """Draw a start: z Gaussian, the rest uniform in its box (or at an end, half the time)."""
        out = np.zeros(self.size)
        n = self.bounds.state_dim
        out[:n] = rng.standard_normal(n)
        for index in range(n, self.size):
            low, high = self.box[index]
            if rng.random() < 0.5 and index < self.slices['phase'].start:
                out[index] = low if rng.random() < 0.5 else high
            else:
                out[index] = rng.uniform(low, high)
        return out


class _Objective:
    """``xi+' P xi+`` of a batch of packed vectors on the level ``c``."""

    def __init__(self, tube: Tube, bounds: PlantBounds, level: float) -> None:
        self.layout = _Layout(bounds)
        self.bounds = bounds
        self.p = tube.shape_matrix
        self.gain = tube.gain
        values, vectors = np.linalg.eigh(self.p)
        self.root_inv = vectors @ np.diag(1.0 / np.sqrt(values)) @ vectors.T
        self.level = float(level)
        self.evaluations = 0

    def unpack(self, batch: np.ndarray) -> dict[str, np.ndarray]:
        """Return the realisations of a (B, size) batch."""
        s = self.layout.slices
        z = batch[:, s['z']]
        norm = np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-300)
        xi = math.sqrt(self.level) * (z / norm) @ self.root_inv
        ts = self.bounds.sampling_time
        arrival = batch[:, s['tau']] - ts * np.arange(self.bounds.delay_steps + 1)[None, :]
        return {'xi': xi, 'command': xi @ self.gain.T + batch[:, s['nu']],
                'arrival': arrival, 'mu_r': batch[:, s['mu_r']], 'mu_l': batch[:, s['mu_l']],
                'phase': batch[:, s['phase']][:, 0], 'w_d': batch[:, s['w_d']][:, 0]}

    def values(self, batch: np.ndarray) -> np.ndarray:
        """Return ``xi+' P xi+`` for every row."""
        parts = self.unpack(batch)
        nxt = nonlinear_step(self.bounds, parts['xi'], parts['command'], parts['arrival'],
                             parts['mu_r'], parts['mu_l'], parts['phase'], parts['w_d'])
        self.evaluations += batch.shape[0]
        return np.einsum('bi,ij,bj->b', nxt, self.p, nxt)

    def negative_with_gradient(self, flat: np.ndarray) -> tuple[float, np.ndarray]:
        """
        Return ``-sum_s V+_s`` of several starts and its forward-difference gradient.

        ``flat`` concatenates one packed vector per start. The starts are independent, so
        the sum is separable and L-BFGS-B on it maximises each start's ``V+``; every
        start's value and gradient come out of one vectorised batch.
        """
        size = self.layout.size
        x = flat.reshape(-1, size)
        count = x.shape[0]
        steps = 1e-7 * np.maximum(1.0, np.abs(x))
        upper = np.array([np.inf if high is None else high for _, high in self.layout.box])
        steps = np.where(x + steps > upper[None, :], -steps, steps)   # inward at an upper bound
        batch = np.repeat(x[:, None, :], size + 1, axis=1)
        index = np.arange(size)
        batch[:, index + 1, index] += steps
        values = self.values(batch.reshape(-1, size)).reshape(count, size + 1)
        gradient = (values[:, 1:] - values[:, :1]) / steps
        return -float(values[:, 0].sum()), -gradient.reshape(-1)


def linear_worst_start(tube: Tube, bounds: PlantBounds, level: float,
                       realisations: int, rng: np.random.Generator) -> list[np.ndarray]:
    """
    Return starts at the worst case of the exact linear step (the linear maximiser).

    For sampled arrival times (ends or uniform), the slip corners held over the period and
    the noise corners, the linear step is affine, ``xi+ = M xi + g + G nu``
    (:func:`skidsync_ros.core.offline.verification.step_map`); its maximiser on the level set is
    ``z = (mu I - H)^-1 f`` at the S-lemma's mu (or the top eigenvector when f = 0). The
    best few realisations become packed starts.
    """
    layout = _Layout(bounds)
    model = tube.model
    p = tube.shape_matrix
    values, vectors = np.linalg.eigh(p)
    root = vectors @ np.diag(np.sqrt(values)) @ vectors.T
    root_inv = vectors @ np.diag(1.0 / np.sqrt(values)) @ vectors.T
    beta = bounds.slip_band
    scored: list[tuple[float, np.ndarray]] = []
    for _ in range(realisations):
        arrival = random_arrivals(model, rng, bounds.max_delay, bool(rng.random() < 0.5))
        rate = bounds.turn_rate * float(rng.choice([-1.0, 1.0]))
        for sr in (-1.0, 1.0):
            for sl in (-1.0, 1.0):
                m, g, inject = step_map(model, tube.gain, arrival, 1.0 + beta * sl,
                                        1.0 + beta * sr, rate)
                a = math.sqrt(level) * root @ m @ root_inv
                for sv in (-1.0, 1.0):
                    for sw in (-1.0, 1.0):
                        nu = np.array([sv * bounds.noise[0], sw * bounds.noise[1]])
                        b = root @ (g + inject @ nu)
                        z = _ball_maximiser(a, b)
                        value = float(np.sum((a @ z + b) ** 2))
                        x = np.zeros(layout.size)
                        s = layout.slices
                        x[s['z']] = z   # xi = sqrt(c) P^-1/2 z
                        x[s['nu']] = nu
                        x[s['tau']] = arrival + bounds.sampling_time * np.arange(
                            bounds.delay_steps + 1)
                        x[s['mu_r']] = 1.0 + beta * sr
                        x[s['mu_l']] = 1.0 + beta * sl
                        x[s['phase']] = 0.5 * bounds.slip_step
                        x[s['w_d']] = rate
                        scored.append((value, x))
    scored.sort(key=lambda item: -item[0])
    return [x for _, x in scored[:4]]


def _ball_maximiser(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return a maximiser of ``||A z + b||^2`` on ``||z|| = 1`` (S-lemma or eigenvector)."""
    h = a.T @ a
    f = a.T @ b
    values, vectors = np.linalg.eigh(0.5 * (h + h.T))
    top = vectors[:, -1]
    if np.linalg.norm(f) < 1e-14:
        return top
    coords = vectors.T @ f
    low, high = values[-1] + 1e-12, values[-1] + np.linalg.norm(f) + 1.0
    for _ in range(200):
        mu = 0.5 * (low + high)
        if np.sum(coords ** 2 / (mu - values) ** 2) > 1.0:
            low = mu
        else:
            high = mu
    z = vectors @ (coords / (high - values))
    norm = np.linalg.norm(z)
    if norm < 0.5:   # the hard case: add the top eigenvector to reach the sphere
        z = z + math.sqrt(max(0.0, 1.0 - norm * norm)) * top
    return z / np.linalg.norm(z)


@dataclass(frozen=True)
class LevelResult:
    """
    The worst case found on one level.

    Attributes
    ----------
    level
        c.
    promise
        ``1 + lam (c - 1)``: what the level schedule relies on.
    worst
        the largest ``xi+' P xi+`` found.
    xi
        its state (on the level set).
    command
        its ``du_k`` (noise included).
    arrival
        its arrival times relative to t_k.
    slip_right
        its ``mu_r`` per slip cell.
    slip_left
        its ``mu_l`` per slip cell.
    turn_rate
        its w_D.
    starts
        number of optimiser starts.

    """

    level: float
    promise: float
    worst: float
    xi: np.ndarray
    command: np.ndarray
    arrival: np.ndarray
    slip_right: np.ndarray
    slip_left: np.ndarray
    turn_rate: float
    starts: int

    @property
    def holds(self) -> bool:
        """Return True when no state found leaves the promise."""
        return self.worst <= self.promise

    def summary(self) -> str:
        """One line naming the level and the worst case."""
        return (f'level {self.level:g}: max xi+\'P xi+ = {self.worst:.6f} against the '
                f'promise 1 + lambda (c - 1) = {self.promise:.6f} (delays '
                f'{np.round(self.arrival + 0.0, 3).tolist()} s, mu_r '
                f'{self.slip_right.min():.3f}..{self.slip_right.max():.3f}, mu_l '
                f'{self.slip_left.min():.3f}..{self.slip_left.max():.3f}, w_D '
                f'{self.turn_rate:.4f} rad/s, e = {np.round(self.xi[:3], 4).tolist()})')


def check_level(tube: Tube, bounds: PlantBounds, level: float, starts: int, seed: int,
                iterations: int, progress: Optional[Progress] = None) -> LevelResult:
    """
    Search one level's boundary (see :func:`adversarial_check`); seeded by seed and level.

    ``progress`` is called with the iteration count at most every 2 s.
    """
    say = progress or (lambda message: None)
    clock = {'last': time.monotonic(), 'iteration': 0}

    def tick(_: np.ndarray) -> None:
        clock['iteration'] += 1
        if time.monotonic() - clock['last'] > 2.0:
            say(f'nonlinear check, level {level:g}: iteration {clock["iteration"]}/'
                f'{iterations}')
            clock['last'] = time.monotonic()

    rng = np.random.default_rng([seed, int(round(level * 1e6))])
    objective = _Objective(tube, bounds, level)
    promise = 1.0 + tube.contraction * (level - 1.0)
    initial = linear_worst_start(tube, bounds, level, 8, rng)
    initial += [objective.layout.random(rng) for _ in range(starts)]
    say(f'nonlinear check, level {level:g}: {len(initial)} starts (L-BFGS-B, '
        f'{iterations} iterations), promise {promise:.6f}')
    found = minimize(objective.negative_with_gradient, np.concatenate(initial), jac=True,
                     method='L-BFGS-B', bounds=objective.layout.box * len(initial),
                     options={'maxiter': iterations, 'maxfun': 4 * iterations},
                     callback=tick)
    candidates = np.vstack([found.x.reshape(len(initial), -1), np.asarray(initial)])
    values = objective.values(candidates)
    best = int(np.argmax(values))
    best_value, best_x = float(values[best]), candidates[best]
    parts = objective.unpack(best_x[None, :])
    return LevelResult(
        level=float(level), promise=promise, worst=best_value, xi=parts['xi'][0],
        command=parts['command'][0], arrival=parts['arrival'][0],
        slip_right=parts['mu_r'][0], slip_left=parts['mu_l'][0],
        turn_rate=float(parts['w_d'][0]), starts=len(initial))


def adversarial_check(tube: Tube, levels: Sequence[float], *, starts: int = 16, seed: int = 0,
                      max_delay: Optional[float] = None,
                      slip_step: float = SIMULATOR_SLIP_STEP, iterations: int = 200,
                      progress: Optional[Progress] = None, jobs: int = 1) -> list[LevelResult]:
    """
    Maximise ``xi+' P xi+`` on each level's boundary over the uncertainty (module docstring).

    Parameters
    ----------
    tube
        K, P, lambda and the model's bounds (Ts, vD, G, Nbar, beta, noise, w_max).
    levels
        the levels c to search (1 and the departure and corner levels).
    starts
        random starts per level, besides the linear worst-case starts.
    seed
        seed of every random start.
    max_delay
        tau_max (default ``Nbar Ts``).
    slip_step
        the slip grid (the simulator's 10 ms).
    iterations
        L-BFGS-B iterations per start.
    progress
        called with a line at least every few seconds.
    jobs
        levels searched at once, each in its own process (the same results as one: each
            level has its own seed).

    """
    bounds = tube_bounds(tube, max_delay, slip_step)
    say = progress or (lambda message: None)
    workers = max(1, min(int(jobs), len(levels)))
    if workers == 1:
        return [check_level(tube, bounds, float(level), starts, seed, iterations, say)
                for level in levels]
    listed = ', '.join(f'{float(level):g}' for level in levels)
    with ProcessPoolExecutor(workers, mp_context=pool_context()) as pool:
        futures = [pool.submit(check_level, tube, bounds, float(level), starts, seed,
                               iterations) for level in levels]
        results = []
        for future in futures:
            with heartbeat(say, f'nonlinear check: levels {listed} in {workers} processes'):
                results.append(future.result())
    return results


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Search the tube of a delays file on the nonlinear plant; print one line per level."""
    parser = argparse.ArgumentParser(prog='python -m skidsync_ros.core.offline.nonlinear_check')
    parser.add_argument('scenario')
    parser.add_argument('--delays', required=True, help='delays file holding K, P, lambda')
    parser.add_argument('--levels', type=float, nargs='*', default=None,
                        help='levels to search (default: 1 and corner_level_max)')
    parser.add_argument('--starts', type=int, default=12)
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args(argv)
    tube, scenario = tube_from_delays(args.scenario, args.delays)
    levels = args.levels or [1.0, tube.level_max]
    results = adversarial_check(tube, levels, starts=args.starts, seed=args.seed,
                                max_delay=scenario.control.max_delay)
    for result in results:
        print(('holds   ' if result.holds else 'BROKEN  ') + result.summary())
    return 0 if all(result.holds for result in results) else 1


if __name__ == '__main__':
    raise SystemExit(main())
