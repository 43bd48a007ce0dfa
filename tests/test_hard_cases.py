"""Hard cases (issue 6) stay stable: converge with a finite, small residual or raise a documented error.

The table of cases lives in `benchmarks/hard_cases.py` (its report script writes the table with times);
here every case runs once in the quick configuration and its outcome is asserted. Slow tier:
`pytest -m slow tests/test_hard_cases.py` (a few minutes on 2 cores, mostly JIT compiles per mesh).
"""

import math
import sys
from pathlib import Path

import pytest

from rhjax.errors import ConvergenceError, RhjaxError

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import hard_cases  # noqa: E402  (benchmarks/hard_cases.py: the table of cases)

pytestmark = pytest.mark.slow

DOCUMENTED = (RhjaxError,)  # ParameterError, MeshError, ConvergenceError, StabilityError
STEADY_TOL = 1e-8  # solve_rop default steady_tol
SHELL_RESIDUAL = 1e-7  # µN; the quick table's shell residuals are 2.8e-13 – 2.5e-10


@pytest.mark.parametrize("case", [c for c in hard_cases.CASES if c.quick], ids=lambda c: c.name)
def test_hard_case_converges_or_raises_a_documented_error(case):
    try:
        out = case.run(True)
    except hard_cases.Unsupported as exc:
        assert case.expect is hard_cases.Unsupported, f"unexpectedly unsupported: {exc}"
        return  # expected: reported as unsupported (the float32 test below checks the report)
    except DOCUMENTED as exc:
        msg = str(exc)
        assert msg and len(msg) > 20, "the error must say what went wrong"
        if case.expect not in (None,) and isinstance(case.expect, type):
            assert isinstance(exc, case.expect), f"expected {case.expect.__name__}, got {type(exc).__name__}: {msg}"
            if case.match:
                import re

                assert re.search(case.match, msg), msg
        else:
            assert case.expect is None, f"{case.name} should converge, raised {type(exc).__name__}: {msg}"
        if isinstance(exc, ConvergenceError):
            assert exc.iterations is not None and exc.residual is not None
        return
    assert case.expect in (None, "converged"), f"{case.name} should have raised {case.expect}"
    assert out["iterations"] is not None and out["iterations"] > 0
    assert math.isfinite(out["residual"]), out
    if case.model == "rop":
        assert out["residual"] <= STEADY_TOL, out
    else:  # ‖r‖₂ in µN: the Newton stops at 1e-9·‖f_ext‖, and these walls carry ‖f_ext‖ ≲ 100 µN
        assert out["residual"] <= SHELL_RESIDUAL, out
    for key in ("alignment", "w_max"):
        if key in out:
            assert math.isfinite(out[key]), out
    if "alignment" in out:
        assert -1.0 <= out["alignment"] <= 1.0
    if case.gradient:
        assert out["grad_finite"], f"non-finite gradient: {out['grad']}"


def test_float32_is_reported_as_unsupported_not_silently_run_in_float64():
    names = {c.name: c for c in hard_cases.CASES}
    for name in ("shell/float32", "rop/float32"):
        row = hard_cases.run_case(names[name], True)
        assert row["outcome"].startswith("unsupported: ") and "dtype" in row["outcome"], row
