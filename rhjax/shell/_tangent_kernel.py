"""The native target of `rhjax.shell.assembly`'s tangent scatter: a numba `cfunc` adding element tangent blocks into
the CSR values of the wall's tangent (XLA's CPU custom-call convention, `rhjax.linalg._numba_ffi`).

Inputs (`ins`): `k_own (B, 9, 3S, T)` — the own-vertex columns `∂r_i/∂X_k` of every element —, `M (B, S−3, S−3,
T)` and `n (B, 3, T)` — the far-far blocks `M[s, s'] n nᵀ` (`assembly._bending_far_coefficients`; M is read on
and above its diagonal, so that part of the tangent is symmetric to the bit) —, `offsets (S, S, 3, T)` int32 —
the CSR place of the entry (row dof `3I + a`, column dof `3J`) for the nodes I, J of the slots (r, c) of
element e, −1 where either node is clamped — and `dims` int32 `(T, S, nnz, B)`. Output: the CSR values `(B,
nnz)`. The entry (row `(r, a)`, column `(c, b)`) of an element block goes to `offsets[r, c, a, e] + b` (a
node's three column dofs are adjacent in its CSR row). The far rows of the own columns are also added
transposed (the own rows of the far columns: the far dofs see only the strain energy, whose Hessian is
symmetric). The element axis is the innermost loop, so every input is read contiguously; the values are added
in a fixed order (the same sums to the bit in every run). `B` is 1 as called (`scatter_tangent`: under `vmap`
the call runs member by member) but any batch is read. The shapes are checked by the caller before tracing:
this function trusts `dims`.
"""

from __future__ import annotations

import numpy as np
from numba import carray

from ..linalg._numba_ffi import ONE_OUTPUT, native_function


@native_function(ONE_OUTPUT)
def tangent_scatter(out, ins, opaque, opaque_len, status):
    dims = carray(ins[4], (4,), np.int32)
    nt, ns, nnz, batch = dims[0], dims[1], dims[2], dims[3]
    nf = ns - 3
    k_all = carray(ins[0], (batch, 9, 3 * ns, nt), np.float64)
    m_all = carray(ins[1], (batch, nf, nf, nt), np.float64)
    n_all = carray(ins[2], (batch, 3, nt), np.float64)
    offsets = carray(ins[3], (ns, ns, 3, nt), np.int32)
    data = carray(out, (batch, nnz), np.float64)
    for m in range(batch):
        values = data[m]
        values[:] = 0.0
        k_own, far, normal = k_all[m], m_all[m], n_all[m]
        for k in range(9):  # own column k = (slot c, component b)
            c, b = k // 3, k % 3
            for i in range(3 * ns):  # row i = (slot r, component a)
                r, a = i // 3, i % 3
                for e in range(nt):
                    place = offsets[r, c, a, e]
                    if place >= 0:
                        values[place + b] += k_own[k, i, e]
                if r >= 3:  # the same entry at (row (c, b), column (r, a))
                    for e in range(nt):
                        place = offsets[c, r, b, e]
                        if place >= 0:
                            values[place + a] += k_own[k, i, e]
        for s1 in range(3, ns):
            for s2 in range(3, ns):
                lo, hi = min(s1, s2) - 3, max(s1, s2) - 3
                for a in range(3):
                    for e in range(nt):
                        place = offsets[s1, s2, a, e]
                        if place >= 0:
                            coef = far[lo, hi, e] * normal[a, e]
                            for b in range(3):
                                values[place + b] += coef * normal[b, e]
