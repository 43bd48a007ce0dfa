"""Strict harness: float64 and no silent rank promotion (as diffrax's test suite).

JAX's persistent compilation cache is shared by this process and the subprocesses the tests start
(command line, reproduce, fits), so each distinct program compiles once per test run.
"""

import os
import tempfile

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "rhjax-test-jax-cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# rhjax's own caches (relaxed cell meshes) likewise in the temporary folder, not the user's home
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(tempfile.gettempdir(), "rhjax-test-cache"))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import rhjax  # noqa: E402,F401
