"""Scans on a Dask cluster: the grid's batches run on `distributed` workers, the client writes the file.

`rhjax.scan.run_scan(..., client=client)` hands each padded batch to a worker, which runs the same jitted
`jax.vmap(point_fn)` batch program as a local scan (compiled once per worker: the point function is
broadcast to every worker once, so each worker keeps one object and JAX's cache keys on it). Finished
batches come back in completion order (`distributed.as_completed`) and only the client writes the HDF5
file, exactly as a local scan does, so kill/resume behaves the same and the file format is unchanged.
A batch whose worker dies is re-run by Dask on another worker; `retries` re-runs one that raised.

The point function travels by (cloud)pickle: use a module-level function or a `functools.partial` of one
(closures over picklable values also work; lambdas typed at an interactive prompt need cloudpickle's
by-value pickling, which Dask uses).

Needs the optional extra: `pip install 'rhjax[cluster]'`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from .errors import ParameterError, RhjaxError


class ClusterError(RhjaxError, ConnectionError):
    """No Dask scheduler at the address given, or `distributed` is not installed."""


def _distributed():
    try:
        import distributed
    except ImportError as exc:  # the optional extra
        raise ClusterError("Dask scans need the 'distributed' package: pip install 'rhjax[cluster]'") from exc
    return distributed


@contextlib.contextmanager
def cluster_client(*, workers: int | None = None, scheduler: str | None = None, timeout: float = 10.0):
    """A `distributed.Client` for a scan, closed (with its local cluster) on exit.

    **Main arguments:**

    - `workers`: start a `LocalCluster` of this many single-threaded worker processes.
    - `scheduler`: or connect to a running scheduler, e.g. `"tcp://10.0.0.5:8786"` (`dask scheduler`).

    **Other arguments:**

    - `timeout`: seconds to wait for the scheduler before `ClusterError`.
    """
    if (workers is None) == (scheduler is None):
        raise ParameterError("cluster_client: give exactly one of 'workers' and 'scheduler'")
    distributed = _distributed()
    if workers is not None:
        if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
            raise ParameterError(f"parameter 'workers' must be a positive integer, got {workers!r}")
        # One thread per worker process: the batch program is the unit of parallelism, and JAX's own
        # threads per process are what a core is for.
        with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                      dashboard_address=None) as cluster, distributed.Client(cluster) as client:
            yield client
        return
    try:
        client = distributed.Client(scheduler, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"no Dask scheduler at {scheduler!r} ({type(exc).__name__}: {exc}); start one with "
                           "'dask scheduler' and give its tcp://HOST:PORT address") from exc
    with client:
        yield client


def _run_batch(make_batch_fn: Callable, batch: dict) -> dict:
    # Runs on a worker: the same compiled batch program as a local scan, results back as numpy.
    import jax

    return {k: np.asarray(v) for k, v in jax.device_get(make_batch_fn()(batch)).items()}


def dask_batches(client, make_batch_fn: Callable, batches: Iterable[tuple[np.ndarray, dict]], *, retries: int = 3,
                 in_flight: int | None = None) -> Iterator[tuple[np.ndarray, dict]]:
    """`(indices, outputs)` of each `(indices, padded batch)` in `batches`, computed on `client`'s workers by
    `make_batch_fn()` (e.g. `functools.partial(rhjax.scan.batched, point_fn)`), in the order they finish.

    At most `in_flight` batches (default four per worker thread) are queued at once, so a large grid is
    not all submitted up front. Pending batches are cancelled if the caller stops early (an error, Ctrl-C).
    """
    distributed = _distributed()
    if in_flight is None:
        in_flight = 4 * max(1, sum(client.nthreads().values()))
    # Once per worker, not per batch: every task then receives the same deserialized point function, on
    # which JAX's cache of the compiled batch program is keyed.
    fn = client.scatter(make_batch_fn, broadcast=True, hash=False)
    todo = iter(batches)
    index, futures = {}, {}
    pending = distributed.as_completed()

    def submit_next() -> bool:
        item = next(todo, None)
        if item is None:
            return False
        idx, batch = item
        fut = client.submit(_run_batch, fn, batch, retries=retries, pure=False)
        index[fut.key], futures[fut.key] = idx, fut
        pending.add(fut)
        return True

    try:
        for _ in range(in_flight):
            if not submit_next():
                break
        for fut in pending:
            outputs = fut.result()
            futures.pop(fut.key)
            yield index.pop(fut.key), outputs
            submit_next()
    finally:
        if futures:
            client.cancel(list(futures.values()))
