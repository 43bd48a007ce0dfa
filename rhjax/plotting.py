"""Figures a biologist can put on a slide: fields on the cell mesh, stress line fields, curves."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402


def _polygons(mesh):
    return [mesh.vertices[mesh.poly_vertices[a:b]] for a, b in zip(mesh.poly_offsets[:-1], mesh.poly_offsets[1:])]


def field_on_cells(ax, mesh, values, *, cmap="viridis", label="", vmin=None, vmax=None):
    """Colour each compartment polygon by `values`; returns the collection (for a colour bar)."""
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
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return Path(path)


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
    gx, gy = np.meshgrid(np.linspace(extent[0], extent[1], n), np.linspace(extent[2], extent[3], n))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    _, idx = cKDTree(centers).query(pts)
    return idx, pts
