"""The stiff integrators on a ROP *trajectory*, not only at the equilibrium they are polished to (where the
integrator no longer matters, only the basin): their order of accuracy against fine RK4, every linear solver of
Rodas4 alike, and the conservation law of Eqs 2–3 without production and degradation."""

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest

from rhjax.mesh.cell import cell_mesh
from rhjax.rop import DenseLU, RopJacobian, RopJacobianValues, RopParams, Rodas4, initial_state, rop_linear_solver, rop_system
from rhjax.rop.etdrk4 import ETDRK4, spectral_diffusion
from rhjax.rop.model import rop_reaction, rop_vector_field
from rhjax.rop.rk4 import RK4

T = 10.0


@pytest.fixture(scope="module")
def setup():
    mesh = cell_mesh(n_compartments=40, aspect=2.0)
    P = RopParams()
    system = rop_system(mesh, 1.2, P)
    # a rough start (25 % noise, the most that keeps seed 0 positive): the fast diffusive modes are excited, the stiff regime is exercised
    y0 = tuple(jnp.asarray(u) for u in initial_state(mesh, 1.2, P, noise=0.25))
    return system, y0


def _run(term, solver, n, system, y0, t1=T):
    # times as arrays: one compile per solver, not per step size (Python floats are static under filter_jit)
    t1 = jnp.asarray(t1, dtype=float)
    return diffrax.diffeqsolve(term, solver, jnp.asarray(0.0), t1, t1 / n, y0, args=system,
                               saveat=diffrax.SaveAt(t1=True),
                               stepsize_controller=diffrax.ConstantStepSize(), max_steps=100_000).ys


def _solvers(system):
    P = system.params
    field = diffrax.ODETerm(rop_vector_field)
    out = {"rodas4 dense": (field, Rodas4(RopJacobian(system.lap.to_dense()), DenseLU()))}
    for kind in ("host-banded", "banded", "sparse"):
        out[f"rodas4 {kind}"] = (field, Rodas4(RopJacobianValues(), rop_linear_solver(system.lap, kind)))
    out["etdrk4"] = (diffrax.ODETerm(rop_reaction), ETDRK4(spectral_diffusion(system.lap), (P.D1, P.D2)))
    return out


def test_stiff_integrators_are_fourth_order_on_a_rop_trajectory(setup):
    """Fixed steps h = T/40, T/80, T/160 against RK4 at T/4096 (its own error 5.5e-12 against T/2048). Measured
    orders over the last halving: Rodas4 3.99 (every linear solver to round-off of each other), ETDRK4 3.82; at
    h ≥ T/20 both show the order reduction of stiff problems (2.7–2.8), so the asymptotic pair is the test."""
    system, y0 = setup
    ref = _run(diffrax.ODETerm(rop_vector_field), RK4(), 4096, system, y0)
    scale = max(float(jnp.max(jnp.abs(r))) for r in ref)
    ends = {}
    for name, (term, solver) in _solvers(system).items():
        err = []
        for n in (40, 80, 160):
            ys = _run(term, solver, n, system, y0)
            err.append(max(float(jnp.max(jnp.abs(a[-1] - b[-1]))) for a, b in zip(ys, ref)) / scale)
            ends[name, n] = ys
        order = np.log2(err[-2] / err[-1])
        assert order > (3.6 if name.startswith("rodas4") else 3.4), (name, err, order)
        assert err[-1] < 1e-6, (name, err)
    for kind in ("host-banded", "banded", "sparse"):  # the linear solver changes nothing but round-off
        for a, b in zip(ends[f"rodas4 {kind}", 80], ends["rodas4 dense", 80]):
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13)


def test_total_rop_is_conserved_without_production_and_loss(setup):
    """With a = b = r = p = e = 0, Σ area·(Ra + Ri) is an exact linear invariant of Eqs 2–3 (activation and
    inactivation exchange the species; the area-weighted sum of the Laplacian is zero), which RK4, Rodas4
    (wᵀJ = 0, so every stage conserves it) and ETDRK4 (mode 0 of the diffusion, a conserving reaction) keep
    to round-off, over steps twice RK4's stability limit (0.5 s against 2.785/λ_max = 0.25 s)."""
    system, y0 = setup
    # rop_system does not validate: r = 0 (which a solve refuses, no sink) is allowed in the bare system
    closed = rop_system(cell_mesh(n_compartments=40, aspect=2.0), 1.2, RopParams(a=0.0, b=0.0, r=0.0, p=0.0, e=0.0))
    area = jnp.asarray(closed.lap.area)

    def total(y):
        return float(jnp.sum(area * (y[0][-1] + y[1][-1])))

    before = float(jnp.sum(area * (y0[0] + y0[1])))
    runs = dict(_solvers(closed), rk4=(diffrax.ODETerm(rop_vector_field), RK4()))
    for name, (term, solver) in runs.items():
        n = 800 if name == "rk4" else 40  # RK4 at a tenth of its stability limit; the stiff ones at h = 0.5 s
        after = total(_run(term, solver, n, closed, y0, t1=20.0))
        assert np.isfinite(after), name
        assert abs(after - before) <= 1e-11 * before, (name, before, after)
