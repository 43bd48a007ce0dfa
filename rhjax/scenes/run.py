"""Run a scene: build exactly the pieces its effects call for, return metrics and fields.

One entry point, `run_scene`. Each model kind has a runner that turns resolved parameters into a
`SceneResult`; the runners import their models lazily so that, for instance, a ROP scene never
imports (let alone builds) the shell mechanics.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from . import registry as _scenes
from .result import SceneResult


def run_scene(name: str, overrides: Mapping[str, object] | None = None, *, quick: bool = False) -> SceneResult:
    """Run the scene `name` with parameter `overrides`.

    **Main arguments:**

    - `name`: a registered scene (`rhjax scenes` lists them).
    - `overrides`: parameter values replacing the scene's (checked against their specs).

    **Other arguments:**

    - `quick`: use the scene's quick settings (smaller meshes, looser tolerances).
    """
    scene = _scenes.get_scene(name)
    params = scene.resolve(overrides, quick=quick)
    return RUNNERS[scene.kind](scene, params)


ROP_METRIC_DOC = {
    "rop_peaks": "number of distinct local maxima of Ra above the prominence threshold (see rhjax.analysis.peaks)",
    "rop_peak_axial": "position of the highest Ra peak along the cell, 0 = basal end, 1 = apical end",
    "rop_peak_lateral": "position of the highest Ra peak across the cell, 0..1, 0.5 = centre",
    "auxin_gradient": "(max A - min A) / max A",
    "t_equilibrium": "simulated RK4 time reached: where the Newton polish took over (default), or where the "
                     "steady-state criterion was met without it",
    "residual": "max|dy/dt| / max|y| at the returned state (1/s)",
}


def _rop_fields(scene, p):
    """Mesh, auxin field and ROP equilibrium for a ROP scene; auxin is solved only if transported."""
    import jax.numpy as jnp

    from ..rop.auxin import AuxinParams, auxin_equilibrium, auxin_time_stepped
    from ..mesh.cell import cell_mesh
    from ..rop.model import solve_rop

    mesh = cell_mesh(n_compartments=p["n_compartments"], aspect=p["aspect"], seed=p["mesh_seed"])
    aux = AuxinParams(D_a=p["D_a"], t=p["t"], s_in=p["s_in"], s_out=p["s_out"], q=p["q"])
    if "auxin_transport" in scene.effects:
        solve = auxin_equilibrium if p["auxin_method"] == "direct" else auxin_time_stepped
        auxin = solve(mesh, aux)
    else:
        auxin = jnp.full((mesh.n,), p["t"] / p["q"])
    sol = solve_rop(mesh, auxin, _rop_params(p), solver=p["solver"], dt=p["dt"] or None, rtol=p["rtol"],
                    steady_tol=p["steady_tol"], t_max=p["t_max"], seed=p["init_seed"],
                    polish=p["polish_tol"] > 0, polish_tol=p["polish_tol"] or 1e-5)
    return mesh, auxin, sol


def _rop_params(p):
    from ..rop.model import RopParams

    return RopParams(**{k: p[k] for k in ("D1", "a", "r", "p", "k1", "k2", "c", "D2", "b", "e")})


def _run_rop(scene, p) -> SceneResult:
    from ..analysis.peaks import rop_metrics

    t0 = time.perf_counter()
    mesh, auxin, sol = _rop_fields(scene, p)
    rop = _rop_params(p)
    metrics = {k: float(v) for k, v in rop_metrics(mesh, sol.Ra, sol.Ri, auxin, sol, rop).items()}
    metrics["wall_time"] = time.perf_counter() - t0
    specs = scene.specs()
    units = {k: s.unit for k, s in specs.items()}
    units.update({"mesh/centroids": "length", "mesh/area": "length^2", "mesh/vertices": "length",
                  "rop/Ra": "conc", "rop/Ri": "conc", "rop/auxin": "conc",
                  "t_equilibrium": "s", "residual": "conc/s", "wall_time": "s"})
    descriptions = {**ROP_METRIC_DOC, **{k: s.description for k, s in specs.items()},
                    "mesh/poly_vertices": "polygon i = vertices[poly_vertices[poly_offsets[i]:poly_offsets[i+1]]], CCW",
                    "mesh/boundary": "compartment has a wall on the cell outline (extra ROP loss p)",
                    "rop/Ra": "active ROP at equilibrium", "rop/Ri": "inactive ROP at equilibrium"}
    groups = {
        "mesh": {"vertices": mesh.vertices, "poly_vertices": mesh.poly_vertices, "poly_offsets": mesh.poly_offsets,
                 "centroids": mesh.centroids, "area": mesh.area, "boundary": mesh.boundary,
                 "source": mesh.source, "sink": mesh.sink, "edges": mesh.edges},
        "rop": {"Ra": np.asarray(sol.Ra), "Ri": np.asarray(sol.Ri), "auxin": np.asarray(auxin)},
    }

    def plot(path):
        from ..plot import plot_rop
        plot_rop(mesh, np.asarray(auxin), np.asarray(sol.Ra), path, title=f"{scene.name}: {scene.summary}",
                 peaks_metric=metrics)

    return SceneResult(scene.name, scene.kind, p, metrics, groups, units, descriptions, plot, mesh)


def _run_shell(scene, p) -> SceneResult:
    from .shell import run_wall_scene

    return run_wall_scene(scene, p)


def _run_coupled(scene, p) -> SceneResult:
    from .coupled import run_coupled_scene

    return run_coupled_scene(scene, p)


RUNNERS: dict[str, Callable[[_scenes.Scene, dict], SceneResult]] = {"rop": _run_rop, "shell": _run_shell,
                                                                     "coupled": _run_coupled}
