"""Total-Lagrangian St Venant-Kirchhoff thin-shell energy, written once at element level.

**Discretisation.** One element per triangle, with an 18-dof stencil: the triangle's own vertices
(slots 0-2) and the three vertices across its edges (slot 3+k is across edge k, the edge opposite
vertex k). Positions only: no rotations, no edge directors.

- *Membrane* (slots 0-2): constant-strain triangle. With `F = [q1-q0, q2-q0] Dm⁻¹` (3×2, reference
  coordinates x, y of the flat wall), the Green-Lagrange strain of the mid-surface is
  `E_m = ½(FᵀF − I)` and the energy is `A · t · W(E_m)`.
- *Bending* (all 6 slots): the deformed mid-surface is fitted by the unique quadratic through the 6
  stencil points, in the reference coordinates (Phaal & Calladine 1992, IJNME 35:955, "a simple class
  of finite elements for plate and shell problems"; cf. the BPT/EBST rotation-free triangles of
  Oñate & Zárate 2000, IJNME 47:557). Its second derivatives `q_,αβ` are constant on the element and
  the second fundamental form is `b_αβ = q_,αβ · n`, n the unit normal of the deformed triangle. The
  reference is flat, so the change of second fundamental form is `ΔII = b` and the energy is
  `A · (t³/12) · W(b)`. The fit is exact for quadratic surfaces, so the element passes the
  constant-curvature patch test on any mesh (the hinge and mid-edge-average operators do not).
- `W(M) = λ'/2 (tr M)² + μ M:M` with the plane-stress Lamé constants λ' = Eν/(1−ν²), μ = E/(2(1+ν)),
  so the bending part is exactly Kirchhoff's `D/2 [(tr κ)² − 2(1−ν) det κ]`, D = Et³/(12(1−ν²)).

**Clamp.** On the outline the missing neighbour is a *mirror ghost*: slot 3+k gathers the element's
own vertex k and reflects it through the vertical plane of edge k. The quadratic is then even across
the edge: zero normal slope (a clamp), and the mirror is linear, so autodiff differentiates through it.

**Layout.** Structure-of-arrays, element axis last (jax-notes §2): the stencil positions are `X (18, T)`
(row = 3·slot + component). Everything below is elementwise over T, so the per-element gradient is the
gradient of the *sum* and the 18 Hessian columns are 18 `jvp`s of it.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..errors import MeshError, ParameterError

__all__ = [
    "ShellGeometry",
    "ShellMaterial",
    "bending_energy",
    "build_geometry",
    "element_energy",
    "lame_plane_stress",
    "membrane_energy",
    "membrane_strain",
]


class ShellMaterial(eqx.Module):
    """Isotropic SVK wall material: each field a scalar (uniform wall) or a per-triangle `(T,)` array.

    **Fields:** `E` Young's modulus (MPa), `nu` Poisson ratio, `thickness` (µm).

    A uniform wall keeps scalars, so no per-element patch fields exist (checkable: `is_uniform`).
    """

    E: jnp.ndarray
    nu: jnp.ndarray
    thickness: jnp.ndarray

    def __init__(self, E=100.0, nu=0.2, thickness=0.5):
        self.E = jnp.asarray(E, dtype=float)
        self.nu = jnp.asarray(nu, dtype=float)
        self.thickness = jnp.asarray(thickness, dtype=float)

    @property
    def is_uniform(self) -> bool:
        return all(jnp.ndim(v) == 0 for v in (self.E, self.nu, self.thickness))

    @staticmethod
    def with_patch(mesh, E=100.0, E_patch=None, nu=0.2, thickness=0.5) -> "ShellMaterial":
        """Wall with modulus `E` and `E_patch` inside the patch (mesh.region == 1); scalar if no patch."""
        validate_material(E, nu, thickness)
        if E_patch is None or mesh.patch_radius is None or float(E_patch) == float(E):
            return ShellMaterial(E, nu, thickness)
        validate_material(E_patch, nu, thickness)
        return ShellMaterial(np.where(mesh.region == 1, float(E_patch), float(E)), nu, thickness)


def validate_material(E, nu, thickness) -> None:
    """Host-side checks (before tracing): E > 0, -1 < ν < 0.5, t > 0, all finite."""
    E, nu, t = (np.asarray(v, float) for v in (E, nu, thickness))
    if not (np.all(np.isfinite(E)) and np.all(E > 0)):
        raise ParameterError("parameter 'E' must be finite and > 0 (MPa)")
    if not (np.all(np.isfinite(nu)) and np.all(nu > -1) and np.all(nu < 0.5)):
        raise ParameterError("parameter 'nu' must lie in (-1, 0.5)")
    if not (np.all(np.isfinite(t)) and np.all(t > 0)):
        raise ParameterError("parameter 'thickness' must be finite and > 0 (µm)")


def lame_plane_stress(E, nu):
    """Plane-stress Lamé constants (λ', μ) = (Eν/(1−ν²), E/(2(1+ν)))."""
    return E * nu / (1.0 - nu * nu), E / (2.0 * (1.0 + nu))


class ShellGeometry(eqx.Module):
    """Static per-element reference data (SoA, element axis last); built once by `build_geometry`.

    - `slots (T, 6)`: node index gathered into each stencil slot (a ghost slot gathers own vertex k).
    - `area (T,)`, `dm_inv (2, 2, T)`: reference area and inverse edge matrix of the triangle.
    - `curv (3, 6, T)`: weights of the 6 slot positions giving q_,xx, q_,xy, q_,yy of the quadratic fit.
    - `ghost (3, T)`: 1.0 where slot 3+k is a mirror ghost; `gp (2, 3, T)` a point on, `gm (2, 3, T)` the
      in-plane unit normal of, the mirror plane of edge k.
    """

    slots: jnp.ndarray
    area: jnp.ndarray
    dm_inv: jnp.ndarray
    curv: jnp.ndarray
    ghost: jnp.ndarray
    gp: jnp.ndarray
    gm: jnp.ndarray


def build_geometry(mesh, *, cond_max: float = 1e8) -> ShellGeometry:
    """Reference data of every element of `mesh` (numpy, host side)."""
    X = mesh.nodes
    tri = mesh.triangles
    opp = mesh.opposite
    T = tri.shape[0]
    P = X[tri]  # (T, 3, 2)
    dm = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]], axis=2)  # (T, 2, 2) columns = edges
    det = dm[:, 0, 0] * dm[:, 1, 1] - dm[:, 0, 1] * dm[:, 1, 0]
    if np.any(det <= 0):
        raise MeshError("inverted or degenerate triangle in shell geometry")
    dm_inv = np.stack(
        [np.stack([dm[:, 1, 1], -dm[:, 0, 1]], -1), np.stack([-dm[:, 1, 0], dm[:, 0, 0]], -1)], axis=1
    ) / det[:, None, None]
    ghost = opp < 0
    slots = np.concatenate([tri, np.where(ghost, tri, opp)], axis=1)
    # Mirror planes: through vertex k+1, normal to edge k (in plane).
    a = P[:, [1, 2, 0]]
    b = P[:, [2, 0, 1]]
    t_edge = b - a
    t_edge /= np.linalg.norm(t_edge, axis=2, keepdims=True)
    m = np.stack([t_edge[..., 1], -t_edge[..., 0]], axis=2)  # (T, 3, 2)
    Q = X[slots].copy()  # (T, 6, 2) reference slot positions
    mirrored = P - 2.0 * np.sum((P - a) * m, axis=2, keepdims=True) * m
    Q[:, 3:][ghost] = mirrored[ghost]
    # Quadratic fit in scaled local coordinates (conditioning independent of the element size).
    c = P.mean(axis=1)
    ell = np.sqrt(det)
    xi = (Q - c[:, None]) / ell[:, None, None]
    V = np.stack([np.ones((T, 6)), xi[..., 0], xi[..., 1], xi[..., 0] ** 2, xi[..., 0] * xi[..., 1], xi[..., 1] ** 2], axis=2)
    cond = np.linalg.cond(V)
    if np.any(~np.isfinite(cond)) or cond.max() > cond_max:
        bad = int(np.argmax(np.where(np.isfinite(cond), cond, np.inf)))
        raise MeshError(f"bending stencil of triangle {bad} is degenerate (6 points on a conic; cond {cond[bad]:.3g})")
    Vinv = np.linalg.inv(V)  # (T, 6, 6): coefficients = Vinv @ values
    curv = np.stack([2.0 * Vinv[:, 3], Vinv[:, 4], 2.0 * Vinv[:, 5]], axis=1) / (ell**2)[:, None, None]  # (T,3,6)
    return ShellGeometry(
        slots=jnp.asarray(slots),
        area=jnp.asarray(0.5 * det),
        dm_inv=jnp.asarray(np.transpose(dm_inv, (1, 2, 0))),
        curv=jnp.asarray(np.transpose(curv, (1, 2, 0))),
        ghost=jnp.asarray(np.transpose(ghost.astype(float))),
        gp=jnp.asarray(np.transpose(a, (2, 1, 0))),
        gm=jnp.asarray(np.transpose(m, (2, 1, 0))),
    )


# ---------------------------------------------------------------- element kernels (SoA, elementwise over T)


def _cross(a, b):
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _W(m11, m12, m22, lam, mu):
    tr = m11 + m22
    return 0.5 * lam * tr * tr + mu * (m11 * m11 + 2.0 * m12 * m12 + m22 * m22)


def slot_positions(X, geom: ShellGeometry):
    """Split `X (18, T)` into 6 slot positions `(3, T)`, with the mirror ghosts applied."""
    q = [X[3 * s : 3 * s + 3] for s in range(6)]
    for k in range(3):
        g = geom.ghost[k]
        mx, my = geom.gm[0, k], geom.gm[1, k]
        d = (q[3 + k][0] - geom.gp[0, k]) * mx + (q[3 + k][1] - geom.gp[1, k]) * my
        # Reflection through a vertical plane: in-plane normal component flips, z is kept.
        q[3 + k] = jnp.stack([q[3 + k][0] - 2.0 * g * d * mx, q[3 + k][1] - 2.0 * g * d * my, q[3 + k][2]])
    return q


def deformation_gradient(q0, q1, q2, geom: ShellGeometry):
    """Columns r_,x and r_,y `(3, T)` of the membrane deformation gradient."""
    e1, e2 = q1 - q0, q2 - q0
    di = geom.dm_inv
    return e1 * di[0, 0][None] + e2 * di[1, 0][None], e1 * di[0, 1][None] + e2 * di[1, 1][None]


def membrane_strain(q0, q1, q2, geom: ShellGeometry):
    """Green-Lagrange membrane strain components (E11, E12, E22), each `(T,)`."""
    fx, fy = deformation_gradient(q0, q1, q2, geom)
    return 0.5 * (_dot(fx, fx) - 1.0), 0.5 * _dot(fx, fy), 0.5 * (_dot(fy, fy) - 1.0)


def membrane_energy(q, geom: ShellGeometry, material: ShellMaterial):
    lam, mu = lame_plane_stress(material.E, material.nu)
    e11, e12, e22 = membrane_strain(q[0], q[1], q[2], geom)
    return geom.area * material.thickness * _W(e11, e12, e22, lam, mu)


def second_fundamental_form(q, geom: ShellGeometry):
    """(b11, b12, b22) `(T,)` of the deformed surface in reference coordinates."""
    n = _cross(q[1] - q[0], q[2] - q[0])
    n = n / jnp.sqrt(_dot(n, n))[None]
    c = geom.curv
    out = []
    for a in range(3):
        d2 = c[a, 0][None] * q[0]
        for s in range(1, 6):
            d2 = d2 + c[a, s][None] * q[s]
        out.append(_dot(d2, n))
    return tuple(out)


def bending_energy(q, geom: ShellGeometry, material: ShellMaterial):
    lam, mu = lame_plane_stress(material.E, material.nu)
    b11, b12, b22 = second_fundamental_form(q, geom)
    t = material.thickness
    return geom.area * (t * t * t / 12.0) * _W(b11, b12, b22, lam, mu)


def element_energy(X, geom: ShellGeometry, material: ShellMaterial):
    """Strain energy `(T,)` of every element from its stencil positions `X (18, T)`."""
    q = slot_positions(X, geom)
    return membrane_energy(q, geom, material) + bending_energy(q, geom, material)
