"""Monte Carlo trials (certify's recalibrations, plan's random baselines, reproduce-paper's seed
studies) in this process, on a local Dask cluster, or on an existing Dask cluster.

Every trial carries its own seed, so the results are the same whatever the number of workers and
whatever order they finish in; they are returned in the order of the inputs. dask.distributed is
imported only when workers are asked for.
"""
from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from contextlib import contextmanager


class ClusterUnavailable(RuntimeError):
    """The Dask scheduler named by the user cannot be reached."""


@contextmanager
def dask_client(jobs: int, scheduler: str | None):
    """A dask.distributed Client: on ``scheduler`` (``tcp://HOST:PORT``) when given, else on a local
    cluster of ``jobs`` single-threaded worker processes, closed on exit."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise ClusterUnavailable(f"cannot reach the Dask scheduler {scheduler}: {str(exc).splitlines()[0]}") from None
        try:
            yield client
        finally:
            client.close()
        return
    # one thread per worker: the trials are numpy/GTSAM bound and hold the GIL in places;
    # no dashboard: it would bind a port and print a warning when bokeh is missing
    with LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


def run_trials(function: Callable, items: Sequence, *, shared=None, jobs: int = 1, scheduler: str | None = None,
               progress: bool = False, desc: str = "trials", unit: str = "trial") -> list:
    """``function(shared, item)`` for every item (``function(item)`` when ``shared`` is None), in the
    order of ``items``. ``jobs`` > 1 runs them on a local Dask cluster of that many workers, and
    ``scheduler`` on an existing cluster; ``shared`` is sent to every worker once. A progress bar
    (tqdm) counts finished trials when ``progress``."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(items), desc=desc, unit=unit)
    call = (lambda item: function(item)) if shared is None else (lambda item: function(shared, item))
    try:
        if jobs <= 1 and not scheduler:
            out = []
            for item in items:
                out.append(call(item))
                bar and bar.update()
            return out
        from distributed import as_completed

        with dask_client(jobs, scheduler) as client:
            if shared is None:
                futures = client.map(function, items, pure=False)
            else:
                handle = client.scatter(shared, broadcast=True)
                futures = client.map(function, [handle] * len(items), items, pure=False)
            for _ in as_completed(futures):
                bar and bar.update()
            return client.gather(futures)
    finally:
        bar and bar.close()
