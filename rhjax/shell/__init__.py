"""Cell-wall mechanics: a St Venant-Kirchhoff thin shell under turgor (paper §2.3, Figs 3-4).

Public API:

- `ShellMaterial`, `pressure_load` / `PressureLoad`, `ATM` (energy.py, loads.py);
- `solve_shell(mesh, material, load, *, options=NewtonOptions(), x0=None) -> ShellSolution` (newton.py);
- pure pieces for implicit gradients: `ShellParams`, `build_system`, `residual`,
  `residual_and_tangent`, `energy`, `potential`, `shell_functions` (assembly.py) and
  `rhjax.linalg.sparse.sparse_solve`;
- stresses: `membrane_stresses`, `principal_stresses` (stress.py).
"""

from .assembly import (
    ShellFunctions,
    ShellParams,
    ShellSystem,
    build_system,
    energy,
    positions,
    potential,
    residual,
    residual_and_tangent,
    shell_functions,
    shell_params,
)
from .energy import ShellGeometry, ShellMaterial, build_geometry, element_energy, lame_plane_stress
from .loads import ATM, PressureLoad, pressure_load
from .newton import NewtonOptions, ShellSolution, get_system, solve_shell

__all__ = [
    "ATM",
    "NewtonOptions",
    "PressureLoad",
    "ShellFunctions",
    "ShellGeometry",
    "ShellMaterial",
    "ShellParams",
    "ShellSolution",
    "ShellSystem",
    "build_geometry",
    "build_system",
    "element_energy",
    "energy",
    "get_system",
    "lame_plane_stress",
    "positions",
    "potential",
    "pressure_load",
    "residual",
    "residual_and_tangent",
    "shell_functions",
    "shell_params",
    "solve_shell",
]
