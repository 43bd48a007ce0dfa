"""A scene simulates only what it calls for (checked by counting calls and imports, not flags)."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

import rhjax.rop.auxin
from rhjax.scenes.run import run_scene


def _forbid(*_, **__):
    raise AssertionError("a constant-auxin scene called an auxin solver")


def test_constant_auxin_scene_solves_no_auxin(monkeypatch):
    monkeypatch.setattr(rhjax.rop.auxin, "auxin_equilibrium", _forbid)
    monkeypatch.setattr(rhjax.rop.auxin, "auxin_time_stepped", _forbid)
    res = run_scene("fig2c", {"t_max": 20.0})
    np.testing.assert_allclose(res.groups["rop"]["auxin"], 1.2)
    assert res.metrics["auxin_gradient"] == 0.0


def test_gradient_scene_does_solve_auxin(monkeypatch):
    calls = []
    real = rhjax.rop.auxin.auxin_equilibrium

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(rhjax.rop.auxin, "auxin_equilibrium", counting)
    res = run_scene("fig2a", {"t_max": 20.0})
    assert calls == [1]
    assert res.metrics["auxin_gradient"] == pytest.approx(0.2, abs=0.05)


def test_time_stepped_auxin_gives_the_direct_solves_field():
    """`auxin_method=time` integrates Eq 1 to its steady state instead of one linear solve: the same field (its
    steady tolerance). Found by probing: the scene took the solver's `(A, t, residual)` for the field and every
    such run ended in "cannot read tuple"."""
    small = {"n_compartments": 40, "t_max": 20.0}
    direct = run_scene("fig2a", small)
    stepped = run_scene("fig2a", {**small, "auxin_method": "time"})
    A_direct, A_stepped = direct.groups["rop"]["auxin"], stepped.groups["rop"]["auxin"]
    assert A_stepped.shape == (40,)
    np.testing.assert_allclose(A_stepped, A_direct, rtol=1e-8)
    assert stepped.metrics["auxin_gradient"] == pytest.approx(direct.metrics["auxin_gradient"], rel=1e-6)


def test_rop_scene_imports_no_mechanics():
    # (`rhjax.linalg.sparse` is no longer on the list: it is the host linear algebra both models share, and
    # the ROP's Rosenbrock steps factorise through it — LAPACK's band LU — since 2026-12-21)
    script = textwrap.dedent("""
        import sys
        from rhjax.scenes.run import run_scene
        run_scene("fig2b", {"t_max": 5.0})
        loaded = [m for m in sys.modules if m.startswith(("rhjax.mesh.wall", "rhjax.shell", "rhjax.wall"))]
        assert not loaded, loaded
        print("clean")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "clean" in proc.stdout


@pytest.mark.parametrize("value, polish, tol", [(None, True, None), (-1.0, True, None), (0.0, False, None),
                                                 (1e-4, True, 1e-4)])
def test_scene_polish_tol(monkeypatch, value, polish, tol):
    """`polish_tol`: negative (the default) = the solver's handover (`rhjax.rop.POLISH_TOL`), 0 = no polish, a
    positive value = that handover — what each scene hands to `solve_rop`."""
    import rhjax.rop.solve

    seen = {}

    class Stop(Exception):
        pass

    def fake(*args, **kwargs):
        seen.update(kwargs)
        raise Stop

    monkeypatch.setattr(rhjax.rop.solve, "solve_rop", fake)
    with pytest.raises(Stop):
        run_scene("fig2b", {} if value is None else {"polish_tol": value})
    assert seen["polish"] is polish and seen["polish_tol"] == tol, seen


def test_a_rop_scene_says_which_limit_ended_its_run():
    """Out of steps before `t_max` the warning names `max_steps` (the scene setting to raise), not `t_max`."""
    small = {"n_compartments": 40, "aspect": 2.0}
    out_of_steps = r"no steady state: out of steps \(max_steps = 5\) at t = .* s of t_max = .*, [0-5] accepted: residual"
    with pytest.warns(UserWarning, match=out_of_steps + r" .* \(raise max_steps\)"):
        capped = run_scene("fig2b", {**small, "max_steps": 5})
    assert capped.metrics["converged"] == 0.0 and "raise max_steps" in capped.warning
    with pytest.warns(UserWarning, match=r"no steady state by t_max = 3 s: .* \(raise t_max\)"):
        run_scene("fig2b", {**small, "t_max": 3.0})
    assert run_scene("fig2b", {**small, "max_steps": 10**6}).metrics["converged"] == 1.0
