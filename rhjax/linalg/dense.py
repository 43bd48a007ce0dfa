"""Dense LU inside programs that may run at the same time in several threads.

`lu_factor(A)`, `lu_solve(factors, b, trans=0)` and `solve(A, b)` are `jax.scipy.linalg`'s (and
`jnp.linalg.solve`'s), except under `jax.vmap`: there
the batch runs in chunks small enough that jaxlib never splits a batched LAPACK call into thread-pool tasks
(`LAPACK_SPLIT_WORK`; one matrix at a time for large matrices), instead of as one batched call.

Why: jaxlib's CPU LAPACK kernels (0.10) split a large enough batch into tasks on XLA's intra-op thread pool
and wait for them on the pool thread that runs the kernel. When two programs do so at once — the chunks of
`rhjax.rop.solve_rop_batch` in their threads, the slices of a scan on several CPU devices — and the pool has
no third thread (a 2-core machine), each waits for tasks that only the other's thread could run: both hang
for ever, with no error. Measured on this project's 2-core box with jax 0.10.2: two threads calling one
jitted program of a batched `jnp.linalg.solve` hung at 5,000 systems of 6 × 6, at 256 of 23 × 23 and at 4 of
100 × 100 (a vmapped chunk of 4 dense ROP Newton matrices is 4 of 572 × 572); one matrix at a time never
hung (1 of 1,500 × 1,500). jaxlib splits a batch only when batch × n³ reaches `LAPACK_SPLIT_WORK` (its own
threshold, 2e5 flops), so the chunks stay below it: the 4 × 23 × 23 blocks of a fig2a ROP chunk (`BandedLU`)
remain one batched call, as before; larger matrices go one at a time, which is what the split would have
saved only with an idle core.

A vmap of a vmap is chunked at the inner level only (the outer one batches the chunk again): keep such
nestings out of programs that run beside each other.

All three are differentiable in forward and reverse mode; their derivatives are JAX's (computed with the batched
LAPACK calls under `vmap`: only a differentiated, batched program running beside another can still meet the
hang above). They are not transposable as linear maps of `b` by themselves (`jax.custom_batching` has no
transpose rule): where a solve is *itself* transposed — `jax.lax.custom_root`'s `tangent_solve`,
`jax.linear_transpose` — use `jnp.linalg.solve`.
"""

from __future__ import annotations

import jax
import jax.scipy.linalg as jsl

__all__ = ["LAPACK_SPLIT_WORK", "lu_factor", "lu_solve", "solve"]


#: jaxlib's threshold (`GetLapackBatchChunkSize` in jaxlib/cpu/lapack_kernels.cc, 0.10): a batched LAPACK call
#: whose batch × per-matrix flop estimate is below it runs inline on its own thread; at or above it (and with
#: more than one pool thread) the batch is split into pool tasks, the case that can hang.
LAPACK_SPLIT_WORK = 200_000


def _below_the_lapack_split(fn, cost):
    """`fn(*arrays)`, under `vmap` in chunks of at most `LAPACK_SPLIT_WORK / cost(*args)` members (`cost`: jaxlib's
    flop estimate of one member's call), so that no batched LAPACK call is ever split into pool tasks."""

    @jax.custom_batching.custom_vmap
    def mapped(*args):
        return fn(*args)

    @mapped.def_vmap
    def _rule(axis_size, in_batched, *args):
        leaves, tree = jax.tree_util.tree_flatten(args)
        batched = jax.tree_util.tree_leaves(in_batched)
        moving = [i for i, b in enumerate(batched) if b]  # batched leaves carry the batch as axis 0
        # one member's shapes (no trace of a slice: the cost needs shapes only)
        unbatched = [jax.ShapeDtypeStruct(leaf.shape[1:], leaf.dtype) if b else leaf
                     for leaf, b in zip(leaves, batched)]
        per_call = max(1, (LAPACK_SPLIT_WORK - 1) // max(1, cost(*jax.tree_util.tree_unflatten(tree, unbatched))))

        def one(parts):  # one member: `fn` itself, no LAPACK batch at all
            full = list(leaves)
            for i, part in zip(moving, parts):
                full[i] = part
            return fn(*jax.tree_util.tree_unflatten(tree, full))

        parts = [leaves[i] for i in moving]
        if per_call >= axis_size:  # the whole batch in one call, inline in jaxlib (no loop in the program)
            out = jax.vmap(one)(parts)
        else:  # `lax.map(batch_size=k)` vmaps `one` over chunks of k members (and the remainder)
            out = jax.lax.map(one, parts, batch_size=per_call)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    @jax.custom_jvp
    def f(*args):
        return mapped(*args)

    @f.defjvp
    def _jvp(primals, tangents):
        return jax.jvp(fn, primals, tangents)

    return f


def _solve_cost(lu, piv, b):
    n = lu.shape[-1]
    return n * n * (b.shape[-1] if b.ndim > 1 else 1)  # jaxlib's trsm estimate: rows · cols · rows


_lu_factor = _below_the_lapack_split(jsl.lu_factor, lambda a: a.shape[-1] ** 3)  # jaxlib's getrf estimate
_lu_solve = {trans: _below_the_lapack_split(lambda lu, piv, b, trans=trans: jsl.lu_solve((lu, piv), b, trans=trans),
                                          _solve_cost)
             for trans in (0, 1)}


def lu_factor(a):
    """LU factors `(lu, piv)` of a square matrix `a` with partial pivoting (`jax.scipy.linalg.lu_factor`);
    under `vmap` in chunks below jaxlib's split (module docstring)."""
    return _lu_factor(a)


def lu_solve(factors, b, trans: int = 0):
    """`A x = b` (`trans=0`) or `Aᵀ x = b` (`trans=1`) from `lu_factor(A)` (`jax.scipy.linalg.lu_solve`); under
    `vmap` in chunks below jaxlib's split."""
    if trans not in _lu_solve:
        raise ValueError(f"lu_solve: trans must be 0 or 1, got {trans!r}")
    lu, piv = factors
    return _lu_solve[trans](lu, piv, b)


def solve(a, b):
    """`x` with `a x = b` by LU with partial pivoting (as `jnp.linalg.solve`, for one matrix and a vector or a
    matrix of right-hand sides); under `vmap` in chunks below jaxlib's split, as `lu_factor`."""
    return lu_solve(lu_factor(a), b)
