"""What every numba kernel of `rhjax.linalg.native` shares: XLA's CPU custom-call signatures and the cached `cfunc`.

XLA's CPU custom-call convention "status returning, unified" is `(out, ins, opaque, opaque_len, status)`: `ins` a
pointer to the input buffers, `out` the output buffer (`ONE_OUTPUT`) or a pointer to the output buffers
(`MANY_OUTPUTS`). Imported only where a kernel module is loaded (numba costs ≈ 0.4 s to import).
"""

from __future__ import annotations

from numba import cfunc, types

__all__ = ["MANY_OUTPUTS", "ONE_OUTPUT", "native_function"]

MANY_OUTPUTS = types.void(types.CPointer(types.voidptr), types.CPointer(types.voidptr), types.voidptr, types.uintp,
                          types.voidptr)
ONE_OUTPUT = types.void(types.voidptr, types.CPointer(types.voidptr), types.voidptr, types.uintp, types.voidptr)


def native_function(signature):
    """`cfunc(signature)` kept in numba's on-disk cache (compiled once, ≈ 1–3 s, then loaded in ≈ 0.1 s); compiled
    afresh each process where no cache location is writable (a read-only install without a writable home: numba
    then refuses `cache=True`)."""
    def wrap(fn):
        try:
            return cfunc(signature, nopython=True, cache=True)(fn)
        except RuntimeError:
            return cfunc(signature, nopython=True)(fn)
    return wrap
