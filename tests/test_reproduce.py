"""`rhjax reproduce --quick` regenerates every figure and a report whose checks agree with the paper."""

import subprocess
import sys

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
