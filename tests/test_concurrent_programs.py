"""Programs that run at the same time in several threads (`solve_rop_batch`'s chunks, a scan's slices on several
CPU devices) must not hang in jaxlib's LAPACK kernels.

jaxlib (0.10) splits a batched LAPACK call whose batch × n³ reaches 2e5 flops into tasks on XLA's intra-op pool
and waits for them on a pool thread; two such calls at once on a 2-core CPU wait for each other for ever
(`rhjax.linalg.dense`). Before the fix a wall scan on two CPU devices (h = 2.5, 4 points) hung on its second call
and `solve_rop_batch(linear_solver="dense")` on its first; these tests hold the two causes away: the wall programs
call no LAPACK at all, and `rhjax.linalg.dense` keeps every batched call below jaxlib's split.
"""

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import pytest
from helpers import primitive_counts

from rhjax.linalg.dense import LAPACK_SPLIT_WORK, lu_factor, lu_solve

LAPACK = ("lu", "triangular_solve", "cholesky", "eigh", "eig", "qr", "svd", "schur", "householder_product")


def _lapack_calls(fn, *args):
    """`(primitive, operand shape)` of every LAPACK primitive in the jaxpr of `fn(*args)`, sub-jaxprs included."""
    out = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name in LAPACK:
                out.append((eqn.primitive.name, tuple(eqn.invars[0].aval.shape), tuple(eqn.invars[-1].aval.shape)))
            for value in eqn.params.values():
                for sub in value if isinstance(value, (tuple, list)) else (value,):
                    inner = getattr(sub, "jaxpr", sub)
                    if hasattr(inner, "eqns"):
                        walk(inner)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return out


@pytest.mark.parametrize("batch,n", [(4, 23), (16, 23), (7, 30), (4, 100), (3, 200)])
def test_vmapped_lu_equals_jax_and_stays_below_the_lapack_split(batch, n):
    rng = np.random.default_rng(n)
    A = jnp.asarray(rng.normal(size=(batch, n, n)) + n * np.eye(n))
    b = jnp.asarray(rng.normal(size=(batch, n)))

    def ours(A, b, trans=0):
        return lu_solve(lu_factor(A), b, trans)

    def theirs(A, b, trans=0):
        return jsl.lu_solve(jsl.lu_factor(A), b, trans=trans)

    for trans in (0, 1):
        got = jax.jit(jax.vmap(lambda A, b: ours(A, b, trans)))(A, b)
        np.testing.assert_allclose(got, jax.vmap(lambda A, b: theirs(A, b, trans))(A, b), rtol=0, atol=1e-13)
    # a shared matrix against batched right-hand sides, and the derivatives (forward and reverse)
    np.testing.assert_allclose(jax.vmap(ours, (None, 0))(A[0], b), jax.vmap(theirs, (None, 0))(A[0], b), atol=1e-13)
    loss = lambda f: lambda A, b: jnp.sum(f(A, b) ** 2)  # noqa: E731
    for x, y in zip(jax.grad(loss(ours), (0, 1))(A[0], b[0]), jax.grad(loss(theirs), (0, 1))(A[0], b[0])):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-14)
    # every LAPACK call of the vmapped program is one jaxlib runs inline (batch × its flop estimate below the split)
    calls = _lapack_calls(jax.vmap(ours), A, b)
    assert {c[0] for c in calls} == {"lu", "triangular_solve"}
    for name, a_shape, b_shape in calls:
        rows = a_shape[-1]
        cost = rows ** 3 if name == "lu" else rows * rows * b_shape[-1]
        calls_batch = int(np.prod(a_shape[:-2], dtype=int)) if len(a_shape) > 2 else 1
        assert calls_batch == 1 or calls_batch * cost < LAPACK_SPLIT_WORK, (name, a_shape, b_shape)
    if batch * n ** 3 < LAPACK_SPLIT_WORK:  # small enough to stay one batched call (the fig2a ROP blocks)
        assert ("lu", (batch, n, n), (batch, n, n)) in calls


def test_wall_point_program_calls_no_lapack():
    """The scan's wall point (set-up, Newton, alignment) holds no LAPACK primitive: the patch geometry's 6 × 6
    normal equations are an unrolled Cholesky, and the tangent goes to the host solver."""
    from rhjax.wall import shell_point_fn, wall_model

    point = {"E_ratio": jnp.asarray(0.7), "P_ratio": jnp.asarray(1.5)}
    counts = primitive_counts(shell_point_fn(wall_model(h=4.0)), point)
    assert not {k for k in counts if k in LAPACK}, counts
    assert counts.get("ffi_call", 0) >= 1  # the host sparse solve is there (the check sees the whole program)


def test_spd_inverse_columns_is_numpys_inverse():
    from rhjax.shell.energy import _spd_inverse_columns

    rng = np.random.default_rng(0)
    M = rng.normal(size=(20, 3, 9, 6))
    A = np.einsum("ekpa,ekpb->ekab", M, M) + 1e-9 * np.eye(6)
    ref = np.linalg.inv(A)[..., :, [1, 2]]
    for xp, a in ((np, A), (jnp, jnp.asarray(A))):
        got = np.asarray(_spd_inverse_columns(xp, a, (1, 2)))
        assert np.max(np.abs(got - ref)) <= 1e-12 * np.max(np.abs(ref))


def test_rop_batch_with_dense_lu_in_two_threads_finishes():
    """`solve_rop_batch(linear_solver="dense")` runs its chunks in two threads, each a vmapped Rodas4 whose dense
    80 × 80 factorisations were one batched LAPACK call over the chunk (2 × 80³ ≥ 2e5: split, and it hung on a
    2-core box); in a subprocess with a timeout, so a hang fails the test instead of stalling the suite."""
    script = textwrap.dedent("""
        import numpy as np
        from rhjax.mesh.cell import cell_mesh
        from rhjax.rop import RopParams, solve_rop_batch
        mesh = cell_mesh(n_compartments=40, aspect=2.0)
        k2 = np.linspace(0.015, 0.016, 4)
        for _ in range(3):
            out = solve_rop_batch(mesh, 1.2, RopParams(k2=k2), seeds=range(4), threads=2, chunk=2,
                                  linear_solver="dense")
            assert bool(np.all(np.asarray(out.converged)))
        print("done")
    """)
    try:
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail("solve_rop_batch with a dense LU in two threads hung (jaxlib's LAPACK thread-pool split)")
    assert proc.returncode == 0 and "done" in proc.stdout, proc.stderr[-3000:]


def test_vmapped_auxin_equilibrium_solves_one_system_at_a_time():
    """`auxin_equilibrium` (a dense N × N solve) vmapped over parameter sets, as a scan or a batch would: one LU per
    member (on 60 compartments here; fig2a's 286 are far above jaxlib's split), the same values as a loop of
    single solves."""
    from rhjax.mesh.cell import cell_mesh
    from rhjax.rop.auxin import AuxinParams, auxin_equilibrium

    mesh = cell_mesh(n_compartments=60, aspect=2.0)
    D = jnp.asarray([0.5, 1.0, 2.0])
    batch = jax.vmap(lambda d: auxin_equilibrium(mesh, AuxinParams(D_a=d)))(D)
    for k in range(3):
        np.testing.assert_allclose(batch[k], auxin_equilibrium(mesh, AuxinParams(D_a=float(D[k]))), rtol=1e-12)
    calls = _lapack_calls(jax.vmap(lambda d: auxin_equilibrium(mesh, AuxinParams(D_a=d))), D)
    assert calls and all(c[1][0] == 1 or len(c[1]) == 2 for c in calls if c[0] == "lu"), calls
