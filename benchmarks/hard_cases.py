"""Hard cases (issue 6): each must converge (residual reported) or raise a documented `RhjaxError`.

    python benchmarks/hard_cases.py [--quick] [--only PREFIX] [--out DIR]

One table of cases, shared with `tests/test_hard_cases.py` (marked slow):

- **shell** (patch wall 20×20 µm, R = 2.5 µm, `patch_mesh(h=2, grading=4)` unless stated; E = 100 MPa,
  ν = 0.2, t = 0.5 µm, turgor 0.2 MPa): E ratio 0.05 / 20, pressure ratio 0.5 (of the load; of the turgor
  it is below 1 atm and must be refused) / 5, thickness 0.05 µm (membrane limit) / 2 µm (plate limit), patch
  radius one near-feature edge (h/grading = 0.5 µm) / the largest with the alignment annulus (6 µm) / half
  the patch (9 µm, no annulus), coarse (h = 4) and fine (h = 0.7) meshes, near threshold (E ratio 0.7,
  P ratio 2: alignment ≈ 0), float32.
- **ROP** (constant auxin 1.3 = Fig 2D's level, Table 1 parameters, a 120-compartment aspect-4 cell unless
  stated): RK4 dt at the stability limit `RK4_STABILITY / rop_lambda_max(y0)` and 1 % beyond it, D2 = 0.01
  and 100 (the latter with the stiff `kvaerno5`: RK4 would need ~10⁶ steps), many peaks (aspect 8),
  a long horizon (t_max = 1e9: must stop at the steady state, not run to t_max), float32.
- **gradients**: `rhjax.wall.WallModel.alignment_and_grad` on three shell cases and the implicit ROP
  equilibrium `rop_steady_state_newton` (jax.grad w.r.t. k2) on one ROP case; all must be finite.

Outcome per case: `converged`, `raised <ErrorType>: message` or `unsupported: reason`; iterations (Newton
steps or time steps), residual (shell ‖r‖₂ in µN; ROP max|dy/dt|/max|y| in 1/s), wall time (includes
JIT compilation the first time a mesh is used). Quick mode drops the fine mesh and uses a smaller
many-peaks cell. Writes `results/hard_cases[_quick].json` and `.md` (`complete` once every case of the mode ran);
`--only PREFIX` (the cases whose name starts with it) writes `results/hard_cases[_quick]_only.json` and `.md`
instead, never `complete`.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402,F401  (OPENBLAS_NUM_THREADS=1, float64)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rhjax.errors import ConvergenceError, ParameterError, RhjaxError, StabilityError  # noqa: E402

E, NU, THICK, TURGOR, R0, H = 100.0, 0.2, 0.5, 0.2, 2.5, 2.0


@dataclasses.dataclass(frozen=True)
class Case:
    """One hard case. `run(quick)` returns a dict with `iterations`, `residual` (and extras) or raises.

    `expect`: `"converged"`, an error class that must be raised (with `match`, a regex its message must
    contain), or `None` (converge or raise a documented RhjaxError: for a new case whose outcome is not yet
    known). Every case of the table states its outcome, so a case that converged and starts raising fails. `gradient`: the case also checks that
    a gradient is finite (reported as `grad_finite`).
    """

    name: str
    model: str
    description: str
    run: Callable[[bool], dict]
    expect: object = None
    match: str = ""
    gradient: bool = False
    quick: bool = True  # also in quick mode


class Unsupported(Exception):
    """The case cannot be run by design (reported honestly, not as a failure)."""


# ------------------------------------------------------------------------------------------------ shell


def _mesh(h=H, radius=R0, annulus=1.5):
    return _cached_mesh(float(h), float(radius), annulus)


_MESHES: dict = {}


def _cached_mesh(h, radius, annulus):
    from rhjax.mesh.wall import patch_mesh

    key = (h, radius, annulus)
    if key not in _MESHES:
        _MESHES[key] = patch_mesh(20.0, radius, h=h, grading=4.0, annulus_ratio=annulus)
    return _MESHES[key]


def _shell(E_ratio=1.0, P_ratio=None, thickness=THICK, h=H, radius=R0, annulus=1.5, ratio_of="turgor"):
    from rhjax.shell.stress import radial_alignment
    from rhjax.shell import ShellMaterial, pressure_load, solve_shell

    mesh = _mesh(h, radius, annulus)
    mat = ShellMaterial.with_patch(mesh, E, E * E_ratio, NU, thickness)
    load = pressure_load(mesh, TURGOR, patch_ratio=P_ratio, ratio_of=ratio_of)
    sol = solve_shell(mesh, mat, load)
    x = np.asarray(sol.x)
    if not np.all(np.isfinite(x)):
        raise AssertionError("solve_shell returned non-finite positions without raising")
    out = {"iterations": sol.iterations, "residual": sol.residual_norm, "load_steps": sol.load_steps,
           "w_max": float(x[:, 2].max()), "nodes": mesh.n_nodes}
    if annulus is not None:
        out["alignment"] = radial_alignment(mesh, sol, mat)
    return out


def _shell_modulus(modulus):
    from rhjax.wall import wall_model

    model = wall_model(radius=R0, h=H, grading=4.0)
    a, u, info = model.alignment_value(model.params(E_ratio=0.7, E=modulus, turgor=TURGOR, nu=NU, thickness=THICK))
    return {"iterations": int(info.iterations), "residual": float(info.residual_norm), "alignment": a}


def _shell_grad(E_ratio, P_ratio):
    from rhjax.wall import wall_model

    model = wall_model(radius=R0, h=H, grading=4.0)
    theta = model.params(E_ratio=E_ratio, P_ratio=P_ratio, E=E, turgor=TURGOR, nu=NU, thickness=THICK)
    a, g, u, info = model.alignment_and_grad(theta)
    grads = {k: float(getattr(g, k)) for k in ("E_ratio", "P_ratio", "thickness", "radius")}
    return {"iterations": int(info.iterations), "residual": float(info.residual_norm), "alignment": a,
            "grad": grads, "grad_finite": all(math.isfinite(v) for v in grads.values())}


def _shell_float32(quick):
    from rhjax.shell import ShellMaterial, solve_shell

    if "dtype" not in inspect.signature(solve_shell).parameters and "dtype" not in inspect.signature(
            ShellMaterial.__init__).parameters:
        raise Unsupported("the shell has no dtype option: float64 throughout (ShellMaterial casts to float, "
                          "host SuperLU in float64)")
    raise Unsupported("float32 path not wired into this benchmark")


# -------------------------------------------------------------------------------------------------- ROP

AUXIN = 1.3


def _cell(n=120, aspect=4.0):
    from rhjax.mesh.cell import cell_mesh

    return cell_mesh(n_compartments=n, aspect=aspect)


def _limit(mesh, params):
    from rhjax.rop import RK4_STABILITY, initial_state, rop_lambda_max, rop_system

    A = np.full(mesh.n, AUXIN)
    lam = rop_lambda_max(rop_system(mesh, A, params), initial_state(mesh, A, params))
    return RK4_STABILITY / lam


def _rop(n=120, aspect=4.0, dt_factor=None, solver="rk4", t_max=2e5, **pk):
    from rhjax.analysis.peaks import find_peaks
    from rhjax.rop import RopParams, solve_rop

    mesh = _cell(n, aspect)
    params = RopParams(**pk)
    dt = None if dt_factor is None else dt_factor * _limit(mesh, params)
    sol = solve_rop(mesh, jnp.full(mesh.n, AUXIN), params, solver=solver, dt=dt, t_max=t_max, throw=True)
    Ra = np.asarray(sol.Ra)
    if not (np.all(np.isfinite(Ra)) and np.all(np.isfinite(np.asarray(sol.Ri)))):
        raise AssertionError("solve_rop returned non-finite fields without raising")
    out = {"iterations": sol.n_steps, "residual": sol.residual, "t_equilibrium": sol.t_equilibrium,
           "peaks": int(find_peaks(mesh, Ra).size), "compartments": mesh.n}
    if dt is not None:
        out["dt"] = dt
    return out, (mesh, params, sol)


def _rop_grad(quick):
    """Implicit ROP equilibrium (custom_root): d(total active ROP)/d k2, must be finite."""
    from rhjax.rop import RopParams, rop_steady_state_newton

    out, (mesh, params, sol) = _rop(solver="kvaerno5")  # the default RK4 step oscillates on this cell
    area = jnp.asarray(mesh.area)

    def total(k2):
        p = RopParams(k2=k2)
        Ra, _ = rop_steady_state_newton(mesh, AUXIN, p, (sol.Ra, sol.Ri), tol=1e-11)
        return jnp.sum(area * Ra)

    g = float(jax.grad(total)(0.015))
    out.update(grad={"k2": g}, grad_finite=math.isfinite(g))
    return out


def _rop_float32(quick):
    from rhjax.rop import solve_rop

    if "dtype" not in inspect.signature(solve_rop).parameters:
        raise Unsupported("solve_rop has no dtype option: auxin and y0 are cast to float (float64 under rhjax)")
    raise Unsupported("float32 path not wired into this benchmark")


def _first(fn):
    return lambda quick: fn(quick)[0]


CASES: list[Case] = [
    Case("shell/E_ratio=0.05", "shell", "very soft patch (5 MPa)", lambda q: _shell(E_ratio=0.05), expect="converged"),
    Case("shell/E_ratio=20", "shell", "very stiff patch (2000 MPa)", lambda q: _shell(E_ratio=20.0), expect="converged"),
    Case("shell/P_ratio=0.5 (load)", "shell", "patch load half the wall's", lambda q: _shell(P_ratio=0.5, ratio_of="load"), expect="converged"),
    Case("shell/P_ratio=0.5 (turgor)", "shell", "patch turgor 0.1 MPa < 1 atm: no outward load, must be refused",
         lambda q: _shell(P_ratio=0.5), expect=ParameterError, match=r"parameter 'patch_ratio' = 0.5: must be in \(0.506"),
    Case("shell/P_ratio=5", "shell", "patch turgor 1 MPa", lambda q: _shell(P_ratio=5.0), expect="converged"),
    Case("shell/thickness=0.05", "shell", "membrane limit (t = 0.05 µm)", lambda q: _shell(thickness=0.05), expect="converged"),
    Case("shell/thickness=2", "shell", "plate limit (t = 2 µm)", lambda q: _shell(thickness=2.0), expect="converged"),
    # the residual's round-off floor sits above rtol·‖f_ext‖ here: converged by the floor test (it failed before)
    Case("shell/thickness=100", "shell", "a block, not a shell (t = 100 µm, the range's top)",
         lambda q: _shell(thickness=100.0), expect="converged"),
    Case("shell/E=1e6", "shell", "a wall 1e4 times stiffer (1e6 MPa: strains ~1e-6)",
         lambda q: _shell_modulus(1e6), expect="converged"),
    Case("shell/radius=0.5", "shell", "patch of one near-feature edge (h/grading)", lambda q: _shell(E_ratio=0.7, radius=0.5), expect="converged"),
    Case("shell/radius=6", "shell", "largest patch with the alignment annulus (1.5 R < 9.5)",
         lambda q: _shell(E_ratio=0.7, radius=6.0), expect="converged"),
    Case("shell/radius=9", "shell", "half the wall (no annulus)", lambda q: _shell(E_ratio=0.7, radius=9.0, annulus=None), expect="converged"),
    Case("shell/h=4", "shell", "coarse mesh", lambda q: _shell(E_ratio=0.7, h=4.0), expect="converged"),
    Case("shell/h=0.7", "shell", "fine mesh", lambda q: _shell(E_ratio=0.7, h=0.7), quick=False),
    Case("shell/threshold", "shell", "E ratio 0.7, P ratio 2 (alignment ≈ 0)", lambda q: _shell(E_ratio=0.7, P_ratio=2.0), expect="converged"),
    Case("shell/float32", "shell", "single precision", _shell_float32, expect=Unsupported),
    Case("shell/grad threshold", "shell", "implicit gradient at E 0.7, P 2", lambda q: _shell_grad(0.7, 2.0), gradient=True, expect="converged"),
    Case("shell/grad E_ratio=0.05", "shell", "implicit gradient, very soft patch", lambda q: _shell_grad(0.05, 1.0),
         gradient=True, expect="converged"),
    Case("shell/grad P_ratio=5", "shell", "implicit gradient, high patch pressure", lambda q: _shell_grad(1.0, 5.0),
         gradient=True, expect="converged"),
    Case("rop/dt=limit", "rop", "RK4 dt = 2.785/λ_max(y0)", _first(lambda q: _rop(dt_factor=1.0)), expect=ConvergenceError, match=r"ROP not at steady state by t="),
    Case("rop/dt=1.01 limit", "rop", "RK4 dt 1 % beyond the limit: refused before stepping",
         _first(lambda q: _rop(dt_factor=1.01)), expect=StabilityError, match=r"RK4 step dt=.* is beyond the stability limit"),
    Case("rop/D2=0.01", "rop", "slow inactive ROP (D2 = D1): no Turing instability", _first(lambda q: _rop(D2=0.01)), expect="converged"),
    Case("rop/D2=100", "rop", "fast inactive ROP (stiff: kvaerno5)", _first(lambda q: _rop(D2=100.0, solver="kvaerno5")), expect="converged"),
    Case("rop/many peaks (rk4)", "rop", "constant auxin 1.3 on an aspect-8 cell, default RK4 step 0.8× the limit at y0",
         _first(lambda q: _rop(n=160 if q else 286, aspect=8.0)), expect=ConvergenceError, match=r"ROP not at steady state by t="),
    Case("rop/many peaks (kvaerno5)", "rop", "the same with the stiff adaptive solver",
         _first(lambda q: _rop(n=160 if q else 286, aspect=8.0, solver="kvaerno5")), expect="converged"),
    # Adaptive: a fixed-step run that oscillates instead of settling would step all the way to t_max.
    Case("rop/long horizon", "rop", "t_max = 1e9 (kvaerno5; must stop at the steady state)",
         _first(lambda q: _rop(t_max=1e9, solver="kvaerno5")), expect="converged"),
    Case("rop/float32", "rop", "single precision", _rop_float32, expect=Unsupported),
    Case("rop/grad k2", "rop", "implicit equilibrium gradient d(∫Ra)/dk2", _rop_grad, gradient=True, expect="converged"),
]


def run_case(case: Case, quick: bool) -> dict:
    """Run one case and classify its outcome (never raises for RhjaxError / Unsupported)."""
    t0 = time.perf_counter()
    row = {"case": case.name, "model": case.model, "description": case.description}
    try:
        out = case.run(quick)
        row.update(outcome="converged", error=None, **out)
    except Unsupported as exc:
        row.update(outcome=f"unsupported: {exc}", error="Unsupported", message=str(exc), iterations=None, residual=None)
    except RhjaxError as exc:
        row.update(outcome=f"raised {type(exc).__name__}: {exc}", error=type(exc).__name__, message=str(exc),
                   iterations=getattr(exc, "iterations", None), residual=getattr(exc, "residual", None))
    row["time_s"] = time.perf_counter() - t0
    return row


def _fmt(v, spec):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return format(v, spec)


def markdown(rows, quick, machine) -> str:
    lines = [f"# Hard cases ({'quick' if quick else 'full'})", "",
             f"Machine: {machine.get('cpu_model', '?')} ({machine.get('cpu_count', '?')} cores), load average "
             f"{', '.join(f'{v:.1f}' for v in machine.get('loadavg', []))} at the end. Times include JIT compiles "
             "(first use of each mesh); the machine was shared.", "",
             "| case | outcome | iterations | residual | time (s) | notes |", "|---|---|---:|---:|---:|---|"]
    for r in rows:
        notes = []
        for k in ("alignment", "w_max", "load_steps", "peaks", "t_equilibrium", "dt"):
            if r.get(k) is not None:
                notes.append(f"{k} {r[k]:.4g}")
        if r.get("grad") is not None:
            notes.append("grad " + ", ".join(f"{k} {v:.3g}" for k, v in r["grad"].items()))
        outcome = r["outcome"].replace("|", "\\|")
        lines.append(f"| {r['case']} | {outcome} | {_fmt(r.get('iterations'), 'd')} | "
                     f"{_fmt(r.get('residual'), '.2e')} | {r['time_s']:.1f} | {'; '.join(notes)} |")
    lines += ["", "Residual: shell ‖r‖₂ (µN, tolerance 1e-9·‖f_ext‖); ROP max|dy/dt|/max|y| (1/s, steady at ≤ 1e-8). "
              "Iterations: Newton steps (shell) or time steps (ROP)."]
    return "\n".join(lines) + "\n"


def select_cases(only: str, quick: bool) -> list[Case]:
    """The cases a run takes: those of the mode (`quick`: the `quick` ones) whose name starts with `only`.

    A prefix that matches no case raises `ValueError` naming some valid ones (a fine-mesh case asked for in quick
    mode is named as such)."""
    mode = [c for c in CASES if c.quick or not quick]
    picked = [c for c in mode if c.name.startswith(only)]
    if not picked:
        hidden = [c.name for c in CASES if c.name.startswith(only) and c not in mode]
        if hidden:
            raise ValueError(f"--only {only!r}: {', '.join(hidden)} only run without --quick")
        names = [c.name for c in mode]
        shown = ", ".join(names[:8]) + (f", ... ({len(names)} cases)" if len(names) > 8 else "")
        raise ValueError(f"--only {only!r} matches no case; names start with shell/ or rop/, e.g. {shown}")
    return picked


def results_stem(quick: bool, only: str = "") -> str:
    """File stem of a run's results: `hard_cases[_quick]`, and `hard_cases[_quick]_only` for an `--only` run (a
    subset must not replace the full table's files)."""
    return "hard_cases" + ("_quick" if quick else "") + ("_only" if only else "")


def main(argv=None):
    import argparse

    from _common import check_out, machine, write_json, write_text

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="drop the fine mesh, smaller many-peaks cell")
    ap.add_argument("--out", default=None, help=f"results folder (default {_common.RESULTS_DIR})")
    ap.add_argument("--only", default="", help="run only the cases whose name starts with this (results: "
                    "hard_cases[_quick]_only.json and .md, never complete)")
    args = ap.parse_args(argv)
    quick = bool(args.quick)
    check_out(ap, args.out)
    try:
        cases = select_cases(args.only, quick)
    except ValueError as exc:
        ap.error(str(exc))
    total = len(select_cases("", quick))  # `complete` counts against the whole table: a subset never is
    out_dir = Path(args.out) if args.out else _common.RESULTS_DIR
    stem = results_stem(quick, args.only)
    rows = []
    for c in cases:
        row = run_case(c, quick)
        print(f"{row['case']:<28} {row['outcome'][:90]:<90} {row['time_s']:7.1f} s", flush=True)
        rows.append(row)
        mach = machine()  # written after every case: an interrupted run keeps its finished rows
        write_json(out_dir / (stem + ".json"), {"quick": quick, "only": args.only or None,
                                                 "complete": len(rows) == total, "cases_total": total,
                                                 "machine": mach, "cases": rows})
        write_text(out_dir / (stem + ".md"), markdown(rows, quick, mach))
    print(f"wrote {out_dir / (stem + '.json')} and .md")

if __name__ == "__main__":
    main()
