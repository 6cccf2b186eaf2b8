"""
The experiment's report (paper Sect. IV, Figs. 3-6), in three modules.

- :mod:`~skidsync_ros.core.report.metrics`: the summary numbers of a run and the claims of
  Sect. IV (numpy only);
- :mod:`~skidsync_ros.core.report.tables`: the Table II and eq. 42 analogues (Markdown,
  CSV) and ``report.md``;
- :mod:`~skidsync_ros.core.report.figures`: Figs. 3-6 and the schedule chart (matplotlib,
  the only module of the package that imports it).

:mod:`~skidsync_ros.core.report.comparison` runs the baselines for a run's requests (the
closed loop without coordination, the hull and zone-reservation schedules); its names are
not attributes of the package.

Importing this package imports none of them, so ``metrics`` and ``tables`` load without
matplotlib. For the callers written before the split, each public name of the three
modules is also an attribute of the package, resolved from its module on first use
(PEP 562): ``report.compute_metrics`` loads ``metrics`` only, ``report.plot_distances``
loads ``figures`` and with it matplotlib. ``report.plain`` is
:func:`skidsync_ros.core.io.bagio.plain_json`. New code imports the module it needs.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

#: Module of each public name offered as an attribute of the package.
HOMES: dict[str, tuple[str, ...]] = {
    'metrics': ('CLAIM_KEYS', 'GrantRecord', 'RunMetrics', 'Claim', 'pose_distances',
                'closest_approach', 'pair_closest_approaches', 'monitor_discrepancy',
                'compute_metrics', 'run_claims',
                'evaluate_claims', 'all_passed', 'format_number', 'forbidden_starts',
                'metrics_json', 'claims_json'),
    'tables': ('timing_table_markdown', 'TIMING_COLUMNS', 'timing_table_csv',
               'delta_matrices_markdown', 'deltas_csv', 'table_markdown', 'report_markdown',
               'baseline_markdown', 'BASELINE_COLUMNS', 'baselines_csv'),
    'figures': ('COLOURS', 'BOUND_COLOUR', 'FIGURE_FILES', 'save_figure', 'plot_distances',
                'plot_tracking_errors', 'plot_velocities', 'plot_snapshot', 'plot_schedule',
                'plot_no_coordination'),
}


def __getattr__(name: str) -> Any:
    """Return a public name of metrics, tables or figures, importing only its module."""
    home: ModuleType
    if name == 'plain':
        from skidsync_ros.core.io.bagio import plain_json
        return plain_json
    if name in HOMES['metrics']:
        from skidsync_ros.core.report import metrics as home
    elif name in HOMES['tables']:
        from skidsync_ros.core.report import tables as home
    elif name in HOMES['figures']:
        from skidsync_ros.core.report import figures as home
    else:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    return getattr(home, name)


def __dir__() -> list[str]:
    """List the names offered by :func:`__getattr__` with the package's own."""
    return sorted({*globals(), 'plain', *(name for names in HOMES.values() for name in names)})
