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
