"""Native CPU kernels inside compiled programs: numba `cfunc`s registered as XLA custom-call targets, once per process.

A kernel that XLA:CPU runs poorly (a LAPACK band LU, a scatter of millions of element-tangent entries into a CSR
matrix) is written as a numba `cfunc` in XLA's CPU custom-call convention "status returning, unified"
(`(out, ins, opaque, opaque_len, status)`), compiled once (numba's on-disk cache) and registered under a name, so
a program calls it with no Python at run time, no GIL taken, and JAX's persistent compile cache keeps the program
(the target is a name, not an address). `NativeTargets` does the one load of a set of such targets: import the
kernels, register them, run a self-test against a pure reference, and remember the outcome. Where any of that
fails (no numba, another LAPACK ABI, a jaxlib without legacy custom calls) it warns once and says False, and the
callers use their portable path (`jax.pure_callback`, or plain XLA operations) — correct everywhere, slower.
"""

from __future__ import annotations

import ctypes
import logging
import threading
from typing import Callable

import jax

__all__ = ["NativeTargets"]


class NativeTargets:
    """A set of custom-call targets, loaded (registered and proven) at the first `available()` of a process.

    `load()` returns `{target name: numba cfunc}` (it imports the kernels module: numba is loaded only then);
    `self_test()` runs the registered targets on a small case and raises if they disagree with a reference (it is
    run eagerly on the CPU, also when the first `available()` comes inside a trace).
    `what` names the kernels in the warning, `fallback` says what serves the calls instead; `logger` is the
    caller's (the warning is the caller's module's).
    """

    def __init__(self, what: str, fallback: str, load: Callable[[], dict], self_test: Callable[[], None],
                 logger: logging.Logger):
        self.what, self.fallback, self._load, self._self_test, self._log = what, fallback, load, self_test, logger
        self._lock = threading.Lock()
        self._outcome: list = []  # [True] or [False] once known
        self._keep: list = []  # the registered functions, alive as long as this object (XLA holds only addresses)

    def available(self) -> bool:
        """The targets are registered and proven (loaded once; concurrent callers, e.g. the threads of a batch
        tracing their first chunk, wait for the one load)."""
        with self._lock:
            if not self._outcome:
                self._outcome.append(self._register())
            return self._outcome[0]

    def reset(self) -> None:
        """Forget the outcome (tests: load again, or pretend the load failed)."""
        with self._lock:
            self._outcome.clear()

    def _register(self) -> bool:
        try:
            jax.devices("cpu")
        except RuntimeError:  # no CPU backend (e.g. JAX_PLATFORMS=cuda): these targets could never run
            self._log.info("rhjax: no CPU backend, so the %s is not loaded; %s", self.what, self.fallback)
            return False
        try:
            targets = self._load()
            new_capsule = ctypes.pythonapi.PyCapsule_New
            new_capsule.restype = ctypes.py_object
            new_capsule.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p]
            for name, fn in targets.items():
                jax.ffi.register_ffi_target(name, new_capsule(fn.address, b"xla._CUSTOM_CALL_TARGET", None),
                                            platform="cpu", api_version=0)
            self._keep[:] = list(targets.values())
            # the first call is usually met while another program is traced: the self-test runs eagerly, on the
            # CPU (every array it makes is then concrete, not a tracer of that program)
            with jax.ensure_compile_time_eval(), jax.default_device(jax.devices("cpu")[0]):
                self._self_test()
        except Exception as err:  # noqa: BLE001  (no numba, another ABI, a jaxlib without legacy custom calls)
            self._log.warning("rhjax: the %s is unavailable (%s: %s); %s (correct, slower)", self.what,
                              type(err).__name__, err, self.fallback)
            self._log.debug("why the %s is unavailable", self.what, exc_info=True)
            return False
        return True
