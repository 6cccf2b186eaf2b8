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
Caution: ``TubeSynthesizer.solve`` returns None on a solver failure as well, and with the
nonlinear terms Clarabel fails (``NumericalError``) rather than certifying infeasibility.

``--form capped`` and ``--form scheduled`` (session 5) solve the forms of
:mod:`skidsync_ros.core.offline.scheduled_tube` as margin problems, which return a
verdict: ``t*`` per lambda (``t* < 0`` feasible, ``t* > 0`` infeasible). A fifth field
of a configuration is the yaw cap (rad/s; default the feedback's share of the yaw
limit). ``capped`` prints the linear and the nonlinear verdicts (``--variant``);
``scheduled`` the idealised speed-scheduled gain (vertices ``vD -+ speed cap``, zero
slip; ``--spread`` overrides the vertices, ``--no-remainders`` drops the remainders).
``--lyapunov switched|neighbours|frozen`` with ``--vertices N`` gives each of N grid
speeds its own Q (form (b), necessary conditions: every pair, pairs one grid step apart,
or each speed on its own). ``--playback`` (capped form) makes the delay constant, as a
playback buffer on the robot would
(:func:`skidsync_ros.core.offline.scheduled_tube.playback_model`; no adversarial search:
the verifier has no such buffer). ``--adversarial`` runs
:func:`skidsync_ros.core.offline.nonlinear_check.adversarial_check` (16 seeded starts
plus the linear worst case, 200 L-BFGS-B iterations) on every tube found, at level 1 and
the level cap::

    .venv/bin/python scripts/probe_nonlinear_lmi.py --form capped --lambdas 0.97,0.98 \
        --adversarial 0,20,0.1,3,0.3
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from typing import Optional, Sequence

from skidsync_ros.core.common.model import SignalBounds, with_nonlinear_terms
from skidsync_ros.core.io.scenario import load_scenario, Scenario
from skidsync_ros.core.offline import scheduled_tube
from skidsync_ros.core.offline.scheduled_tube import delay_consistent_departure
from skidsync_ros.core.offline import tube as tube_module
from skidsync_ros.core.offline.lmi import lmi_certificate
from skidsync_ros.core.offline.nonlinear_check import adversarial_check

#: Odometry-noise command bound assumed (what the shipped tube's K needs, rounded up).
NOISE_COMMAND = (0.002, 0.01)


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


def parse_config(text: str) -> tuple[float, ...]:
    """``slip_band,heading_cap_deg,speed_cap,level_cap[,yaw_cap]`` -> numbers (heading in rad)."""
    parts = text.split(',')
    if len(parts) not in (4, 5):
        raise argparse.ArgumentTypeError(
            f'expected slip_band,heading_cap_deg,speed_cap,level_cap[,yaw_cap], got {text!r}')
    try:
        numbers = [float(part) for part in parts]
    except ValueError as error:
        raise argparse.ArgumentTypeError(f'expected four or five numbers, got {text!r}') \
            from error
    numbers[1] = math.radians(numbers[1])
    return tuple(numbers)


def probe_margin(scenario: Scenario, config: tuple[float, ...], form: str, nonlinear: bool,
                 lambdas: Sequence[float], adversarial: bool, spread: Optional[float],
                 remainders: bool, vertices: int = 2, lyapunov: str = 'common',
                 playback: bool = False) -> None:
    """Print the margin verdict of one form per lambda (and the adversarial search)."""
    band, heading, speed, level = config[:4]
    changed = scheduled_tube.with_slip_band(scenario, band)
    yaw = (config[4] if len(config) == 5
           else changed.limits.yaw_rate_max - changed.tube.max_turn_rate)
    caps = scheduled_tube.SignalCaps(heading=heading, speed=speed, yaw=yaw)
    if form == 'capped':
        synthesizer = scheduled_tube.capped_synthesizer(changed, caps, level, NOISE_COMMAND,
                                                        nonlinear, playback=playback)
        name = ('capped ' + ('nonlinear' if nonlinear else 'linear')
                + (', constant delay (playback)' if playback else ''))
    else:
        synthesizer = scheduled_tube.scheduled_relaxation(
            changed, caps, level, NOISE_COMMAND, speed_spread=spread, remainders=remainders,
            vertices=vertices, lyapunov=lyapunov)
        name = (f'scheduled (spread {speed if spread is None else spread:g} m/s, '
                f'{"with" if remainders else "without"} remainders, {lyapunov} Q'
                + ('' if lyapunov == 'common' else f', {vertices} grid speeds') + ')')
    label = (f'slip {band:.3f}, |e_theta| <= {math.degrees(heading):.0f} deg, '
             f'|dv| <= {speed:.3f} m/s, |dw| <= {yaw:.3f} rad/s, level cap {level:g}, '
             f'{name}')
    for lam in lambdas:
        started = time.monotonic()
        status, margin, tube = synthesizer.solve(lam)
        seconds = time.monotonic() - started
        verdict = ('solver failed' if margin is None
                   else ('feasible' if margin <= 0.0 else 'infeasible'))
        margin_text = 'n/a' if margin is None else f'{margin:.3e}'
        print(f'{label}, lambda {lam:g}: {verdict} (t* = {margin_text}, {status}, '
              f'{seconds:.1f} s)', flush=True)
        if tube is None or not adversarial or playback:
            continue
        report = lmi_certificate(tube.certificate, tube.shape_matrix, tube.gain, lam)
        print(f'  LMI checked in numpy: smallest eigenvalue {report.min_eigenvalue:.3e}, '
              f'multiplier sum {report.multiplier_sum:.9f}', flush=True)
        started = time.monotonic()
        results = adversarial_check(tube, [1.0, level], starts=16, seed=0,
                                    max_delay=changed.control.max_delay, iterations=200)
        for result in results:
            print(('  holds   ' if result.holds else '  BROKEN  ') + result.summary(),
                  flush=True)
        print(f'  adversarial search {time.monotonic() - started:.0f} s', flush=True)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Print one line per configuration and LMI variant."""
    parser = argparse.ArgumentParser(prog='scripts/probe_nonlinear_lmi.py')
    parser.add_argument('--scenario', default='config/paper_scenario.yaml')
    parser.add_argument('--variant', choices=('linear', 'nonlinear', 'both'), default='both')
    parser.add_argument('--form', choices=('tube', 'capped', 'scheduled'), default='tube')
    parser.add_argument('--lambdas', default=None, help='comma-separated (default: grid)')
    parser.add_argument('--adversarial', action='store_true')
    parser.add_argument('--spread', type=float, default=None)
    parser.add_argument('--no-remainders', action='store_true')
    parser.add_argument('--lyapunov', choices=('common', 'switched', 'neighbours', 'frozen'),
                        default='common', help='scheduled form: one Q or one per grid speed')
    parser.add_argument('--vertices', type=int, default=2, help='grid speeds (scheduled)')
    parser.add_argument('--playback', action='store_true',
                        help='capped form: the delay made constant by a playback buffer')
    parser.add_argument('configs', nargs='+', type=parse_config,
                        metavar='slip_band,heading_cap_deg,speed_cap,level_cap[,yaw_cap]')
    args = parser.parse_args(argv)
    scenario = load_scenario(args.scenario)
    variants = ((False, True) if args.variant == 'both'
                else ((args.variant == 'nonlinear'),))
    if args.form != 'tube':
        lambdas = ([float(part) for part in args.lambdas.split(',')] if args.lambdas
                   else list(scenario.tube.lambda_grid))
        for config in args.configs:
            for nonlinear in (variants if args.form == 'capped' else (True,)):
                probe_margin(scenario, config, args.form, nonlinear, lambdas,
                             args.adversarial, args.spread, not args.no_remainders,
                             args.vertices, args.lyapunov, args.playback)
        return 0
    grid = ', '.join(f'{lam:g}' for lam in scenario.tube.lambda_grid)
    print(f'scenario {scenario.name}, lambda grid [{grid}], delay-consistent departure')
    for band, heading, speed, level in (config[:4] for config in args.configs):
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
