"""numpy's BLAS on one thread, where this package does its linear algebra.

A calibration's matrices are small (parameter blocks of 30–60, pose blocks of 6): on them OpenBLAS
threads cost far more than they save, most of all on a loaded machine (docs/gtsam.md). GTSAM's own
linear algebra (Eigen, no TBB) is unaffected."""
from __future__ import annotations

import functools

_CONTROLLER = None


def single_threaded_blas():
    """A context in which numpy's BLAS runs on one thread (threadpoolctl), restored on leaving."""
    global _CONTROLLER
    if _CONTROLLER is None:
        from threadpoolctl import ThreadpoolController

        _CONTROLLER = ThreadpoolController()  # finds the loaded BLAS libraries once
    return _CONTROLLER.limit(limits=1, user_api="blas")


def single_threaded(function):
    """``function`` run inside single_threaded_blas (a decorator)."""

    @functools.wraps(function)
    def run(*args, **kwargs):
        with single_threaded_blas():
            return function(*args, **kwargs)

    return run
