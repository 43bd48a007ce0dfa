"""The native targets of `rhjax.linalg.band`'s custom calls: numba `cfunc`s calling LAPACK's `dgbtrf` / `dgbtrs`.

Imported only when `band`'s `NativeTargets` load them (`rhjax.linalg.native`; numba costs ≈ 0.4 s to import).
LAPACK comes from scipy's `cython_lapack`, as external symbols that LLVM resolves when it loads the machine code
(`llvmlite.binding.add_symbol`), not as addresses compiled in, so numba's on-disk cache of these functions
(`cache=True`: compiled once, ≈ 3 s, then loaded in ≈ 0.1 s) is valid in every process.

Both follow XLA's CPU custom-call convention "status returning, unified": `(out, ins, opaque, opaque_len,
status)`, `out` a pointer to the output buffers when there are several. `dims` (an int32 input buffer) is `(n,
kl, ku, ldab, batch)`: LAPACK takes every scalar by pointer, so they are passed as pointers into it. A batch is
solved member by member. The buffers' shapes are checked by the callers (`band.band_factor`, `band.band_solve`)
before tracing: these functions trust `dims`.
"""

from __future__ import annotations

import ctypes

import llvmlite.binding as llvm
import numpy as np
from numba import carray, types

from ._numba_ffi import MANY_OUTPUTS, ONE_OUTPUT, native_function


# the C signatures these functions are called with (32-bit integers, doubles); another scipy build (e.g. ILP64)
# would differ, and then the native path is not used
_SIGNATURES = {"dgbtrf": "void (int *, int *, int *, int *, __pyx_t_5scipy_6linalg_13cython_lapack_d *, int *, "
                         "int *, int *)",
               "dgbtrs": "void (char *, int *, int *, int *, int *, __pyx_t_5scipy_6linalg_13cython_lapack_d *, "
                         "int *, int *, __pyx_t_5scipy_6linalg_13cython_lapack_d *, int *, int *)"}


def _lapack_address(name: str) -> int:
    from scipy.linalg import cython_lapack

    capsule = cython_lapack.__pyx_capi__[name]
    get_name = ctypes.pythonapi.PyCapsule_GetName
    get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
    signature = get_name(capsule)
    if signature.decode() != _SIGNATURES[name]:
        raise ImportError(f"scipy's cython_lapack.{name} has the signature {signature.decode()!r}, not the expected "
                          f"{_SIGNATURES[name]!r}")
    get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
    get_pointer.restype, get_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    return get_pointer(capsule, signature)


llvm.add_symbol("rhjax_dgbtrf", _lapack_address("dgbtrf"))
llvm.add_symbol("rhjax_dgbtrs", _lapack_address("dgbtrs"))
_gbtrf = types.ExternalFunction("rhjax_dgbtrf", types.void(*[types.voidptr] * 8))
_gbtrs = types.ExternalFunction("rhjax_dgbtrs", types.void(*[types.voidptr] * 11))

@native_function(MANY_OUTPUTS)
def factor(out, ins, opaque, opaque_len, status):
    """ins: `ab (batch, n, ldab)`, `dims`; out: `lu` (the same shape), `piv (batch, n)` (LAPACK's, 1-based)."""
    dims = carray(ins[1], (5,), np.int32)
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


@native_function(ONE_OUTPUT)
def solve(out, ins, opaque, opaque_len, status):
    """ins: `lu`, `piv`, `b (batch, n)`, `dims`; out: `x (batch, n)` (NaN for a member LAPACK refused)."""
    dims = carray(ins[3], (5,), np.int32)
    n, ldab, batch = dims[0], dims[3], dims[4]
    size = ldab * n
    lu = carray(ins[0], (batch * size,), np.float64)
    piv = carray(ins[1], (batch * n,), np.int32)
    x = carray(out, (batch * n,), np.float64)
    x[:] = carray(ins[2], (batch * n,), np.float64)
    nrhs = np.ones(1, np.int32)
    info = np.zeros(1, np.int32)
    trans = np.empty(1, np.uint8)
    trans[0] = 78  # 'N': no transpose
    for k in range(batch):
        _gbtrs(trans.ctypes, dims[0:].ctypes, dims[1:].ctypes, dims[2:].ctypes, nrhs.ctypes,
               lu[k * size:].ctypes, dims[3:].ctypes, piv[k * n:].ctypes, x[k * n:].ctypes, dims[0:].ctypes,
               info.ctypes)
        if info[0] != 0:
            x[k * n:(k + 1) * n] = np.nan
