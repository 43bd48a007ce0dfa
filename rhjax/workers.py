"""Helper processes on this machine: run picklable calls while this process computes (`rhjax reproduce`).

`rhjax reproduce` runs the ROP scenes and draws every figure in helper processes while it solves the walls:
matplotlib's layout and JAX's tracing are Python under the GIL, so threads would not overlap them; processes
do, one per core. (Scans spread over machines use Dask, `rhjax.distributed`; this is the one-machine case of
a few long, known jobs, where a cluster's start-up would cost more than it saves.)

Each helper is a plain `python` subprocess fed pickled jobs on its stdin, answering on its stdout — not
`multiprocessing`, whose spawned children re-import the caller's main module (a user's script without a
`__main__` guard would run again) and whose forked children inherit JAX's threads. A helper exits when its
stdin closes, so it never outlives its parent, even one killed with SIGKILL. Ctrl-C is the parent's to handle
(helpers ignore SIGINT; the parent closes their stdin).
"""

from __future__ import annotations

import concurrent.futures
import pickle
import subprocess
import sys
import threading
from pathlib import Path

from .errors import RhjaxError, check_int

__all__ = ["Helpers", "WorkerError", "MAX_PROCESSES"]

#: The most helper processes `Helpers` starts: the bound of `rhjax.reproduce(helpers=...)` (0-8, where 0 starts
#: none). Each helper is a Python process importing JAX and matplotlib on its own, so more than there are
#: jobs running side by side costs memory and start-up without overlapping anything more.
MAX_PROCESSES = 8


class WorkerError(RhjaxError, RuntimeError):
    """A job failed in a helper process with an exception that could not be sent back as itself, could not be
    unpickled there, or its helper stopped before answering."""


class Helpers:
    """`processes` helper Python processes running picklable calls (`submit`), each job's answer a `Future`.

    **Arguments:** `processes` (1-8, `MAX_PROCESSES`).

    Use as a context manager: `submit(fn, *args, helper=None, **kwargs)` queues `fn(*args, **kwargs)` on helper
    number `helper` (default the one with the fewest unfinished jobs) and returns a
    `concurrent.futures.Future` of its return value or exception (the warnings it issued are issued again
    by `Helpers.result(future)`, in the thread that takes the answer). Jobs of one helper run in order. A job
    that cannot be pickled runs here, at once; one that pickles by reference to something the helper cannot
    import (a function defined in the `__main__` script) fails with `WorkerError`: a helper is a fresh Python
    process, so a job's function must come from an importable module. Leaving the block waits for every job;
    leaving it with an exception stops the helpers at once (their unfinished jobs fail with `WorkerError`).
    """

    def __init__(self, processes: int = 2):
        # before any process starts: max(1, int(...)) made 0 or -3 one helper and 2.7 two
        processes = check_int("processes", processes, 1, MAX_PROCESSES)
        root = str(Path(__file__).resolve().parent.parent)
        # -P: the helper's sys.path does not start with the current folder; rhjax's own root comes first
        code = f"import sys; sys.path.insert(0, {root!r}); from rhjax.workers import _serve; _serve()"
        self._procs = [subprocess.Popen([sys.executable, "-P", "-c", code], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE) for _ in range(processes)]
        self._lock = threading.Lock()
        self._pending: list[dict[int, concurrent.futures.Future]] = [{} for _ in self._procs]
        self._next = 0
        self._readers = [threading.Thread(target=self._read, args=(k,), daemon=True, name=f"rhjax-helper-{k}")
                         for k in range(len(self._procs))]
        for reader in self._readers:
            reader.start()

    @property
    def processes(self) -> int:
        return len(self._procs)

    def submit(self, fn, /, *args, helper: int | None = None, **kwargs) -> concurrent.futures.Future:
        """Queue `fn(*args, **kwargs)` (see the class) on helper number `helper` (0 … processes − 1, or None for
        the least busy); returns its `Future`."""
        if helper is not None:  # -1 would have run on the last helper, 5 of 2 raised IndexError
            helper = check_int("helper", helper, 0, len(self._procs) - 1)
        future: concurrent.futures.Future = concurrent.futures.Future()
        with self._lock:
            job_id = self._next
            self._next += 1
        try:
            job = pickle.dumps((fn, args, kwargs), protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:  # a closure or a live model: run it here
            return _run_here(future, fn, args, kwargs)
        order = [helper] if helper is not None else sorted(range(len(self._procs)), key=lambda k: len(self._pending[k]))
        for k in order:
            with self._lock:
                self._pending[k][job_id] = future
            try:
                # the job id travels outside the pickle, so that the helper can answer a job it cannot unpickle
                self._procs[k].stdin.write(len(job).to_bytes(8, "little") + job_id.to_bytes(8, "little") + job)
                self._procs[k].stdin.flush()
                return future
            except (BrokenPipeError, OSError, ValueError):  # that helper is gone: the next one
                with self._lock:
                    self._pending[k].pop(job_id, None)
        return _run_here(future, fn, args, kwargs)

    def _read(self, k: int) -> None:
        """Answers of helper `k` to their futures; when it stops, its unanswered jobs fail with its exit status."""
        proc = self._procs[k]
        while True:
            try:
                job_id, ok, value, caught = pickle.load(proc.stdout)
            except Exception:
                break
            with self._lock:
                future = self._pending[k].pop(job_id, None)
            if future is None:
                continue
            future.warnings = caught  # issued again by `result`, in the thread that takes the answer
            if ok:
                future.set_result(value)
            else:
                future.set_exception(value)
        status = proc.wait()
        with self._lock:
            left, self._pending[k] = self._pending[k], {}
        for future in left.values():
            if not future.done():
                future.set_exception(WorkerError(f"the helper process stopped (exit status {status}) before "
                                                 "finishing this job"))

    @staticmethod
    def result(future: concurrent.futures.Future, timeout: float | None = None):
        """`future.result(timeout)`, after issuing here the warnings its job issued in the helper."""
        import warnings

        value = future.exception(timeout)  # waits
        for category, message in getattr(future, "warnings", ()):
            warnings.warn(message, category, stacklevel=2)
        if value is not None:
            raise value
        return future.result()

    def _close_inputs(self) -> None:
        for proc in self._procs:
            if proc.stdin and not proc.stdin.closed:
                try:
                    proc.stdin.close()
                except OSError:
                    pass

    def close(self, *, wait: bool = True) -> None:
        """Close the helpers' inputs and wait until they have answered every job and exited; without `wait`
        (the caller failed or was interrupted) stop them at once: their unfinished jobs fail with `WorkerError`
        (a file a job was writing is left as it was: rhjax writes every file atomically)."""
        self._close_inputs()
        for proc, reader in zip(self._procs, self._readers):
            if not wait:
                proc.kill()
            proc.wait()
            reader.join()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(wait=exc_type is None)


def _run_here(future, fn, args, kwargs):
    try:
        future.set_result(fn(*args, **kwargs))
    except Exception as exc:
        future.set_exception(exc)
    return future


def _portable(exc: BaseException) -> BaseException:
    """`exc` if it survives pickling (rhjax's errors do), else a `WorkerError` with its text."""
    import traceback

    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return WorkerError("".join(traceback.format_exception_only(exc)).strip())


def _serve() -> None:
    """A helper process: run each job from stdin, answer `(job id, ok, value or exception, warnings)`."""
    import os
    import queue
    import signal
    import warnings

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # the answers get their own copy of the stdout pipe, and file descriptor 1 becomes stderr: nothing a job
    # prints, from Python or from a library's C code, can corrupt the answers
    answers = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    jobs_in = sys.stdin.buffer
    jobs: queue.Queue = queue.Queue()

    def read():
        # take every job as it comes, so that the parent never blocks on a full pipe while a job runs
        while True:
            head = jobs_in.read(16)
            if len(head) < 16:
                jobs.put(None)
                return
            jobs.put((int.from_bytes(head[8:], "little"), jobs_in.read(int.from_bytes(head[:8], "little"))))

    threading.Thread(target=read, daemon=True).start()
    while (item := jobs.get()) is not None:
        job_id, job = item
        ok, value, caught = False, None, []
        try:
            fn, args, kwargs = pickle.loads(job)
        except Exception as exc:
            # pickle sends a module-level function by name and the helper imports it from its module: a
            # `__main__` script's function is not in the helper's `__main__`. Answered under the job's id, which
            # travels outside the pickle (an answer without one was dropped, and the job waited forever).
            value = WorkerError(
                f"the job could not be unpickled in the helper process ({type(exc).__name__}: {exc}): a helper is "
                "a fresh Python process that imports a job's function and arguments by module and name, so they "
                "must be importable there: define the function in a module (installed or on PYTHONPATH), not in "
                "the __main__ script or at an interactive prompt")
        else:
            try:
                with warnings.catch_warnings(record=True) as record:
                    warnings.simplefilter("always")
                    value, ok = fn(*args, **kwargs), True
                caught = [(w.category, str(w.message)) for w in record]
            except Exception as exc:
                value = _portable(exc)
        try:
            answer = pickle.dumps((job_id, ok, value, caught), protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # an unpicklable return value
            answer = pickle.dumps((job_id, False, WorkerError(f"the job's result cannot be sent back: {exc}"), caught))
        answers.write(answer)
        answers.flush()
