import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import primitive_counts
from rhjax.rop import auxin as auxin_module
from rhjax.rop.auxin import AuxinParams, auxin_equilibrium, auxin_time_stepped, is_constant
from rhjax.mesh.cell import cell_mesh
from rhjax.errors import ParameterError, StabilityError
from rhjax.rop.transport import laplacian


@pytest.fixture(scope="module")
def mesh():
    return cell_mesh()


def test_fig2a_gradient_about_20_percent(mesh):
    A = np.asarray(auxin_equilibrium(mesh, AuxinParams()))
    grad = (A.max() - A.min()) / A.max()
    print(f"auxin {A.min():.4f}..{A.max():.4f}, gradient {grad:.4f}")
    assert 0.15 < grad < 0.25
    assert np.argmax(A) in np.flatnonzero(mesh.source) and np.argmin(A) in np.flatnonzero(mesh.sink)
    # monotone on average along the axis: basal half richer than apical half
    x = mesh.centroids[:, 0] / mesh.length
    assert A[x < 0.5].mean() > A[x > 0.5].mean()


def test_equilibrium_residual_and_mass_balance(mesh):
    p = AuxinParams()
    A = auxin_equilibrium(mesh, p)
    lap = laplacian(mesh)
    src, snk = (jnp.asarray(s, dtype=float) for s in (mesh.source, mesh.sink))
    dA = p.D_a * lap.apply(A) + p.t + p.s_in * src - p.s_out * snk * A - p.q * A
    assert float(jnp.max(jnp.abs(dA))) < 1e-12
    a = mesh.area
    s_in, s_out, q = (float(v) for v in (p.s_in, p.s_out, p.q))
    influx = s_in * a[mesh.source].sum()
    outflux = s_out * np.sum(a * mesh.sink * A) + q * np.sum(a * A)
    assert outflux == pytest.approx(influx, rel=1e-10)


def test_direct_and_time_stepped_agree(mesh):
    A = auxin_equilibrium(mesh)
    A_ts, t_eq, res = auxin_time_stepped(mesh, steady_tol=1e-10)
    print(f"time-stepped equilibrium at t={t_eq:.1f}, residual {res:.2e}")
    assert res <= 1e-10
    np.testing.assert_allclose(A_ts, A, rtol=1e-6)


def test_time_step_beyond_limit_raises(mesh):
    with pytest.raises(StabilityError, match="stability limit"):
        auxin_time_stepped(mesh, dt=1.0)


def test_constant_auxin_solves_nothing(mesh, monkeypatch):
    p = AuxinParams.constant(1.2)
    assert is_constant(p) and not is_constant(AuxinParams())
    assert (float(p.t), float(p.q)) == pytest.approx((0.12, 0.1))

    def boom(*a, **k):
        raise AssertionError("a constant-auxin scene must not solve")

    # the solve auxin_equilibrium would call (the module's own `dense.solve`), and no LU anywhere in its program
    # (sub-jaxprs included: a solve sits inside a custom-derivative rule)
    monkeypatch.setattr(auxin_module.dense, "solve", boom)
    np.testing.assert_allclose(auxin_equilibrium(mesh, p), 1.2, rtol=1e-14)
    counts = primitive_counts(lambda: auxin_equilibrium(mesh, p))
    assert not any("lu" in name or "solve" in name for name in counts), counts
    with pytest.raises(AssertionError, match="must not solve"):  # the guard is live: a non-constant field solves
        auxin_equilibrium(mesh, AuxinParams())


def test_differentiable_wrt_params(mesh):
    def mean_grad(s_in, D_a):
        A = auxin_equilibrium(mesh, AuxinParams(s_in=s_in, D_a=D_a))
        return (jnp.max(A) - jnp.min(A)) / jnp.max(A) + jnp.mean(A)

    g = jax.grad(mean_grad, argnums=(0, 1))(0.25, 5.0)
    # h = 1e-4: truncation O(h²) ≈ 1e-9 relative; at 1e-6 the round-off of the dense solve (≈ 1e-13 in A)
    # already moves the D_a quotient by 2e-6 (measured: FD at 1e-3, 1e-4, 1e-5 agree with grad to 3e-8)
    h = 1e-4
    fd = ((mean_grad(0.25 + h, 5.0) - mean_grad(0.25 - h, 5.0)) / (2 * h),
          (mean_grad(0.25, 5.0 + h) - mean_grad(0.25, 5.0 - h)) / (2 * h))
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    batch = jax.vmap(lambda s: auxin_equilibrium(mesh, AuxinParams(s_in=s)))(jnp.array([0.2, 0.25]))
    np.testing.assert_allclose(batch[1], auxin_equilibrium(mesh), rtol=1e-12)


@pytest.mark.parametrize("name, value, h", [("t", 0.01, 1e-5), ("s_out", 0.31, 1e-4), ("q", 2e-3, 1e-6)])
def test_gradient_wrt_the_other_rates(mesh, name, value, h):
    """∂/∂t, ∂/∂s_out, ∂/∂q of the same functional against central differences (s_in and D_a above)."""
    def F(v):
        A = auxin_equilibrium(mesh, AuxinParams(**{"t": 0.01, "q": 2e-3, name: v}))  # uniform production too
        return (jnp.max(A) - jnp.min(A)) / jnp.max(A) + jnp.mean(A)

    g = float(jax.grad(F)(value))
    fd = (float(F(value + h)) - float(F(value - h))) / (2 * h)
    assert g != 0.0 and g == pytest.approx(fd, rel=1e-6), (g, fd)


@pytest.mark.parametrize("kw", [dict(D_a=-1.0), dict(q=float("inf")), dict(q=0.0, s_out=0.0)])
def test_bad_params(mesh, kw):
    with pytest.raises(ParameterError):
        auxin_equilibrium(mesh, AuxinParams(**kw))


# ------------------------------------------------------------- found by probing the API (2026-12-25)

def test_per_compartment_rates_give_the_same_equilibrium_both_ways():
    """A per-compartment D_a is D_i (ΔA)_i in both solvers (the direct one scaled the Laplacian's columns: 68 %
    apart on 24 compartments); a per-compartment q passes `validate` (its float() raised a TypeError)."""
    mesh = cell_mesh(24, aspect=1.5)
    for P in (AuxinParams(D_a=np.linspace(1.0, 9.0, mesh.n)), AuxinParams(q=np.full(mesh.n, 1e-3))):
        direct = np.asarray(auxin_equilibrium(mesh, P))
        stepped = np.asarray(auxin_time_stepped(mesh, P, steady_tol=1e-12)[0])
        assert np.max(np.abs(direct - stepped)) <= 1e-8 * np.max(np.abs(direct))


@pytest.mark.parametrize("kwargs, message", [
    (dict(check_every=0), r"parameter 'check_every' = 0: must be an integer in \[1, inf\)"),  # never ended
    (dict(check_every=-1), r"parameter 'check_every' = -1"),
    (dict(check_every="10"), r"parameter 'check_every' = '10'"),
    (dict(check_every=1.5), r"parameter 'check_every' = 1.5"),
    (dict(t_max=float("inf"), steady_tol=0.0), r"parameter 'steady_tol' = 0: must be in \(0, inf\)"),
    (dict(t_max=float("nan")), r"parameter 't_max' = nan: must be finite"),
    (dict(t_max=-1.0), r"parameter 't_max' = -1"),
    (dict(steady_tol=-1.0), r"parameter 'steady_tol' = -1"),  # ran the whole t_max before failing
    (dict(throw="no"), r"parameter 'throw' = 'no': must be True or False"),
    # parameters of the wrong shape are named, as auxin_equilibrium names them (a raw TypeError before)
    (dict(params=AuxinParams(q=np.ones((2, 2)))), r"parameter 'q' has shape \(2, 2\)"),
])
def test_auxin_time_stepped_checks_its_options_before_running(kwargs, message):
    mesh = cell_mesh(24, aspect=1.5)
    with pytest.raises(ParameterError, match=message):
        auxin_time_stepped(mesh, **kwargs)
