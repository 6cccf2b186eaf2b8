"""
Worker processes of the offline phase: one start method, safe after a solve.

The tube synthesis, the nonlinear check and the windows solve in worker processes when
asked to (``offline --jobs``). ``fork`` is not safe here: once this process has run one
Clarabel solve, a forked child can wait forever on a lock of the solver's runtime that was
held at the fork (reproduced: a solve in the parent, then a forked pool solving the tube
LMIs, hangs in a futex). The workers are therefore started by a *forkserver* that imports
the solver stack once and has never solved anything; each worker is forked from it (fast:
no re-import), and nothing is inherited from this process but the task's arguments.
Where the platform has no forkserver, ``spawn``. The results never depend on the start
method: every solve starts from scratch.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.context

#: Modules the forkserver imports before it forks any worker (import cost paid once).
FORKSERVER_PRELOAD = ('numpy', 'scipy.optimize', 'cvxpy', 'skidsync_ros.core.offline.tube',
                      'skidsync_ros.core.offline.nonlinear_check',
                      'skidsync_ros.core.offline.windows')


def pool_context() -> multiprocessing.context.BaseContext:
    """Return the start method of every worker pool of the package (module docstring)."""
    if 'forkserver' in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context('forkserver')
        context.set_forkserver_preload(list(FORKSERVER_PRELOAD))
        return context
    return multiprocessing.get_context('spawn')
