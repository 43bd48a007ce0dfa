"""The native targets of `rhjax.linalg.band`'s custom calls: numba `cfunc`s calling LAPACK's `dgbtrf` / `dgbtrs`.

Imported only by `band._native()` (numba costs ≈ 0.4 s to import). LAPACK comes from scipy's `cython_lapack`, as
external symbols that LLVM resolves when it loads the machine code (`llvmlite.binding.add_symbol`), not as
addresses compiled in, so numba's on-disk cache of these functions (`cache=True`: compiled once, ≈ 3 s, then
loaded in ≈ 0.1 s) is valid in every process.

Both follow XLA's CPU custom-call convention "status returning, unified": `(out, ins, opaque, opaque_len,
status)`, `out` a pointer to the output buffers when there are several. `dims` (an int32 input buffer) is `(n,
kl, ku, ldab, batch, 'N')`: LAPACK takes every scalar by pointer, so they are passed as pointers into it (78 is
`'N'`, the no-transpose flag, read as a character). A batch is solved member by member.
"""

from __future__ import annotations

import ctypes

import llvmlite.binding as llvm
import numpy as np
from numba import carray, cfunc, types


def _lapack_address(name: str) -> int:
    from scipy.linalg import cython_lapack

    capsule = cython_lapack.__pyx_capi__[name]
    get_name = ctypes.pythonapi.PyCapsule_GetName
    get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
    get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
    get_pointer.restype, get_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    return get_pointer(capsule, get_name(capsule))


llvm.add_symbol("rhjax_dgbtrf", _lapack_address("dgbtrf"))
llvm.add_symbol("rhjax_dgbtrs", _lapack_address("dgbtrs"))
_gbtrf = types.ExternalFunction("rhjax_dgbtrf", types.void(*[types.voidptr] * 8))
_gbtrs = types.ExternalFunction("rhjax_dgbtrs", types.void(*[types.voidptr] * 11))

_MANY = types.void(types.CPointer(types.voidptr), types.CPointer(types.voidptr), types.voidptr, types.uintp,
                   types.voidptr)
_ONE = types.void(types.voidptr, types.CPointer(types.voidptr), types.voidptr, types.uintp, types.voidptr)


@cfunc(_MANY, nopython=True, cache=True)
def factor(out, ins, opaque, opaque_len, status):
    """ins: `ab (batch, n, ldab)`, `dims`; out: `lu` (the same shape), `piv (batch, n)` (LAPACK's, 1-based)."""
    dims = carray(ins[1], (6,), np.int32)
    n, ldab, batch = dims[0], dims[3], dims[4]
    size = ldab * n
    lu = carray(out[0], (batch * size,), np.float64)
    piv = carray(out[1], (batch * n,), np.int32)
    lu[:] = carray(ins[0], (batch * size,), np.float64)
    info = np.zeros(1, np.int32)
    for k in range(batch):
        _gbtrf(dims[0:].ctypes, dims[0:].ctypes, dims[1:].ctypes, dims[2:].ctypes, lu[k * size:].ctypes,
               dims[3:].ctypes, piv[k * n:].ctypes, info.ctypes)
        if info[0] != 0:  # a zero pivot (or a bad argument): NaN factors, so every solve is NaN
            lu[k * size:(k + 1) * size] = np.nan


@cfunc(_ONE, nopython=True, cache=True)
def solve(out, ins, opaque, opaque_len, status):
    """ins: `lu`, `piv`, `b (batch, n)`, `dims`; out: `x (batch, n)`."""
    dims = carray(ins[3], (6,), np.int32)
    n, ldab, batch = dims[0], dims[3], dims[4]
    size = ldab * n
    lu = carray(ins[0], (batch * size,), np.float64)
    piv = carray(ins[1], (batch * n,), np.int32)
    x = carray(out, (batch * n,), np.float64)
    x[:] = carray(ins[2], (batch * n,), np.float64)
    nrhs = np.ones(1, np.int32)
    info = np.zeros(1, np.int32)
    for k in range(batch):
        _gbtrs(dims[5:].ctypes, dims[0:].ctypes, dims[1:].ctypes, dims[2:].ctypes, nrhs.ctypes,
               lu[k * size:].ctypes, dims[3:].ctypes, piv[k * n:].ctypes, x[k * n:].ctypes, dims[0:].ctypes,
               info.ctypes)
