"""Pressure loads on the wall: follower (per-element field) and conservative (uniform, −p·V).

Pressure acts on the deformed surface along its normal (paper §2.3: "under pressure load perpendicular
to its surface at all times"). On triangle f with deformed area vector `a_f = ½ (q1−q0)×(q2−q0)` the
follower force on each of its vertices is `p_f a_f / 3`.

For a *uniform* p this load is conservative: it is the gradient of `p·V` with `V = Σ_f q0·(q1×q2)/6` the
volume between the surface and the (fixed) base plane z = 0 through the clamped outline. The two agree
exactly at every free node (the one-ring cross terms cancel), which a test checks. The solver then
minimises `U − p·V` and its tangent is a symmetric energy Hessian (no load-stiffness Jacobian is traced).

**Atmospheric offset and pressure ratios.** The paper (§2.3) applies a load of turgor minus 1 atm
(0.101325 MPa). `pressure_load` takes *turgor* values and, by default, subtracts 1 atm. A patch pressure
given as a ratio is ambiguous; `ratio_of` says which is meant:

- `"turgor"` (default): patch turgor = ratio × turgor, then both are offset (paper: "0.2 MPa turgor, 0.4 MPa
  in the central region" = ratio 2 of turgor; load ratio (0.4−0.101)/(0.2−0.101) ≈ 3.03);
- `"load"`: patch load = ratio × background load.

The choice and the resulting loads are recorded in `PressureLoad.info` and can be printed.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ParameterError, check_bool, check_call, check_choice, check_real
from .energy import vec_cross, vec_dot

__all__ = ["ATM", "TURGOR_RANGE", "PressureLoad", "check_patch_loads", "follower_forces", "guard_patch_loads",
           "patch_fields", "patch_loads", "pressure_forces", "pressure_load", "volume_energy"]

#: One standard atmosphere, MPa.
ATM = 0.101325

#: Allowed turgor (MPa): `WallParams.turgor`'s range (`rhjax.spec.specs(WallParams)["turgor"]`) and
#: `pressure_load`'s, here so that the shell below the wall model reads it too. Far beyond any wall (turgor < 10
#: MPa) but finite: 1e300 reached the Newton as |r| = inf (found by probing the API).
TURGOR_RANGE = (0.0, 1e3)


class PressureLoad(eqx.Module):
    """Pressure load: `p` scalar (uniform, conservative path) or `(T,)` (per element, follower path).

    **Fields:** `p` load pressure (MPa, already offset), `follower` (static: True → residual path with an
    unsymmetric load-stiffness Jacobian), `info` (static description: turgor, offset, ratio semantics).
    """

    p: jnp.ndarray
    follower: bool = eqx.field(static=True)
    info: tuple = eqx.field(static=True)

    def describe(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.info)


def pressure_load(
    mesh,
    turgor: float = 0.2,
    *,
    patch_ratio: float | None = None,
    patch_turgor: float | None = None,
    ratio_of: str = "turgor",
    atmospheric_offset: bool = True,
    force_follower: bool = False,
    verbose: bool = False,
) -> PressureLoad:
    """Build the load of a scene from turgor values (MPa).

    **Main arguments:**

    - `turgor`: background turgor (paper: 0.2 MPa).
    - `patch_ratio` or `patch_turgor`: raised pressure inside the patch (`mesh.region == 1`). Give at most
      one; neither (or a ratio of 1) gives a uniform load: a scalar p on the conservative path.
    - `ratio_of`: `"turgor"` (default, the paper's 0.2 → 0.4 MPa is ratio 2) or `"load"`.

    **Other arguments:**

    - `atmospheric_offset`: subtract 1 atm from every turgor (paper §2.3; default True).
    - `force_follower`: use the follower residual path even for a uniform load (for tests).
    - `verbose`: print the resolved loads.
    """
    from ..mesh.wall import TriMesh  # noqa: PLC0415

    check_call("pressure_load", mesh=(mesh, TriMesh))
    check_choice("ratio_of", ratio_of, {"turgor", "load"})
    # flags as bools: the word "no" is truthy (verbose="no" printed), 1 read as True
    atmospheric_offset, force_follower, verbose = (check_bool(k, v) for k, v in (
        ("atmospheric_offset", atmospheric_offset), ("force_follower", force_follower), ("verbose", verbose)))
    off = ATM if atmospheric_offset else 0.0
    hi = TURGOR_RANGE[1]
    turgor = check_real("turgor", turgor, off, hi, lo_open=True)
    if patch_ratio is not None and patch_turgor is not None:
        raise ParameterError("give at most one of 'patch_ratio' and 'patch_turgor'")
    p0 = turgor - off
    p1 = None
    if patch_turgor is not None:
        p1 = check_real("patch_turgor", patch_turgor, off, hi, lo_open=True) - off
    elif patch_ratio is not None:
        # The patch load must be > 0: ratio·turgor > offset ("turgor") or ratio > 0 ("load"); the patch turgor
        # at most the turgor's bound, as patch_turgor's
        r_min, r_max = (off / turgor, hi / turgor) if ratio_of == "turgor" else (0.0, (hi - off) / p0)
        r = check_real("patch_ratio", patch_ratio, r_min, r_max, lo_open=True)
        p1 = float(patch_loads(turgor, r, ratio_of=ratio_of, offset=off)[1])
    if p1 is not None and mesh.patch_radius is None:
        raise ParameterError("a patch pressure needs a mesh with a patch (mesh.patch_radius is None)")
    info = [
        ("turgor_MPa", turgor),
        ("atmospheric_offset_MPa", off),
        ("load_MPa", p0),
        ("ratio_of", ratio_of),
    ]
    if p1 is None or p1 == p0:
        p = jnp.asarray(p0, dtype=float)
        if force_follower:
            p = jnp.full((mesh.n_triangles,), p0)
        follower = bool(force_follower)
    else:
        p = jnp.asarray(np.where(mesh.region == 1, p1, p0))
        follower = True
        info += [("patch_turgor_MPa", p1 + off), ("patch_load_MPa", p1), ("load_ratio", p1 / p0),
                 ("turgor_ratio", (p1 + off) / turgor)]
    info.append(("path", "follower" if follower else "conservative"))
    load = PressureLoad(p=p, follower=follower, info=tuple(info))
    if verbose:
        print(f"[rhjax.shell] pressure: {load.describe()}")
    return load


def patch_loads(turgor, ratio, *, ratio_of: str = "turgor", offset: float = ATM):
    """`(p_bg, p_patch)` (MPa): the applied loads of background and patch from the background `turgor` and a
    patch `ratio` (module docstring: `"turgor"` → patch turgor = ratio·turgor, `"load"` → patch load =
    ratio·background load), both offset by `offset` (1 atm by default). Traceable."""
    p_bg = turgor - offset
    return p_bg, (ratio * turgor - offset if ratio_of == "turgor" else ratio * p_bg)


def check_patch_loads(turgor, ratio, *, ratio_of: str = "turgor", offset: float = ATM):
    """Host: `patch_loads` of concrete values, or `ParameterError` when either load is ≤ 0 (a suction, which
    neither the wall nor the alignment are made for). Returns `(p_bg, p_patch)` as floats."""
    guard_patch_loads(turgor, ratio, ratio_of=ratio_of, offset=offset)
    return tuple(float(v) for v in patch_loads(turgor, ratio, ratio_of=ratio_of, offset=offset))


def guard_patch_loads(turgor, ratio, *, ratio_of: str = "turgor", offset: float = ATM):
    """`(turgor, ratio)` under the rule of `check_patch_loads` (both loads > 0): a concrete load is checked on the
    host (`ParameterError`), a traced one (a caller's `jit`, `vmap` or `grad`, where nothing can be refused
    before the program runs) by `equinox.error_if`, which stops the program naming the parameter. Values and
    derivatives are unchanged."""
    p_bg, p_patch = patch_loads(turgor, ratio, ratio_of=ratio_of, offset=offset)
    # (a turgor ≤ 0 fails the first rule: no bound on the ratio to name)
    least = (f"; P_ratio must be > {offset / float(turgor):g} at this turgor"
             if ratio_of == "turgor" and not isinstance(turgor, jax.core.Tracer) and float(turgor) > 0 else "")
    return (_positive_load("turgor", turgor, p_bg, f"the load (turgor less {offset:g} MPa) must be > 0 MPa", "",
                           ": raise turgor"),
            _positive_load("P_ratio", ratio, p_patch, "the patch load must be > 0 MPa",
                           f" (the patch turgor less {offset:g} MPa)", least))


def _positive_load(name, value, load, rule, what, hint):
    """`value` (the parameter `name`) once its `load` is > 0: refused on the host naming the value and the load
    found, or, traced, guarded by `eqx.error_if` with the same rule."""
    if isinstance(load, jax.core.Tracer):
        return eqx.error_if(value, load <= 0, f"parameter '{name}': {rule}{what}{hint}")
    if float(load) <= 0:
        raise ParameterError(f"parameter '{name}' = {float(value):g}: {rule}, found {float(load):g}{what}{hint}")
    return value


def patch_fields(E, E_ratio, p_bg, p_patch, s):
    """Per-element `(E_e, p_e)` for a patch indicator `s (T,)` (0 outside, 1 inside, or a smooth switch):
    `E_e = E (1 + (E_ratio − 1) s)`, `p_e = p_bg + (p_patch − p_bg) s`. Traceable."""
    return E * (1.0 + (E_ratio - 1.0) * s), p_bg + (p_patch - p_bg) * s


def follower_forces(q0, q1, q2, p):
    """Follower nodal force `(3, T)` (same on the 3 vertices) of a pressure `p` on each deformed triangle."""
    a = 0.5 * vec_cross(q1 - q0, q2 - q0)
    p = jnp.asarray(p)
    return a * (p / 3.0 if p.ndim == 0 else (p / 3.0)[None])


def pressure_forces(q0, q1, q2, p, follower):
    """Nodal pressure forces `(9, T)` on the vertices of each triangle, on either load path.

    `follower` (bool, may be traced): the follower force `p a_f / 3` on each vertex; otherwise the
    conservative `∇(p q0·(q1×q2)/6) = p/6 (q1×q2, q2×q0, q0×q1)`. Both are computed and one is selected,
    so the two load paths are one compiled program (the selection is exact: no blending of values).
    """
    f = follower_forces(q0, q1, q2, p)
    p6 = jnp.asarray(p) / 6.0
    p6 = p6 if p6.ndim == 0 else p6[None]
    c = [p6 * vec_cross(q1, q2), p6 * vec_cross(q2, q0), p6 * vec_cross(q0, q1)]
    return jnp.where(follower, jnp.concatenate([f, f, f]), jnp.concatenate(c))


def volume_energy(q0, q1, q2, p):
    """Potential of a uniform pressure per element, `−p · q0·(q1×q2)/6` `(T,)`."""
    return -p * vec_dot(q0, vec_cross(q1, q2)) / 6.0
