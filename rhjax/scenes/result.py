"""`SceneResult`: what a scene run produced, and how it is saved (HDF5 + figure)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import FileError
from ..io import write_result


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

    @classmethod
    def of_scene(cls, scene, params: dict, metrics, groups, units, descriptions, plot=None, mesh=None, warning=""):
        """A result of `scene` run with `params`: the units and descriptions of its parameters (from their
        specs) come first, then the runner's `units`/`descriptions` of metrics and fields."""
        specs = scene.specs()
        return cls(scene.name, scene.kind, params, metrics, groups,
                   {k: s.unit for k, s in specs.items()} | dict(units),
                   {k: s.description for k, s in specs.items()} | dict(descriptions), plot, mesh, warning)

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
        path = Path(path)
        png = self.figure_path(path) if figure and self.plot is not None else None
        write_result(path, scene=self.scene, kind=self.kind, params=self.params, metrics=self.metrics,
                     groups=self.groups, units=self.units, descriptions=self.descriptions)
        if png is not None:
            from ..plot import draw_atomically

            draw_atomically(self.plot, png)
        return path
