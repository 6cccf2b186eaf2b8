"""
Probe which tube LMIs of our form are feasible once the nonlinear terms are in them.

Evidence for issue 10 (docs/paper-deviations.md, "What a certificate for the nonlinear
plant needs"). For each configuration ``slip_band,heading_cap_deg,speed_cap,level_cap`` it
builds the tube LMIs of :mod:`skidsync_ros.core.offline.tube` on the shipped scenario with

- the departure of a *delay-consistent* start: the tracker sends the feed-forward
  ``[vD, 0]`` for Nbar periods before its reference starts moving, half a delay range
  later, so the history at the first closed-loop step holds no stop commands and the
  error lies in the box ``ex0 + vD Nbar Ts / 2 + beta vD Nbar Ts``,
  ``theta0 + 2 beta vD / G Nbar Ts``, ``ey0 + vD (1 + beta) sin(theta) Nbar Ts``
  (:func:`delay_consistent_departure`: exact kinematics, any arrival order of the
  identical go commands);
- a heading cap and a feedback speed cap imposed on the level cap (they bound the
  coefficients of the quasi-LPV blocks: ``|e_theta|`` and ``|dv|``), so that the
  coupling ``ey' = v sinc(e_theta) e_theta`` stays away from 0;
- with (``nonlinear``) or without (``linear``) the blocks of
  :func:`skidsync_ros.core.common.model.nonlinear_terms` for those caps,

and solves every lambda of the scenario's grid. It prints one line per configuration:
feasible (with the objective and the departure level) or infeasible. Usage::

    .venv/bin/python scripts/probe_nonlinear_lmi.py [--scenario FILE] CONFIG ...

A configuration that is infeasible for the whole grid is evidence (a solver verdict on a
grid of lambdas, not a proof for every lambda) that no tube of this form exists for it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from typing import Optional, Sequence

import numpy as np

from skidsync_ros.core.common.model import AugmentedErrorModel, SignalBounds, with_nonlinear_terms
from skidsync_ros.core.io.scenario import load_scenario, Scenario
from skidsync_ros.core.offline import tube as tube_module

#: Odometry-noise command bound assumed (what the shipped tube's K needs, rounded up).
NOISE_COMMAND = (0.002, 0.01)


def delay_consistent_departure(model: AugmentedErrorModel, initial_error: Sequence[float],
                               slip_band: float) -> list[np.ndarray]:
    """Vertices of the error box at the first closed-loop step, zero history (docstring)."""
    speed, gauge = model.speed, model.track_gauge
    span = model.delay_steps * model.sampling_time
    ex = initial_error[0] + speed * span / 2.0 + slip_band * speed * span
    theta = initial_error[2] + 2.0 * slip_band * speed / gauge * span
    ey = initial_error[1] + speed * (1.0 + slip_band) * math.sin(theta) * span
    vertices = []
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            for st in (1.0, -1.0):
                xi = np.zeros(model.state_dim)
                xi[:3] = [sx * ex, sy * ey, st * theta]
                vertices.append(xi)
    return vertices


def probe(scenario: Scenario, slip_band: float, heading_cap: float, speed_cap: float,
          level_cap: float, nonlinear: bool) -> tuple[Optional[tube_module.Tube], float]:
    """Solve the grid for one configuration; return the best tube (or None) and seconds."""
    changed = dataclasses.replace(
        scenario, control=dataclasses.replace(scenario.control, slip_band=slip_band))
    model = tube_module.scenario_model(changed, NOISE_COMMAND)
    yaw_box = changed.limits.yaw_rate_max - changed.tube.max_turn_rate
    models = tube_module.scenario_lmi_models(changed, NOISE_COMMAND)
    if nonlinear:
        signals = SignalBounds(speed_deviation=speed_cap + NOISE_COMMAND[0],
                               yaw_deviation=yaw_box + NOISE_COMMAND[1], heading=heading_cap)
        models = with_nonlinear_terms(models, signals)
    box = [changed.limits.error_box[0], changed.limits.error_box[1], heading_cap]
    synthesizer = tube_module.TubeSynthesizer(
        model, box, [speed_cap, yaw_box],
        tube_module.initial_corner_states(model, changed.initial_error), level_cap,
        delay_consistent_departure(model, changed.initial_error, slip_band), lmi_models=models)
    started = time.monotonic()
    tubes = [synthesizer.solve(lam) for lam in changed.tube.lambda_grid]
    found = [tube for tube in tubes if tube is not None]
    best = min(found, key=lambda tube: tube.objective) if found else None
    return best, time.monotonic() - started


def parse_config(text: str) -> tuple[float, float, float, float]:
    """``slip_band,heading_cap_deg,speed_cap,level_cap`` -> numbers (heading in rad)."""
    parts = text.split(',')
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(
            f'expected slip_band,heading_cap_deg,speed_cap,level_cap, got {text!r}')
    try:
        band, heading, speed, level = (float(part) for part in parts)
    except ValueError as error:
        raise argparse.ArgumentTypeError(f'expected four numbers, got {text!r}') from error
    return band, math.radians(heading), speed, level


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Print one line per configuration and LMI variant."""
    parser = argparse.ArgumentParser(prog='scripts/probe_nonlinear_lmi.py')
    parser.add_argument('--scenario', default='config/paper_scenario.yaml')
    parser.add_argument('--variant', choices=('linear', 'nonlinear', 'both'), default='both')
    parser.add_argument('configs', nargs='+', type=parse_config,
                        metavar='slip_band,heading_cap_deg,speed_cap,level_cap')
    args = parser.parse_args(argv)
    scenario = load_scenario(args.scenario)
    variants = ((False, True) if args.variant == 'both'
                else ((args.variant == 'nonlinear'),))
    grid = ', '.join(f'{lam:g}' for lam in scenario.tube.lambda_grid)
    print(f'scenario {scenario.name}, lambda grid [{grid}], delay-consistent departure')
    for band, heading, speed, level in args.configs:
        for nonlinear in variants:
            best, seconds = probe(scenario, band, heading, speed, level, nonlinear)
            label = (f'slip {band:.2f}, |e_theta| <= {math.degrees(heading):.0f} deg, '
                     f'|dv| <= {speed:.2f} m/s, level cap {level:g}, '
                     f'{"nonlinear" if nonlinear else "linear"}:')
            if best is None:
                print(f'{label} infeasible for every lambda ({seconds:.0f} s)', flush=True)
                continue
            model = best.model
            departure = max(best.level(xi) for xi in delay_consistent_departure(
                model, scenario.initial_error, band))
            print(f'{label} feasible, lambda {best.contraction:g}, trace(Q_xy) '
                  f'{best.objective:.4f} m^2, departure level {departure:.2f} '
                  f'({seconds:.0f} s)', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
