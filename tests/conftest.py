"""Strict harness: float64 and no silent rank promotion (as diffrax's test suite)."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import rhjax  # noqa: E402,F401
