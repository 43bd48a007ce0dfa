"""Builds the notebooks in this folder (edit here, then run: python notebooks/_build_notebooks.py)."""
import hashlib
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent

def nb(cells):
    n = nbf.v4.new_notebook()
    n.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    n.cells = [nbf.v4.new_markdown_cell(c[3:]) if c.startswith("md:") else nbf.v4.new_code_cell(c) for c in cells]
    # cell ids from the cell's place and text, not nbformat's random ones: a rebuild changes only what was edited
    for i, (cell, text) in enumerate(zip(n.cells, cells)):
        cell["id"] = hashlib.sha1(f"{i}:{text}".encode()).hexdigest()[:8]
    return n

SETUP = '''import os
import numpy as np
import matplotlib.pyplot as plt
import jax, jax.numpy as jnp
import rhjax
# The test suite sets RHJAX_QUICK=1 to run every notebook top to bottom cheaply (coarse meshes, short horizons).
QUICK = os.environ.get("RHJAX_QUICK") == "1"
def result(name, value):
    """Print a named number; the test suite reads these lines back and checks them."""
    print(f"RESULT {name} = {float(value):.10g}")'''

rop = nb([
"md:# The auxin–ROP model (paper §2.2, Fig 2)\n\nAuxin diffuses on the outer membrane of a root epidermal cell from a basal source to an apical sink (Eq 1); it drives ROP activation with self-feedback (Eqs 2–3). This notebook builds the cell, solves the auxin gradient, watches the active-ROP patch form, compares constant-auxin regimes and sweeps a parameter.",
SETUP,
"md:## The cell: 286 polygonal compartments (centroidal Voronoi)",
'''from rhjax import cell_mesh
from rhjax.plot import field_on_cells
mesh = cell_mesh()
print(f"{mesh.n} compartments on a {mesh.length:g} x {mesh.width:g} cell; area sum {mesh.area.sum():.6g}")
result("n_compartments", mesh.n)
result("area_error", abs(mesh.area.sum() - mesh.length * mesh.width))''',
"md:## Auxin equilibrium: one linear solve",
'''from rhjax import AuxinParams, auxin_equilibrium
A = auxin_equilibrium(mesh, AuxinParams())
gradient = (A.max() - A.min()) / A.max()
fig, ax = plt.subplots(figsize=(8, 2.4))
field_on_cells(ax, mesh, A, cmap="Greens", label="auxin (conc)")
ax.set_title(f"auxin, gradient {gradient:.1%}")
result("auxin_gradient", gradient)''',
"md:## Patch formation over time\n\nRK4 with a constant step (the paper's method; `solve_rop` takes 0.8× the stability limit at the start of each segment) from the uniform state plus 1 % noise, with snapshots at t = 500, 2000, 5000 and 20000 s (300 and 1500 s in quick mode). Each segment continues from the previous snapshot with `polish=False`: with the default `polish=True`, `solve_rop` hands over to a Newton polish once the residual falls below its handover tolerance and returns the equilibrium, so every later panel would show that same final state instead of the trajectory. A `steady_tol` far below round-off keeps a segment from stopping early as \"steady\"; the titles give the simulated time reached (RK4's fixed steps overshoot the requested time by less than one step).",
'''from rhjax import RopParams, solve_rop
from rhjax.rop import initial_state
from rhjax.analysis.peaks import rop_metrics
params = RopParams()
y = initial_state(mesh, A, params)
# quick mode's 1500 s lies past the time where the default polish would take over (the test checks the times)
times = [300, 1500] if QUICK else [500, 2000, 5000, 20000]
fig, axes = plt.subplots(len(times), 1, figsize=(8, 2.2 * len(times)), constrained_layout=True)
t_now, snaps, reached = 0.0, [], []
for ax, t in zip(axes, times):
    # polish=False: RK4 all the way (no Newton jump to the equilibrium); steady_tol tiny: never "steady"
    sol = solve_rop(mesh, A, params, y0=y, t_max=t - t_now, steady_tol=1e-30, polish=False)
    y, t_now = (sol.Ra, sol.Ri), t_now + sol.t_equilibrium
    snaps.append(np.asarray(sol.Ra)); reached.append(t_now)
    field_on_cells(ax, mesh, sol.Ra, cmap="inferno", label="active ROP")
    ax.set_title(f"t = {t_now:.1f} s: {sol.n_steps} RK4 steps, max active ROP {float(sol.Ra.max()):.3f}")
    print(f"requested t = {t} s, reached t = {t_now:.4f} s, {sol.n_steps} steps, polished={sol.polished}, "
          f"residual {sol.residual:.2e}")
changes = [float(np.max(np.abs(b - a))) for a, b in zip(snaps, snaps[1:])]
print("largest change of active ROP between consecutive snapshots:", np.round(changes, 4))
m = rop_metrics(mesh, sol.Ra, sol.Ri, A, params=params)
print(f"at t = {t_now:.1f} s:", m)
result("snapshot_time_error", max(abs(r - t) for r, t in zip(reached, times)))
result("snapshot_min_change", min(changes))
result("rop_peak_axial_snapshot", m["rop_peak_axial"])''',
"md:## Constant auxin: the basal bias is lost\n\nWith D_a = s_in = s_out = 0 the auxin equation gives A = t/q everywhere (Figs 2B–D: q = 0.1, t = 0.11, 0.12, 0.13), so the constant level goes to `solve_rop` directly and nothing is solved for auxin. Without the gradient nothing favours the basal end: each title gives the axial position x/length of the highest peak (0 basal, 1 apical), to compare with `rop_peak_axial` of the gradient case above.",
'''levels = [1.3] if QUICK else [1.1, 1.2, 1.3]
fig, axes = plt.subplots(len(levels), 1, figsize=(8, 2.2 * len(levels)), constrained_layout=True, squeeze=False)
for ax, level in zip(axes[:, 0], levels):
    sol = solve_rop(mesh, level, params, t_max=1000.0 if QUICK else 2e5)
    m = rop_metrics(mesh, sol.Ra, sol.Ri, level, sol, params)
    field_on_cells(ax, mesh, sol.Ra, cmap="inferno", label="active ROP")
    ax.set_title(f"A = {level}: {m['rop_peaks']} peak(s), highest at x/length {m['rop_peak_axial']:.2f}, "
                 f"converged={sol.converged}")
    result(f"peaks_A{level}", m["rop_peaks"])
    result(f"peak_axial_A{level}", m["rop_peak_axial"])''',
"md:## A vmapped parameter sweep: auxin diffusion vs auxin gradient\n\n`auxin_equilibrium` is a pure JAX function, so a sweep is one `jax.vmap`, and its derivative one `jax.grad`.",
'''def gradient_of(D_a):
    A = auxin_equilibrium(mesh, AuxinParams(D_a=D_a))
    return (A.max() - A.min()) / A.max()
D_values = jnp.linspace(1.0, 10.0, 4 if QUICK else 12)
g = jax.vmap(gradient_of)(D_values)
dg = jax.grad(gradient_of)(5.0)
plt.figure(figsize=(4, 3)); plt.plot(D_values, g, "o-"); plt.xlabel("D_a (length²/s)"); plt.ylabel("auxin gradient")
result("gradient_at_D1_over_D10", float(g[0] / g[-1]))
result("dgradient_dD_a", dg)''',
])

wall = nb([
"md:# The cell-wall mechanics (paper §2.3, Figs 3–4)\n\nThe outer wall as a St Venant–Kirchhoff shell, 20 × 20 × 0.5 µm, clamped, under turgor (0.2 MPa minus 1 atm). A circular patch (R = 2.5 µm) can be softer, stiffer or carry extra pressure. The radial-alignment metric, the area-weighted mean of (σ_rr − σ_θθ)/(σ_rr + σ_θθ) over the annulus R ≤ r ≤ 1.5R, is positive when the maximal principal stress around the patch is radial, negative when it is circumferential and 0 for isotropic stress (±1 only for uniaxial stress). A clamped square is slightly anisotropic around its centre even when uniform, so each scene is compared with the uniform wall's value.",
SETUP,
'''from rhjax import run_scene
overrides = {"h": 2.0} if QUICK else {}
runs = {name: run_scene(name, overrides) for name in ["uniform", "fig3b", "fig3c", "fig4a"]}
for name, r in runs.items():
    print(f"{name:8s} alignment {r.metrics['radial_alignment']:+.4f}  (uniform {r.metrics['radial_alignment_uniform']:+.4f})  "
          f"w_max {r.metrics['w_max']:.3f} µm, {r.metrics['newton_iterations']:.0f} Newton steps")
result("alignment_uniform", runs["uniform"].metrics["radial_alignment"])
result("alignment_soft", runs["fig3b"].metrics["radial_alignment"])
result("alignment_stiff", runs["fig3c"].metrics["radial_alignment"])
result("alignment_pressure", runs["fig4a"].metrics["radial_alignment"])''',
"md:## Principal-stress line fields around the patch",
'''from rhjax.plot import close_up
fig, axes = plt.subplots(1, 3, figsize=(15, 4.4), constrained_layout=True)
for ax, name in zip(axes, ["fig3b", "fig3c", "fig4a"]):
    r = runs[name]
    close_up(ax, r.mesh, r.groups["shell"], r.metrics)
    ax.set_title(name + ": " + ax.get_title(), fontsize=9)''',
"md:## Deflection profiles: soft bulges, stiff flattens (Fig 3D)",
'''d = run_scene("fig3d", overrides)
pr = d.groups["profiles"]
plt.figure(figsize=(5, 3.5))
for key in ("w_uniform", "w_soft", "w_stiff"):
    plt.plot(pr["x"], pr[key], label=key[2:])
plt.xlabel("x (µm)"); plt.ylabel("w (µm)"); plt.legend()
result("bulge_soft_minus_uniform", d.metrics["w_center_soft"] - d.metrics["w_center_uniform"])
result("flatten_uniform_minus_stiff", d.metrics["w_center_uniform"] - d.metrics["w_center_stiff"])''',
"md:## The alignment metric by hand\n\nThe metric needs no eigenvectors: σ_rr − σ_θθ = (σ1 − σ2) cos 2(θ1 − θ_r). Check it against the principal stresses and directions of the stiff patch.",
'''r = runs["fig3c"]
mesh, shell = r.mesh, r.groups["shell"]
c = mesh.centroids - mesh.patch_center
rr = np.hypot(*c.T) / mesh.patch_radius
ring = (rr >= 1) & (rr <= 1.5)
d1 = shell["sigma_directions"][ring, 0, :2]; d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
er = c[ring] / np.linalg.norm(c[ring], axis=1, keepdims=True)
s1, s2 = shell["sigma_principal"][ring].T
cos2 = 2 * np.sum(d1 * er, axis=1) ** 2 - 1
w = mesh.areas[ring]
by_eigen = np.sum(w * (s1 - s2) / (s1 + s2) * cos2) / w.sum()
print(f"eigenvector form {by_eigen:+.4f} vs metric {r.metrics['radial_alignment']:+.4f}")
result("eigen_vs_metric_gap", abs(by_eigen - r.metrics["radial_alignment"]))''',
])

acc = nb([
"md:# Accuracy versus cost\n\nWhat each digit costs: the RK4 step for the ROP model and the mesh size for the wall. (The full benchmarks, with peers, are in `benchmarks/`.)",
SETUP,
"md:## RK4 step: error against a fine-step reference on a short horizon",
'''import time
from rhjax import AuxinParams, RopParams, auxin_equilibrium, cell_mesh
from rhjax.rop import initial_state, rop_lambda_max, rop_system, rop_vector_field
from rhjax.rop.rk4 import RK4_STABILITY, rk4_step
mesh = cell_mesh(); A = auxin_equilibrium(mesh, AuxinParams()); params = RopParams()
system = rop_system(mesh, A, params); y0 = initial_state(mesh, A, params)
dt_max = RK4_STABILITY / rop_lambda_max(system, y0)
T = 20.0
f = lambda y: rop_vector_field(0.0, y, system)
def integrate(n):
    step = jax.jit(lambda y: jax.lax.fori_loop(0, n, lambda i, y: rk4_step(f, y, T / n), y))
    step(y0)[0].block_until_ready()
    t0 = time.perf_counter(); y = step(y0); y[0].block_until_ready()
    return y, time.perf_counter() - t0
ref, _ = integrate(8192)
n0 = int(np.ceil(T / dt_max))  # the stability limit; the asymptotic order shows from dt_max/2 down
ns = [2 * n0, 4 * n0, 8 * n0]
rows = []
for n in ns:
    y, wall = integrate(n)
    rows.append((T / n, float(jnp.max(jnp.abs(y[0] - ref[0]))), wall))
    print(f"dt = {T/n:.4f} s   error {rows[-1][1]:.2e}   {wall*1e3:.1f} ms")
order = np.polyfit(np.log([r[0] for r in rows]), np.log([r[1] for r in rows]), 1)[0]
result("rk4_observed_order", order)
result("rk4_dt_limit", dt_max)''',
"md:## Wall mesh: alignment and deflection against a finer mesh",
'''from rhjax import run_scene
hs = [4.0, 2.0] if QUICK else [2.0, 1.0, 0.7]
out = []
for h in hs:
    t0 = time.perf_counter()
    r = run_scene("fig3c", {"h": h})
    out.append((h, r.metrics["radial_alignment"], r.metrics["w_center"], time.perf_counter() - t0))
    print(f"h = {h}: alignment {out[-1][1]:+.5f}, w_center {out[-1][2]:.5f} µm, {out[-1][3]:.1f} s")
plt.figure(figsize=(4, 3)); plt.plot([o[3] for o in out], [o[1] for o in out], "o-")
plt.xlabel("wall time (s)"); plt.ylabel("radial alignment")
result("alignment_change_last_refinement", abs(out[-1][1] - out[-2][1]))''',
])

trade = nb([
"md:# The softening / pressure trade-off (paper Fig 4B/4D)\n\nHow much extra pressure does a softened patch need before the stress around it turns radial? rhjax answers with implicit gradients through the shell equilibrium: one forward Newton solve plus one adjoint solve per gradient, then a safeguarded Newton search on the scalar alignment.",
SETUP,
"md:## Gradients of the alignment through the equilibrium\n\nThe implicit gradient is checked against a central finite difference.",
'''from rhjax import threshold_curve, threshold_pressure, wall_model
model = wall_model(h=4.0 if QUICK else 1.5)
theta = model.params(E_ratio=0.7, P_ratio=2.0)
a, g, u, info = model.alignment_and_grad(theta)
eps = 1e-5
fd = (model.alignment_value(theta.replace(P_ratio=2.0 + eps))[0] - model.alignment_value(theta.replace(P_ratio=2.0 - eps))[0]) / (2 * eps)
print(f"alignment {a:+.5f}; d/dP_ratio implicit {float(g.P_ratio):.6e}, finite difference {fd:.6e}; d/dE_ratio {float(g.E_ratio):.4e}")
result("dalign_dP_rel_error", abs(float(g.P_ratio) - fd) / abs(fd))''',
"md:## The threshold pressure for a softened patch: gradient search vs bisection\n\n`threshold_pressure` (safeguarded Newton on the implicit gradient) against `rhjax.threshold.bisection` (forward solves only) on the bracket 1 ≤ P ≤ 4, halved until it is at most `xtol` = 1e-9 wide: the two roots agree within that tolerance.",
'''from rhjax.threshold import bisection
r = threshold_pressure(0.7, model=model)
print(r)
b = bisection(0.7, model=model, bracket=(1.0, 4.0), xtol=1e-9)
print(f"gradient search P* = {r.value:.10f} ({r.forward_solves} forward solves, each with an adjoint); "
      f"bisection P* = {b.value:.10f} ({b.forward_solves} forward solves); difference {abs(r.value - b.value):.2e}")
result("P_star_E0.7", r.value)
result("newton_solves", r.forward_solves)
result("bisection_solves", b.forward_solves)
result("P_star_newton_minus_bisection", abs(r.value - b.value))''',
"md:## The whole curve P*(E ratio), continued from point to point",
'''E_ratios = np.array([0.7, 0.8]) if QUICK else np.linspace(0.5, 1.0, 6)[:-1]
curve = threshold_curve(E_ratios, model=model)
plt.figure(figsize=(4.5, 3.4))
plt.plot(curve["E_ratio"], curve["P_star"], "o-")
plt.xlabel("patch / wall Young's modulus"); plt.ylabel("threshold pressure ratio P*")
plt.title("radial above the curve")
print({k: (v if v.dtype == bool else np.round(v, 4)) for k, v in curve.items() if isinstance(v, np.ndarray)})
result("threshold_points", int(np.sum(curve["converged"])))
result("P_star_decreases_with_E", float(np.all(np.diff(curve["P_star"]) < 0)))''',
"md:## A scan heat map of the alignment\n\n`run_scan` evaluates `shell_point_fn(model)` on the grid, resumably (an HDF5 file written batch by batch). By default the point function runs a batch's points one after another in one compiled loop, each Newton started from a grid neighbour's equilibrium; `shell_point_fn(model, vectorize=True)` would `vmap` them instead.",
'''from rhjax.wall import shell_point_fn
from rhjax import run_scan
import tempfile
axes_ = {"E_ratio": np.linspace(0.6, 1.3, 3 if QUICK else 8), "P_ratio": np.linspace(1.0, 3.0, 3 if QUICK else 9)}
grid = run_scan("alignment", shell_point_fn(model), axes_, os.path.join(tempfile.mkdtemp(), "scan.h5"),
                batch_size=9, shard=False, progress=False)
key = "alignment"
plt.figure(figsize=(4.8, 3.6))
plt.pcolormesh(axes_["P_ratio"], axes_["E_ratio"], grid[key], cmap="coolwarm", vmin=-0.2, vmax=0.2, shading="nearest")
plt.colorbar(label="radial alignment"); plt.xlabel("pressure ratio"); plt.ylabel("E ratio")
result("scan_points_done", grid["done"].sum())''',
])

coupled = nb([
"md:# One differentiable chain: auxin → ROP patch → wall properties → stress\n\nThe paper's 'main challenge': the ROP equilibrium on the cell membrane sets, through a sigmoid of active ROP, the Young's modulus (or the pressure) of the wall of the same cell; the alignment is measured around the patch the ROP model found, and its gradient flows back to the auxin source and the ROP rates through both equilibria.",
SETUP,
'''from rhjax import CoupledParams, coupled_model
model = coupled_model(h=4.0)   # coarse wall mesh (the coupled scenes' quick mode; their default is h = 3)
theta = CoupledParams(E_ratio=0.7)
a, g, out = model.value_and_grad(theta)
print(f"alignment around the found patch {a:+.4f}; d/ds_in {float(g.s_in):+.4f}, d/dk2 {float(g.k2):+.4f}, d/dE_ratio {float(g.E_ratio):+.4f}")
c = np.asarray(out.center)
print("patch centre on the wall (µm):", c, "radius", float(out.radius))
result("coupled_alignment_soft", a)
result("coupled_patch_x_um", c[0])
result("dalign_dE_ratio", float(g.E_ratio))''',
"md:Softer where ROP is active gives circumferential stress (negative alignment), as for the hand-placed patch. The same chain with a stiffening coupling (E_ratio = 1.3): the ROP patch is the same (the wall does not act back on the ROP model), the alignment changes sign and turns radial, while each gradient keeps its sign.",
'''theta_stiff = CoupledParams(E_ratio=1.3)
a_stiff, g_stiff, out_stiff = model.value_and_grad(theta_stiff)
print(f"E_ratio 1.3: alignment {a_stiff:+.4f}; d/ds_in {float(g_stiff.s_in):+.4f}, d/dk2 {float(g_stiff.k2):+.4f}, "
      f"d/dE_ratio {float(g_stiff.E_ratio):+.4f}")
same_signs = all(np.sign(float(getattr(g, k))) == np.sign(float(getattr(g_stiff, k))) for k in ("s_in", "k2", "E_ratio"))
print("patch centre moved by", float(np.max(np.abs(np.asarray(out_stiff.center) - c))), "µm; gradients keep their signs:", same_signs)
result("coupled_alignment_stiff", a_stiff)
result("coupled_gradient_signs_kept", float(same_signs))''',
])

for name, n in [("01_rop_model", rop), ("02_wall_mechanics", wall), ("03_tradeoff", trade), ("04_accuracy_vs_cost", acc), ("05_coupled", coupled)]:
    nbf.write(n, HERE / f"{name}.ipynb")
