"""`rhjax reproduce --quick` regenerates every figure and a report whose checks agree with the paper."""

import subprocess
import sys

import numpy as np
import pytest

from rhjax.reproduce import CHECKS, PAPER_FIGURES, report_rows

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


# The model's own outcome where it differs from the paper (README, "Where the model differs from the paper"):
# pinned, so that a change of outcome is seen, not absorbed by the report's "no — see ..." text.
KNOWN_DIFFERENCES = {"Fig 2B": "1 peak(s)", "Fig 2D": "1 peak(s)"}


def test_report_agreement_column(quick_run):
    rows = report_rows(quick_run / "report.md")
    assert set(rows) == {c.figure for c in CHECKS}
    assert {c.figure for c in CHECKS if c.explained} == set(KNOWN_DIFFERENCES)
    for check in CHECKS:
        measured, verdict = rows[check.figure]
        if check.explained:  # a known difference: the model's outcome, and the pointer to its explanation
            assert measured.startswith(KNOWN_DIFFERENCES[check.figure]), (check.figure, measured)
            assert verdict == "no — see " + check.explained, (check.figure, verdict)
        else:
            assert verdict == "yes", (check.figure, measured, verdict)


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
        import h5py
        import numpy as np
        import rhjax.scenes.run
        from rhjax.cli import main
        from rhjax.scenes.result import SceneResult

        # killed inside the HDF5 write (the temporary is open, half written): write_result checks its
        # arguments before it opens the file, so a value that dies when read would die before the write
        create = h5py.Group.create_dataset
        def dies_on_ra(self, name, *args, **kwargs):
            if name == "Ra":
                os.kill(os.getpid(), signal.SIGKILL)
            return create(self, name, *args, **kwargs)
        h5py.Group.create_dataset = dies_on_ra

        def run_scene(name, overrides=None, quick=False):
            return SceneResult(name, "rop", {{}}, {{"rop_peaks": 2.0}}, {{"rop": {{"Ra": np.arange(4.0)}}}}, {{}}, {{}})

        rhjax.scenes.run.run_scene = run_scene
        main(["reproduce", "--quick", "--no-progress", "--helpers", "0", "--out", {str(out)!r}])
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    # it died inside the write: its half-written temporary is there (a later run removes it), the file is not
    assert list((out / "scenes").glob(f".{first}.h5.*.tmp.h5"))
    for path, data in earlier.items():
        assert path.read_bytes() == data, path
    assert read_result(h5)["metrics"]["rop_peaks"] == 1.0


def test_helpers_out_of_range_is_refused_before_any_scene(tmp_path, capsys):
    from rhjax.cli import main

    assert main(["reproduce", "--quick", "--helpers", "9", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "helpers" in err and "8" in err, err
    assert not (tmp_path / "out").exists()
