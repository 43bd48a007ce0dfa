"""The Payne–Grierson model with Breña-Medina's parameter Set A, on a 50 × 20 µm cell (issue 13: any configuration).

Payne & Grierson (2009, PLoS ONE 4:e8337) and Breña-Medina et al. (2014, Phys. Rev. E 89:062717) write the ROP
model of Eqs 2–3 without boundary loss (no-flux walls, p = 0), without active production or inactive
degradation (a = e = 0), and with a *prescribed* auxin profile α(x) = exp(−ν x/L) that falls from the basal
end. Their Set A (restated in `research/rop-anchors.md` §2): L = 50, L_y = 20 µm; D1 = 0.1, D2 = 10 µm²/s;
k1 = b = 0.01; c = 0.1; r = 0.01; k20 = 0.1 /s; ν = 1.5. Expected: one ROP spot at the high-auxin (basal) end.
Measured here (random 1 % start, seed 0): 120 compartments (spacing ≈ 2.9 µm, coarser than the spot,
ε·L ≈ 1 µm): a stable equilibrium with three peaks, at x/L = 0.44 (Ra 20.2, the highest) and two at the basal
end side by side (0.027 and 0.028, Ra 10.4 and 9.8; rechecked 2026-12-25); 400 compartments: peaks at x/L = 0.095
and 0.51 (max Ra 19.1, min 0.038; 159 Rodas4 steps, 18 s with compile on a loaded 2-core box). So two or three
spots, not the single basal spot expected: not yet checked against the FreeFEM reference
(finer meshes, the published initial state, and the 2-D stripe/spot multiplicity of Breña-Medina 2015 are the
open questions).

Everything below uses public names only: `rhjax.cell_mesh` (the rectangle: `aspect = 50/20`, `width = 20`),
`rhjax.RopParams` (every rate a parameter), `rhjax.solve_rop` (auxin as a function of position, `solver="rodas4"`),
`rhjax.analysis.peaks.find_peaks`.

    >>> mesh, sol = payne_grierson(n_compartments=120)        # doctest: +SKIP
    >>> sol.converged, sol.max_growth < 0                     # doctest: +SKIP
    (True, True)

Run: `python fits/payne_grierson.py [--n 400]` (prints the patch position and the solver's cost).
"""

from __future__ import annotations

import argparse

import numpy as np

from rhjax import RopParams, cell_mesh, solve_rop
from rhjax.analysis.peaks import find_peaks

#: Breña-Medina et al. Set A in `RopParams` names (their k20 multiplies α(x) u² v, our k2·A·Ra²·Ri).
SET_A = dict(D1=0.1, D2=10.0, k1=0.01, b=0.01, c=0.1, r=0.01, k2=0.1, a=0.0, e=0.0, p=0.0)
LENGTH, WIDTH, NU = 50.0, 20.0, 1.5


def payne_grierson(n_compartments: int = 400, nu: float = NU, seed: int = 0, **solve_kw):
    """Mesh and `solve_rop` result of Set A on the `LENGTH × WIDTH` rectangle with auxin `exp(−nu·x/L)`.

    `solve_kw` go to `solve_rop` (default `solver="rodas4"`, `t_max=1e6`).
    """
    mesh = cell_mesh(n_compartments=n_compartments, aspect=LENGTH / WIDTH, width=WIDTH, seed=seed)
    kw = dict(solver="rodas4", t_max=1e6) | solve_kw
    sol = solve_rop(mesh, lambda x, y: np.exp(-nu * x / mesh.length), RopParams(**SET_A), **kw)
    return mesh, sol


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=400, help="compartments (default 400)")
    ap.add_argument("--nu", type=float, default=NU, help="auxin decay ν in exp(−ν x/L) (default 1.5)")
    args = ap.parse_args()
    mesh, sol = payne_grierson(args.n, args.nu)
    peaks = find_peaks(mesh, sol.Ra)
    x = mesh.centroids[peaks, 0] / mesh.length
    print(f"{mesh.n} compartments: converged {sol.converged}, residual {sol.residual:.2g}, "
          f"max growth {sol.max_growth:.3g}/s, {sol.n_steps} Rodas4 steps, {sol.wall_time:.2f} s")
    print(f"ROP peaks at x/L = {np.round(np.sort(x), 3).tolist()} (max Ra {float(np.max(sol.Ra)):.3g}, "
          f"min {float(np.min(sol.Ra)):.3g})")


if __name__ == "__main__":
    main()
