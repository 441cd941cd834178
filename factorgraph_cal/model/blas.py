"""numpy's BLAS on one thread, where this package does its linear algebra.

A calibration's matrices are small (parameter blocks of 30–60, pose blocks of 6): on a loaded
machine OpenBLAS threads made one 32×32 eigh take 11–16 ms instead of 0.1 ms (docs/gtsam.md), a
session's identifiability check 24 ms instead of 1.3 ms, and a plan of 5,000 candidates and 60 poses
6.4 s instead of 2.5 s. GTSAM's own linear algebra (Eigen, no TBB) is unaffected."""
from __future__ import annotations

import functools

_CONTROLLER = None


def single_threaded_blas():
    """A context in which numpy's BLAS runs on one thread (threadpoolctl), restored on leaving."""
    global _CONTROLLER
    if _CONTROLLER is None:
        from threadpoolctl import ThreadpoolController

        _CONTROLLER = ThreadpoolController()  # finds the loaded BLAS libraries once (~1 ms)
    return _CONTROLLER.limit(limits=1, user_api="blas")


def single_threaded(function):
    """``function`` run inside single_threaded_blas (a decorator)."""

    @functools.wraps(function)
    def run(*args, **kwargs):
        with single_threaded_blas():
            return function(*args, **kwargs)

    return run
