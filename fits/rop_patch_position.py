"""Fit the auxin source rate s_in so that the ROP patch sits at a target axial position (optax, implicit gradients).

Position: the smooth Ra⁴-weighted axial centroid `x_c = Σ a_i Ra_i⁴ x_i / Σ a_i Ra_i⁴` (the fourth power
concentrates the weight on the patch; no argmax, so it is differentiable). The chain is
`auxin_equilibrium` (linear solve) → `rop_steady_state_newton` (Newton, `lax.custom_root`: implicit gradient)
→ x_c; each optimiser step warm-starts Newton from the previous equilibrium (same pattern branch).
Loss `((x_c − target)/width)²`, optax Adam on log s_in (momentum 0.5 and a cosine-decayed rate 0.05: with
optax's defaults, rate 0.02, the patch overshot the target and was 0.063 from it after the quick run's 30 steps;
now 3e-4). The result is the iterate of least loss, `converged` when it is within `TOL` of the target. Writes
rop_patch_position.h5 / .png.

    python fits/rop_patch_position.py [--quick] [--shift -0.2]
"""

import time

import _fits_common as _common  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import optax

from rhjax.rop import AuxinParams, auxin_equilibrium
from rhjax.mesh.cell import cell_mesh
from rhjax.errors import ConvergenceError, check_real
from rhjax.io import atomic_h5
from rhjax.rop import RopParams, rop_steady_state_newton, solve_rop


TOL = 1e-3  # of the cell's width: how close to the target the patch must come to count as fitted


def position(mesh, log_s_in, y0):
    A = auxin_equilibrium(mesh, AuxinParams(s_in=jnp.exp(log_s_in)))
    Ra, Ri = rop_steady_state_newton(mesh, A, RopParams(), y0)
    w = Ra**4 * jnp.asarray(mesh.area)
    return jnp.sum(w * jnp.asarray(mesh.centroids[:, 0])) / jnp.sum(w), (Ra, Ri)


def main():
    p = _common.parser(__doc__)
    p.add_argument("--shift", type=float, default=-0.2, help="target = initial position + shift (length units)")
    p.add_check(lambda a: check_real("--shift", a.shift))  # a target position is a finite number
    args = p.parse_args()
    out = _common.out_dir(args)
    mesh = cell_mesh()
    steps = 30 if args.quick else 80
    t0 = time.perf_counter()
    A0 = auxin_equilibrium(mesh, AuxinParams())
    sol = solve_rop(mesh, A0)
    y = (sol.Ra, sol.Ri)
    theta0 = jnp.asarray(np.log(0.25), dtype=float)  # strongly typed, as optax's updates are: no recompile at step 1
    x_init, _ = position(mesh, theta0, y)
    target = float(x_init) + args.shift
    print(f"initial patch position {float(x_init):.4f} (s_in = 0.25), target {target:.4f}")

    def loss(theta, y0):
        x, yy = position(mesh, theta, y0)
        return ((x - target) / mesh.width) ** 2, (x, yy)

    vg = jax.value_and_grad(loss, has_aux=True)  # eager: auxin_equilibrium's Laplacian is host-built
    theta = theta0
    # small log-steps keep each warm start inside the Newton basin of the current pattern
    opt = optax.adam(optax.cosine_decay_schedule(0.05, steps), b1=0.5)
    state = opt.init(theta)
    hist = []
    for k in range(steps):
        try:
            (L, (x, yy)), g = vg(theta, y)
        except ConvergenceError:  # the warm start left the basin: re-settle by time stepping, then polish
            A = auxin_equilibrium(mesh, AuxinParams(s_in=float(jnp.exp(theta))))
            s = solve_rop(mesh, A, y0=y)
            (L, (x, yy)), g = vg(theta, (s.Ra, s.Ri))
            print(f"  step {k}: Newton left the basin; re-settled by RK4 (pattern may change)")
        y = yy
        hist.append((k, float(jnp.exp(theta)), float(x), float(L)))
        if k % 5 == 0 or k == steps - 1:
            print(f"  step {k:3d}: s_in {float(jnp.exp(theta)):.6f}  x_c {float(x):.5f}  loss {float(L):.3e}  grad {float(g):+.3e}")
        upd, state = opt.update(g, state)
        theta = optax.apply_updates(theta, upd)
    wall = time.perf_counter() - t0
    best = min(range(len(hist)), key=lambda i: hist[i][3])  # the iterate of least loss, not the last one
    _, s_fit, x_fit, _ = hist[best]
    converged = abs(x_fit - target) <= TOL * mesh.width
    print(f"{'fitted' if converged else 'NOT converged (best iterate)'}: s_in = {s_fit:.6f}, patch at {x_fit:.5f} "
          f"(target {target:.5f}, error {x_fit - target:+.2e}, step {best} of {steps}); {wall:.1f} s")
    H = np.array(hist)
    with atomic_h5(out / "rop_patch_position.h5") as f:
        f.attrs["kind"] = "fit_rop_patch_position"
        f.attrs["target"] = target
        f.attrs["s_in_fit"] = s_fit
        f.attrs["converged"] = converged
        f.attrs["best_step"] = best
        f["history"] = H
        f["history"].attrs["columns"] = "step, s_in, x_c, loss"
        f["history"].attrs["units"] = "1, 1/s, length, 1"
        f["Ra"] = np.asarray(y[0])
        f["Ra"].attrs["description"] = "active ROP at the last step's equilibrium (per compartment)"
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].plot(H[:, 0], H[:, 2], "o-", ms=3)
    ax[0].axhline(target, color="r", ls=":")
    ax[0].set_xlabel("optax step")
    ax[0].set_ylabel("patch position x_c (length)")
    ax[0].set_title("patch position toward the target (dotted)")
    sc = ax[1].scatter(mesh.centroids[:, 0], mesh.centroids[:, 1], c=np.asarray(y[0]), s=12)
    ax[1].axvline(target, color="r", ls=":")
    ax[1].set_aspect("equal")
    ax[1].set_xlabel("x (length; 0 = basal end)")
    ax[1].set_ylabel("y (length)")
    ax[1].set_title(f"active ROP at s_in = {hist[-1][1]:.4f} (last step)")
    fig.colorbar(sc, ax=ax[1], label="Ra (conc)")
    fig.tight_layout()
    fig.savefig(out / "rop_patch_position.png", dpi=110)
    _common.report({"s_in": s_fit, "x_c": x_fit, "target": target, "error": x_fit - target, "steps": steps,
                    "best_step": best, "converged": bool(converged), "wall_time": wall})


if __name__ == "__main__":
    main()
