"""An exponential integrator for reaction–diffusion on a compartment mesh: ETDRK4 as a diffrax solver.

The system `dy_s/dt = c_s Δ y_s + N_s(y)` (species s, `Δ` the finite-volume Laplacian, `N` the local
reaction) is stiff only through diffusion: `c_s λ_max(−Δ)` sets the explicit step limit (≈ 0.06 s for the
ROP model) while the pattern forms over thousands of seconds. Diffusion is linear with a constant
operator, and `Δ = −M⁻¹K` (M = diag(area), K the symmetric graph Laplacian) is symmetric in the
area-weighted inner product, so it is diagonalised once per mesh by the generalised symmetric
eigenproblem `K v = μ M v`, `Vᵀ M V = I`:

    exp(t c Δ) = V diag(exp(−t c μ)) Vᵀ M          (`SpectralDiffusion`)

and the diffusion part is integrated exactly. The reaction is treated by the fourth-order exponential
time differencing Runge–Kutta scheme of Cox & Matthews (2002, J. Comput. Phys. 176:430), with the φ
functions evaluated stably by their Taylor series near 0 (the reason for Kassam & Trefethen's contour
integrals, 2005, SIAM J. Sci. Comput. 26:1214). With `z = h L` (diagonal in the eigenbasis),
`φ1(z) = (eᶻ − 1)/z`, `φ2 = (φ1 − 1)/z`, `φ3 = (φ2 − 1/2)/z`:

    a  = e^{z/2} u + (h/2) φ1(z/2) N(u)
    b  = e^{z/2} u + (h/2) φ1(z/2) N(a)
    c  = e^{z/2} a + (h/2) φ1(z/2) (2 N(b) − N(u))
    u₁ = eᶻ u + h [(φ1 − 3φ2 + 4φ3) N(u) + 2(φ2 − 2φ3)(N(a) + N(b)) + (4φ3 − φ2) N(c)]

**Error control** on the reaction time scale: an embedded second-order exponential solution from the
same stages, `u₂ = eᶻ u + h [(φ1 − 2φ2) N(u) + 2φ2 N(a)]` (N interpolated linearly between t and t + h/2),
gives `u₁ − u₂ = O(h³)` (diffrax `error_order` 3), so any diffrax step-size controller adapts `h` to the
reaction alone: diffusion adds no error and no stability limit.

All transforms are dense matrix products against the eigenbasis (the species stacked as columns: GEMMs),
`O(N²)` per stage, well suited to a few thousand compartments and to batches.
"""

from __future__ import annotations


import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .rk4 import AdaptiveOneStep
from .transport import Laplacian

__all__ = ["ETDRK4", "SpectralDiffusion", "phi_functions", "spectral_diffusion"]


class SpectralDiffusion(eqx.Module):
    """`Δ = −V diag(μ) W` with `W = Vᵀ M` (so `W V = I`): the diagonalised Laplacian of a mesh.

    Build with `spectral_diffusion(lap)`. `basis` V `(N, N)` (columns: M-orthonormal eigenvectors),
    `dual` W `(N, N)`, `eigenvalues` μ `(N,)` of `−Δ` (ascending, `μ_0 = 0` the constant mode).
    """

    basis: jax.Array
    dual: jax.Array
    eigenvalues: jax.Array

    def to_modes(self, u):
        """Modal coefficients `W u` of a field (or of columns `(N, S)`)."""
        return self.dual @ u

    def from_modes(self, u_hat):
        """The field `V û` of modal coefficients."""
        return self.basis @ u_hat


def spectral_diffusion(lap: Laplacian) -> SpectralDiffusion:
    """Diagonalise `lap` once (host, `numpy.linalg.eigh` of `M^{-1/2} K M^{-1/2}`; ≈ 10 ms at N = 286)."""
    a = np.asarray(lap.area, dtype=float)
    s = 1.0 / np.sqrt(a)
    K = lap.stiffness_scipy().toarray()
    mu, Q = np.linalg.eigh(s[:, None] * K * s[None, :])
    mu = np.maximum(mu, 0.0)  # K is positive semi-definite: a −1e-15 is round-off of the constant mode
    V = s[:, None] * Q
    W = Q.T * np.sqrt(a)[None, :]
    return SpectralDiffusion(jnp.asarray(V), jnp.asarray(W), jnp.asarray(mu))


_TAYLOR_TERMS = 20  # |z| < 1: the series of φ_k has terms z^j/(j+k)!, below 1e-19 from j = 20 on


def phi_functions(z):
    """`(eᶻ, φ1(z), φ2(z), φ3(z))` elementwise, accurate to round-off for every real `z ≤ 0` (and near 0).

    Near 0 the closed forms cancel catastrophically (φ3 ≈ 1/6 from differences of O(1) terms), so
    `|z| < 1` uses the Taylor series `φ_k(z) = Σ_j z^j/(j + k)!`; elsewhere the recurrence
    `φ_{k+1} = (φ_k − 1/k!)/z` from `φ1 = expm1(z)/z`, which is stable for `|z| ≥ 1`.
    """
    small = jnp.abs(z) < 1.0
    zs = jnp.where(small, 1.0, z)  # the unselected branch stays finite
    p1 = jnp.expm1(zs) / zs
    p2 = (p1 - 1.0) / zs
    p3 = (p2 - 0.5) / zs

    def series(k):
        fact = [1.0 / float(np.prod(np.arange(1, j + k + 1))) for j in range(_TAYLOR_TERMS)]
        acc = jnp.full_like(z, fact[-1])
        for c in reversed(fact[:-1]):
            acc = acc * z + c
        return acc

    return (jnp.exp(z), jnp.where(small, series(1), p1), jnp.where(small, series(2), p2),
            jnp.where(small, series(3), p3))


def _stack(y):
    return jnp.stack(jax.tree_util.tree_leaves(y), axis=1)


def _unstack(Y, like):
    leaves = [Y[:, k] for k in range(Y.shape[1])]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), leaves)


class ETDRK4(AdaptiveOneStep):
    """ETDRK4 (Cox–Matthews) with an embedded second-order error estimate (module docstring).

    **Arguments:**

    - `diffusion`: the `SpectralDiffusion` of the mesh.
    - `coefficients`: the diffusion coefficient of each species, a pytree with the structure of `y`
      (e.g. `(D1, D2)` for `y = (Ra, Ri)`); may be traced.

    The term given to `diffeqsolve` is the reaction `N(t, y, args)` only (an `ODETerm`); `func` returns
    the full right-hand side `c Δ y + N(y)` (what diffrax's events and `steady_state_event` read). Each
    leaf of `y` is an `(N,)` field.
    """

    diffusion: SpectralDiffusion
    coefficients: object

    def _rates(self):
        c = jnp.stack([jnp.asarray(v, dtype=float) for v in jax.tree_util.tree_leaves(self.coefficients)])
        return -self.diffusion.eigenvalues[:, None] * c[None, :]  # (N, S): eigenvalues of c_s Δ

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        h = t1 - t0
        sd = self.diffusion
        lam = self._rates()
        E, p1, p2, p3 = phi_functions(h * lam)
        E2, q1, _, _ = phi_functions(0.5 * h * lam)
        half = 0.5 * h * q1

        def n_hat(t, Y):  # modal coefficients of the reaction at the field Y (N, S)
            return sd.to_modes(_stack(terms.vf(t, _unstack(Y, y0), args)))

        Y0 = _stack(y0)
        u = sd.to_modes(Y0)
        Nu = n_hat(t0, Y0)
        tm = t0 + 0.5 * h
        a = E2 * u + half * Nu
        Na = n_hat(tm, sd.from_modes(a))
        b = E2 * u + half * Na
        Nb = n_hat(tm, sd.from_modes(b))
        c = E2 * a + half * (2.0 * Nb - Nu)
        Nc = n_hat(t1, sd.from_modes(c))
        Eu = E * u
        u4 = Eu + h * ((p1 - 3.0 * p2 + 4.0 * p3) * Nu + 2.0 * (p2 - 2.0 * p3) * (Na + Nb) + (4.0 * p3 - p2) * Nc)
        u2 = Eu + h * ((p1 - 2.0 * p2) * Nu + 2.0 * p2 * Na)
        S = u.shape[1]
        out = sd.from_modes(jnp.concatenate([u4, u4 - u2], axis=1))  # one GEMM for the solution and its error
        y1, err = _unstack(out[:, :S], y0), _unstack(out[:, S:], y0)
        return y1, err, dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        Y = _stack(y0)
        lin = self.diffusion.from_modes(self._rates() * self.diffusion.to_modes(Y))  # c Δ = V diag(−c μ) W
        return jax.tree_util.tree_map(lambda a, b: a + b, _unstack(lin, y0), terms.vf(t0, y0, args))
