"""ROP scenes (paper Fig 2): cell mesh, auxin (solved only when it is transported), ROP equilibrium, metrics.

A scene without `auxin_transport` solves no auxin equation: auxin is the constant `t/q`. Nothing here
imports the wall mechanics.
"""

from __future__ import annotations

import functools
import time
import warnings

import numpy as np

from ..errors import ParameterError
from ..spec import from_values
from .result import SceneResult, metric_values

ROP_METRIC_DOC = {
    "rop_peaks": "number of distinct local maxima of Ra above the prominence threshold (see rhjax.analysis.peaks)",
    "rop_peak_axial": "position of the highest Ra peak along the cell, 0 = basal end, 1 = apical end",
    "rop_peak_lateral": "position of the highest Ra peak across the cell, 0..1, 0.5 = centre",
    "auxin_gradient": "(max A - min A) / max A",
    "t_equilibrium": "simulated time reached: where the Newton polish took over (default), or where the "
                     "steady-state criterion was met without it",
    "residual": "max|dy/dt| / max|y| at the returned state (1/s)",
    "converged": "1 when the returned state meets the steady-state criterion (residual <= steady_tol), else 0: "
                 "the run stopped at t_max and its pattern is not an equilibrium",
    "rop_balance_error": "relative error of the total-ROP balance: production sum (a + b) A against degradation "
                         "sum (r + p on the outline) Ra A + e Ri A (0 at an exact equilibrium; "
                         "rhjax.analysis.peaks.rop_balance_error)",
}

# Metric units; the fields' units and descriptions are `rhjax.scenes.result.FIELD_DOC`.
UNITS = {"t_equilibrium": "s", "residual": "1/s"}

DESCRIPTIONS = ROP_METRIC_DOC


def rop_fields(scene, p):
    """Mesh, auxin field and ROP equilibrium of a ROP scene with resolved parameters `p`."""
    import jax.numpy as jnp

    from ..mesh.cell import cell_mesh
    from ..rop import auxin
    from ..rop.model import RopParams
    from ..rop.solve import solve_rop

    if "auxin_transport" not in scene.effects and p["q"] == 0:
        raise ParameterError(f"parameter 'q' = 0: scene '{scene.name}' has constant auxin A = t/q, so q must be > 0")
    mesh = cell_mesh(n_compartments=p["n_compartments"], aspect=p["aspect"], seed=p["mesh_seed"])
    if "auxin_transport" in scene.effects:
        # looked up on the module at call time, so the tests can count calls (tests/test_scene_effects.py)
        params = from_values(auxin.AuxinParams, p)
        if p["auxin_method"] == "direct":
            A = auxin.auxin_equilibrium(mesh, params)
        else:  # `(A, t, residual)`; it raises when Eq 1 is not steady by its t_max (found by probing: the tuple
            A = auxin.auxin_time_stepped(mesh, params)[0]  # was taken for the field: "cannot read tuple")
    else:
        A = jnp.full((mesh.n,), p["t"] / p["q"])
    sol = solve_rop(mesh, A, from_values(RopParams, p), solver=p["solver"], dt=p["dt"] or None, rtol=p["rtol"] or None,
                    steady_tol=p["steady_tol"], t_max=p["t_max"], seed=p["init_seed"],
                    **({"max_steps": p["max_steps"]} if p["max_steps"] else {}),
                    polish=p["polish_tol"] != 0, polish_tol=p["polish_tol"] if p["polish_tol"] > 0 else None)
    return mesh, A, sol


def _not_converged(sol, p) -> str:
    """Why a ROP scene's solve is not at steady state, and which setting to raise: the integration ended at
    `t_max`, or before it when it ran out of steps (`max_steps`)."""
    residual = f"residual {float(sol.residual):.3g} > steady_tol {p['steady_tol']:g}"
    if sol.t_equilibrium < p["t_max"] * (1 - 1e-12):
        cap = f"max_steps = {p['max_steps']}" if p["max_steps"] else "max_steps, the solver's default"
        return (f"no steady state: out of steps ({cap}) at t = {sol.t_equilibrium:g} s of t_max = {p['t_max']:g} s, "
                f"{sol.n_steps} accepted: {residual} (raise max_steps)")
    return f"no steady state by t_max = {p['t_max']:g} s: {residual} (raise t_max)"


def run_rop_scene(scene, p) -> SceneResult:
    """Run a ROP scene with resolved parameters `p`: metrics, HDF5 groups `mesh` and `rop`, the Fig 2 plot."""
    from ..analysis.peaks import rop_metrics
    from ..rop.model import RopParams

    t0 = time.perf_counter()
    mesh, auxin, sol = rop_fields(scene, p)
    metrics = dict(rop_metrics(mesh, sol.Ra, sol.Ri, auxin, sol, from_values(RopParams, p)))
    metrics["converged"] = sol.converged
    metrics["wall_time"] = time.perf_counter() - t0
    metrics = metric_values(metrics)
    warning = "" if sol.converged else _not_converged(sol, p)
    if warning:
        warnings.warn(f"scene {scene.name}: {warning}", stacklevel=3)
    groups = {
        "mesh": {"vertices": mesh.vertices, "poly_vertices": mesh.poly_vertices, "poly_offsets": mesh.poly_offsets,
                 "centroids": mesh.centroids, "area": mesh.area, "boundary": mesh.boundary,
                 "source": mesh.source, "sink": mesh.sink, "edges": mesh.edges},
        "rop": {"Ra": np.asarray(sol.Ra), "Ri": np.asarray(sol.Ri), "auxin": np.asarray(auxin)},
    }

    from ..plot import plot_rop

    # a partial, not a closure: it pickles, so `rhjax reproduce` can draw it in a helper process
    plot = functools.partial(plot_rop, mesh, np.asarray(auxin), np.asarray(sol.Ra),
                             title=scene.title(p, metrics), peaks_metric=metrics)

    # which factorisation ran ("auto" resolves by the band's cost and by what is installed), as the walls' `solver`
    return SceneResult.of_scene(scene, p, metrics, groups, UNITS, DESCRIPTIONS, plot, mesh, warning,
                                {"linear_solver": sol.linear_solver})
