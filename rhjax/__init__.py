"""rhjax: a differentiable JAX simulator of root-hair initiation.

Two models after Krupinski et al. (2016, Front. Plant Sci. 7:1560):

* the molecular model: auxin diffusing on the outer membrane of a root epidermal cell drives
  ROP activation with self-feedback, on a polygonal compartment mesh (`rhjax.mesh.cell`,
  `rhjax.rop.transport`, `rhjax.rop.auxin`, `rhjax.rop.model`);
* the mechanical model: the outer cell wall as a thin St Venant-Kirchhoff shell under turgor
  (`rhjax.mesh.wall`, `rhjax.shell`).

Importing rhjax switches JAX to float64: every verification in this package is made in double
precision, and single precision is an explicit per-call choice.
"""

import jax

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"

from .errors import ConvergenceError, MeshError, ParameterError, RhjaxError, StabilityError  # noqa: E402

__all__ = ["ConvergenceError", "MeshError", "ParameterError", "RhjaxError", "StabilityError", "__version__"]
