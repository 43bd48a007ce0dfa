"""`SceneResult`: what a scene run produced, and how it is saved (HDF5 + figure)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import FileError
from ..io import check_result_path, check_writable, write_result

#: Unit ("" for none) and description of every field a scene stores, keyed `"group/dataset"`: written once for
#: all scene kinds (a ROP, wall and coupled file describe their shared groups alike). A runner's own `units` /
#: `descriptions` override an entry (e.g. the coupled `shell/p` is the turgor field's load).
FIELD_DOC = {
    "mesh/vertices": ("length", "Voronoi vertices of the cell's compartments (x along the cell, basal x = 0)"),
    "mesh/poly_vertices": ("", "polygon i = vertices[poly_vertices[poly_offsets[i]:poly_offsets[i+1]]], CCW"),
    "mesh/poly_offsets": ("", "start of each compartment's polygon in poly_vertices (n + 1 entries)"),
    "mesh/centroids": ("length", "compartment centroids (x along the cell, y across)"),
    "mesh/area": ("length^2", "compartment areas"),
    "mesh/boundary": ("", "compartment has a wall on the cell outline (extra ROP loss p)"),
    "mesh/source": ("", "compartment on the basal wall, where auxin enters (Eq 1's source)"),
    "mesh/sink": ("", "compartment on the apical wall, where auxin leaves (Eq 1's sink)"),
    "mesh/edges": ("", "pairs of compartments sharing a wall (the graph Laplacian's edges)"),
    "rop/Ra": ("conc", "active ROP at equilibrium, per compartment"),
    "rop/Ri": ("conc", "inactive ROP at equilibrium, per compartment"),
    "rop/auxin": ("conc", "auxin per compartment (Eq 1's equilibrium, or the constant t/q)"),
    "shell/nodes": ("µm", "reference (flat) node positions x, y"),
    "shell/nodes_deformed": ("µm", "deformed node positions x, y, z at equilibrium"),
    "shell/displacement": ("µm", "node displacement (deformed minus reference, z of the reference 0)"),
    "shell/triangles": ("", "node indices per triangle (CCW in the reference plane)"),
    "shell/region": ("", "1 inside the patch, 0 outside"),
    "shell/sigma": ("MPa", "Cauchy membrane stress per triangle, 3×3 in the global frame"),
    "shell/sigma_principal": ("MPa", "Cauchy membrane principal stresses (descending) per triangle"),
    "shell/sigma_directions": ("", "unit principal directions (3D, deformed tangent plane) per triangle, "
                                   "first then second principal stress"),
    "shell/S_principal": ("MPa", "2nd Piola-Kirchhoff membrane principal stresses (descending) per triangle"),
    "shell/E": ("MPa", "Young's modulus per triangle"),
    "shell/p": ("MPa", "applied pressure load per triangle (turgor minus the atmospheric offset)"),
    "profiles/x": ("µm", "positions along the wall's centre line y = 0"),
    "profiles/w_uniform": ("µm", "out-of-plane displacement along the centre line, uniform wall"),
    "profiles/w_soft": ("µm", "out-of-plane displacement along the centre line, softened patch (E_ratio)"),
    "profiles/w_stiff": ("µm", "out-of-plane displacement along the centre line, stiffened patch (2 - E_ratio)"),
    "sweep/P_ratio": ("", "patch pressure ratios of the sweep"),
    "sweep/alignment_uniform_material": ("", "radial_alignment at each P_ratio with a uniform modulus"),
    "sweep/alignment_patch_material": ("", "radial_alignment at each P_ratio with the scene's E_ratio patch"),
    "coupling/Ra_tri": ("conc", "active ROP interpolated to wall triangle centroids (normalised Gaussian kernel)"),
    "coupling/s": ("", "coupling switch sigmoid((Ra_tri - Ra_half)/Ra_width) per wall triangle"),
    "coupling/center": ("µm", "centre of the patch the mechanics sees (s-weighted centroid of the wall)"),
    "coupling/radius": ("µm", "equivalent-circle radius of the ROP-switched wall area"),
    "coupling/kernel_length": ("length", "width of the Gaussian kernel interpolating Ra to the wall"),
}

#: Metrics every scene kind writes.
COMMON_METRIC_DOC = {"wall_time": ("s", "wall-clock time of the run in this process, compile included")}

#: Metrics that are counts or flags (1/0): stored and returned as integers, the others as floats. A count stored
#: as 1.0 read back as a float, one more cast for every reader (and `rhjax run --json` printed "rop_peaks": 1.0).
INTEGER_METRICS = frozenset({"rop_peaks", "converged", "valid", "newton_iterations", "load_steps"})


def metric_values(metrics) -> dict:
    """A runner's metrics as stored: `int` for `INTEGER_METRICS` (a non-finite one, which no count is, stays a
    float so that it is seen), `float` for the others."""
    return {k: int(v) if k in INTEGER_METRICS and math.isfinite(float(v)) else float(v) for k, v in metrics.items()}


@dataclasses.dataclass
class SceneResult:
    """What a scene run produced: parameters, scalar metrics and the fields to store."""

    scene: str
    kind: str
    params: dict
    metrics: dict[str, float]
    groups: dict[str, dict[str, np.ndarray]]
    units: dict[str, str]
    descriptions: dict[str, str]
    plot: Callable[[Path], None] | None = None  # draws the figure to a path; a partial, so that it pickles
    mesh: object = None
    warning: str = ""  # why the run is not to be trusted (e.g. no steady state by t_max); "" when it is
    notes: dict[str, str] = dataclasses.field(default_factory=dict)  # about the run: root attributes of its file

    @classmethod
    def of_scene(cls, scene, params: dict, metrics, groups, units, descriptions, plot=None, mesh=None, warning="",
                 notes=None):
        """A result of `scene` run with `params`: the units and descriptions of its parameters (from their
        specs), of its fields (`FIELD_DOC`) and of `wall_time` come first, then the runner's
        `units`/`descriptions` of its metrics (and of a field it stores differently)."""
        specs = scene.specs()
        docs = {**COMMON_METRIC_DOC, **{f"{g}/{k}": FIELD_DOC[f"{g}/{k}"] for g, fields in groups.items()
                                        for k in fields if f"{g}/{k}" in FIELD_DOC}}
        return cls(scene.name, scene.kind, params, metrics, groups,
                   {k: s.unit for k, s in specs.items()} | {k: u for k, (u, _) in docs.items() if u} | dict(units),
                   {k: s.description for k, s in specs.items()} | {k: d for k, (_, d) in docs.items()}
                   | dict(descriptions), plot, mesh, warning, dict(notes or {}))

    @staticmethod
    def figure_path(path: str | Path) -> Path:
        """Where `save(path)` puts the figure: next to the result, as `.png`; never the result's own path."""
        path = Path(path)
        png = path.with_suffix(".png")
        if png == path:
            raise FileError(f"cannot write {path}: the result is HDF5 and its figure goes next to it as .png; "
                            "name the result FILE.h5")
        return png

    def save(self, path: str | Path, *, figure: bool = True) -> Path:
        """Write the HDF5 file and, with `figure`, a PNG next to it (`figure_path`), each atomically."""
        path = check_result_path(path)  # both paths checked before either file is written
        png = check_writable(self.figure_path(path)) if figure and self.plot is not None else None
        write_result(path, scene=self.scene, kind=self.kind, params=self.params, metrics=self.metrics,
                     groups=self.groups, units=self.units, descriptions=self.descriptions, notes=self.notes)
        if png is not None:
            from ..plot import draw_atomically

            draw_atomically(self.plot, png)
        return path
