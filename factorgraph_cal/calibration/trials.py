"""Monte Carlo trials (certify's recalibrations, plan's random baselines, reproduce-paper's seed
studies) in this process, on a local Dask cluster, or on an existing Dask cluster.

Every trial carries its own seed, so the results are the same whatever the number of workers and
whatever order they finish in; they are returned in the order of the inputs. dask.distributed is
imported only when workers are asked for.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from contextlib import contextmanager


class ClusterUnavailable(RuntimeError):
    """The Dask scheduler named by the user cannot be reached."""


def cores() -> int:
    """CPUs this process may run on: the default number of local workers."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


SCHEDULER_TIMEOUT = 10.0
"""Seconds to wait for a Dask scheduler named by the user before it is said unreachable."""


@contextmanager
def dask_client(jobs: int, scheduler: str | None, timeout: float = SCHEDULER_TIMEOUT):
    """A dask.distributed Client: on ``scheduler`` (``tcp://HOST:PORT``, reached within ``timeout``
    seconds) when given, else on a local cluster of ``jobs`` single-threaded worker processes,
    closed on exit."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{timeout}s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise ClusterUnavailable(
                f"cannot reach the Dask scheduler {scheduler} within {timeout:g} s:"
                f" {str(exc).splitlines()[0]}"
            ) from None
        try:
            yield client
        finally:
            client.close()
        return
    # one thread per worker: the trials are numpy/GTSAM bound and hold the GIL in places;
    # no dashboard: it would bind a port and print a warning when bokeh is missing
    with (
        LocalCluster(
            n_workers=jobs,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


@contextmanager
def trial_client(jobs: int = 1, scheduler: str | None = None, timeout: float = SCHEDULER_TIMEOUT):
    """The Dask client several run_trials calls share (one local cluster started once), or None
    when the trials run in this process (``jobs`` ≤ 1 and no ``scheduler``); ``timeout``: dask_client's."""
    if jobs <= 1 and not scheduler:
        yield None
        return
    with dask_client(jobs, scheduler, timeout) as client:
        yield client


def run_trials(
    function: Callable,
    items: Sequence,
    *,
    shared=None,
    jobs: int = 1,
    scheduler: str | None = None,
    progress: bool = False,
    desc: str = "trials",
    unit: str = "trial",
    client=None,
    on_done: Callable[[int], None] | None = None,
    timeout: float = SCHEDULER_TIMEOUT,
) -> list:
    """``function(shared, item)`` for every item (``function(item)`` when ``shared`` is None), in the
    order of ``items``. ``jobs`` > 1 runs them on a local Dask cluster of that many workers,
    ``scheduler`` on an existing cluster, and ``client`` on an open dask.distributed Client
    (trial_client; jobs and scheduler are then ignored); ``shared`` is sent to every worker once;
    ``timeout``: seconds to reach ``scheduler`` (dask_client).
    A progress bar (tqdm) counts finished trials when ``progress``; ``on_done(index)`` is called as
    each trial finishes (index into ``items``), e.g. to step a caller's own progress bar."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(items), desc=desc, unit=unit)

    def done(index: int) -> None:
        bar and bar.update()
        on_done and on_done(index)

    call = (lambda item: function(item)) if shared is None else (lambda item: function(shared, item))
    try:
        if client is None and jobs <= 1 and not scheduler:
            out = []
            for k, item in enumerate(items):
                out.append(call(item))
                done(k)
            return out
        if client is not None:
            return _on_client(client, function, items, shared, done)
        with dask_client(jobs, scheduler, timeout) as opened:
            return _on_client(opened, function, items, shared, done)
    finally:
        bar and bar.close()


def _on_client(client, function: Callable, items: Sequence, shared, done: Callable[[int], None]) -> list:
    from distributed import as_completed

    if not len(items):
        return []
    if shared is None:
        futures = client.map(function, items, pure=False)
    else:
        # hash=False: a unique key per call. With the content's hash, a second run_trials on the same
        # client with the same ``shared`` reused the key while the first call's release of it was in
        # flight, and its trials failed with "lost dependencies"
        handle = client.scatter(shared, broadcast=True, hash=False)
        futures = client.map(function, [handle] * len(items), items, pure=False)
    index = {f.key: k for k, f in enumerate(futures)}
    for future in as_completed(futures):
        done(index[future.key])
    return client.gather(futures)
