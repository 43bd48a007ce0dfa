"""`rhjax reproduce --quick` regenerates every figure and a report whose checks agree with the paper."""

import subprocess
import sys

import numpy as np
import pytest

from rhjax.reproduce import CHECKS, PAPER_FIGURES, agreement_table

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    proc = subprocess.run([sys.executable, "-m", "rhjax.cli", "reproduce", "--quick", "--out", str(out),
                           "--no-progress"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_every_figure_is_a_valid_png(quick_run):
    for fig, scenes in PAPER_FIGURES.items():
        assert (quick_run / f"{fig}.png").read_bytes()[:8] == PNG
        for scene in scenes:
            assert (quick_run / "scenes" / f"{scene}.png").read_bytes()[:8] == PNG
            assert (quick_run / "scenes" / f"{scene}.h5").stat().st_size > 0


def test_report_agreement_column(quick_run):
    table = agreement_table(quick_run / "report.md")
    assert set(table) == {c.figure for c in CHECKS}
    for check in CHECKS:
        verdict = table[check.figure]
        if check.explained:
            # Known differences from the paper must point at their explanation when they occur.
            assert verdict == "yes" or check.explained in verdict, (check.figure, verdict)
        else:
            assert verdict == "yes", (check.figure, verdict)


def test_sigkill_during_reproduce_keeps_every_earlier_output(tmp_path):
    """`rhjax reproduce` killed while it writes its first scene's HDF5 file: the earlier run's scene files,
    figures and report are untouched (every output is written to a temporary and renamed)."""
    import signal
    import textwrap

    from rhjax.io import read_result, write_result

    out = tmp_path / "out"
    (out / "scenes").mkdir(parents=True)
    first = next(iter(PAPER_FIGURES.values()))[0]
    earlier = {out / "report.md": b"earlier report", out / "fig2.png": b"earlier figure",
               out / "scenes" / f"{first}.png": b"earlier scene figure"}
    for path, data in earlier.items():
        path.write_bytes(data)
    h5 = write_result(out / "scenes" / f"{first}.h5", scene=first, kind="rop", params={}, metrics={"rop_peaks": 1.0},
                      groups={"rop": {"Ra": np.arange(3.0)}})
    script = textwrap.dedent(f"""
        import os, signal
        import numpy as np
        import rhjax.scenes.run
        from rhjax.cli import main
        from rhjax.scenes.result import SceneResult

        class DiesWhenWritten:
            def __array__(self, dtype=None, copy=None):
                os.kill(os.getpid(), signal.SIGKILL)

        def run_scene(name, overrides=None, quick=False):
            return SceneResult(name, "rop", {{}}, {{"rop_peaks": 2.0}}, {{"rop": {{"Ra": DiesWhenWritten()}}}}, {{}}, {{}})

        rhjax.scenes.run.run_scene = run_scene
        main(["reproduce", "--quick", "--no-progress", "--out", {str(out)!r}])
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    for path, data in earlier.items():
        assert path.read_bytes() == data, path
    assert read_result(h5)["metrics"]["rop_peaks"] == 1.0


def _draw_a_cell_figure(tmp_path):
    import functools

    from rhjax.mesh.cell import cell_mesh
    from rhjax.plot import plot_rop

    mesh = cell_mesh(n_compartments=40, lloyd_iterations=5)
    return functools.partial(plot_rop, mesh, np.linspace(1.0, 1.2, mesh.n), np.linspace(0.0, 1.0, mesh.n), title="t")


def test_figure_worker_draws_queued_figures_and_names_each_failure(tmp_path):
    """`FigureWorker` (reproduce's second process) draws every queued figure atomically; a failing one is named
    in a `FigureError` raised when the block ends, after the others are drawn; a draw function that cannot be
    pickled (a lambda) is drawn in this process instead."""
    import functools

    from rhjax.errors import FigureError
    from rhjax.plot import FigureWorker, plot_rop

    good = _draw_a_cell_figure(tmp_path)
    bad = functools.partial(plot_rop, None, np.ones(3), np.ones(3))  # no mesh: fails inside the worker
    with pytest.raises(FigureError, match=r"bad\.png.*AttributeError") as info:
        with FigureWorker() as worker:
            worker.submit(good, tmp_path / "good.png")
            worker.submit(bad, tmp_path / "bad.png")
            worker.submit(lambda tmp: good(tmp), tmp_path / "inline.png")
            worker.submit(good, tmp_path / "after.png")
    assert "good.png" not in str(info.value)
    for name in ("good.png", "inline.png", "after.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG, name
    assert not (tmp_path / "bad.png").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["after.png", "good.png", "inline.png"]  # no temporaries
    assert worker._proc.returncode == 0


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/status"), reason="reads /proc (Linux)")
def test_figure_worker_never_outlives_its_parent(tmp_path):
    """A parent killed with SIGKILL (no clean-up runs) closes the worker's stdin: the worker exits."""
    import os
    import time

    script = ("import time; from rhjax.plot import FigureWorker; w = FigureWorker(); print(w._proc.pid, flush=True); "
              "time.sleep(120)")
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    parent.kill()
    parent.wait()

    def running(pid):
        try:
            with open(f"/proc/{pid}/status") as fh:
                return "\tZ" not in next(line for line in fh if line.startswith("State:"))
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 60
    while running(worker) and time.monotonic() < deadline:
        time.sleep(0.2)
    if running(worker):
        os.kill(worker, 9)
        pytest.fail("the figure worker outlived its killed parent by 60 s")
