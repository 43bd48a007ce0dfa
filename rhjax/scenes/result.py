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

    def save(self, path: str | Path, *, figure: bool = True) -> Path:
        """Write the HDF5 file (atomically) and, with `figure`, a PNG next to it."""
        path = Path(path)
        write_result(path, scene=self.scene, kind=self.kind, params=self.params, metrics=self.metrics,
                     groups=self.groups, units=self.units, descriptions=self.descriptions)
        if figure and self.plot is not None:
            self.plot(path.with_suffix(".png"))
        return path
