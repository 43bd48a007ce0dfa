"""Fit the patch (E ratio, pressure ratio, radius) to a measured microtubule-orientation field, with error bars.

**What is measured.** Cortical microtubules align with the maximal principal stress, and an image gives
their orientation as an *undirected* angle θ (θ ≡ θ + π) per image region. The data are such angles on a
regular grid of pixels (spacing `spacing`, default 1 µm) within `window`·R₀ of the patch centre, with
Gaussian angle jitter and a contiguous angular sector of the image missing.

**What the model predicts at a pixel.** The Cauchy membrane stress of every triangle in its deformed
tangent basis (`rhjax.shell.tangent_stress`: t1 along the deformed x line, so the angle is the image angle
to first order in the wall slope) is seen through a Gaussian blur of width `ℓ_j = max(blur, √A)` (A: the
area of the nearest triangle; the orientation analysis of an image averages over a ~1 µm window) centred on
the *fixed* pixel position: `(d, s, t)_j = Σ_i K_ji (σ11 − σ22, 2σ12, σ11 + σ22)_i`, `K_ji ∝ A_i
exp(−|x_j − c_i(θ)|² / 2ℓ_j²)` with `c_i(θ)` the morphed centroids. The pixels do not move with the patch
radius, so the radius is seen where it is in an image: in the position of the pattern. The nematic
orientation is the normalised tensor `q_j = (d, s)_j / t_j`: |q| is the stress anisotropy (σ1−σ2)/(σ1+σ2),
its angle is 2θ_σ1 — no eigenvector, smooth at isotropic points.

**Misfit.** With `n_j = (cos 2θ_obs, sin 2θ_obs)`, `n⊥_j = (−sin 2θ_obs, cos 2θ_obs)`:

    L = Σ_j m_j (|q_j|_ε − q_j·n_j)  =  Σ_j m_j w_j (1 − cos 2(θ_obs,j − θ_σ1,j))

with w_j = |q_j| the anisotropy (`|q|_ε = √(|q|² + ε²)` keeps it differentiable at q = 0) and `m_j` the
0/1 mask of present pixels. For Gauss–Newton the same misfit is a sum of squares of the signed residuals

    r_j = m_j (q_j·n⊥_j) / √(|q_j|_ε + q_j·n_j)     (r_j² = m_j w_j (1 − cos 2Δ_j) up to O(ε²)),

r_j ≈ √(2 w_j) (θ_σ1,j − θ_obs,j) near the fit. The parameters are z = log(E_ratio, P_ratio, R);
gradients go through the wall equilibrium by its implicit adjoint (`WallModel.equilibrium`): `jax.grad`
for the optax loop, `jax.jacrev` (one factorisation for all rows) for the Jacobian.

**Error bars (`error_bars`).** The estimator minimises a weighted misfit, so its covariance is the sandwich
`C = (JᵀJ)⁻¹ Jᵀ D J (JᵀJ)⁻¹` with `D = diag(Var r_j) = diag(2 w_j v)`, `v = Var(sin ε) = (1 − e^{−2s²})/2` for
Gaussian jitter s. `se` uses the *known* jitter; `se_hat` the jitter estimated from the residuals
(`v̂ = Σ r² / Σ 2 m w · n/(n − 3)`), reported as `jitter_hat_deg`. `crb` is the Cramér–Rao bound (Fisher
information Σ g gᵀ / s² of the angles, g = J/√(2w)) of an efficient, unweighted estimator. The smallest
eigenvector of JᵀJ is the near-degenerate direction in log space.

    python fits/orientation_fit.py [--quick] [--replicates 10] [--out DIR]

writes `orientation_fit.h5` / `.png` and a `RESULT {json}` line.
"""

from __future__ import annotations

import time
import warnings

import _fits_common as _common  # noqa: F401  (path, float64)
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from rhjax.errors import ConvergenceError, ParameterError, check_array, check_call, check_int, check_real
from rhjax.shell import implicit_equilibrium, newton, tangent_stress
from rhjax.wall import WallModel, WallParams, wall_model

__all__ = ["FIT_NAMES", "TRUTH", "ModulusMap", "ModulusMapAndPressure", "PatchFit", "Pixels", "error_bars", "field",
           "fit_adam", "fit_lm", "jacobian", "misfit", "orientation", "pixels", "prior_precision", "residuals",
           "synthetic", "take", "theta_of"]

FIT_NAMES = ("E_ratio", "P_ratio", "radius")
TRUTH = (0.7, 2.0, 2.5)  # (E_ratio, P_ratio, radius µm) of the synthetic studies (issue 15)
EPS = 1e-3  # smoothing of |q| (anisotropies in the window are 0.01 … 0.6)
#: Most pixels `pixels` makes: the nearest-triangle search and the blur kernel are dense (pixels × triangles),
#: so a fine spacing or a wide window ran out of memory (168 GiB at spacing 1e-4) instead of being refused.
#: 20,000 is ~110× the study's grid (177 pixels) and admits a 0.1 µm spacing over the default window.
MAX_PIXELS = 20_000


# ------------------------------------------------------------------------------------- observation


class Pixels(eqx.Module):
    """Fixed observation points and the blur through which the model is seen (module docstring).

    `xy (n, 2)`: pixel positions (µm, reference plane); `ell (n,)`: blur widths; `src (m,)`: the triangles that
    may contribute (those with a free node within reach); `phi`, `r` (host): polar angle and distance / R₀ of
    each pixel about the patch centre (for masks and plots).
    """

    xy: jax.Array
    ell: jax.Array
    src: jax.Array
    phi: np.ndarray
    r: np.ndarray


def pixels(model: WallModel, *, window: float = 3.0, spacing: float = 1.0, blur: float = 1.0) -> Pixels:
    """Host: a square pixel grid of `spacing` (µm) centred on the patch, kept within `window`·R₀.

    Raises `ParameterError` naming `spacing` and `window` when the grid would hold more than `MAX_PIXELS`
    pixels (checked before any array of that size is made)."""
    check_call("pixels", model=(model, WallModel))
    window = check_real("window", window, 0.0, lo_open=True)
    spacing = check_real("spacing", spacing, 0.0, lo_open=True)
    blur = check_real("blur", blur, 0.0)
    mesh = model.mesh
    c0 = np.asarray(mesh.patch_center, float)
    R0 = model.R0
    steps = float(window * R0 / spacing)  # grid steps from the centre to the edge of the window

    def too_many(count):
        return ParameterError(f"parameter 'spacing' = {spacing:g} µm with 'window' = {window:g} (radius "
                              f"{window * R0:g} µm): {count} pixels, more than MAX_PIXELS = {MAX_PIXELS}; use a "
                              "larger spacing or a smaller window")

    area = np.pi * steps * steps  # Python floats: inf past the range, no overflow error
    if area > 4 * MAX_PIXELS:  # far over: the disc's area says so before the square grid is made
        raise too_many(f"about {area:.3g}")
    k = np.arange(-np.floor(steps), np.floor(steps) + 1) * spacing
    xy = np.stack(np.meshgrid(k, k, indexing="ij"), -1).reshape(-1, 2)
    xy = xy[np.hypot(*xy.T) <= window * R0 + 1e-9] + c0
    if xy.shape[0] > MAX_PIXELS:
        raise too_many(xy.shape[0])
    cen = np.asarray(mesh.centroids)
    area = np.asarray(model.system.geom.area)
    nearest = np.argmin(((xy[:, None, :] - cen[None]) ** 2).sum(-1), axis=1)
    ell = np.maximum(blur, np.sqrt(area[nearest]))
    free_tri = ~np.all(np.asarray(mesh.fixed)[np.asarray(mesh.triangles)], axis=1)
    reach = window * R0 + 0.35 * 1.5 * R0 + 4 * ell.max()  # + the largest radius-morph displacement
    src = np.flatnonzero(free_tri & (np.hypot(*(cen - c0).T) <= reach))
    rel = xy - c0
    return Pixels(jnp.asarray(xy), jnp.asarray(ell), jnp.asarray(src), np.arctan2(rel[:, 1], rel[:, 0]),
                  np.hypot(*rel.T) / R0)


def _check_z(name: str, z, param, **interval) -> np.ndarray:
    """`z` as the float `(param.n_params,)` vector of what a fit varies (host, before anything is traced): JAX
    clamps an index past the end, so a short vector would run with its last entry standing in for the missing
    ones (a radius of 2.0 for `(0.7, 2.0)`). `interval`: the `lo`, `hi`, … of `check_array`."""
    return check_array(name, z, (param.n_params,), **interval)


def theta_of(model: WallModel, z, base=None):
    """`WallParams` with (E_ratio, P_ratio, radius) = exp(z) and the rest from `base` (default the model's)."""
    base = model.params() if base is None else base
    return base.replace(E_ratio=jnp.exp(z[0]), P_ratio=jnp.exp(z[1]), radius=jnp.exp(z[2]))


class PatchFit(eqx.Module):
    """What a fit varies: `z = log(E_ratio, P_ratio, R)` of the patch (the default of every fit here).
    `__call__(model, z) -> (theta, log_modulus)` as `orientation` takes them."""

    n_params = 3

    def __call__(self, model: WallModel, z):
        return theta_of(model, z), None

    def valid(self, model: WallModel, z) -> bool:
        try:
            model.validate(theta_of(model, jnp.asarray(z)))
            return True
        except ParameterError:
            return False


class ModulusMap(eqx.Module):
    """What a fit varies: a smooth modulus map `E_e = E(theta)_e · exp(Σ_k c_k φ_k(x_e))` with the loads, the
    patch radius and the rest of `theta` known; `basis (T, K)` the values φ_k(x_e) (`fits/modulus_map.py`)."""

    theta: WallParams
    basis: jax.Array

    @property
    def n_params(self) -> int:
        return int(self.basis.shape[1])

    def __call__(self, model: WallModel, c):
        return self.theta, self.basis @ c

    def valid(self, model: WallModel, c) -> bool:
        """The map stays within 0.1–10× the modulus of `theta` (a wilder LM trial step is rejected, not solved)."""
        log_modulus = np.asarray(self.basis) @ np.asarray(c)
        return bool(np.all(np.isfinite(log_modulus)) and np.max(np.abs(log_modulus)) <= np.log(10.0))


class ModulusMapAndPressure(eqx.Module):
    """What a fit varies: the modulus map of `ModulusMap` and the patch's pressure ratio together,
    `z = (c_1 … c_K, log P_ratio)`; the radius and the rest of `theta` known. The pressure reaches the shell
    through `theta` as in `PatchFit`, so its Jacobian column comes from the same implicit adjoint as the
    map's (`_jacobian_program`)."""

    theta: WallParams
    basis: jax.Array

    @property
    def n_params(self) -> int:
        return int(self.basis.shape[1]) + 1

    def __call__(self, model: WallModel, z):
        return self.theta.replace(P_ratio=jnp.exp(z[-1])), self.basis @ z[:-1]

    def valid(self, model: WallModel, z) -> bool:
        """The map's range of `ModulusMap` and loads that `model.validate` accepts."""
        z = np.asarray(z)
        if not ModulusMap(self.theta, self.basis).valid(model, z[:-1]):
            return False
        try:
            model.validate(self(model, jnp.asarray(z))[0])
            return True
        except ParameterError:
            return False


def orientation(model: WallModel, pix: Pixels, theta, u0=None, log_modulus=None):
    """`(q (n, 2), (u*, info))`: the blurred nematic stress tensor at the pixels (pure, differentiable).
    `log_modulus (T,)`: per-element factor `exp(log_modulus)` on the modulus field of `theta` (a modulus map,
    `fits/modulus_map.py`)."""
    system, params = _system_and_params(model, theta, log_modulus)
    u, info = model.equilibrium(theta, u0, system, params)
    return _blurred_stress(model, pix, theta, system, params, u), (u, info)


def _system_and_params(model, theta, log_modulus):
    # the fit's programs are checked on the host (`_start`, the parametrisation's ranges): without the runtime
    # guard, whose host callback would keep these 25-30 s compiles out of JAX's persistent cache
    system, params = model.system_and_params(theta, check_traced=False)
    if log_modulus is not None:
        params = eqx.tree_at(lambda q: q.E, params, params.E * jnp.exp(log_modulus))
    return system, params


def _blurred_stress(model, pix, theta, system, params, u):
    st = tangent_stress(system, model.positions(u, theta, check_traced=False), params.material)
    c11, c12, c22 = (c[pix.src] for c in st.sigma)
    comps = jnp.stack([c11 - c22, 2 * c12, c11 + c22], axis=1)  # (m, 3)
    cen = system.centroids()[pix.src]
    area = system.geom.area[pix.src]
    d2 = jnp.sum((pix.xy[:, None, :] - cen[None]) ** 2, axis=-1)
    logk = jnp.log(area)[None] - d2 / (2 * pix.ell[:, None] ** 2)
    K = jax.nn.softmax(logk, axis=1)  # normalised weights, stable for far triangles
    d, s, t = (K @ comps).T
    return jnp.stack([d / t, s / t], axis=1)


def _dirs(angle):
    return jnp.stack([jnp.cos(2 * angle), jnp.sin(2 * angle)], 1), jnp.stack([-jnp.sin(2 * angle), jnp.cos(2 * angle)], 1)


def residuals(q, angle, mask, wfix=None):
    """Signed nematic residuals `r (n,)` and anisotropies `w (n,)` (module docstring); `Σ r²` is the misfit.

    The weight enters as `stop_gradient(√w)`: the fit solves `Σ w sin 2Δ ∂θ_σ1 = 0`, which has zero mean at
    the truth for any symmetric jitter; differentiating the weight too adds `Σ ∂w (1 − cos 2Δ)`, whose mean
    `2v Σ ∂w` is not zero (the fit then prefers parameters that make the misfitting pixels isotropic:
    a bias of the order of the error bars, measured in fits/README.md). `wfix`: use these weights instead
    (the LM acceptance test compares trial points with the weights of the current one).
    """
    n, nperp = _dirs(angle)
    w = jnp.sqrt(jnp.sum(q * q, axis=1) + EPS**2)
    qh = q / w[:, None]
    wk = jax.lax.stop_gradient(w) if wfix is None else jnp.asarray(wfix)
    return mask * jnp.sqrt(wk) * jnp.sum(qh * nperp, 1) / jnp.sqrt(1 + jnp.sum(qh * n, 1)), w


def misfit(q, angle, mask):
    """`Σ m w (1 − cos 2Δ)` as `Σ m sg(|q|_ε) (1 − q̂·n)` (the optax loss; weights as in `residuals`)."""
    n, _ = _dirs(angle)
    w = jnp.sqrt(jnp.sum(q * q, axis=1) + EPS**2)
    return jnp.sum(mask * jax.lax.stop_gradient(w) * (1 - jnp.sum(q * n, 1) / w))


def synthetic(q_true, pix: Pixels, rng, *, jitter_deg: float = 10.0, missing: float = 0.3, sector_start=None):
    """Host: `(angle (n,), mask (n,))`: the true σ1 angles plus Gaussian jitter (`jitter_deg` ≥ 0), with a
    contiguous sector of `missing`·360° (`missing` in [0, 1); starting at `sector_start` rad, default drawn from
    `rng`) removed."""
    q = check_array("q_true", q_true, (int(np.shape(pix.phi)[0]), 2))
    jitter_deg = check_real("jitter_deg", jitter_deg, 0.0)
    # missing = 1 leaves only the centre pixel; above 1 or NaN the sector test silently kept or dropped everything
    missing = check_real("missing", missing, 0.0, 1.0, hi_open=True)
    if sector_start is not None:
        sector_start = check_real("sector_start", sector_start)
    ang = 0.5 * np.arctan2(q[:, 1], q[:, 0]) + np.deg2rad(jitter_deg) * rng.standard_normal(q.shape[0])
    start = rng.uniform(0, 2 * np.pi) if sector_start is None else sector_start
    inside = np.mod(pix.phi - start, 2 * np.pi) < missing * 2 * np.pi
    mask = np.where((pix.r > 0) & inside, 0.0, 1.0)  # the centre pixel has no polar angle: always kept
    return np.mod(ang, np.pi), mask


# ------------------------------------------------------------------------------------- programs


def take(pix: Pixels, idx) -> Pixels:
    """The pixels `idx` (a fit only needs the present ones: fewer Jacobian rows)."""
    idx = np.asarray(idx)
    return Pixels(pix.xy[idx], pix.ell[idx], pix.src, pix.phi[idx], pix.r[idx])


#: The fits run on the present pixels padded with missing ones (zero rows) to a multiple of this many, so that
#: masks of nearly the same count share the compiled programs: a new missing sector (123 or 125 of 177 pixels)
#: compiled both again (25–30 s) when the present count itself was the shape; all pixels as zero rows instead
#: made every fit 1.4–1.6× dearer (reverse mode: one adjoint row per pixel).
PIXEL_BUCKET = 32


def present_pixels(mask) -> np.ndarray:
    """Indices of the present pixels (`mask` > 0), then of missing ones (zero rows in a fit) up to a multiple of
    `PIXEL_BUCKET` (at most every pixel): the rows `fit_lm` and `fit_adam` run on."""
    mask = np.asarray(mask)
    keep, rest = np.flatnonzero(mask > 0), np.flatnonzero(~(mask > 0))
    size = min(mask.size, -(-keep.size // PIXEL_BUCKET) * PIXEL_BUCKET)
    return np.concatenate([keep, rest[: size - keep.size]])


@eqx.filter_jit
def _field_program(model, param, pix, z, tangent_at_root, u0):
    """`(q, u*, info, (tangent, root_tangent))` at z: the forward half (`newton`, not differentiated; the
    tangents for the adjoint of `_jacobian_program`, K(u*) assembled when `tangent_at_root`, a traced flag)."""
    theta, log_modulus = param(model, z)
    system, params = _system_and_params(model, theta, log_modulus)
    u, info, tangent, root = newton(system, params, u0, model.options, tangent_at_root=tangent_at_root)
    return _blurred_stress(model, pix, theta, system, params, u), u, info, (tangent, root)


@eqx.filter_jit
def _jacobian_program(model, param, pix, z, angle, mask, u, tangents):
    """`(r, J, w)` at z from the equilibrium `u` and the `tangents` found by `_field_program` (no Newton loop
    and no tangent assembly in this program: the implicit adjoint differentiates the root, one factorisation
    for all rows)."""
    def f(z):
        theta, log_modulus = param(model, z)
        system, params = _system_and_params(model, theta, log_modulus)
        u_z = implicit_equilibrium(system, params, u, model.options, *tangents)
        r, w = residuals(_blurred_stress(model, pix, theta, system, params, u_z), angle, mask)
        return r, (r, w)

    J, (r, w) = jax.jacrev(f, has_aux=True)(z)
    return r, J, w


@eqx.filter_jit
def _misfit_program(model, param, pix, z, angle, mask, u0):
    def f(z):
        theta, log_modulus = param(model, z)
        q, (u, info) = orientation(model, pix, theta, u0, log_modulus)
        return misfit(q, angle, mask), (u, info)

    return jax.value_and_grad(f, has_aux=True)(z)


def _start(model, z, u0, param=PatchFit()):
    """A converged start for the differentiable programs: the checked host solve (continuation fallback) of
    `param`'s theta (without a modulus map: its Newton starts from there)."""
    u, _ = model.solve(model.validate(param(model, jnp.asarray(z))[0]), u0)
    return u


def _run(program, model, param, *args, u0, info_of):
    """`program(model, param, *args, u0)` (args[1] = z); if its Newton fails, again from the checked host solve."""
    args = tuple(a if isinstance(a, Pixels) else jnp.asarray(a) for a in args)
    out = program(model, param, *args, u0)
    if not bool(info_of(out).converged):
        out = program(model, param, *args, _start(model, args[1], u0, param))
        if not bool(info_of(out).converged):
            raise ConvergenceError("shell Newton failed inside the fit program")
    return out


def field(model, pix, z, u0=None, param=PatchFit(), *, tangent: bool = False):
    """Host: `(q (n, 2), u*)` at z; with `tangent=True` `(q, u*, tangents)`, the Newton's last factorised
    tangent and K(u*) too (one assembly more), so that `jacobian(..., at=(u*, tangents))` at the same z runs
    no Newton, assembles nothing and refines its adjoint solve on factors that are kept."""
    z = _check_z("z", z, param)
    u0 = _start(model, z, None, param) if u0 is None else u0
    q, u, _, t = _run(_field_program, model, param, pix, z, tangent, u0=u0, info_of=lambda o: o[2])
    return (q, u, t) if tangent else (q, u)


def jacobian(model, pix, z, angle, mask, u0=None, param=PatchFit(), *, at=None):
    """Host: `(r, J (n, p), w, u*)` at z (J = ∂r/∂z, e.g. z = log(E_ratio, P_ratio, R); reverse mode through the
    adjoint). `at = (u*, tangents)`: the equilibrium at z found already by `field(..., tangent=True)` (no Newton
    is run then); otherwise the field program finds it, starting from `u0`."""
    z = _check_z("z", z, param)
    n = int(np.shape(pix.phi)[0])
    angle, mask = check_array("angle", angle, (n,)), check_array("mask", mask, (n,), 0.0)
    if at is not None:
        u, tangents = at
    else:
        u0 = _start(model, z, None, param) if u0 is None else u0
        _, u, _, tangents = _run(_field_program, model, param, pix, z, True, u0=u0, info_of=lambda o: o[2])
    r, J, w = _jacobian_program(model, param, pix, jnp.asarray(z), jnp.asarray(angle), jnp.asarray(mask), u, tangents)
    return np.asarray(r), np.asarray(J), np.asarray(w), u


# ------------------------------------------------------------------------------------- optimisers


def prior_precision(prior, p: int) -> np.ndarray:
    """Host: the `(p, p)` precision matrix `P` of the quadratic prior `zᵀ P z` of `fit_lm` and `error_bars`.

    `prior`: a scalar α ≥ 0 (`P = α I`, the ridge) or a symmetric positive semi-definite `(p, p)` matrix
    (e.g. `α I + β G` with a roughness matrix G, `fits/modulus_map.py`; a zero row leaves that parameter
    unpenalised). Raises `ParameterError` otherwise (checked on the host, before anything is traced).
    """
    if np.ndim(prior) == 0:
        return check_real("prior", prior, 0.0) * np.eye(p)
    P = check_array("prior", prior, (p, p))
    if not np.allclose(P, P.T, rtol=1e-12, atol=0.0):
        raise ParameterError(f"parameter 'prior': a ({p}, {p}) precision matrix must be symmetric")
    lowest = float(np.linalg.eigvalsh(P)[0]) if p else 0.0
    if lowest < -1e-10 * max(float(np.max(np.abs(P))), 1e-300):
        raise ParameterError(f"parameter 'prior': a precision matrix must be positive semi-definite "
                             f"(smallest eigenvalue {lowest:.3g})")
    return P


def _check_fit(where, model, pix, angle, mask, z0, param):
    """The data and start of a fit, checked on the host before anything is traced: `(angle, mask, z0)` as
    float arrays. A fit needs more present pixels than parameters (else JᵀJ is singular)."""
    check_call(where, model=(model, WallModel), pix=(pix, Pixels))
    n = int(np.shape(pix.phi)[0])
    angle = check_array("angle", angle, (n,))
    mask = check_array("mask", mask, (n,), 0.0)
    p = param.n_params
    z0 = _check_z("z0", z0, param)
    present = int(np.count_nonzero(mask > 0))
    if present <= p:
        raise ParameterError(f"parameter 'mask': {present} present pixel(s) for {p} parameters; a fit needs more")
    return angle, mask, z0


def fit_lm(model, pix, angle, mask, z0, *, jitter_deg: float = 10.0, max_iter: int = 40, se_tol: float = 0.05,
           lam0: float = 1e-2, param=PatchFit(), prior=0.0):
    """Levenberg–Marquardt on the residuals, weights re-frozen at every accepted point (IRLS; host loop).

    Step `(H + λ diag H) δ = −(Jᵀr + P z)`, `H = JᵀJ + P`, with the exact J (`jacobian`: reverse mode through
    the adjoint) and the quadratic prior `zᵀ P z` added to the misfit, `P = prior_precision(prior)`: a scalar
    α is the ridge `P = α I` (0 for the patch fit, > 0 for a modulus map with more coefficients than the
    orientations determine), a matrix is used as it is (ridge plus roughness, an unpenalised pressure:
    `fits/modulus_map.py`). The prior lives on the host only, so a new one compiles nothing. Accepted when
    the penalised Σr² with the weights of the current point decreases (λ / 3, new J), else λ × 4; a step
    leaving `param`'s valid range (the radius morph) is rejected. Converged when the Gauss–Newton step is
    below `se_tol` × its own standard errors (at the jitter `jitter_deg`): the re-weighting makes the
    iteration linear (rate ~0.45 measured), so the last digits cost many Jacobians and move the fit by a
    negligible fraction of its error bar. Only present pixels (`mask` > 0) count: the fit runs on them padded
    with a few missing ones as zero rows (`present_pixels`), so masks of nearly one count share its programs.
    `param`: what z is
    (`PatchFit`, `ModulusMap`, `ModulusMapAndPressure`).

    Returns a dict with `z`, `misfit` (Σ w (1 − cos 2Δ), without the prior), `converged` (the step test
    passed; otherwise a `RuntimeWarning` says why it stopped), `iterations` (trial points), `jacobian_evals`,
    `history` (z, misfit per accepted step) and `r`, `J`, `w` (all pixels, zero rows where missing) at the
    optimum.
    """
    angle, mask, z0 = _check_fit("fit_lm", model, pix, angle, mask, z0, param)
    jitter_deg = check_real("jitter_deg", jitter_deg, 0.0, lo_open=True)
    max_iter = check_int("max_iter", max_iter, 1)
    se_tol = check_real("se_tol", se_tol, 0.0, lo_open=True)
    lam0 = check_real("lam0", lam0, 0.0, lo_open=True)
    keep = present_pixels(mask)
    pk, ak, mk = take(pix, keep), np.asarray(angle)[keep], (np.asarray(mask)[keep] > 0).astype(float)
    z = np.asarray(z0, float)
    P = prior_precision(prior, z.size)
    r, J, w, u = jacobian(model, pk, z, ak, mk, _start(model, z, None, param), param)
    lam, hist, nj, it, fresh = lam0, [(*z, float(r @ r))], 1, 0, True
    converged, why = False, f"max_iter = {max_iter} trial points"
    while it < max_iter:
        A, g = J.T @ J + P, J.T @ r + P @ z
        if fresh:
            se = error_bars(J, r, w, mk, jitter_deg, P)["se"]
            if np.max(np.abs(np.linalg.solve(A, -g)) / se) < se_tol:
                converged = True
                break
        fresh = False
        it += 1
        dz = np.linalg.solve(A + lam * np.diag(np.diag(A)), -g)
        zn = z + dz
        if not param.valid(model, zn):
            lam *= 4
            continue
        qn, un, tn = field(model, pk, zn, u, param, tangent=True)
        rn = np.asarray(residuals(qn, ak, mk, w)[0])
        if float(rn @ rn + zn @ P @ zn) < float(r @ r + z @ P @ z):
            z, lam, fresh = zn, max(lam / 3, 1e-7), True
            r, J, w, u = jacobian(model, pk, z, ak, mk, param=param, at=(un, tn))
            nj += 1
            hist.append((*z, float(r @ r)))
        else:
            lam *= 4
            if lam > 1e8:
                why = "no step lowers the misfit (damping above 1e8)"
                break
    if not converged:
        warnings.warn(f"fit_lm: not converged ({why}); the Gauss–Newton step is still ≥ {se_tol:g} of its standard "
                      f"errors: the result is the best point found, not the optimum", RuntimeWarning, stacklevel=2)
    out = {}  # back on all pixels (zero rows where missing) for error_bars
    for k, a in (("r", r), ("J", J), ("w", w)):
        b = np.zeros((np.size(mask),) + np.shape(a)[1:])
        b[keep] = a
        out[k] = b
    return {"z": z, "misfit": float(r @ r), "converged": converged, "iterations": it, "jacobian_evals": nj,
            "history": np.array(hist), "u": u, **out}


def fit_adam(model, pix, angle, mask, z0, *, steps: int = 200, lr: float = 0.03, param=PatchFit()):
    """optax Adam on `misfit` in log space (pure init/update loop, Newton warm-started from the last step).
    Returns a dict with `z`, `misfit`, `history` (z, misfit per step)."""
    angle, mask, z0 = _check_fit("fit_adam", model, pix, angle, mask, z0, param)
    steps = check_int("steps", steps, 1)
    lr = check_real("lr", lr, 0.0, lo_open=True)
    keep = present_pixels(mask)
    pk, ak, mk = take(pix, keep), np.asarray(angle)[keep], (np.asarray(mask)[keep] > 0).astype(float)
    z = jnp.asarray(z0, float)
    u = _start(model, z, None, param)
    opt = optax.adam(lr)
    state = opt.init(z)
    hist = []
    for _ in range(steps):
        (L, (u, info)), g = _run(_misfit_program, model, param, pk, z, ak, mk, u0=u, info_of=lambda o: o[0][1][1])
        hist.append((*np.asarray(z), float(L)))
        upd, state = opt.update(g, state)
        zn = optax.apply_updates(z, upd)
        z = zn if param.valid(model, zn) else z  # a step out of the morph range is dropped (rare: small lr)
    return {"z": np.asarray(z), "misfit": hist[-1][-1], "history": np.array(hist)}


# ------------------------------------------------------------------------------------- error bars


def error_bars(J, r, w, mask, jitter_deg: float, prior=0.0) -> dict:
    """Host: standard errors (log space) and correlations of the fit from the Jacobian (module docstring).

    Returns `cov`, `se` (known jitter), `se_hat` (jitter estimated from `r`), `jitter_hat_deg`, `corr` (NaN
    in the row and column of a parameter with SE 0), `crb` (Cramér–Rao SEs; NaN with a prior), `eigvals`,
    `eigvecs` of JᵀJ (ascending; column 0 the near-degenerate direction). `prior`: that of `fit_lm`, a ridge
    α or a precision matrix P (`prior_precision`; `H = JᵀJ + P` in the sandwich: the spread of the penalised
    estimator over noise, not a Bayesian posterior).

    `J (n, p)`, `r (n,)`, `w (n,)`, `mask (n,)` must be finite, `w` and `mask` ≥ 0, with more present pixels
    (mask > 0) than parameters and a weight > 0 at each (`ParameterError` naming the argument otherwise).

    **Parameters the data do not determine.** When `H` is singular (to rounding), a direction of the parameters
    changes no residual to first order and the prior does not hold it: its variance is infinite, and so is the
    standard error of every parameter that has a share in it. That is refused with a `ParameterError` ("not
    identifiable from these data", giving the direction) rather than returned as `inf`, which a replicate
    summary would average and a plot would draw, or as a pseudo-inverse's finite numbers, which describe a
    constrained fit that was not made. A nearly singular `H` gives large, finite standard errors.
    """
    J = check_array("J", J, (None, None))
    n, p = J.shape
    if p == 0:
        raise ParameterError("parameter 'J' has shape (n, 0): needs a column per fitted parameter")
    r = check_array("r", r, (n,))
    w = check_array("w", w, (n,), 0.0)
    mask = check_array("mask", mask, (n,), 0.0)
    s = np.deg2rad(check_real("jitter_deg", jitter_deg, 0.0, lo_open=True))  # 0 gave zero error bars, NaN NaN
    present = mask > 0
    if np.count_nonzero(present) <= p:
        raise ParameterError(f"parameter 'mask': {np.count_nonzero(present)} present pixel(s) for {p} parameters; "
                             "error bars need more")
    if np.any(w[present] == 0):  # the jitter estimate divides by Σ 2 m w, the Cramér–Rao bound by each w
        raise ParameterError(f"parameter 'w': {np.count_nonzero(w[present] == 0)} present pixel(s) (mask > 0) of "
                             "weight 0; the weights (anisotropies |q|_ε ≥ 1e-3) must be > 0 where mask > 0")
    v = (1 - np.exp(-2 * s * s)) / 2
    P = prior_precision(prior, p)
    A = J.T @ J + P
    ev_A, V_A = np.linalg.eigh(A)
    tol = p * np.finfo(float).eps * max(ev_A[-1], 0.0)  # the rank rule of np.linalg.matrix_rank
    if ev_A[0] <= tol:
        direction = ", ".join(f"{x:+.3g}" for x in V_A[:, 0])
        raise ParameterError(f"parameter 'J': the parameters are not identifiable from these data: JᵀJ + prior has "
                             f"rank {np.count_nonzero(ev_A > tol)} of {p}, and the direction ({direction}) of z "
                             "changes no residual and is not penalised (its standard error would be infinite)")
    Ai = np.linalg.inv(A)
    B = J.T @ ((2 * w * mask)[:, None] * J)
    cov = v * Ai @ B @ Ai
    m = mask.sum()
    v_hat = float(r @ r) / float(np.sum(2 * w * mask)) * m / max(m - p, 1)
    se = np.sqrt(np.diag(cov))
    G = J / np.sqrt(2 * np.where(mask > 0, w, 1.0))[:, None]
    crb = np.sqrt(np.diag(np.linalg.inv(G.T @ G / (s * s)))) if not P.any() else np.full(J.shape[1], np.nan)
    ev, V = np.linalg.eigh(J.T @ J)
    V = V * np.sign(V[1:2, :] + 1e-300)  # sign convention: P_ratio component ≥ 0
    # a parameter that only the prior holds (its J column zero) has SE 0 and no correlation: NaN, not 0 / 0
    outer = np.outer(se, se)
    corr = np.divide(cov, outer, out=np.full(cov.shape, np.nan), where=outer > 0)
    return {"cov": cov, "se": se, "se_hat": se * np.sqrt(v_hat / v),
            "jitter_hat_deg": float(np.rad2deg(np.sqrt(-0.5 * np.log(max(1 - 2 * v_hat, 1e-300))))),
            "corr": corr, "crb": crb, "eigvals": ev, "eigvecs": V}


# ------------------------------------------------------------------------------------- study


def true_field(model, pix, truth):
    """Host: the noise-free blurred field q (n, 2) at `truth` = (E_ratio, P_ratio, R), each > 0."""
    q, _ = field(model, pix, np.log(_check_z("truth", truth, PatchFit(), lo=0.0, lo_open=True)))
    return np.asarray(q)


def replicates(model, pix, truth, n, *, jitter_deg=10.0, missing=0.3, sector_start=0.25 * np.pi, z0=None,
               seed0=0, log=print):
    """Host: `n` noise replicates (seeds seed0…), each fitted by LM from `z0` (default log(1, 1.5, 0.9 R₀)),
    with its own error bars. Returns a list of dicts (fit + `error_bars` + `seed`)."""
    q = true_field(model, pix, truth)
    z0 = np.log([1.0, 1.5, 0.9 * model.R0]) if z0 is None else np.asarray(z0)
    out = []
    for k in range(n):
        angle, mask = synthetic(q, pix, np.random.default_rng(seed0 + k), jitter_deg=jitter_deg, missing=missing,
                                sector_start=sector_start)
        t0 = time.perf_counter()
        fit = fit_lm(model, pix, angle, mask, z0, jitter_deg=jitter_deg)
        eb = error_bars(fit["J"], fit["r"], fit["w"], mask, jitter_deg)
        rec = {**fit, **eb, "seed": seed0 + k, "angle": angle, "mask": mask, "time": time.perf_counter() - t0}
        out.append(rec)
        zt = np.log(truth)
        log(f"  seed {seed0 + k}: fit {np.round(np.exp(fit['z']), 4)}  se(log) {np.round(eb['se'], 4)}  "
            f"|z−z_true|/se {np.round(np.abs(fit['z'] - zt) / eb['se'], 2)}  {fit['jacobian_evals']} J, "
            f"jitter_hat {eb['jitter_hat_deg']:.2f}°, {rec['time']:.1f} s")
    return out


def summary(reps, truth) -> dict:
    """Coverage (truth within the fit's own 2σ, per parameter), replicate spread vs mean reported SE.

    `se_over_spread` is NaN for a parameter whose replicates are all equal (zero spread: a noise-free study,
    one seed repeated), where there is no spread to compare the standard error with."""
    if len(reps) < 2:
        raise ParameterError(f"parameter 'reps': {len(reps)} replicate(s); a spread needs at least 2")
    Z = np.array([r["z"] for r in reps])
    SE = np.array([r["se"] for r in reps])
    zt = np.log(np.asarray(truth, float))
    spread = Z.std(axis=0, ddof=1)
    mean_se = SE.mean(axis=0)
    se_over_spread = np.divide(mean_se, spread, out=np.full(spread.shape, np.nan), where=spread > 0)
    return {"n": len(reps), "within_2se": (np.abs(Z - zt) <= 2 * SE).sum(axis=0).tolist(),
            "within_2se_all": int(np.all(np.abs(Z - zt) <= 2 * SE, axis=1).sum()),
            "mean_fit": np.exp(Z.mean(axis=0)).tolist(), "bias_log": (Z.mean(axis=0) - zt).tolist(),
            "spread_log": spread.tolist(), "mean_se_log": mean_se.tolist(),
            "se_over_spread": se_over_spread.tolist(),
            "mean_corr": np.mean([r["corr"] for r in reps], axis=0).tolist(),
            "degenerate_direction": np.mean([r["eigvecs"][:, 0] for r in reps], axis=0).tolist(),
            "jitter_hat_deg": float(np.mean([r["jitter_hat_deg"] for r in reps]))}


# ------------------------------------------------------------------------------------- script


def _plot(path, pix, rep0, reps, truth, mean_cov):
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(1, 3, figsize=(13, 4.2))
    xy, m = np.asarray(pix.xy), rep0["mask"] > 0
    a = rep0["angle"]
    ax[0].quiver(xy[m, 0], xy[m, 1], np.cos(a[m]), np.sin(a[m]), color="k", headwidth=0, headlength=0,
                 headaxislength=0, pivot="mid", scale=25)
    ax[0].plot(xy[~m, 0], xy[~m, 1], ".", color="0.8", label="missing")
    R = truth[2]
    t = np.linspace(0, 2 * np.pi, 200)
    for f, ls in ((1, "-"), (1.5, "--")):
        ax[0].plot(f * R * np.cos(t), f * R * np.sin(t), "r" + ls, lw=1)
    ax[0].set_aspect("equal")
    ax[0].set_title("data: MT angles (10° jitter), patch and annulus")
    ax[0].set_xlabel("x (µm)")
    ax[0].set_ylabel("y (µm)")
    Z = np.exp(np.array([r["z"] for r in reps]))
    for k, (i, j) in enumerate(((0, 1), (0, 2))):
        axk = ax[k + 1]
        axk.plot(Z[:, i], Z[:, j], "o", ms=4, label="fits (noise replicates)")
        axk.plot(truth[i], truth[j], "r*", ms=12, label="truth")
        C = mean_cov[np.ix_([i, j], [i, j])]
        ev, V = np.linalg.eigh(C)
        e = V @ (2 * np.sqrt(ev)[:, None] * np.stack([np.cos(t), np.sin(t)]))  # 2σ in log space
        axk.plot(truth[i] * np.exp(e[0]), truth[j] * np.exp(e[1]), "r-", lw=1, label="2σ (mean Fisher/sandwich)")
        axk.set_xlabel("patch / wall stiffness (E ratio)")
        axk.set_ylabel(["patch / wall pressure (P ratio)", "patch radius R (µm)"][k])
        axk.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def study_parser(description: str):
    """The command line of a synthetic-orientation study: `--quick`, `--out`, `--jitter` (> 0: the error bars
    need noise), `--missing` (in [0, 1)), checked when parsed (`_common.Parser`)."""
    p = _common.parser(description)
    p.add_argument("--jitter", type=float, default=10.0, help="angle noise (degrees, Gaussian; > 0)")
    p.add_argument("--missing", type=float, default=0.3, help="fraction of the annulus missing (one sector; [0, 1))")
    p.add_check(_check_study_args)
    return p


def _check_study_args(args) -> None:
    check_real("--jitter", args.jitter, 0.0, lo_open=True)
    check_real("--missing", args.missing, 0.0, 1.0, hi_open=True)


def _check_args(args) -> None:
    check_int("--replicates", args.replicates, 2)
    check_int("--seed0", args.seed0, 0)  # numpy's default_rng refuses one too, but after the wall's solve
    check_int("--adam", args.adam, 0)


def study_wall(quick: bool):
    """`(h, model, pixels)` of a synthetic-orientation study: h = 4 (quick) or 2.5, the default pixel grid."""
    h = 4.0 if quick else 2.5
    model = wall_model(h=h)
    return h, model, pixels(model)


def main(argv=None):
    from rhjax.io import atomic_h5  # noqa: PLC0415

    p = study_parser(__doc__)
    p.add_argument("--replicates", type=int, default=10, help="noise replicates (≥ 2: the summary compares their "
                   "spread with the error bars)")
    p.add_argument("--seed0", type=int, default=0, help="first noise seed ≥ 0 (replicates: seed0, seed0 + 1, …)")
    p.add_argument("--adam", type=int, default=0, help="also fit replicate 0 with optax Adam for this many steps")
    p.add_check(_check_args)
    args = p.parse_args(argv)
    out = _common.out_dir(args)
    truth = TRUTH
    t0 = time.perf_counter()
    h, model, pix = study_wall(args.quick)
    print(f"mesh h={h}: {model.system.n_free} dofs; {pix.xy.shape[0]} pixels (1 µm grid, r ≤ 3R), "
          f"jitter {args.jitter}°, {100 * args.missing:.0f} % sector missing")
    reps = replicates(model, pix, truth, args.replicates, jitter_deg=args.jitter, missing=args.missing, seed0=args.seed0)
    summ = summary(reps, truth)
    adam = None
    if args.adam:
        r0 = reps[0]
        ta = time.perf_counter()
        adam = fit_adam(model, pix, r0["angle"], r0["mask"], np.log([1.0, 1.5, 0.9 * model.R0]), steps=args.adam)
        adam["time"] = time.perf_counter() - ta
        print(f"  Adam {args.adam} steps on seed 0: {np.round(np.exp(adam['z']), 4)} (LM {np.round(np.exp(r0['z']), 4)}), "
              f"misfit {adam['misfit']:.6f} vs LM {r0['misfit']:.6f}, {adam['time']:.1f} s vs {r0['time']:.1f} s")
    wall = time.perf_counter() - t0
    json_summary = summ
    print(json_summary)
    with atomic_h5(out / "orientation_fit.h5") as f:
        f.attrs["kind"] = "fit_orientation"
        f.attrs["truth"] = np.asarray(truth)
        f.attrs["h"] = h
        f.attrs["jitter_deg"] = args.jitter
        f.attrs["missing"] = args.missing
        f.attrs["wall_time_s"] = wall
        f["pixels"] = np.asarray(pix.xy)
        f["fit"] = np.exp(np.array([r["z"] for r in reps]))
        f["fit"].attrs["columns"] = "E_ratio, P_ratio, radius"
        for k in ("se", "se_hat", "crb", "corr", "cov", "eigvecs", "eigvals"):
            f[k] = np.array([r[k] for r in reps])
        f["se"].attrs["note"] = "standard errors of log(E_ratio, P_ratio, R), sandwich with the known jitter"
        f["jacobian_evals"] = np.array([r["jacobian_evals"] for r in reps])
        f["time_s"] = np.array([r["time"] for r in reps])
        f["seeds"] = np.array([r["seed"] for r in reps])
        f["angle_seed0"] = reps[0]["angle"]
        f["mask"] = reps[0]["mask"]
        if adam is not None:
            f["adam_history"] = adam["history"]
    _plot(out / "orientation_fit.png", pix, reps[0], reps, truth, np.mean([r["cov"] for r in reps], axis=0))
    res = {**json_summary, "truth": truth, "h": h, "wall_time": wall,
           "jacobian_evals": [r["jacobian_evals"] for r in reps]}
    if adam is not None:
        res["adam"] = {"fit": np.exp(adam["z"]).tolist(), "misfit": adam["misfit"], "time": adam["time"],
                       "lm_fit": np.exp(reps[0]["z"]).tolist(), "lm_misfit": reps[0]["misfit"], "lm_time": reps[0]["time"]}
    _common.report(res)


if __name__ == "__main__":
    main()
