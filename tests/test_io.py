"""HDF5 results describe themselves and are written atomically."""

import os
import signal
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from rhjax.io import atomic_h5, read_result, write_result


def _write(path, value):
    return write_result(
        path, scene="demo", kind="rop", params={"k2": 0.015, "solver": "rk4", "n": 3},
        metrics={"rop_peaks": value}, groups={"rop": {"Ra": np.arange(3.0)}},
        units={"k2": "1/(conc^3 s)", "rop/Ra": "conc"}, descriptions={"rop_peaks": "peak count"},
    )


def test_round_trip_keeps_units_and_params(tmp_path):
    path = _write(tmp_path / "r.h5", 1.0)
    back = read_result(path)
    assert back["attrs"]["scene"] == "demo" and back["attrs"]["rhjax_version"]
    assert back["params"] == {"k2": 0.015, "solver": "rk4", "n": 3}
    assert back["units"]["k2"] == "1/(conc^3 s)"
    assert back["metrics"]["rop_peaks"] == 1.0
    np.testing.assert_array_equal(back["rop"]["Ra"], np.arange(3.0))
    with h5py.File(path) as f:
        assert f["rop/Ra"].attrs["units"] == "conc"
        assert f["metrics/rop_peaks"].attrs["description"] == "peak count"


def test_failed_write_keeps_previous_file_and_leaves_no_temporary(tmp_path):
    path = _write(tmp_path / "r.h5", 1.0)
    with pytest.raises(RuntimeError):
        with atomic_h5(path) as f:
            f["x"] = np.zeros(10)
            raise RuntimeError("crash mid-write")
    assert read_result(path)["metrics"]["rop_peaks"] == 1.0
    assert os.listdir(tmp_path) == ["r.h5"]


def test_sigkill_mid_write_leaves_a_readable_file(tmp_path):
    path = tmp_path / "r.h5"
    _write(path, 7.0)
    script = textwrap.dedent(f"""
        import os, signal, numpy as np
        from rhjax.io import atomic_h5
        with atomic_h5({str(path)!r}) as f:
            f["big"] = np.zeros(200_000)
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == -signal.SIGKILL
    assert read_result(path)["metrics"]["rop_peaks"] == 7.0


def test_scene_result_save_is_atomic(tmp_path):
    """`rhjax run` writes through `SceneResult.save`: a write that fails half-way keeps the previous file."""
    from rhjax.scenes.run import SceneResult

    path = _write(tmp_path / "run.h5", 3.0)
    bad = SceneResult("demo", "rop", {"k2": 0.015}, {"rop_peaks": 9.0},
                      {"rop": {"Ra": np.arange(3.0), "broken": np.array([object()], dtype=object)}}, {}, {})
    with pytest.raises(TypeError):
        bad.save(path, figure=False)
    assert read_result(path)["metrics"]["rop_peaks"] == 3.0
    assert os.listdir(tmp_path) == ["run.h5"]


# ------------------------------------------------------------------ every file failure is a FileError naming it


def _corrupt(tmp_path, kind):
    good = _write(tmp_path / "good.h5", 1.0)
    data = good.read_bytes()
    path = tmp_path / f"{kind}.h5"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        path.write_bytes(data[: len(data) * 9 // 10])
    elif kind == "random":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "text":
        path.write_text("Ra,Ri\n1,2\n")
    elif kind == "foreign":
        with h5py.File(path, "w") as f:
            f["x"] = 1.0
    elif kind == "folder":
        path.mkdir()
    return path


@pytest.mark.parametrize("kind, message", [
    ("missing", r"missing.h5: no such file"),
    ("empty", r"empty.h5: not an HDF5 file"),
    ("truncated", r"truncated.h5: file is truncated"),
    ("random", r"random.h5: not an HDF5 file"),
    ("text", r"text.h5: not an HDF5 file"),
    ("foreign", r"foreign.h5: not an rhjax file \(no 'rhjax_version' attribute\)"),
    ("folder", r"cannot read .*folder.h5: is a folder, not a file"),
])
def test_unreadable_files_raise_file_error_naming_file_and_problem(tmp_path, kind, message):
    from rhjax.errors import FileError

    path = tmp_path / "missing.h5" if kind == "missing" else _corrupt(tmp_path, kind)
    with pytest.raises(FileError, match=message):
        read_result(path)


@pytest.mark.parametrize("where, message", [
    ("folder", r"cannot write .*: is a folder, not a file"),
    ("under_a_file", r"cannot write .*: a part of the path is a file, not a folder"),
    ("long_name", r"cannot write .*: file name too long"),
    ("proc", r"cannot write /proc/r.h5: the folder does not accept new files"),
])
def test_unwritable_destinations_raise_file_error_and_leave_no_file(tmp_path, where, message):
    from rhjax.errors import FileError

    path = {"folder": tmp_path, "under_a_file": tmp_path / "good.h5" / "r.h5",
            "long_name": tmp_path / ("x" * 240 + ".h5"), "proc": "/proc/r.h5"}[where]
    _write(tmp_path / "good.h5", 1.0)
    with pytest.raises(FileError, match=message):
        _write(path, 2.0)
    assert sorted(os.listdir(tmp_path)) == ["good.h5"]
    assert read_result(tmp_path / "good.h5")["metrics"]["rop_peaks"] == 1.0


def test_files_get_the_usual_mode_and_a_killed_writers_temporary_is_removed(tmp_path):
    from rhjax.io import atomic_path

    mask = os.umask(0)
    os.umask(mask)
    path = _write(tmp_path / "r.h5", 1.0)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask
    # a temporary whose writer no longer runs (pid 2**22 + 1 is above Linux's pid_max default) ...
    stale = tmp_path / ".r.h5.4194305.deadbeef.tmp.h5"
    stale.write_bytes(b"half a file")
    mine = tmp_path / f".r.h5.{os.getpid()}.cafe.tmp.h5"  # ... and one of a live writer
    mine.write_bytes(b"in progress")
    with atomic_path(path) as tmp:
        tmp.write_bytes(b"new")
    assert not stale.exists() and mine.exists() and path.read_bytes() == b"new"


def test_one_writer_per_file_second_process_refused_with_the_holders_pid(tmp_path):
    from rhjax.errors import FileError
    from rhjax.io import exclusive

    path = tmp_path / "scan.h5"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from rhjax.io import exclusive
        with exclusive({str(path)!r}):
            print("locked", flush=True)
            time.sleep(60)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(FileError, match=rf"scan.h5 is being written by process {holder.pid} \(lock .*scan.h5.lock\)"):
            with exclusive(path):
                pass
    finally:
        holder.kill()
        holder.wait()
    with exclusive(path):  # the killed holder's lock is taken over
        assert (tmp_path / "scan.h5.lock").read_text().strip() == str(os.getpid())
    assert not (tmp_path / "scan.h5.lock").exists()


def test_sigkill_while_a_figure_is_written_keeps_the_old_figure(tmp_path):
    """Every output (PNG, VTU, report) goes through `atomic_path`: a kill mid-write keeps the earlier file, and
    the next write removes the killed writer's temporary."""
    from rhjax.io import atomic_path

    png = tmp_path / "fig.png"
    png.write_bytes(b"old figure")
    script = textwrap.dedent(f"""
        import os, signal
        from rhjax.io import atomic_path
        with atomic_path({str(png)!r}) as tmp:
            tmp.write_bytes(b"half a new fig")
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == -signal.SIGKILL
    assert png.read_bytes() == b"old figure"
    assert len(list(tmp_path.glob(".fig.png.*.tmp.png"))) == 1
    with atomic_path(png) as tmp:
        tmp.write_bytes(b"new figure")
    assert png.read_bytes() == b"new figure" and sorted(os.listdir(tmp_path)) == ["fig.png"]


def test_an_empty_file_name_is_a_file_error_not_a_traceback():
    """`rhjax scan --out ""` ended in pathlib's "PosixPath('.') has an empty name" (found by probing the CLI)."""
    from rhjax.errors import FileError
    from rhjax.io import check_writable, exclusive

    with pytest.raises(FileError, match="cannot write '': the file name is empty"):
        check_writable("")
    with pytest.raises(FileError, match="cannot write '': the file name is empty"):
        with exclusive(""):
            pass


def test_read_result_reads_a_scan_file(tmp_path):
    """A scan file was reported as 'corrupt' by read_result (its `done` mask is a root dataset; found by probing)."""
    from rhjax.scan import run_scan

    run_scan("t", lambda p: {"v": p["a"] * 2.0}, {"a": [1.0, 2.0]}, tmp_path / "s.h5", progress=False)
    r = read_result(tmp_path / "s.h5")
    assert r["attrs"]["kind"] == "scan" and r["done"].all()
    np.testing.assert_array_equal(r["results"]["v"].ravel(), [2.0, 4.0])
    np.testing.assert_array_equal(r["axes"]["a"], [1.0, 2.0])
