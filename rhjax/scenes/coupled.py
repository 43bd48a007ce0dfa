"""Coupled scenes (kind "coupled"): auxin → ROP patch → wall fields → stress pattern (rhjax.coupled).

Metrics: where the mechanics sees the patch (`patch_axial`, `patch_lateral`, `patch_radius`) against
where the ROP model puts it (`rop_peak_axial`, `rop_peak_lateral`), the alignment around it and its
uniform-wall reference, solver status, and the cost of the chain relative to its two parts.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from .result import SceneResult, metric_values

COUPLED_METRIC_DOC = {
    "patch_axial": "centre of the patch the mechanics sees (s-weighted centroid of the wall), 0 = basal, 1 = apical",
    "patch_lateral": "the same across the cell, 0..1, 0.5 = centre",
    "patch_radius": "equivalent-circle radius sqrt(sum A s / pi) of the ROP-switched wall area",
    "rop_peak_axial": "position of the highest Ra peak along the cell (ROP model, rhjax.analysis.peaks), 0 = basal",
    "rop_peak_lateral": "position of the highest Ra peak across the cell (ROP model)",
    "radial_alignment": "area-weighted (smooth annulus R..1.5R about the found patch) mean of "
                        "(s_rr - s_tt)/(s_rr + s_tt): +1 radial, -1 circumferential (rhjax.coupled)",
    "radial_alignment_uniform": "the same metric and annulus for the uniform wall (E_ratio = P_ratio = 1)",
    "radial_alignment_sharp": "the rhjax.analysis.alignment metric with the hard annulus about the found patch",
    "annulus_compression": "share of the smooth annulus (by weight) where s_rr or s_tt is compressive (< 0; 0 for a "
                           "wall in tension; above 0 radial_alignment is no measure of direction)",
    "valid": "1 when the alignment annulus is in tension, else 0 (the run warns why)",
    "newton_iterations": "shell Newton steps (coupled wall)",
    "rop_residual": "relative ROP residual max|dy/dt| / max|y| after the Newton",
    "residual": "final shell equilibrium residual norm",
    "rop_peaks": "number of distinct local maxima of Ra above the prominence threshold (rhjax.analysis.peaks)",
    "scale_um_per_length": "µm of wall per length unit of the ROP cell (the cell is mapped onto the wall)",
    "t_rop": "time of the ROP part: auxin + ROP Newton + interpolation + coupling law (compiled, s)",
    "t_wall": "time of the wall part: shell Newton + alignment given the fields (compiled, s)",
    "t_total": "time of the whole chain (compiled, s)",
    "cost_ratio": "t_total / (t_rop + t_wall)",
    "t_rop_reference": "one-off ROP solve (Rodas4 + polish) that seeds the Newton basin, "
                       "with compile (s)",
}


def _theta(p):
    from ..coupled import PARAM_NAMES, CoupledParams

    return CoupledParams(**{k: p[k] for k in PARAM_NAMES})


def run_coupled_scene(scene, p) -> SceneResult:
    from ..coupled import coupled_model
    from ..analysis.peaks import rop_metrics
    from ..rop.model import RopParams
    from ..shell import ShellMaterial, membrane_stresses

    tic = time.perf_counter()
    model = coupled_model(p["h"], p["grading"], p["n_compartments"], p["mesh_seed"])
    theta = _theta(p)
    out, uni = model.run(theta)
    rm = rop_metrics(model.cell, out.Ra, out.Ri, out.auxin, None, RopParams(k2=float(theta.k2)))
    ax, lat = model.axial_lateral(out.center)
    timing = model.timed_parts(theta)
    metrics = {"patch_axial": ax, "patch_lateral": lat, "patch_radius": float(out.radius),
               "rop_peak_axial": float(rm["rop_peak_axial"]), "rop_peak_lateral": float(rm["rop_peak_lateral"]),
               "rop_peaks": float(rm["rop_peaks"]),
               "radial_alignment": float(out.alignment), "radial_alignment_uniform": float(uni.alignment),
               "radial_alignment_sharp": model.sharp_alignment(out, theta),
               "annulus_compression": float(out.compressed), "valid": float(float(out.compressed) == 0.0),
               "newton_iterations": float(out.info.iterations), "residual": float(out.info.residual_norm),
               "rop_residual": float(out.rop_residual), **timing,
               "cost_ratio": timing["t_total"] / (timing["t_rop"] + timing["t_wall"]),
               "t_rop_reference": float(model.t_rop_reference), "scale_um_per_length": model.scale}
    mesh = model.wall
    mat = ShellMaterial(np.asarray(out.E), float(theta.nu), float(theta.thickness))
    x = np.asarray(model.positions(out.u))
    st = membrane_stresses(model.system, x, mat)
    cell = model.cell
    groups = {
        "rop": {"Ra": np.asarray(out.Ra), "Ri": np.asarray(out.Ri), "auxin": np.asarray(out.auxin)},
        "mesh": {"vertices": cell.vertices, "poly_vertices": cell.poly_vertices, "poly_offsets": cell.poly_offsets,
                 "centroids": cell.centroids, "area": cell.area},
        "shell": {"nodes": mesh.nodes, "nodes_deformed": x, "triangles": mesh.triangles,
                  "sigma_principal": np.asarray(st.sigma_principal),
                  "sigma_directions": np.asarray(st.sigma_directions),
                  "E": np.asarray(out.E), "p": np.asarray(out.p)},
        "coupling": {"Ra_tri": np.asarray(out.Ra_tri), "s": np.asarray(out.s), "center": np.asarray(out.center),
                     "radius": np.asarray(out.radius), "kernel_length": np.asarray(model.kernel_length)},
    }
    metrics["wall_time"] = time.perf_counter() - tic
    metrics = metric_values(metrics)
    units = {"patch_radius": "µm", "t_rop": "s", "t_wall": "s", "t_total": "s", "t_rop_reference": "s",
             "residual": "µN", "rop_residual": "1/s", "scale_um_per_length": "µm/length"}
    descriptions = COUPLED_METRIC_DOC | {"shell/p": "applied load per triangle (turgor field - 1 atm)"}

    def plot(path):
        plot_coupled(model, groups, metrics, path, title=scene.title(p, metrics))

    return SceneResult.of_scene(scene, p, metrics, groups, units, descriptions, plot, mesh,
                                notes={"solver": out.info.solver})


def plot_coupled(model, groups, metrics, path, *, title=""):
    """ROP map on the cell, wall E field, and the first-principal-stress line field around the found patch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..plot import field_on_cells, line_field_panel, save_figure

    cpl, sh = groups["coupling"], groups["shell"]
    c, R = np.asarray(cpl["center"]), float(cpl["radius"])
    fig, axes = plt.subplots(3, 1, figsize=(9, 10), constrained_layout=True)
    field_on_cells(axes[0], model.cell, groups["rop"]["Ra"], cmap="inferno", label="active ROP Ra (conc)")
    axes[0].plot(metrics["rop_peak_axial"] * model.cell.length, metrics["rop_peak_lateral"] * model.cell.width,
                 "c+", ms=12, mew=2, label="ROP peak")
    cc = model.to_cell(c[None, :])[0]
    axes[0].plot(cc[0], cc[1], "wx", ms=10, mew=2, label="patch seen by the wall")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("ROP equilibrium (cell, length units; basal left)")
    mesh = model.wall
    tp = axes[1].tripcolor(mesh.nodes[:, 0], mesh.nodes[:, 1], mesh.triangles, facecolors=sh["E"], cmap="coolwarm")
    fig.colorbar(tp, ax=axes[1], shrink=0.8, pad=0.02).set_label("E (MPa)")
    t = np.linspace(0, 2 * np.pi, 200)
    for k in (1.0, 1.5):
        axes[1].plot(c[0] + k * R * np.cos(t), c[1] + k * R * np.sin(t), "k--", lw=0.8)
    axes[1].set_aspect("equal")
    axes[1].set_title(f"wall E field (µm); found patch R = {R:.2f} µm, annulus R..1.5R", fontsize=9)
    m2 = dataclasses.replace(mesh, patch_center=c, patch_radius=R)
    ext = (c[0] - 3 * R, c[0] + 3 * R, max(-model.W / 2, c[1] - 3 * R), min(model.W / 2, c[1] + 3 * R))
    line_field_panel(axes[2], m2, sh, ext, 15,
                      f"σ1 lines around the found patch: alignment {metrics['radial_alignment']:+.3f} "
                      f"(uniform {metrics['radial_alignment_uniform']:+.3f})")
    if title:
        fig.suptitle(title, fontsize=10)
    save_figure(fig, path, dpi=120)
