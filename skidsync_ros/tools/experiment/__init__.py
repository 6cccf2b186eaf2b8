"""
``experiment``: the paper's experiment end to end (Sect. IV, Tables I-II, Figs. 3-6).

Usage::

    experiment [--scenario config/paper_scenario.yaml] [--runs 10] [--seed S]
               [--windows exact|hull] [--output DIR] [--domain-ids 80-89] ...
    python -m skidsync_ros.tools.experiment ...

1. **Offline phase** (Sect. III.A): the delays file next to the scenario (``X_scenario.yaml``
   -> ``X_delays.yaml``, or ``--delays``) is reused when its ``scenario_digest`` is the
   scenario's SHA-256; otherwise (missing or stale) :func:`run_offline` computes it. Either
   way it is written into the output directory, and the nodes load that copy.
2. **Runs** (Sect. IV): each run starts the real nodes, each in its own process, over DDS on
   loopback (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) in a run-specific
   ``ROS_DOMAIN_ID``: the coordinator, the simulation (lockstep pacing, ``/clock``), one
   tracker per robot (namespace ``/<robot>``) and the monitor (advisory: ``safety_stop``
   off, so that the claims measure the method, not the safety net). Every node but the
   simulation runs on sim time. This process hosts the ``driver`` node, a lockstep
   participant that makes the requests at exact sim times and records every topic from
   the wire (``driver.py``).
3. **Requests** (Sect. IV, Table I): robot 1 asks at t = 0; every other robot at a time
   drawn from a Gaussian (mean ``--request-mean`` 30 s, standard deviation
   ``--request-sd`` 15 s) truncated to [0, ``--request-max`` = 60 s], rounded up to the
   next control instant. The paper says only "a Gaussian distribution in the range
   [0, 60] s"; mean and spread are ours.
4. **End**: a run ends at the last planned arrival (the grants are predicted with the
   coordinator's own :class:`GrantBook`) plus ``--tail``; every robot must have reported
   ``arrived`` by then (claim 5).
5. **Outputs** in ``DIR/<UTC timestamp>/``: ``report.md``, ``summary.json``, tables,
   figures, ``delays.yaml``, one bag per run (``bags/run_NN``, MCAP, recorded from the
   live topics) and the nodes' logs (``logs/run_NN/``); see ``docs/experiment.md``.

Modules: :mod:`.cli` (options, checks, :func:`main`), :mod:`.processes` (node processes,
domain claims), :mod:`.driver` (the ROS driver node), :mod:`.recorder` (the raw
subscriptions of the bag), :mod:`.runner` (requests, the delays file, the run loop),
:mod:`.outputs` (tables, figures, summary, report). The names below are re-exported for
the callers of the single-module tool.
"""

from skidsync_ros.tools.experiment.cli import (build_parser, check_arguments, console_main,
                                               DEFAULT_DOMAINS, DEFAULT_SCENARIO,
                                               EXIT_BAD_INPUT, EXIT_CLAIM_FAILED,
                                               EXIT_INTERRUPTED, find_scenario, main)
from skidsync_ros.tools.experiment.driver import DRIVER, Driver, DriverState, request_order
from skidsync_ros.tools.experiment.outputs import (make_output_dir, software_versions,
                                                   write_outputs)
from skidsync_ros.tools.experiment.processes import (claim_domain, MAX_DOMAIN_ID,
                                                     NodeProcess, parse_domain_ids,
                                                     RunError, stop_all)
from skidsync_ros.tools.experiment.runner import (default_delays_path, draw_request_times,
                                                  Experiment, predict_grants,
                                                  prepare_delays, quantise, RunOutcome,
                                                  RunPlan, simulation_seed)

__all__ = [
    'build_parser', 'check_arguments', 'claim_domain', 'console_main', 'default_delays_path',
    'DEFAULT_DOMAINS', 'DEFAULT_SCENARIO', 'draw_request_times', 'DRIVER', 'Driver',
    'DriverState', 'EXIT_BAD_INPUT', 'EXIT_CLAIM_FAILED', 'EXIT_INTERRUPTED', 'Experiment',
    'find_scenario', 'main', 'make_output_dir', 'MAX_DOMAIN_ID', 'NodeProcess',
    'parse_domain_ids', 'predict_grants', 'prepare_delays', 'quantise', 'request_order',
    'RunError', 'RunOutcome', 'RunPlan', 'simulation_seed', 'software_versions', 'stop_all',
    'write_outputs',
]
