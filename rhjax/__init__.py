"""rhjax: a differentiable JAX simulator of root-hair initiation.

Two models after Krupinski et al. (2016, Front. Plant Sci. 7:1560):

* the molecular model: auxin diffusing on the outer membrane of a root epidermal cell drives
  ROP activation with self-feedback, on a polygonal compartment mesh (`cell_mesh`, `AuxinParams`,
  `auxin_equilibrium`, `RopParams`, `solve_rop`, `solve_rop_batch` for many parameter sets at once,
  `rop_steady_state_newton` for implicit gradients of an equilibrium; read-outs `find_peaks`, `rop_metrics`);
* the mechanical model: the outer cell wall as a thin St Venant-Kirchhoff shell under turgor
  (`patch_mesh`, `rect_wall_mesh`, `ShellMaterial`, `pressure_load`, `solve_shell`), and the patch wall
  as a differentiable function of its parameters (`WallParams`, `wall_model`, `threshold_pressure`,
  `threshold_curve`); the coupled auxin → ROP → wall chain (`CoupledParams`, `coupled_model`);
* scenes (`run_scene`: one per paper panel) and resumable parameter scans (`run_scan`); self-describing
  result files (`write_result`, `read_result`) and their ParaView export (`export_paraview`).

Every name above is importable from `rhjax`; each is imported on first use, so `import rhjax` loads
no model (and never matplotlib), and a ROP run never imports the shell.

Importing rhjax switches JAX to float64 (every verification in this package is made in double
precision; an entry point called after x64 was switched off again raises `PrecisionError`) and turns on JAX's persistent compile cache in `~/.cache/rhjax/jax` (`$XDG_CACHE_HOME`;
`RHJAX_NO_CACHE=1` turns it off, `JAX_COMPILATION_CACHE_DIR` chooses another folder), so a second run
of the same program skips its compile time; `cell_mesh` keeps its relaxed generators next to it
(`~/.cache/rhjax/cell_mesh`, also off with `RHJAX_NO_CACHE=1`).
"""

from __future__ import annotations

import os as _os
from typing import TYPE_CHECKING

# Single-threaded BLAS unless the user chose: OpenBLAS threads fight over small matrices on few cores
# (benchmarks/README.md). Read when numpy loads it, hence before `import jax`.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)

from .cache import cache_root as _cache_root  # noqa: E402


def _enable_compile_cache() -> None:
    """Persistent compile cache on, unless turned off (`RHJAX_NO_CACHE`), in rhjax's cache folder unless another
    is chosen (`JAX_COMPILATION_CACHE_DIR`), keeping every program in either.

    Set through `jax.config` rather than the environment: JAX reads its environment when it is imported,
    which may have happened before `import rhjax`; the config holds until the first compile.
    """
    root = _cache_root()
    if root is None:
        return
    folder = _jax.config.jax_compilation_cache_dir or _os.path.join(root, "jax")
    try:  # a folder that cannot be made (a file in its place, no permission) leaves the cache off, said once:
        _os.makedirs(folder, exist_ok=True)  # JAX warned at every program instead (an error under -W error)
    except OSError as exc:
        import logging

        logging.getLogger("rhjax").warning("rhjax: compile cache off: cannot use %s (%s)", folder, exc.strerror or exc)
        if _jax.config.jax_compilation_cache_dir:
            _jax.config.update("jax_compilation_cache_dir", None)
        return
    if not _jax.config.jax_compilation_cache_dir:
        _jax.config.update("jax_compilation_cache_dir", folder)
    # In a folder of the user's choosing too (`JAX_COMPILATION_CACHE_DIR`: fig3c wrote 2 entries instead of 46
    # there, found by probing). Every program, however quick to compile: a scene's host code compiles dozens of small programs
    # (50-300 ms each, ~5 s per wall scene), which a 0.5 s floor left out (`rhjax reproduce --quick` wrote 2
    # entries instead of 242, 1.4 MB; warm 72 s vs 55 s in back-to-back runs, benchmarks/README.md).
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in _os.environ:
        _jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


_enable_compile_cache()

from ._version import __version__ as __version__  # noqa: E402

from .errors import ConvergenceError as ConvergenceError  # noqa: E402
from .errors import FileError as FileError  # noqa: E402
from .errors import MeshError as MeshError  # noqa: E402
from .errors import ParameterError as ParameterError  # noqa: E402
from .errors import PrecisionError as PrecisionError  # noqa: E402
from .errors import ResourceError as ResourceError  # noqa: E402
from .errors import RhjaxError as RhjaxError  # noqa: E402
from .errors import StabilityError as StabilityError  # noqa: E402

if TYPE_CHECKING:  # the public entry points; at run time each is imported on first use (`__getattr__`)
    from .analysis.peaks import find_peaks as find_peaks
    from .analysis.peaks import rop_metrics as rop_metrics
    from .coupled import CoupledParams as CoupledParams
    from .coupled import coupled_model as coupled_model
    from .mesh.cell import cell_mesh as cell_mesh
    from .mesh.wall import patch_mesh as patch_mesh
    from .mesh.wall import rect_wall_mesh as rect_wall_mesh
    from .rop.auxin import AuxinParams as AuxinParams
    from .rop.auxin import auxin_equilibrium as auxin_equilibrium
    from .rop.model import RopParams as RopParams
    from .io import read_result as read_result
    from .io import write_result as write_result
    from .export import export_paraview as export_paraview
    from .rop.solve import rop_steady_state_newton as rop_steady_state_newton
    from .rop.solve import solve_rop as solve_rop
    from .rop.solve import solve_rop_batch as solve_rop_batch
    from .scan import run_scan as run_scan
    from .scenes.run import run_scene as run_scene
    from .shell import ShellMaterial as ShellMaterial
    from .shell import pressure_load as pressure_load
    from .shell import solve_shell as solve_shell
    from .threshold import threshold_curve as threshold_curve
    from .threshold import threshold_pressure as threshold_pressure
    from .wall import WallParams as WallParams
    from .wall import wall_model as wall_model


def _lazy_names() -> dict[str, str]:
    """`{name: module}` of the `TYPE_CHECKING` imports above, read from this file: the list is written once,
    and type checkers and editors see ordinary re-exports."""
    import ast

    with open(__file__, encoding="utf-8") as fh:
        tree = ast.parse(fh.read())
    block = next(n for n in tree.body if isinstance(n, ast.If) and getattr(n.test, "id", None) == "TYPE_CHECKING")
    return {a.asname or a.name: "." * imp.level + (imp.module or "") for imp in block.body for a in imp.names}


_LAZY = _lazy_names()


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'rhjax' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(_LAZY[name], __name__), name)


__all__ = sorted(["ConvergenceError", "FileError", "MeshError", "ParameterError", "PrecisionError", "ResourceError", "RhjaxError",
                  "StabilityError", "__version__",
                  *_LAZY])


def __dir__() -> list[str]:
    return __all__
