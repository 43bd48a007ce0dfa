"""`SceneResult`: what a scene run produced, and how it is saved (HDF5 + figure)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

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
    plot: Callable[[Path], None] | None = None
    mesh: object = None

    @classmethod
    def of_scene(cls, scene, params: dict, metrics, groups, units, descriptions, plot=None, mesh=None):
        """A result of `scene` run with `params`: the units and descriptions of its parameters (from their
        specs) come first, then the runner's `units`/`descriptions` of metrics and fields."""
        specs = scene.specs()
        return cls(scene.name, scene.kind, params, metrics, groups,
                   {k: s.unit for k, s in specs.items()} | dict(units),
                   {k: s.description for k, s in specs.items()} | dict(descriptions), plot, mesh)

    def save(self, path: str | Path, *, figure: bool = True) -> Path:
        """Write the HDF5 file (atomically) and, with `figure`, a PNG next to it."""
        path = Path(path)
        write_result(path, scene=self.scene, kind=self.kind, params=self.params, metrics=self.metrics,
                     groups=self.groups, units=self.units, descriptions=self.descriptions)
        if figure and self.plot is not None:
            self.plot(path.with_suffix(".png"))
        return path
