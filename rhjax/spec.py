"""Parameter specs written once: default, unit, meaning and allowed range of every model parameter.

A model's parameter pytree (`RopParams`, `AuxinParams`, `WallParams`, `CoupledParams`) declares each field
with `param(default, unit, description, lo=..., hi=...)`. The field's value is converted to a float64 array,
so a new value never recompiles a jitted function (equinox treats Python floats as static, arrays as
traced), and its `ParamSpec` sits in the field's metadata. Everything else reads the spec from there:
scene parameters (`rhjax.scenes`), the command line (`--set`, `rhjax threshold`, `rhjax scan`), the Python
API's validation (`check_params`). One range per parameter, at every entry point.

Non-model settings of a scene (mesh size, solver name, tolerances) are plain `ParamSpec`s in the scene
registry.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .errors import ParameterError, check_bool, check_choice, check_int, check_real, format_interval

__all__ = ["GRADING_RANGE", "MAX_EDGE_SHARE", "RATE_MAX", "ParamSpec", "check_params", "from_values", "guard_params", "param", "specs"]

# Upper end of every rate of the molecular model (1/s, conc/s, length²/s, 1/(conc³ s)): eight orders above
# Table 1's values. Beyond it a rate has no biological reading and only carries the state toward overflow
# (found by probing: c = 1e300 "converged" to Ri ≈ 3.6e301).
RATE_MAX = 1e6

#: Allowed `grading` (far-field / near-feature edge length) of every wall mesh: the mesh factories'
#: (`rhjax.mesh.wall`) and the scenes' range, here so that a ROP scene's registry does not import the wall meshes.
#: At 50 the patch mesh's annulus R..1.5R alone, meshed at h/50 throughout, holds 2500× the triangles it has at h
#: (408,585 free dofs at h = 1): such meshes are refused by their cost (`rhjax.mesh.wall._check_solvable`).
GRADING_RANGE = (1.0, 50.0)

#: A wall mesh's far-field edge `h` is at most this share of the wall's smallest side (`rhjax.mesh.wall`'s
#: `patch_mesh` and `rect_wall_mesh` refuse more); here for the same reason as `GRADING_RANGE`: the scenes and the
#: command line check `h` by one range before any mesh (`rhjax.scenes.registry.wall_h_spec`).
MAX_EDGE_SHARE = 0.25


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """Default, unit, allowed range and meaning of one parameter."""

    default: object
    unit: str
    description: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] | None = None

    def check(self, name: str, value):
        """`value` checked against the range (`ParameterError` naming `name` and the range otherwise)."""
        if self.choices is not None:
            return check_choice(name, value, self.choices)
        if isinstance(self.default, bool):
            return check_bool(name, value)  # numpy's bool_ too (an array's element)
        if isinstance(self.default, int):
            return check_int(name, value, self.lo, self.hi)
        return check_real(name, value, self.lo, self.hi, lo_open=self.lo_open, hi_open=self.hi_open)

    def parse(self, name: str, text: str):
        """Parse a command-line value (as typed after `--set NAME=`) into the spec's type, then check it."""
        text = text.strip()
        try:
            if self.choices is not None:
                value = text
            elif "_" in text:  # Python reads "1_0" as 10: not what anyone typing a value means
                raise ValueError
            elif isinstance(self.default, bool):
                low = text.lower()
                if low not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError
                value = low in ("true", "1", "yes")
            elif isinstance(self.default, int):
                value = int(text)
            else:
                value = float(text)
        except ValueError:
            kind = "one of " + ", ".join(self.choices) if self.choices else type(self.default).__name__
            raise ParameterError(f"parameter '{name}': cannot read {text!r} as {kind}") from None
        return self.check(name, value)


def _as_float_array(v):
    # Keep tracers as they are (vmap/grad pass them); numbers and arrays become f64 arrays. A value that is
    # not a number at all is kept too, so that `check_params` refuses it naming the parameter and its range.
    if isinstance(v, jax.core.Tracer):
        return v
    if isinstance(v, (str, bytes, bool, np.bool_)):  # jnp.asarray would read "0.7" and True as numbers
        return v
    try:
        return jnp.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return v


def param(default: float, unit: str, description: str, *, lo: float | None = None, hi: float | None = None,
          lo_open: bool = False, hi_open: bool = False):
    """An `eqx.Module` field holding a traced number, with its `ParamSpec` in the metadata.

    Example: `k2: jax.Array = param(0.015, "1/(conc^3 s)", "auxin-dependent ROP auto-activation", lo=0.0)`.
    """
    spec = ParamSpec(float(default), unit, description, lo, hi, lo_open, hi_open)
    return eqx.field(default=float(default), converter=_as_float_array, metadata={"spec": spec})


def specs(cls) -> dict[str, ParamSpec]:
    """`{name: ParamSpec}` of a parameter class declared with `param` (in field order)."""
    return {f.name: f.metadata["spec"] for f in dataclasses.fields(cls) if "spec" in f.metadata}


def from_values(cls, values):
    """`cls(...)` from the entries of the mapping `values` that name one of its fields (e.g. a scene's resolved
    parameters, which also hold mesh and solver settings)."""
    return cls(**{f.name: values[f.name] for f in dataclasses.fields(cls) if f.name in values})


def check_param_shapes(params, n: int, where: str, hint: str, prefix: str = ""):
    """One parameter set: every concrete field of `params` a scalar or a per-compartment field `(n,)`, else a
    `ParameterError` naming the field (`prefix` + name), `where` it was given and `hint` (how to pass several sets).
    Traced fields pass through. Returns `params`."""
    for name in type(params).__dataclass_fields__:
        v = getattr(params, name)
        if not isinstance(v, jax.core.Tracer) and np.shape(v) not in ((), (n,)):
            raise ParameterError(f"parameter '{prefix}{name}' has shape {np.shape(v)}: {where} takes a scalar or a "
                                 f"per-compartment field ({n},); {hint}")
    return params


def _outside(spec: ParamSpec, a, xp):
    """Where the elements of `a` are not finite or outside `spec`'s range (`xp`: numpy on the host, jax.numpy in a
    program): the one test of `check_params` and `guard_params`."""
    bad = ~xp.isfinite(a)
    if spec.lo is not None:
        bad |= (a <= spec.lo) if spec.lo_open else (a < spec.lo)
    if spec.hi is not None:
        bad |= (a >= spec.hi) if spec.hi_open else (a > spec.hi)
    return bad


def check_params(params):
    """Check every concrete field of `params` against its spec; traced fields pass through.

    Scalars are checked as numbers; arrays (a per-element field) element by element, naming the parameter.
    Returns `params` so it can be used inline.
    """
    for name, spec in specs(type(params)).items():
        v = getattr(params, name)
        if isinstance(v, jax.core.Tracer):
            continue
        try:
            a = None if isinstance(v, (str, bytes)) else np.asarray(v, float)
        except (TypeError, ValueError):  # a ragged list, an object: numpy's own error named nothing
            a = None
        if a is None or a.ndim == 0:
            spec.check(name, v)  # a number, or refused naming the parameter and its range
        else:
            bad = _outside(spec, a, np)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                spec.check(f"{name}[{i}]", float(a.ravel()[i]))
    return params


def guard_params(params):
    """`check_params` for the concrete fields of `params`, and for the traced ones (a caller's `jax.jit`, `vmap`
    or `grad`, where nothing can be refused before tracing) a check when the program runs: each traced field
    passes through `equinox.error_if`, which stops the program with "parameter 'NAME' must be finite, in RANGE"
    where any element is out of its range (found by probing: a jitted `auxin_equilibrium` with `D_a = -1`
    returned negative auxin, a jitted wall alignment at `E_ratio = -1` a number). Values and gradients are
    unchanged; `EQX_ON_ERROR=nan` turns the stop into NaN. The check is a host callback, so a program holding it
    is not written to JAX's persistent compile cache: rhjax's own programs, whose values are checked on the host
    first, are built without it (the entry points' `check_traced=False`). Returns the guarded `params`."""
    check_params(params)
    guarded = {}
    for name, spec in specs(type(params)).items():
        v = getattr(params, name)
        if not isinstance(v, jax.core.Tracer):
            continue
        guarded[name] = eqx.error_if(v, _outside(spec, v, jnp), f"parameter '{name}' must be finite, in "
                                             f"{format_interval(spec.lo, spec.hi, spec.lo_open, spec.hi_open)}")
    return dataclasses.replace(params, **guarded) if guarded else params
