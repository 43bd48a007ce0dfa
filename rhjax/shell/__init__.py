"""Cell-wall mechanics: a St Venant-Kirchhoff thin shell under turgor (paper §2.3, Figs 3-4).

Public API:

- material and load: `ShellMaterial` (energy.py), `pressure_load` / `PressureLoad`, `ATM` (loads.py);
- the host solve: `solve_shell(mesh, material, load, *, options=NewtonOptions(), x0=None) -> ShellSolution`;
- the pure pieces (`eqx.filter_jit` them): `shell_system(mesh) -> ShellSystem`, `ShellParams`,
  `shell_params(material, load)`, `residual`, `residual_and_tangent`, `energy`, `potential`, `positions`
  (assembly.py); `equilibrium(system, params, u0, options) -> (u, EquilibriumInfo)`, the one Newton with its
  implicit adjoint, its halves `newton` (the root, with the tangents it kept) and `implicit_equilibrium` (the
  adjoint at a root), `find_equilibrium` (`newton` compiled once per mesh for host callers) and
  `membrane_guess` (newton.py);
- stresses: `tangent_stress`, `membrane_stresses` (stress.py).
"""

from .assembly import (
    ShellParams,
    ShellSystem,
    energy,
    positions,
    potential,
    residual,
    residual_and_tangent,
    shell_params,
    shell_system,
)
from .energy import ShellMaterial
from .loads import ATM, PressureLoad, pressure_load
from .newton import (EquilibriumInfo, NewtonOptions, ShellSolution, equilibrium, find_equilibrium, implicit_equilibrium,
                     membrane_guess, newton, solve_shell)
from .stress import membrane_stresses, tangent_stress

__all__ = [
    "ATM",
    "EquilibriumInfo",
    "NewtonOptions",
    "PressureLoad",
    "ShellMaterial",
    "ShellParams",
    "ShellSolution",
    "ShellSystem",
    "energy",
    "equilibrium",
    "find_equilibrium",
    "implicit_equilibrium",
    "membrane_guess",
    "membrane_stresses",
    "newton",
    "pressure_load",
    "positions",
    "potential",
    "residual",
    "residual_and_tangent",
    "shell_params",
    "shell_system",
    "solve_shell",
    "tangent_stress",
]
