"""Figures a biologist can put on a slide: fields on the cell mesh, stress line fields, curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    """matplotlib's pyplot on the file backend, imported on first draw: a scene's figure is a picklable
    partial of the functions here, so that making one must not cost matplotlib's import."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path, dpi: int = 130) -> Path:
    """Write `fig` to `path` and close it. The saved box is the drawn one (`bbox_inches="tight"`): constrained
    layout keeps the panels apart but not inside the canvas, and the x-label of a wide wall (fig3a) or of a figure
    under a title of several lines touched or left the bottom edge (found by probing)."""
    fig.savefig(path, dpi=dpi, bbox_inches="tight", pad_inches=0.08)
    _pyplot().close(fig)
    return Path(path)


def _polygons(mesh):
    return [mesh.vertices[mesh.poly_vertices[a:b]] for a, b in zip(mesh.poly_offsets[:-1], mesh.poly_offsets[1:])]


def field_on_cells(ax, mesh, values, *, cmap="viridis", label="", vmin=None, vmax=None):
    """Colour each compartment polygon by `values`; returns the collection (for a colour bar)."""
    from matplotlib.collections import PolyCollection

    coll = PolyCollection(_polygons(mesh), array=np.asarray(values), cmap=cmap, edgecolors="0.4", linewidths=0.2)
    coll.set_clim(vmin, vmax)
    ax.add_collection(coll)
    ax.set_xlim(0, mesh.length)
    ax.set_ylim(0, mesh.width)
    ax.set_aspect("equal")
    cb = ax.figure.colorbar(coll, ax=ax, shrink=0.8, pad=0.02)
    cb.set_label(label)
    return coll


def plot_rop(mesh, auxin, Ra, path, *, title="", peaks_metric=None):
    """Two stacked panels as the paper's Fig 2: auxin and active ROP on the compartments."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.2), constrained_layout=True)
    field_on_cells(axes[0], mesh, auxin, cmap="Greens", label="auxin A (conc)")
    axes[0].set_title("auxin")
    field_on_cells(axes[1], mesh, Ra, cmap="inferno", label="active ROP Ra (conc)")
    axes[1].set_title("active ROP")
    if peaks_metric is not None and peaks_metric.get("rop_peaks", 0) > 0:
        axes[1].plot(peaks_metric["rop_peak_axial"] * mesh.length, peaks_metric["rop_peak_lateral"] * mesh.width,
                     marker="+", color="cyan", ms=12, mew=2, label="highest peak")
        axes[1].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("basal  \u2190  position along the cell (length units)  \u2192  apical")
    for ax in axes:
        ax.set_ylabel("across (length)")
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def stress_lines(ax, centers, directions, magnitude, *, length=None, cmap="plasma", label="", clim=None):
    """Principal-stress line field: a short segment along `directions` at each point, coloured by
    `magnitude` (as the paper's Figs 3-4). `centers` (K,2), `directions` (K,2) unit vectors."""
    from matplotlib.collections import LineCollection

    centers = np.asarray(centers)
    d = np.asarray(directions)
    if length is None:
        span = np.ptp(centers, axis=0).max()
        length = 0.8 * span / np.sqrt(len(centers))
    seg = np.stack([centers - 0.5 * length * d, centers + 0.5 * length * d], axis=1)
    lc = LineCollection(seg, array=np.asarray(magnitude), cmap=cmap, linewidths=1.3)
    if clim is not None:
        lc.set_clim(*clim)
    ax.add_collection(lc)
    ax.set_aspect("equal")
    ax.autoscale_view()
    cb = ax.figure.colorbar(lc, ax=ax, shrink=0.8, pad=0.02)
    cb.set_label(label)
    return lc


def resample_grid(centers, values, *, n=21, extent=None):
    """Pick, for each point of an n×n grid over `extent` (xmin, xmax, ymin, ymax), the nearest of
    `centers`: thins dense element fields to a legible line field. Returns (indices, grid points)."""
    from scipy.spatial import cKDTree

    centers = np.asarray(centers)
    if extent is None:
        extent = (centers[:, 0].min(), centers[:, 0].max(), centers[:, 1].min(), centers[:, 1].max())
    nx, ny = (n, n) if np.isscalar(n) else n
    gx, gy = np.meshgrid(np.linspace(extent[0], extent[1], nx), np.linspace(extent[2], extent[3], ny))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    _, idx = cKDTree(centers).query(pts)
    return idx, pts


def line_field_panel(ax, mesh, shell, extent, n, title, clim=None):
    """First-principal-stress directions of a shell result (`shell`: its HDF5 group) on an `n`-across grid
    over `extent = (x0, x1, y0, y1)`, with the patch outline; `clim`: the colour range of σ1 (default: the
    drawn lines' own)."""
    centers = mesh.centroids
    inside = ((centers[:, 0] >= extent[0]) & (centers[:, 0] <= extent[1])
              & (centers[:, 1] >= extent[2]) & (centers[:, 1] <= extent[3]))
    sub = np.flatnonzero(inside)
    span = max(extent[1] - extent[0], extent[3] - extent[2])
    spacing = span / n
    grid = (max(2, round((extent[1] - extent[0]) / spacing)), max(2, round((extent[3] - extent[2]) / spacing)))
    idx, pts = resample_grid(centers[sub], None, n=grid, extent=extent)
    ids = sub[idx]
    d = shell["sigma_directions"][ids, 0, :2]
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    s1 = shell["sigma_principal"][ids, 0]
    stress_lines(ax, pts, d, s1, length=0.8 * spacing, label="first principal stress σ1 (MPa)", clim=clim)
    if mesh.patch_radius is not None:
        t = np.linspace(0, 2 * np.pi, 200)
        c = np.asarray(mesh.patch_center)
        ax.plot(c[0] + mesh.patch_radius * np.cos(t), c[1] + mesh.patch_radius * np.sin(t), "k--", lw=1)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xlabel("x (µm)")
    ax.set_ylabel("y (µm)")
    ax.set_title(title, fontsize=9)


def _profile_panel(ax, mesh, pr):
    for key, style, label in (("w_uniform", "k-", "uniform"), ("w_soft", "C0-", "soft patch"),
                              ("w_stiff", "C3-", "stiff patch")):
        ax.plot(pr["x"], pr[key], style, label=label)
    if mesh.patch_radius is not None:
        ax.axvspan(-mesh.patch_radius, mesh.patch_radius, color="0.9", zorder=0, label="patch")
    ax.set_xlabel("x across the patch, y = 0 (µm)")
    ax.set_ylabel("out-of-plane deflection w (µm)")
    ax.legend(fontsize=8, loc="upper right")
    inset = ax.inset_axes([0.33, 0.08, 0.34, 0.3])
    inset.plot(pr["x"], pr["w_soft"] - pr["w_uniform"], "C0-")
    inset.plot(pr["x"], pr["w_stiff"] - pr["w_uniform"], "C3-")
    inset.axhline(0, color="k", lw=0.5)
    if mesh.patch_radius is not None:
        inset.set_xlim(-3 * mesh.patch_radius, 3 * mesh.patch_radius)
    inset.set_title("w − w_uniform (µm)", fontsize=7)
    inset.tick_params(labelsize=6)
    ax.set_title("deflection profiles", fontsize=9)


def _sweep_panel(ax, sw, e_ratio):
    ax.plot(sw["P_ratio"], sw["alignment_uniform_material"], "ko-", label="uniform material")
    ax.plot(sw["P_ratio"], sw["alignment_patch_material"], "C0s-", label=f"patch E ratio {e_ratio:g}")
    ax.axhline(0, color="0.5", lw=0.8, ls="--")
    ax.set_xlabel("patch / wall pressure ratio")
    ax.set_ylabel("radial alignment (+1 radial, −1 circumferential)")
    ax.legend(fontsize=8)
    ax.set_title("alignment vs pressure ratio", fontsize=9)


def close_up(ax, mesh, shell, metrics, n=19, title=None, clim=None):
    """`line_field_panel` over 3 patch radii around the patch, titled with the radial alignment metrics."""
    R = mesh.patch_radius
    c = np.asarray(mesh.patch_center)
    zoom = (c[0] - 3 * R, c[0] + 3 * R, c[1] - 3 * R, c[1] + 3 * R)
    al, au = metrics.get("radial_alignment"), metrics.get("radial_alignment_uniform")
    line_field_panel(ax, mesh, shell, zoom, n,
                     title or f"close-up; radial alignment {al:+.3f} (uniform wall {au:+.3f})", clim=clim)


def plot_wall(mesh, shell, path, *, scene, params, metrics, groups):
    """Principal-stress line fields (whole wall and close-up, as the paper's Figs 3-4), plus the
    deflection profiles (Fig 3D) or the alignment-vs-pressure curve (Fig 4D) when the scene has them;
    `params`: the run's resolved parameters (the legend names the E ratio that was run, not the scene's)."""
    plt = _pyplot()
    lo, hi = mesh.nodes.min(0), mesh.nodes.max(0)
    extra = "profiles" in groups or "sweep" in groups
    ncols = 1 + (mesh.patch_radius is not None) + extra
    aspect = (hi[0] - lo[0]) / (hi[1] - lo[1])
    size = (5.2 * ncols, 4.6) if aspect < 1.5 else (2.6 * aspect + 1.5, 3.4)
    fig, axes = plt.subplots(1, ncols, figsize=size, constrained_layout=True, squeeze=False)
    axes = axes[0]
    n_full = 25 if mesh.patch_radius is not None else 48
    # one colour range for the whole wall and its close-up: the same σ1 read alike on both (each scaled to its own
    # lines, one colour stood for two stresses; found by probing)
    s1 = np.asarray(shell["sigma_principal"])[:, 0]
    clim = (float(s1.min()), float(s1.max()))
    line_field_panel(axes[0], mesh, shell, (lo[0], hi[0], lo[1], hi[1]), n_full, "maximal principal stress directions",
                     clim=clim)
    if mesh.patch_radius is not None:
        close_up(axes[1], mesh, shell, metrics, clim=clim)
    if "profiles" in groups:
        _profile_panel(axes[-1], mesh, groups["profiles"])
    if "sweep" in groups:
        _sweep_panel(axes[-1], groups["sweep"], params["E_ratio"])
    fig.suptitle(scene.title(params, metrics), fontsize=10)
    return save_figure(fig, path)


def paper_figure(fig: str, results, path):
    """One figure per paper figure (`fig2`, `fig3`, `fig4`), panels in the paper's order."""
    plt = _pyplot()
    letters = "ABCDE"
    if fig == "fig2":
        f, axes = plt.subplots(len(results) + 1, 1, figsize=(8, 2.3 * (len(results) + 1)), constrained_layout=True)
        a = results[0]
        field_on_cells(axes[0], a.mesh, a.groups["rop"]["auxin"], cmap="Greens", label="auxin (conc)")
        axes[0].set_title("A  auxin gradient", loc="left", fontsize=9)
        for ax, res, letter in zip(axes[1:], results, letters):
            field_on_cells(ax, res.mesh, res.groups["rop"]["Ra"], cmap="inferno", label="active ROP (conc)")
            m = res.metrics
            ax.set_title(f"{letter}  {res.scene}: {m['rop_peaks']:.0f} peak(s)"
                         + (f", highest at {m['rop_peak_axial']:.2f} along" if m["rop_peaks"] else ""),
                         loc="left", fontsize=9)
        axes[-1].set_xlabel("basal  \u2190  position along the cell (length units)  \u2192  apical")
    else:
        n = len(results)
        rect_first = results[0].mesh.patch_radius is None
        if rect_first:  # Fig 3: the elongated wall across the top, the patch panels below
            f = plt.figure(figsize=(4.6 * (n - 1), 8.4), constrained_layout=True)
            gs = f.add_gridspec(2, n - 1, height_ratios=[0.8, 1])
            axes = [f.add_subplot(gs[0, :])] + [f.add_subplot(gs[1, k]) for k in range(n - 1)]
        else:
            f, axes = plt.subplots(1, n, figsize=(4.6 * n, 4.4), constrained_layout=True)
        for ax, res, letter in zip(axes, results, letters):
            mesh, shell, m = res.mesh, res.groups["shell"], res.metrics
            if "profiles" in res.groups:
                _profile_panel(ax, mesh, res.groups["profiles"])
            elif "sweep" in res.groups:
                _sweep_panel(ax, res.groups["sweep"], res.params["E_ratio"])
            elif mesh.patch_radius is None:
                lo, hi = mesh.nodes.min(0), mesh.nodes.max(0)
                line_field_panel(ax, mesh, shell, (lo[0], hi[0], lo[1], hi[1]), 48,
                                 f"{m['transverse_fraction']:.0%} of the wall: σ1 across the long axis")
            else:
                close_up(ax, mesh, shell, m, n=27 if "close_up" in res.groups or res.scene == "fig3e" else 19,
                         title=f"alignment {m['radial_alignment']:+.3f} (uniform {m['radial_alignment_uniform']:+.3f})")
            title = ax.get_title()
            ax.set_title("")
            ax.set_title(f"{letter}  {res.scene}: {title}", loc="left", fontsize=9)
    return save_figure(f, path, dpi=120)


def draw_atomically(draw, path) -> Path:
    """Call `draw(tmp)` on a temporary path next to `path` and move it over `path` on success (`atomic_path`)."""
    from .io import atomic_path

    with atomic_path(path) as tmp:
        draw(tmp)
    return Path(path)
