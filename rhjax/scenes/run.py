"""Run a scene: `run_scene(name, overrides)` resolves the scene's parameters and hands them to the runner of
its kind (`rhjax.scenes.rop`, `.shell`, `.coupled`).

Each runner builds exactly the pieces its scene's effects call for and imports its models when it runs,
so a ROP scene never imports (let alone builds) the shell mechanics. A field holding NaN or Inf is never
returned as a result (`ConvergenceError` naming the field).
"""

from __future__ import annotations

from collections.abc import Mapping
from types import NoneType

import numpy as np

from ..errors import ConvergenceError, check_bool, check_call
from .registry import get_scene
from .result import SceneResult


def _runner(kind: str):
    if kind == "rop":
        from .rop import run_rop_scene

        return run_rop_scene
    if kind == "shell":
        from .shell import run_wall_scene

        return run_wall_scene
    from .coupled import run_coupled_scene

    return run_coupled_scene


def run_scene(name: str, overrides: Mapping[str, object] | None = None, *, quick: bool = False) -> SceneResult:
    """Run the scene `name` with parameter `overrides`.

    **Main arguments:**

    - `name`: a registered scene (`rhjax scenes` lists them).
    - `overrides`: parameter values replacing the scene's (checked against their specs, `ParameterError`
      naming the parameter and its range otherwise).

    **Other arguments:**

    - `quick`: use the scene's quick settings (smaller meshes, looser tolerances).

    Before anything is built the run's memory and time are estimated (`rhjax.resources`): `ResourceError`
    when it cannot fit in the available memory, a `CostWarning` when it should take more than a few minutes.

    Returns a `SceneResult` (metrics, fields; `.save(path)` writes the HDF5 file and the figure).
    """
    check_call("run_scene", name=(name, str), overrides=(overrides, (Mapping, NoneType)))
    quick = check_bool("quick", quick)  # "no" is truthy
    from ..resources import check_cost
    from .cost import scene_cost

    scene = get_scene(name)
    params = scene.resolve(overrides, quick=quick)
    check_cost(f"scene {name}", scene_cost(scene, params))  # refuses what cannot fit, warns of a long run
    return _check_finite(_runner(scene.kind)(scene, params))


def _check_finite(result: SceneResult) -> SceneResult:
    """A field with NaN or Inf is a failed solve, never a result: `ConvergenceError` naming the field."""
    for gname, arrays in result.groups.items():
        for k, v in arrays.items():
            a = np.asarray(v)
            if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
                bad = int(np.count_nonzero(~np.isfinite(a)))
                raise ConvergenceError(f"scene {result.scene}: field '{gname}/{k}' holds {bad} of {a.size} values "
                                       "that are NaN or Inf: the solve failed (try a smaller step or other "
                                       "parameters)")
    return result
