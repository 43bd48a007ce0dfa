"""Rodas4's step-size control (issue 13): the default controller and first step against a tight reference.

For the Fig 2 scenes (fig2a: the auxin gradient; fig2b–d: constant auxin 1.1 / 1.2 / 1.3 on 286 compartments)
and the ROP hard cases (many peaks: constant 1.3 on an aspect-8 cell of 286; D2 = 0.01, D2 = 100 and Table 1 on
120 compartments, aspect 4), `solve_rop(solver="rodas4")` with its defaults (`rodas4_controller`: an I controller
of gain `RODAS4_I_GAIN`; first step `reaction_time_step`) against the same solve at rtol 1e-6 from a first step
of 0.01 s: ‖ΔRa‖/‖Ra‖, accepted steps, step attempts (factorisations, the polish's included, counted on the host
sparse solver's path), residual and the stability check of both. The slow tests hold fig2a–d against fine RK4 (tests/test_rop_fast.py) and the four
hard cases against this reference (tests/test_rop_rosenbrock.py).

Writes `results/rop_controller_check.json`.
"""

from __future__ import annotations

import _common  # noqa: F401  (x64, thread settings)
from _common import Results, log, parse_args

import numpy as np  # noqa: E402

from rhjax.linalg import sparse  # noqa: E402
from rhjax.mesh.cell import cell_mesh  # noqa: E402
from rhjax.rop import AuxinParams, RopParams, auxin_equilibrium, solve_rop  # noqa: E402


def cases(quick: bool):
    cell = cell_mesh(n_compartments=286)
    out = {"fig2a": (cell, auxin_equilibrium(cell, AuxinParams()), RopParams())}
    if quick:
        return out
    out.update({name: (cell, level, RopParams()) for name, level in (("fig2b", 1.1), ("fig2c", 1.2), ("fig2d", 1.3))})
    long_cell, small = cell_mesh(n_compartments=286, aspect=8.0), cell_mesh(n_compartments=120, aspect=4.0)
    out.update({"many peaks (aspect 8, auxin 1.3)": (long_cell, 1.3, RopParams()),
                "D2 = 0.01 (120, aspect 4)": (small, 1.3, RopParams(D2=0.01)),
                "D2 = 100 (120, aspect 4)": (small, 1.3, RopParams(D2=100.0)),
                "Table 1 (120, aspect 4)": (small, 1.3, RopParams())})
    return out


def main():
    args = parse_args(__doc__.splitlines()[0])
    R = Results("rop_controller_check", quick=args.quick, out=args.out)
    rows = []
    for name, (mesh, auxin, params) in cases(args.quick).items():
        sol = solve_rop(mesh, auxin, params, solver="rodas4")
        # step attempts + polish iterations, counted by the host sparse solver's pool (the default band LU keeps
        # its factors in the program, where nothing counts them; every linear solver takes the same steps)
        before = sparse.POOL.counts["factorizations"]
        counted = solve_rop(mesh, auxin, params, solver="rodas4", linear_solver="sparse")
        factorizations = sparse.POOL.counts["factorizations"] - before
        assert counted.n_steps == sol.n_steps, (counted.n_steps, sol.n_steps)
        ref = solve_rop(mesh, auxin, params, solver="rodas4", rtol=1e-6, dt=0.01)
        dist = float(np.linalg.norm(np.asarray(sol.Ra) - np.asarray(ref.Ra)) / np.linalg.norm(np.asarray(ref.Ra)))
        row = dict(case=name, compartments=mesh.n, steps=sol.n_steps, factorizations=factorizations,
                   reference_steps=ref.n_steps, distance=dist, residual=sol.residual, max_growth=sol.max_growth,
                   reference_max_growth=ref.max_growth, polished=sol.polished, converged=sol.converged)
        log(row)
        rows.append(row)
    R["rows"] = rows
    R["max_distance"] = max(r["distance"] for r in rows)
    log("max distance", R["max_distance"])
    R.write()


if __name__ == "__main__":
    main()
