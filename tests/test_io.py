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
        units={"k2": "1/(conc^3 s)", "rop/Ra": "conc"}, descriptions={"rop_peaks": "peak count", "k2": "feedback"},
    )


def test_round_trip_keeps_units_and_params(tmp_path):
    path = _write(tmp_path / "r.h5", 1.0)
    back = read_result(path)
    assert back["attrs"]["scene"] == "demo" and back["attrs"]["rhjax_version"]
    assert back["params"] == {"k2": 0.015, "solver": "rk4", "n": 3}
    assert back["units"]["k2"] == "1/(conc^3 s)" and back["descriptions"] == {"k2": "feedback"}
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
    """`rhjax run` writes through `SceneResult.save`: a field HDF5 cannot hold (it failed half-way through the
    write) is refused before the file is opened, and the previous file is kept."""
    from rhjax.errors import ParameterError
    from rhjax.scenes.run import SceneResult

    path = _write(tmp_path / "run.h5", 3.0)
    bad = SceneResult("demo", "rop", {"k2": 0.015}, {"rop_peaks": 9.0},
                      {"rop": {"Ra": np.arange(3.0), "broken": np.array([object()], dtype=object)}}, {}, {})
    with pytest.raises(ParameterError, match=r"group 'rop' dataset 'broken': must be an array of numbers or "
                                             r"booleans, got dtype object"):
        bad.save(path, figure=False)
    assert read_result(path)["metrics"]["rop_peaks"] == 3.0
    assert os.listdir(tmp_path) == ["run.h5"]


def test_every_scene_kind_describes_every_dataset_and_names_its_units(tmp_path):
    """Found by probing: the ROP `residual` was labelled conc/s (it is relative, 1/s) and ~20 datasets had no
    description (`rop_balance_error`, `mesh/edges`, `shell/sigma`, the Fig 3D profiles, the Fig 4D sweep, the
    coupled groups). One field table (`rhjax.scenes.result.FIELD_DOC`) serves every kind now. The ROP kind and
    fig3b are checked in tests/test_export.py; here the other groups: Fig 3D profiles, the Fig 4D sweep, the
    elongated wall and the coupled chain."""
    from helpers import assert_self_describing
    from rhjax.scenes.run import run_scene

    for name, overrides in (("fig3d", {"h": 5.0}), ("fig4d", {"h": 5.0, "sweep_points": 2}), ("fig4a", {"h": 5.0}),
                            ("coupled-soft", {})):
        path = run_scene(name, overrides, quick=True).save(tmp_path / f"{name}.h5", figure=False)
        assert_self_describing(path)
        with h5py.File(path) as f:
            if name == "coupled-soft":
                assert f["metrics/rop_residual"].attrs["units"] == "1/s"
                assert f["shell/p"].attrs["units"] == "MPa"
            if name == "fig3d":
                assert f["profiles/w_soft"].attrs["units"] == "µm"


def test_a_scene_file_describes_its_parameters_and_stores_counts_and_flags_as_integers(tmp_path):
    """Found by probing: a scene's file held every parameter's unit but none of their descriptions (every ParamSpec
    has one), and the ROP count `rop_peaks` and flag `converged` (and the wall's `valid`, `newton_iterations`,
    `load_steps`) as floats. `read_result` gives the same `params` as before, and the descriptions beside them."""
    import json
    import warnings

    from rhjax.scenes.registry import get_scene
    from rhjax.scenes.result import INTEGER_METRICS
    from rhjax.scenes.run import run_scene

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # t_max = 5 s: no steady state, said by a warning (converged = 0)
        rop = run_scene("fig2b", {"n_compartments": 40, "aspect": 2.0, "t_max": 5.0})
    wall = run_scene("fig4a", {"h": 5.0}, quick=True)
    for res, counts in ((rop, {"rop_peaks", "converged"}), (wall, {"valid", "newton_iterations", "load_steps"})):
        path = res.save(tmp_path / f"{res.scene}.h5", figure=False)
        specs = get_scene(res.scene).specs()
        back = read_result(path)
        assert set(back["params"]) == set(specs) and back["params"] == res.params
        assert back["descriptions"] == {k: s.description for k, s in specs.items()}
        assert back["units"] == {k: s.unit for k, s in specs.items()}
        with h5py.File(path) as f:
            assert json.loads(f["params"].attrs["_descriptions"])["turgor" if res.kind == "shell" else "k2"]
            for k in f["metrics"]:
                kind = f[f"metrics/{k}"].dtype.kind
                assert (kind in "iu") == (k in INTEGER_METRICS), (k, kind)
        assert counts <= set(back["metrics"]) and counts <= INTEGER_METRICS
        for k in counts:
            assert type(back["metrics"][k]) is int and type(res.metrics[k]) is int, k
        assert rop.metrics["converged"] == 0
        for k in set(back["metrics"]) - INTEGER_METRICS:
            assert type(back["metrics"][k]) is float, k


def test_a_file_without_parameter_descriptions_reads_as_before(tmp_path):
    """A file of an earlier rhjax (no `_descriptions`) reads with empty descriptions and the same params."""
    path = _write(tmp_path / "r.h5", 1.0)
    with h5py.File(path, "a") as f:
        del f["params"].attrs["_descriptions"]
    back = read_result(path)
    assert back["params"] == {"k2": 0.015, "solver": "rk4", "n": 3} and back["descriptions"] == {}


def test_result_path_is_checked_before_anything_is_written(tmp_path):
    """Found by probing: `save('')` was a raw ValueError from pathlib; `save('x.vtu')` wrote an HDF5 file that
    `rhjax export` then overwrote with its own output; an unwritable figure path was found only after the HDF5
    file had been written."""
    from rhjax.errors import FileError
    from rhjax.scenes.result import SceneResult

    res = SceneResult("demo", "rop", {}, {"rop_peaks": 1.0}, {}, {}, {"rop_peaks": "peaks"}, plot=lambda path: None)
    with pytest.raises(FileError, match="the file name is empty"):
        res.save("")
    for name in ("r.vtu", "r.txt", "r"):
        with pytest.raises(FileError, match="a result is an HDF5 file, name it FILE.h5"):
            res.save(tmp_path / name, figure=False)
    (tmp_path / "f.png").mkdir()  # the figure's path is a folder
    with pytest.raises(FileError, match="f.png"):
        res.save(tmp_path / "f.h5")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.png"]
    assert res.save(tmp_path / "ok.hdf5", figure=False).exists()


def test_a_wall_result_records_the_solver_that_ran_where_pardiso_is_missing(tmp_path):
    """"Say which one ran in every result file": the requested `wall_solver=auto` was all a file held, the
    solver that ran was dropped on writing (found by probing). With PARDISO hidden the file says superlu."""
    script = textwrap.dedent(f"""
        import sys
        sys.modules["pypardiso"] = None  # as on a machine without it
        import h5py
        from rhjax.scenes.run import run_scene
        path = run_scene("fig3b", quick=True).save({str(tmp_path / "w.h5")!r}, figure=False)
        with h5py.File(path) as f:
            print(f.attrs["solver"], f["params"].attrs["wall_solver"])
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.split() == ["superlu", "auto"]


def test_notes_are_checked_and_read_back(tmp_path):
    from rhjax.errors import ParameterError

    path = write_result(tmp_path / "n.h5", scene="demo", kind="rop", params={}, metrics={}, groups={},
                        notes={"solver": "superlu"})
    assert read_result(path)["attrs"]["solver"] == "superlu"
    with pytest.raises(ParameterError, match="note name 'scene' is reserved"):
        write_result(tmp_path / "m.h5", scene="demo", kind="rop", params={}, metrics={}, groups={},
                     notes={"scene": "other"})
    with pytest.raises(ParameterError, match="note 'solver' = 3: must be a string"):
        write_result(tmp_path / "m.h5", scene="demo", kind="rop", params={}, metrics={}, groups={},
                     notes={"solver": 3})
    assert not (tmp_path / "m.h5").exists()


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


_RACE = """
import os, sys, time
from pathlib import Path
from rhjax.errors import FileError
from rhjax.io import exclusive
start, path = float(sys.argv[1]), sys.argv[2]
while time.time() < start:
    pass
try:
    with exclusive(path):
        a = time.time(); time.sleep(0.3); print("held", a, time.time())
except FileError as exc:
    print("refused", exc)
"""


@pytest.mark.parametrize("stale", [False, True], ids=["no lock", "a dead holder's lock"])
def test_processes_racing_for_one_file_never_hold_it_together(tmp_path, stale):
    """Found by probing: the lock was created empty and its pid written after, so a process reading it at that
    instant took it for a dead holder's, removed it and took its own: two writers at once (1 trial in 15 of 8
    racing processes). Now it appears with its pid in it, and a dead holder's lock is replaced by one process.
    Three trials of 6 processes started at one instant: never two hold the file at once, the others are refused
    (a race: the old code failed this now and then, the dead holder's case most often)."""
    import time

    path = tmp_path / "x.h5"
    for trial in range(3):
        if stale:
            (tmp_path / "x.h5.lock").write_text("4000000\n")  # above any pid: no such process
        start = time.time() + 1.5
        procs = [subprocess.Popen([sys.executable, "-c", _RACE, str(start), str(path)], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True) for _ in range(6)]
        outs = [p.communicate(timeout=60) for p in procs]
        lines = [o.strip() for o, _ in outs]
        held = [ln for ln in lines if ln.startswith("held")]
        assert all(ln.startswith(("held", "refused")) for ln in lines), outs
        spans = sorted((float(a), float(b)) for _, a, b in (ln.split() for ln in held))
        overlapping = any(b1 > a2 for (_, b1), (a2, _) in zip(spans, spans[1:]))
        assert held and not overlapping, lines
        assert not (tmp_path / "x.h5.lock").exists() and not list(tmp_path.glob(".x.h5.lock.*"))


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


# ------------------------------------------------- write_result refuses what read_result cannot give back
# (found by probing, 2026-12-25: each was written and then unreadable, read back altered, or a raw h5py error)

_GOOD = dict(scene="demo", kind="rop", params={"k2": 0.015}, metrics={"m": 1.0}, groups={"rop": {"Ra": np.arange(3.0)}})


@pytest.mark.parametrize("change, message", [
    (dict(metrics={"m": np.arange(3)}), r"metric 'm' = array\(\[0, 1, 2\]\): must be one real number \(NaN allowed\) "
                                        r"or True/False, got an array of shape \(3,\)"),
    (dict(metrics={"m": "hello"}), r"metric 'm' = 'hello': must be one real number .* got str"),
    (dict(metrics={"m": None}), r"metric 'm' = None: must be one real number .* got NoneType"),
    (dict(metrics={"m/n": 1.0}), r"metric name 'm/n': must be a non-empty string without '/'"),
    (dict(metrics=[1.0]), r"parameter 'metrics' must be a dict, got list"),
    (dict(groups={"rop": {"Ra": [np.arange(2), np.arange(3)]}}), r"group 'rop' dataset 'Ra': .* got a ragged sequence"),
    (dict(groups={"rop": {"Ra": np.array(["a", "b"])}}), r"group 'rop' dataset 'Ra': must be an array of numbers"),
    (dict(groups={"rop": np.arange(3)}), r"group 'rop' must be a dict of arrays, got ndarray"),
    (dict(groups={"g/h": {"x": np.arange(3)}}), r"group name 'g/h': must be a non-empty string without '/'"),
    (dict(groups={"rop": {".": np.arange(3)}}), r"group 'rop' dataset name '.': .* other than '.'"),
    (dict(groups={"params": {"x": np.arange(3)}}), r"group name 'params' is reserved: it is the group of the "
                                                   r"parameters"),
    (dict(groups={"metrics": {"x": np.arange(3)}}), r"group name 'metrics' is reserved"),
    (dict(groups={"attrs": {"x": np.arange(3)}}), r"group name 'attrs' is reserved: it is read_result's key"),
    (dict(groups={"units": {"x": np.arange(3)}}), r"group name 'units' is reserved"),
    (dict(params={"": 1.0}), r"parameter name '': must be a non-empty string"),
    (dict(params={"_units": 1.0}), r"parameter name '_units' is reserved"),
    (dict(params={"_descriptions": 1.0}), r"parameter name '_descriptions' is reserved: it is the attribute holding "
                                          r"the parameters' descriptions"),
    (dict(groups={"descriptions": {"x": np.arange(3)}}), r"group name 'descriptions' is reserved"),
    (dict(params={"a": None}), r"parameter 'a' = None: must be a number, True/False, a string without NUL or an array "
                               r"of numbers, got NoneType"),
    (dict(params={"a": {"x": 1}}), r"parameter 'a' = \{'x': 1\}: must be a number, .* got dict"),
    (dict(params={"a": ["x", "y"]}), r"parameter 'a' = \['x', 'y'\]: must be a number, .* got list"),
    (dict(params={"a": 2 ** 70}), r"parameter 'a' = 1180591620717411303424: must be a number"),
    (dict(scene=None), r"parameter 'scene' = None: must be a non-empty string"),
    (dict(kind=""), r"parameter 'kind' = '': must be a non-empty string"),
    (dict(kind="scan"), r"parameter 'kind' = 'scan' is reserved for the files of run_scan"),
    (dict(units={"k2": None}), r"parameter 'units' entry 'k2' = None: must be a string"),
])
def test_write_result_refuses_what_read_result_cannot_give_back_before_writing(tmp_path, change, message):
    from rhjax.errors import ParameterError

    with pytest.raises(ParameterError, match=r"^write_result: " + message):
        write_result(tmp_path / "r.h5", **{**_GOOD, **change})
    assert os.listdir(tmp_path) == []


def test_a_path_of_another_type_is_refused_by_name(tmp_path):
    from rhjax.errors import ParameterError

    with pytest.raises(ParameterError, match=r"write_result: parameter 'path' = b'.*r.h5': must be a file name "
                                             r"\(a str or os.PathLike\), got bytes"):
        write_result(str(tmp_path / "r.h5").encode(), **_GOOD)
    for bad in (None, 3):
        with pytest.raises(ParameterError, match=rf"read_result: parameter 'path' = {bad}: must be a file name"):
            read_result(bad)
    assert os.listdir(tmp_path) == []


def test_params_and_metrics_read_back_as_written(tmp_path):
    """Arrays and lists of numbers as parameters came back as text ('"[1. 2.]"'): now as arrays. Metrics come
    back as Python scalars of their kind (NaN, ints and bools included)."""
    params = {"x": 0.5, "n": 3, "flag": True, "solver": "rk4", "v": np.array([1.0, 2.0]), "l": [1, 2],
              "m": [[True, False]], "z": np.float64("nan")}
    metrics = {"f": 1.5, "i": np.int64(7), "b": np.bool_(True), "nan": float("nan"), "zero_d": np.array(2.0)}
    back = read_result(write_result(tmp_path / "r.h5", **{**_GOOD, "params": params, "metrics": metrics}))
    assert set(back["params"]) == set(params)
    for k, v in params.items():
        np.testing.assert_array_equal(back["params"][k], v)
    assert isinstance(back["params"]["v"], np.ndarray) and back["params"]["m"].dtype == bool
    assert back["metrics"]["i"] == 7 and type(back["metrics"]["i"]) is int
    assert back["metrics"]["b"] is True and np.isnan(back["metrics"]["nan"]) and back["metrics"]["zero_d"] == 2.0


def test_a_file_written_before_the_checks_still_reads(tmp_path):
    """Earlier files stored a list, array or None parameter as text: they read as that text, as before."""
    path = _write(tmp_path / "old.h5", 1.0)
    with h5py.File(path, "a") as f:
        f["params"].attrs["v"] = '"[1. 2.]"'
        f["params"].attrs["none"] = "None"
    back = read_result(path)
    assert back["params"]["v"] == '"[1. 2.]"' and back["params"]["none"] == "None"
    assert back["metrics"]["rop_peaks"] == 1.0


def test_a_foreign_kind_attribute_that_is_an_array_is_named(tmp_path):
    """`kind` stored as an array (a file not written by rhjax, with an rhjax_version attribute): the kind check
    compared arrays and raised numpy's ambiguous-truth ValueError (found by probing)."""
    import h5py

    from rhjax.errors import FileError
    from rhjax.io import open_h5

    path = tmp_path / "foreign.h5"
    with h5py.File(path, "w") as f:
        f.attrs["rhjax_version"] = "0"
        f.attrs["kind"] = np.arange(3)
    with pytest.raises(FileError, match=r"holds a '\[0 1 2\]' result, not a 'scan' file"):
        with open_h5(path, kind="scan"):
            pass
