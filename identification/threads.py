"""One BLAS thread for the engine's dense work.

The matrices of an identification or a pose design are small (tens of parameters; Jacobians of a few thousand
rows) and their products are many: OpenBLAS's threads cost more to wake than they save, and on a machine
another process keeps busy they spin against it (the solve of 1000 poses took 0.8-3.7 s with the default
threads against 0.09-0.13 s with one, issue 14). threadpoolctl limits them for the duration of a call, whichever
BLAS numpy was built with, and restores them after.
"""

from __future__ import annotations

import functools

from threadpoolctl import threadpool_limits


def one_blas_thread(fn):
    """``fn`` run with BLAS limited to one thread (restored on return)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        import scipy.linalg  # noqa: F401 - its own OpenBLAS, loaded now so that the limit covers it too (a library
        # first loaded inside the call ran with every thread)
        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)
    return wrapper
