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
import os
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from .errors import ParameterError, RhjaxError, check_int, check_real
from .resources import usable_cores

try:  # the optional extra; without it `cluster_client` raises ClusterError before a plugin is made
    from distributed.diagnostics.plugin import WorkerPlugin as _WorkerPlugin
except ImportError:  # pragma: no cover
    _WorkerPlugin = object


class ClusterError(RhjaxError, ConnectionError):
    """No Dask scheduler at the address given, or `distributed` is not installed."""


# Dask's background work on a local cluster's processes, slowed down or off. On 2 cores with 2 pinned workers
# every wake-up takes CPU from a task: idle, the client (scheduler and nannies) and the two workers used 1.44 s
# of CPU per 10 s with distributed's defaults and 0.20 s with these; in 3 interleaved 512-point wall scans
# (h = 2.5, batches of 32) the client's CPU fell from 0.9–1.7 s to 0.4–0.5 s and the steady throughput rose
# 1.02–1.35× (benchmarks/README.md §3b). Only for clusters `cluster_client` starts: a user's scheduler and
# workers keep their own configuration.
LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,  # the statistical profiler: the task thread's stack every 10 ms
    "distributed.admin.tick.interval": "1s",  # event-loop health checks, every 20 ms
    "distributed.admin.system-monitor.interval": "5s",  # the dashboard's CPU, memory and network samples, 500 ms
    "distributed.worker.memory.monitor-interval": "1s",  # the memory-limit checks, 100 ms
}


def config_environment(config: dict) -> dict[str, str]:
    """Dask configuration as the `DASK_...` environment variables a new worker process reads at start."""
    return {"DASK_" + key.upper().replace(".", "__").replace("-", "_"): str(value) for key, value in config.items()}


def _distributed():
    try:
        import distributed
    except ImportError as exc:  # the optional extra
        raise ClusterError("Dask scans need the 'distributed' package: pip install 'rhjax[cluster]'") from exc
    return distributed


#: The scheduler address schemes `cluster_client` connects to: Dask's plain TCP (a bare HOST:PORT is TCP too).
#: Dask's others need what `cluster_client` does not take: tls:// a `Security` with certificates, ucx:// the
#: UCX extras, inproc:// a scheduler in this very process.
SCHEMES = ("tcp",)

#: The most local worker processes `cluster_client(workers=...)` starts (the bound of `rhjax scan --workers`).
MAX_WORKERS = 1024


@contextlib.contextmanager
def cluster_client(*, workers: int | None = None, scheduler: str | None = None, timeout: float = 10.0):
    """A `distributed.Client` for a scan, closed (with its local cluster) on exit.

    **Main arguments:**

    - `workers`: start a `LocalCluster` of this many single-threaded worker processes (1-1024).
    - `scheduler`: or connect to a running scheduler, e.g. `"tcp://10.0.0.5:8786"` (`dask scheduler`); only
      `tcp://HOST:PORT` addresses (or `HOST:PORT`), see `SCHEMES`.

    **Other arguments:**

    - `timeout`: seconds (> 0) to wait for the scheduler to accept the connection and answer Dask's handshake
      before `ClusterError` (a server that accepts and stays silent, or answers in another protocol, is no
      scheduler either).
    """
    if (workers is None) == (scheduler is None):
        raise ParameterError("cluster_client: give exactly one of 'workers' and 'scheduler'")
    timeout = check_real("timeout", timeout, 0.0, None, lo_open=True)
    if workers is not None:
        workers = check_int("workers", workers, 1, MAX_WORKERS)
    elif not isinstance(scheduler, str):
        raise ParameterError(f"parameter 'scheduler' = {scheduler!r}: must be a Dask scheduler address, a string "
                             "tcp://HOST:PORT")
    distributed = _distributed()
    if workers is not None:
        share = core_shares(workers)
        # One task thread per worker process: the batch program is the unit of parallelism. Each worker gets
        # its own share of the cores for XLA's and MKL's threads (`worker_environment`, `_PinCores`), so N
        # workers on C cores run C compute threads, not XLA's N × C (distributed itself only sets MKL/OpenMP
        # to one thread). Pinned also with one core each: two unpinned single-threaded workers shared cores with
        # each other and the client (2 workers on 2 cores, interleaved rounds: 0.86–1.49× one process unpinned,
        # 1.17–1.75× pinned; benchmarks/README.md §3b). Dask's own background work slowed down in every
        # process of the cluster (`LOCAL_CLUSTER_CONFIG`: this one's scheduler and nannies, the workers' env).
        import dask

        env = {**worker_environment(len(share[0])), **config_environment(LOCAL_CLUSTER_CONFIG)}
        with dask.config.set(LOCAL_CLUSTER_CONFIG), \
                distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                         dashboard_address=None, env=env) as cluster, \
                distributed.Client(cluster) as client:
            client.register_plugin(_PinCores(share), name="rhjax-pin-cores")
            yield client
        return
    address = _tcp_address(scheduler)
    hint = "start one with 'dask scheduler' and give its tcp://HOST:PORT address"
    # Dask's `timeout` bounds only the TCP connect: the handshake read after it has none, so a server that
    # accepts and never answers hung `Client(...)` for good, and one answering in another protocol (HTTP)
    # had its first bytes read as a frame length (an exabyte allocation). The handshake is read first here,
    # under a deadline, and any failure to read one is this error.
    _check_handshake(distributed, scheduler, address, timeout, hint)
    try:
        client = distributed.Client(address, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"no Dask scheduler at {scheduler!r} ({type(exc).__name__}: {exc}); {hint}") from exc
    with client:
        yield client


def _tcp_address(scheduler: str) -> str:
    """`scheduler` as `tcp://HOST:PORT`, else `ParameterError` naming it, the supported schemes and the form
    (Dask's other schemes failed with a `TypeError` from deep inside its connectors)."""
    from distributed.comm.addressing import parse_host_port

    scheme, sep, location = scheduler.strip().rpartition("://")
    want = (f"parameter 'scheduler' = {scheduler!r}: must be a Dask scheduler address tcp://HOST:PORT (schemes "
            f"supported: {', '.join(s + '://' for s in SCHEMES)}; HOST:PORT alone is tcp://)")
    if sep and scheme not in SCHEMES:
        raise ParameterError(f"{want}, not {scheme}://")
    try:
        host, port = parse_host_port(location)
    except ValueError:
        host, port = "", 0
    if not host or not 1 <= port <= 65535:
        raise ParameterError(f"{want} with PORT in [1, 65535]")
    return f"tcp://{location}"


def _check_handshake(distributed, scheduler: str, address: str, timeout: float, hint: str) -> None:
    """`ClusterError` unless `address` accepts a connection and sends Dask's handshake within `timeout` s."""
    import asyncio
    import threading

    async def probe():
        comm = await distributed.comm.connect(address, timeout=timeout)
        await comm.close()

    outcome: list = []
    # The connect's own `timeout` ends first for an address that refuses or does not route (Dask's OSError,
    # named as such); the deadline, a second later, for a server that accepted and stays silent.
    deadline = timeout + 1.0

    def run():
        try:
            # cancelled at the deadline: Dask's comm then aborts its stream, so nothing is left open
            asyncio.run(asyncio.wait_for(probe(), deadline))
            outcome.append(None)
        except BaseException as exc:  # noqa: BLE001 - every way of not being a scheduler, reported below
            outcome.append(exc)

    # A thread with its own event loop: the caller may be running one already (a notebook), where a second
    # one cannot run in its thread.
    thread = threading.Thread(target=run, name="rhjax-scheduler-handshake", daemon=True)
    thread.start()
    thread.join(deadline + 10.0)  # the probe ends by its own deadline; the margin is for a loop that did not
    exc = outcome[0] if outcome else TimeoutError()
    if exc is None:
        return
    if isinstance(exc, TimeoutError):
        why = f"it accepted the connection but sent no Dask handshake within {deadline:g} s"
    elif isinstance(exc, OSError):  # refused, unreachable, closed by the other end (Dask's CommClosedError)
        why = f"{type(exc).__name__}: {exc}"
    else:
        text = str(exc)
        why = (f"it answered, but not in Dask's protocol ({type(exc).__name__}: "
               f"{text[:160] + '…' if len(text) > 160 else text})")
    raise ClusterError(f"no Dask scheduler at {scheduler!r} ({why}); {hint}") from exc


def core_shares(workers: int, cores: list[int] | None = None) -> list[list[int]]:
    """The cores (this process's CPU affinity, else `os.cpu_count()`) dealt out to `workers` local worker processes:
    disjoint, equal shares of `⌊C / workers⌋` cores (at least one; with more workers than cores, shared in turn)."""
    workers = check_int("workers", workers, 1)  # a share of zero workers is a ZeroDivisionError
    if cores is None:
        cores = usable_cores()
    per = max(1, len(cores) // workers)
    return [[cores[(k * per + j) % len(cores)] for j in range(per)] for k in range(workers)]


def worker_environment(threads: int) -> dict[str, str]:
    """Environment of a local worker process that may use `threads` compute threads: the BLAS/MKL/OpenMP thread
    counts, and for one thread XLA's CPU client without its multi-threaded Eigen pool (XLA sizes that pool by
    the process's CPU affinity, which `_PinCores` narrows when a worker has several cores)."""
    n = str(int(threads))
    env = {"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n}
    if threads == 1:
        env["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), "--xla_cpu_multi_thread_eigen=false"]).strip()
    return env


class _PinCores(_WorkerPlugin):
    """Worker plugin: restricts worker `k` of a `LocalCluster` (named 0 … N−1) to its share of the cores (one core
    included), before its first task creates XLA's thread pool (every thread of the process, so whichever one
    starts JAX)."""

    def __init__(self, shares: list[list[int]]):
        self.shares = shares

    def setup(self, worker):
        name = worker.name
        if not hasattr(os, "sched_setaffinity") or not isinstance(name, int) or not 0 <= name < len(self.shares):
            return
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(OSError):
                os.sched_setaffinity(int(tid), self.shares[name])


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
