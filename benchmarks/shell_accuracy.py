"""Shell mechanics (paper §2.3, soft-patch wall): accuracy vs time, and where the Newton time goes.

    python benchmarks/shell_accuracy.py [--quick] [--out DIR]

Case: `patch_mesh(size=20, radius=2.5, h, grading=4)`, E = 100 MPa, soft patch E_patch = 70 MPa
(E_ratio 0.7, Fig 3), ν = 0.2, t = 0.5 µm, turgor 0.2 MPa (conservative load, symmetric tangent).

- **Mesh sweep** over h: centre deflection w(0) and `radial_alignment`, errors against the finest
  mesh; time to equilibrium (the second solve on the mesh: the first includes the jit compile, given
  separately).
- **Newton tolerance sweep** at the scene default h = 1: errors against rtol = 1e-12 on the same mesh.
- **Time split** (`sol.timings`): assembly (jitted residual + tangent), factorisation (+ solve),
  line search, rest; and the floor `Newton steps × one sparse factorisation` of the tangent at the
  solution with the same `rhjax.linalg.sparse.factorize`.
- **float32**: the shell has no dtype option (float64 throughout, host sparse factorisation in
  float64); recorded as unsupported.

Quick mode: one mesh, h = 4 (errors are then 0 by construction; each new mesh costs a jit compile of
~30–45 s on a loaded 2-core machine, so quick mode cannot hold several and stay near 60 s). Writes
`results/shell_accuracy[_quick].json` and `.png`.
"""

from __future__ import annotations

import time

import _common
from _common import Results, fmt_table, log, parse_args

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rhjax.shell.stress import radial_alignment  # noqa: E402
import equinox as eqx  # noqa: E402

from rhjax.shell import NewtonOptions, ShellMaterial, pressure_load, residual_and_tangent, shell_params, shell_system, solve_shell  # noqa: E402
from rhjax.linalg.sparse import factorize  # noqa: E402
from rhjax.mesh.wall import patch_mesh  # noqa: E402

E, E_RATIO, NU, THICK, TURGOR = 100.0, 0.7, 0.2, 0.5, 0.2


def config(quick):
    if quick:
        return dict(hs=[4.0], h_tol=4.0, rtols=[1e-3, 1e-9], rtol_ref=1e-12, repeats=3)
    return dict(hs=[4.0, 2.0, 1.41, 1.0, 0.71, 0.5], h_tol=1.0, rtols=[1e-3, 1e-5, 1e-7, 1e-9, 1e-11],
                rtol_ref=1e-12, repeats=5)


def case(h):
    mesh = patch_mesh(size=20.0, radius=2.5, h=h, grading=4.0)
    mat = ShellMaterial.with_patch(mesh, E, E * E_RATIO, NU, THICK)
    load = pressure_load(mesh, TURGOR)
    return mesh, mat, load


def centre_deflection(mesh, sol):
    i = int(np.argmin(np.sum((mesh.nodes - np.asarray(mesh.patch_center)) ** 2, axis=1)))
    return float(np.asarray(sol.x)[i, 2])


def solve_timed(mesh, mat, load, rtol=1e-9):
    opts = NewtonOptions(rtol=rtol)
    tic = time.perf_counter()
    sol = solve_shell(mesh, mat, load, options=opts)
    jax.block_until_ready(sol.x)
    wall = time.perf_counter() - tic
    t = dict(sol.timings)
    return sol, dict(wall_s=wall, total_s=t["total"], setup_s=t["setup"], newton_s=t["newton"],
                     iterations=sol.iterations, load_steps=sol.load_steps, residual_norm=sol.residual_norm)


def factor_floor(mesh, mat, load, sol, repeats):
    """Minimum time of one `factorize` (+ one solve) of the tangent at `sol`, and of one assembly."""
    system = shell_system(mesh)
    params = shell_params(mat, load)
    u = jnp.asarray(sol.u)
    tangent = eqx.filter_jit(residual_and_tangent)
    r, data = tangent(system, u, params)
    data = np.asarray(data)
    r = np.asarray(r)
    tf, ta = [], []
    for _ in range(repeats):
        tic = time.perf_counter()
        lu = factorize(data, system.pattern, symmetric_values=not params.follower)
        lu.solve(r)
        tf.append(time.perf_counter() - tic)
        tic = time.perf_counter()
        out = tangent(system, u, params)
        np.asarray(out[0]), np.asarray(out[1])
        ta.append(time.perf_counter() - tic)
    return dict(factor_solve_min_s=min(tf), factor_solve_median_s=float(np.median(tf)), assembly_min_s=min(ta),
                assembly_median_s=float(np.median(ta)), nnz=int(data.size), n_free=int(system.n_free))


def main():
    args = parse_args(__doc__.splitlines()[0])
    R = Results("shell_accuracy", quick=args.quick, out=args.out)
    C = config(args.quick)
    R["config"] = dict(C, E=E, E_ratio=E_RATIO, nu=NU, thickness=THICK, turgor=TURGOR, grading=4.0, size=20.0,
                       radius=2.5)
    log(f"load {R['machine']['loadavg']}")

    # --- mesh sweep
    rows = []
    for h in C["hs"]:
        mesh, mat, load = case(h)
        sol1, t1 = solve_timed(mesh, mat, load)  # includes the jit compile of this mesh's functions
        sol, t2 = solve_timed(mesh, mat, load)
        fl = factor_floor(mesh, mat, load, sol, C["repeats"])
        row = dict(h=h, nodes=mesh.n_nodes, triangles=mesh.n_triangles, free_dofs=mesh.n_free_dofs,
                   w_centre=centre_deflection(mesh, sol), alignment=radial_alignment(mesh, sol, mat),
                   first_call_s=t1["wall_s"], compile_est_s=t1["wall_s"] - t2["wall_s"], **t2, **fl)
        row["floor_s"] = row["iterations"] * row["factor_solve_min_s"]
        # The Newton is one compiled loop: its split is estimated from one assembly / factorisation × steps.
        row["assembly_s"] = row["iterations"] * row["assembly_min_s"]
        row["factorisation_s"] = row["floor_s"]
        row["rest_s"] = row["total_s"] - row["assembly_s"] - row["factorisation_s"]
        row["ratio_total_vs_floor"] = row["total_s"] / row["floor_s"] if row["floor_s"] > 0 else None
        row["assembly_us_per_element"] = row["assembly_min_s"] / mesh.n_triangles * 1e6
        rows.append(row)
        log("  ", {k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in row.items()})
    ref = rows[-1]
    for r in rows:
        r["err_w"] = abs(r["w_centre"] - ref["w_centre"]) / abs(ref["w_centre"])
        r["err_alignment"] = abs(r["alignment"] - ref["alignment"]) / abs(ref["alignment"])
        r["err_alignment_abs"] = abs(r["alignment"] - ref["alignment"])
    R["mesh_sweep"] = rows
    R["mesh_reference_h"] = ref["h"]

    # --- Newton tolerance sweep
    mesh, mat, load = case(C["h_tol"])
    solve_timed(mesh, mat, load)  # warm (cached if the mesh sweep had this h: patch_mesh is cached)
    sref, tref = solve_timed(mesh, mat, load, rtol=C["rtol_ref"])
    w_ref, a_ref = centre_deflection(mesh, sref), radial_alignment(mesh, sref, mat)
    trows = []
    for rt in C["rtols"]:
        try:
            s, t = solve_timed(mesh, mat, load, rtol=rt)
        except Exception as exc:  # noqa: BLE001
            trows.append(dict(rtol=rt, status=type(exc).__name__, message=str(exc)[:200]))
            continue
        trows.append(dict(rtol=rt, status="ok", err_w=abs(centre_deflection(mesh, s) - w_ref) / abs(w_ref),
                          err_alignment=abs(radial_alignment(mesh, s, mat) - a_ref) / abs(a_ref), **t))
    trows.append(dict(rtol=C["rtol_ref"], status="reference", err_w=0.0, err_alignment=0.0, **tref))
    R["tolerance_sweep"] = dict(h=C["h_tol"], rows=trows)

    # --- float32
    # measured, not declared: a float32 path would need a dtype option on the solve, and a float32 material
    # would have to stay float32 (ShellMaterial casts its numbers to float64 under rhjax's x64)
    import inspect  # noqa: PLC0415

    f32 = ShellMaterial(E=np.float32(100.0), nu=np.float32(0.2), thickness=np.float32(0.5))
    R["float32"] = dict(supported="dtype" in inspect.signature(solve_shell).parameters
                        or np.asarray(f32.E).dtype == np.float32, reason=(
        "solve_shell has no dtype option: materials, loads and geometry are cast to float (float64 under "
        "rhjax's x64), the tangent is factorised on the host by rhjax.linalg.sparse (scipy/SuperLU, float64). "
        "research/jax-notes.md §6: CHOLMOD and klujax are float64-only; f32 element Hessians were 2.1x "
        "faster there, but f32 CG stalled at a relative residual of 1e-5, above Newton's rtol 1e-9."))

    # --- default-setting summary and target
    default = next((r for r in rows if abs(r["h"] - 1.0) < 1e-9), rows[-1])
    R["default"] = dict(h=default["h"], ratio_total_vs_floor=default["ratio_total_vs_floor"],
                        split=dict(assembly=default["assembly_s"], factorisation=default["factorisation_s"],
                                   rest=default["rest_s"], total=default["total_s"], estimated=True))
    R["targets"] = dict(newton_within_2x_floor=dict(value=default["ratio_total_vs_floor"], target="<= 2",
                                                    met=bool(default["ratio_total_vs_floor"] <= 2), h=default["h"]))
    plot(R)
    path = R.write()
    print(fmt_table(rows, [("h", "h µm", ".3g"), ("free_dofs", "dofs", "d"), ("w_centre", "w(0) µm", ".5g"),
                           ("err_w", "err w", ".1e"), ("alignment", "alignment", ".5f"),
                           ("err_alignment", "err align", ".1e"), ("iterations", "Newton", "d"),
                           ("total_s", "total s", ".3g"), ("assembly_s", "assembly", ".3g"),
                           ("factorisation_s", "factor", ".3g"), ("rest_s", "rest", ".3g"), ("floor_s", "floor", ".3g"),
                           ("ratio_total_vs_floor", "total/floor", ".2f"), ("compile_est_s", "compile", ".3g")]))
    print()
    print(fmt_table(trows, [("rtol", "rtol", ".0e"), ("err_w", "err w", ".1e"), ("err_alignment", "err align", ".1e"),
                            ("iterations", "Newton", "d"), ("total_s", "total s", ".3g"), ("status", "status", "")]))
    print(R["targets"])
    log(f"wrote {path}  ({R['script_wall_s']:.1f} s)")


def plot(R):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = R["mesh_sweep"][:-1] or R["mesh_sweep"]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    t = [r["total_s"] for r in rows]
    ax[0].loglog(t, [max(r["err_w"], 1e-16) for r in rows], "o-", label="centre deflection")
    ax[0].loglog(t, [max(r["err_alignment"], 1e-16) for r in rows], "s-", label="radial_alignment")
    for r in rows:
        ax[0].annotate(f"h={r['h']:g}", (r["total_s"], max(r["err_w"], 1e-16)), fontsize=7)
    ax[0].set_xlabel("time to equilibrium [s] (compile excluded)")
    ax[0].set_ylabel(f"relative error vs h={R['mesh_reference_h']:g}")
    ax[0].grid(True, which="both", alpha=0.3)
    ax[0].legend(fontsize=8)
    allr = R["mesh_sweep"]
    x = np.arange(len(allr))
    bottom = np.zeros(len(allr))
    for key, lab in (("assembly_s", "assembly (est.)"), ("factorisation_s", "factorisation (est.)"),
                     ("rest_s", "rest: line search, callbacks")):
        v = np.array([r[key] for r in allr])
        ax[1].bar(x, v, bottom=bottom, label=lab)
        bottom += v
    ax[1].plot(x, [r["floor_s"] for r in allr], "k_", markersize=20, mew=2, label="floor: steps × 1 factorisation")
    ax[1].set_xticks(x, [f"h={r['h']:g}\n{r['free_dofs']} dofs" for r in allr], fontsize=7)
    ax[1].set_ylabel("seconds")
    ax[1].legend(fontsize=7)
    fig.suptitle(f"shell soft patch (E_ratio {E_RATIO}), {'quick' if R['quick'] else 'full'}", fontsize=9)
    fig.tight_layout()
    R.savefig(fig, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
