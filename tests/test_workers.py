"""`rhjax.workers.Helpers`: helper processes that run picklable jobs (reproduce's ROP scenes and figures)."""

import functools
import math
import os
import subprocess
import sys
import time
import types
import warnings

import numpy as np
import pytest

from rhjax.errors import ParameterError, check_int
from rhjax.workers import Helpers

PNG = b"\x89PNG\r\n\x1a\n"


def test_jobs_answer_values_exceptions_and_warnings_in_order():
    """Values come back; a job's rhjax error comes back as itself; its warnings are issued again by `result`;
    jobs of one helper run in submission order; an unpicklable job (a lambda) runs in this process."""
    with Helpers(2) as pool:
        assert pool.processes == 2
        roots = [pool.submit(math.sqrt, float(k), helper=0) for k in range(5)]
        failing = pool.submit(check_int, "n_steps", -3, 1, helper=1)
        warned = pool.submit(warnings.warn, "a warning from the helper", RuntimeWarning)
        here = pool.submit(lambda: os.getpid())
        pids = [pool.submit(os.getpid, helper=k) for k in (0, 1)]
        printed = pool.submit(os.write, 1, b"printed by C-level stdout\n", helper=0)  # must not corrupt answers
        after = pool.submit(math.sqrt, 16.0, helper=0)
        assert [pool.result(f, timeout=60) for f in roots] == [math.sqrt(k) for k in range(5)]
        with pytest.raises(ParameterError, match="n_steps"):
            pool.result(failing)
        with pytest.warns(RuntimeWarning, match="a warning from the helper"):
            assert pool.result(warned) is None
        assert pool.result(here) == os.getpid()
        helper_pids = [pool.result(f) for f in pids]
        assert pool.result(printed, timeout=60) > 0 and pool.result(after, timeout=60) == 4.0
    assert len(set(helper_pids)) == 2 and os.getpid() not in helper_pids


def test_figures_are_drawn_atomically_by_a_helper(tmp_path):
    """A scene figure (a partial of `rhjax.plot`) is drawn in a helper and written atomically; one that fails
    raises its error through the future and leaves no file or temporary."""
    from rhjax.mesh.cell import cell_mesh
    from rhjax.plot import draw_atomically, plot_rop

    mesh = cell_mesh(n_compartments=40, lloyd_iterations=5)
    good = functools.partial(plot_rop, mesh, np.linspace(1.0, 1.2, mesh.n), np.linspace(0.0, 1.0, mesh.n), title="t")
    bad = functools.partial(plot_rop, None, np.ones(3), np.ones(3))  # no mesh: fails inside the helper
    with Helpers(1) as pool:
        drawn = pool.submit(draw_atomically, good, tmp_path / "good.png")
        failed = pool.submit(draw_atomically, bad, tmp_path / "bad.png")
        assert pool.result(drawn) == tmp_path / "good.png"
        with pytest.raises(AttributeError):
            pool.result(failed)
    assert (tmp_path / "good.png").read_bytes()[:8] == PNG
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.png"]  # no temporaries


def test_leaving_with_an_exception_stops_the_helpers_at_once():
    """An interrupted caller does not wait for a long job: the helpers are stopped and the job fails."""
    from rhjax.workers import WorkerError

    tic = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        with Helpers(1) as pool:
            long = pool.submit(time.sleep, 60)
            raise KeyboardInterrupt
    assert time.monotonic() - tic < 30
    with pytest.raises(WorkerError, match="stopped"):
        long.result(timeout=5)


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads /proc (Linux)")
def test_a_helper_never_outlives_its_parent():
    """A parent killed with SIGKILL (no clean-up runs) closes the helper's stdin: the helper exits."""
    script = ("import time; from rhjax.workers import Helpers; h = Helpers(1); print(h._procs[0].pid, flush=True); "
              "time.sleep(120)")
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    helper = int(parent.stdout.readline())

    def running(pid):
        try:
            with open(f"/proc/{pid}/status") as fh:
                return "\tZ" not in next(line for line in fh if line.startswith("State:"))
        except FileNotFoundError:
            return False

    assert running(helper)  # else the check below would pass without testing anything
    parent.kill()
    parent.wait()

    deadline = time.monotonic() + 60
    while running(helper) and time.monotonic() < deadline:
        time.sleep(0.2)
    if running(helper):
        os.kill(helper, 9)
        pytest.fail("the helper outlived its killed parent by 60 s")


def _square(x):
    return x * x


def test_a_job_the_helper_cannot_unpickle_fails_at_once_saying_why(monkeypatch):
    """A function of the `__main__` script pickles here (by name) but cannot be found in the helper's own
    `__main__`: the job fails at once with `WorkerError` saying so (its answer once came without a job id and
    was dropped, so the job waited forever); the helper goes on serving."""
    from rhjax.errors import RhjaxError
    from rhjax.workers import WorkerError

    square = types.FunctionType(_square.__code__, {}, "rhjax_test_square")
    square.__module__, square.__qualname__ = "__main__", "rhjax_test_square"
    monkeypatch.setattr(sys.modules["__main__"], "rhjax_test_square", square, raising=False)
    with Helpers(1) as pool:
        lost = pool.submit(square, 3)
        after = pool.submit(math.sqrt, 9.0)
        with pytest.raises(WorkerError, match=r"could not be unpickled in the helper.*rhjax_test_square.*__main__ "
                                              r"script") as caught:
            pool.result(lost, timeout=20)
        assert isinstance(caught.value, RhjaxError)
        assert pool.result(after, timeout=20) == 3.0


@pytest.mark.parametrize("processes", [0, -3, 9, 2.7, None, True, "2"])
def test_a_bad_number_of_processes_is_refused_before_any_starts(processes, monkeypatch):
    """0 and -3 once started one helper and 2.7 two; None raised TypeError; nothing bounded the count."""
    def no_process(*args, **kwargs):
        raise AssertionError("a helper process was started")

    monkeypatch.setattr(subprocess, "Popen", no_process)
    with pytest.raises(ParameterError, match=r"parameter 'processes' .*must be an integer in \[1, 8\]"):
        Helpers(processes)


def test_a_bad_helper_number_is_refused_by_name():
    """helper=-1 once ran on the last helper, 5 raised IndexError and 1.0 TypeError."""
    with Helpers(2) as pool:
        for helper in (2, 5, -1, 1.0, "0", True):
            with pytest.raises(ParameterError, match=r"parameter 'helper' .*must be an integer in \[0, 1\]"):
                pool.submit(math.sqrt, 4.0, helper=helper)
        pids = {pool.result(pool.submit(os.getpid, helper=k), timeout=60) for k in (np.int64(0), 1)}
    assert len(pids) == 2 and os.getpid() not in pids
