"""numpy's BLAS on one thread for a whole command or service process (threadpoolctl).

A calibration's matrices are small (parameter blocks of 30–60, pose blocks of 6): BLAS threads cost
more in hand-over than they save on them (docs/gtsam.md). GTSAM's own linear algebra (Eigen) does not
use BLAS. The CLI's main and the service's create_app set the limit; Dask's workers start with it."""

from __future__ import annotations


def one_blas_thread():
    """numpy's BLAS limited to one thread (threadpoolctl): restored on leaving it as a context, held
    for the process otherwise. numpy is imported first: threadpoolctl limits the libraries loaded."""
    import numpy  # noqa: F401
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")
