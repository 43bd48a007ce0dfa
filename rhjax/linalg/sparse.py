"""Fixed-pattern sparse matrices: CSR patterns with entry maps, host factorisation, one differentiable solve.

The pattern of a finite-element tangent never changes, so it is built once on the host (`np.unique` of
the element (row, col) keys) together with an *entry map*: for every element-matrix entry the position
of its CSR slot (or a dump slot `nnz` for entries on fixed dofs). How element matrices are added into the CSR
values is the element's business (the wall's tangent: `rhjax.shell.assembly.scatter_tangent`, a native kernel).

**Solvers** (`solver=`, `resolve_solver`): MKL PARDISO (`PardisoFactorization`, pip `pypardiso`, x86-64) where
importable, with its symbolic analysis once per pattern and a numeric factorisation per matrix; otherwise
scipy's SuperLU (`Factorization`, symmetric ordering `MMD_AT_PLUS_A`, `SymmetricMode`; the CSR arrays of `A`
are handed over as the CSC arrays of `Aᵀ` and solved with `trans="T"`), which always works.
`solver="banded"` (asked for, never `"auto"`): LAPACK's band LU after a bandwidth-reducing ordering
(`BandFactorization`), the fastest of the three for the narrow-band systems of small cells (the ROP's
Rosenbrock steps), not for a shell tangent.
`solver="dense"` (asked for, never `"auto"`) is the seam for accelerators: the matrix densified and
LU-factorised inside the program (`_dense_solve`), nothing on the host, `n³` per matrix.
Factorisations are kept in a bounded pool keyed by pattern and the values themselves (`_FactorPool`), so
a later solve with the same matrix (the adjoint after the forward) factorises nothing, and a solve `near`
a kept matrix refines on its factors.

**The one callback.** `solve` is the only way from JAX to the solvers: one host routine (`_host_solve`), reached
on a CPU as an XLA *custom call* (`_custom_call_solve`: a C entry point made by `ctypes` and registered with
`jax.ffi`, the pattern found by its digest) and elsewhere as a `pure_callback`. Why not always the
`pure_callback`: JAX's persistent compile cache never keeps a program that holds one (the Python function is
baked into the executable), so every process compiled every wall program again; a custom call is named by a
string, so its program is cached and a second process loads it. Both batch as `vmap_method="expand_dims"`
(the custom call by a `custom_vmap` rule), so the matrix and the right-hand side may carry batch axes. The host
routine factorises every *distinct* matrix once and solves all right-hand sides that share it with that one
factorisation (an unbatched matrix under a batched right-hand side, e.g. every row of a `jacrev`, costs one
factorisation); systems switched off by `where` are not factorised at all (a Newton batch whose member has
converged stops paying). `sparse_solve` is the same solve with a `custom_vjp` (one transposed solve).
"""

from __future__ import annotations

import _thread
import contextlib
import ctypes
import dataclasses
import hashlib
import json
import logging
import os
import threading
import time
import weakref
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import ParameterError
from .dense import lu_factor, lu_solve

__all__ = ["DENSE_MAX_N", "POOL", "SOLVERS", "BandFactorization", "CSRPattern", "Factorization", "PardisoFactorization",
           "build_pattern", "check_dense_size", "factorize",
           "pardiso_available", "pardiso_threads", "resolve_solver", "solve", "sparse_solve", "to_scipy"]


#: Every live pattern by its digest (weak references: a registry must not keep meshes alive), registered whenever
#: a program that solves with it is traced — a program loaded from the persistent cache is traced in its process
#: too, and an unpickled pattern (a Dask worker's copy of a model) is then registered like any other. A compiled
#: program names its pattern by digest only; equal patterns share a digest, so any live one serves.
_PATTERNS: dict[str, list] = {}
_PATTERNS_LOCK = threading.Lock()


def _register_pattern(pattern) -> None:
    key = pattern.digest.hex()
    with _PATTERNS_LOCK:
        refs = [r for r in _PATTERNS.get(key, ()) if r() is not None]
        if not any(r() is pattern for r in refs):
            refs.append(weakref.ref(pattern))
        _PATTERNS[key] = refs


def _find_pattern(key: str):
    for ref in _PATTERNS.get(key, ()):
        pattern = ref()
        if pattern is not None:
            return pattern
    return None


@dataclasses.dataclass(frozen=True, eq=False)
class CSRPattern:
    """Static CSR pattern of an `n × n` matrix assembled from element blocks.

    - `indptr (n+1,)`, `indices (nnz,)`: the CSR structure (sorted columns).
    - `entry_map (M,)`: CSR position of each flattened element entry, `nnz` for dropped ones.
    - `rows (nnz,)`: row of every stored entry (for transposes and VJPs).
    - `symmetric`: the pattern (not necessarily the values) is symmetric.

    Equal and hashed by content (a digest of `n`, `indptr`, `indices`, taken once): a pattern is a static
    argument of compiled programs, so two builds of the same mesh share them.
    """

    n: int
    indptr: np.ndarray
    indices: np.ndarray
    entry_map: np.ndarray
    rows: np.ndarray
    symmetric: bool
    digest: bytes = dataclasses.field(default=b"", repr=False)

    def __post_init__(self):
        if not self.digest:
            h = hashlib.sha1(np.int64(self.n).tobytes())
            h.update(np.ascontiguousarray(self.indptr, np.int64).tobytes())
            h.update(np.ascontiguousarray(self.indices, np.int64).tobytes())
            object.__setattr__(self, "digest", h.digest())

    def __hash__(self):
        return hash(self.digest)

    def __eq__(self, other):
        return isinstance(other, CSRPattern) and self.digest == other.digest

    @property
    def nnz(self) -> int:
        return int(self.indices.shape[0])


def build_pattern(rows: np.ndarray, cols: np.ndarray, n: int) -> CSRPattern:
    """Pattern and entry map for element entries at global `(rows, cols)`; negative indices are dropped."""
    rows = np.asarray(rows, np.int64).ravel()
    cols = np.asarray(cols, np.int64).ravel()
    ok = (rows >= 0) & (cols >= 0)
    keys = rows[ok] * n + cols[ok]
    uniq, inv = np.unique(keys, return_inverse=True)
    r, c = uniq // n, uniq % n
    indptr = np.zeros(n + 1, np.int64)
    np.add.at(indptr, r + 1, 1)
    indptr = np.cumsum(indptr)
    entry_map = np.full(rows.shape[0], uniq.shape[0], np.int64)
    entry_map[ok] = inv
    tkeys = c * n + r
    symmetric = bool(np.array_equal(np.sort(tkeys), uniq))
    return CSRPattern(n=n, indptr=indptr, indices=c.astype(np.int32), entry_map=entry_map, rows=r, symmetric=symmetric)


def to_scipy(data, pattern: CSRPattern) -> sp.csr_matrix:
    return sp.csr_matrix((np.asarray(data), pattern.indices, pattern.indptr), shape=(pattern.n, pattern.n))


class Factorization:
    """SuperLU factors of a CSR matrix; `solve(b)` solves `A x = b`, `solve(b, transpose=True)` `Aᵀ x = b`."""

    name = "superlu"

    def __init__(self, data, pattern: CSRPattern, *, symmetric_values: bool = True):
        # CSR(A) == CSC(Aᵀ): factor Aᵀ without a format conversion, solve with trans="T".
        at = sp.csc_matrix((np.asarray(data, float), pattern.indices, pattern.indptr), shape=(pattern.n, pattern.n))
        self._lu = spla.splu(
            at,
            permc_spec="MMD_AT_PLUS_A",
            # The shell tangent is diagonally dominant near a stable equilibrium (also the slightly
            # unsymmetric follower one): pivoting on the diagonal keeps the symmetric ordering's fill.
            diag_pivot_thresh=0.0 if symmetric_values else 0.01,
            options={"SymmetricMode": True},
        )

    def solve(self, b, transpose: bool = False):
        return self._lu.solve(np.asarray(b, float), trans="N" if transpose else "T")


def factorize(data, pattern: CSRPattern, *, symmetric_values: bool = True) -> Factorization:
    """Host SuperLU factorisation of the CSR matrix `(data, pattern)`."""
    return Factorization(data, pattern, symmetric_values=symmetric_values)


def _pardiso_solver(mtype: int):
    """A `pypardiso.PyPardisoSolver`. pypardiso looks for MKL's library afresh for every solver it makes (a
    recursive glob of the Python environment: 0.16 s here, against 0.05 ms for the rest), and a pool slot, a
    pattern or each load path makes its own; after the first, it is pointed at the library that one loaded
    through its documented override `PYPARDISO_MKL_RT` (unless the user set it), which worker processes inherit."""
    from pypardiso import PyPardisoSolver  # noqa: PLC0415  (optional: x86-64 wheels only)

    solver = PyPardisoSolver(mtype=mtype)
    os.environ.setdefault("PYPARDISO_MKL_RT", solver.libmkl._name)
    return solver


class PardisoFactorization:
    """MKL PARDISO (through `pypardiso`'s ctypes binding) on one pattern: real unsymmetric (`mtype=11`), or
    real symmetric indefinite (`mtype=-2`, Bunch–Kaufman pivoting) on the upper triangle with `symmetric=True`.

    The symbolic analysis (phase 11: METIS ordering, symbolic factorisation) is done once, with the first
    matrix (and again when MKL's thread count has changed since, e.g. inside `pardiso_threads`: every phase
    runs with its analysis's count); `refactor(data)` is the numeric factorisation only (phase 22),
    `solve(b, transpose)` phase 33 (`iparm[11] = 2`: `Aᵀ x = b` with the same factors). Measured on the default
    h = 1 follower tangent (7,281 dofs, one thread): analysis 0.10–0.19 s, numeric factorisation 0.14–0.17 s,
    SuperLU 0.26–0.43 s.
    The follower tangent takes the unsymmetric factorisation: a symmetric factor of its symmetric part is 2×
    cheaper, but refining it against the unsymmetric tangent gains only ~20× per sweep (benchmarks/README.md),
    which costs more solves than it saves. The conservative path's tangent *is* symmetric (to 2e-16, the
    round-off of its assembly): there the symmetric factorisation reads the upper triangle only, at 0.55× the
    unsymmetric numeric factorisation's time on the h = 1 fig3b tangent (0.065 against 0.117 s) and with the
    same residual (3e-14).
    """

    name = "pardiso"

    def __init__(self, pattern: CSRPattern, *, symmetric: bool = False, matching: bool = True):
        self.pattern, self.symmetric = pattern, bool(symmetric)
        self._s = _pardiso_solver(mtype=-2 if self.symmetric else 11)
        it = self._s.iparm
        it[0] = 1  # explicit iparm (iparm[0] = 0 would reset them all to defaults, transpose included)
        it[1] = 2  # METIS nested dissection
        it[9] = 13  # pivot perturbation 1e-13
        # scaling and weighted matching (the unsymmetric defaults; for the symmetric indefinite matrix its
        # symmetric variant) are computed from the values in the analysis, hence the analysis runs with the
        # first matrix (phase 12) and later ones reuse it (22)
        it[10] = it[12] = int(matching)
        if self.symmetric:  # the upper triangle, diagonal included (every diagonal entry is in the pattern)
            self._take = np.flatnonzero(np.asarray(pattern.indices) >= np.asarray(pattern.rows))
            counts = np.bincount(np.asarray(pattern.rows)[self._take], minlength=pattern.n)
            indptr, indices = np.concatenate([[0], np.cumsum(counts)]), np.asarray(pattern.indices)[self._take]
        else:
            self._take, indptr, indices = slice(None), pattern.indptr, pattern.indices
        self._a = sp.csr_matrix((np.zeros(len(indices)), indices, indptr), shape=(pattern.n,) * 2)
        self._analysed, self._perturbed, self._threads = False, None, 0

    def _call(self, phase, b, transpose=False):
        self._s.iparm[11] = 2 if transpose and not self.symmetric else 0
        self._s.set_phase(phase)
        # Every phase runs with the MKL thread count of the handle's analysis (this thread's own setting for
        # the call): PARDISO sizes its work for that count, and a factorisation with fewer threads than its
        # analysis crashes MKL (measured: analysis with 2, numeric factorisation with 1: segmentation fault).
        lib = self._s.libmkl
        previous = lib.MKL_Set_Num_Threads_Local(ctypes.c_int(self._threads))
        try:
            return self._s._call_pardiso(self._a, b)
        finally:
            lib.MKL_Set_Num_Threads_Local(ctypes.c_int(previous))

    def refactor(self, data):
        self._a.data[:] = np.asarray(data, float)[self._take]
        threads = int(self._s.libmkl.MKL_Get_Max_Threads())  # MKL's setting now (a `pardiso_threads` limit)
        if threads != self._threads:  # analysed with another count: analyse again with this one
            self._analysed, self._threads = False, threads
        self._call(22 if self._analysed else 12, np.zeros((self.pattern.n, 1)))
        self._analysed = True
        # A pivot PARDISO cannot use it replaces by ±1e-13·‖A‖ and carries on (`iparm[13]` counts them), so the
        # factors of a singular matrix give a finite, wrong solution (two equal rows: |x| ~ 1e20, ‖Ax − b‖ ~ 3e4‖b‖)
        # where SuperLU and LAPACK stop. Only then, each solve checks its residual (`_solved_or_nan`).
        # (a copy: `data` may be a view of an XLA buffer that is reused once the call returns)
        self._perturbed = to_scipy(np.array(data, float), self.pattern) if int(self._s.iparm[13]) > 0 else None
        return self

    def solve(self, b, transpose: bool = False):
        shape = np.shape(b)
        b = np.asfortranarray(np.asarray(b, float).reshape(self.pattern.n, -1))
        x = self._call(33, b, transpose).reshape(b.shape)
        if self._perturbed is not None:
            x = _solved_or_nan(self._perturbed.T if transpose else self._perturbed, x, b)
        return x.reshape(shape)


def _solved_or_nan(A, x, b, tol: float = 1e-6):
    """`x (n, k)`, each column NaN unless `‖A x − b‖∞ ≤ tol·‖b‖∞`. The residual relative to `b`, not to `‖A‖‖x‖`:
    the enormous `x` of a singular system makes the latter small. A backward-stable solve of a nonsingular system
    has `‖A x − b‖ ≲ κ ε ‖b‖`, so 1e-6 passes condition numbers up to ~1e9."""
    r = np.max(np.abs(A @ x - b), axis=0)
    ok = np.isfinite(r) & (r <= tol * np.max(np.abs(b), axis=0))
    return np.where(ok[None, :], x, np.nan)


class BandFactorization:
    """LAPACK's banded LU (`gbtrf` / `gbtrs` with partial pivoting, `rhjax.linalg.band`'s host wrappers) after a
    reverse Cuthill–McKee ordering of the pattern (its `BandLayout`), on one pattern.

    For matrices whose pattern has a small bandwidth once reordered (the `I/(hγ) − J` of the ROP system on a
    cell: half-bandwidth 23 of 572 unknowns at 286 compartments, 54 of 2,000 at 1,000), a band LU has no
    symbolic phase and no indirection: measured on those two matrices (2-vCPU EPYC, one thread) it factorises in
    0.19 / 2.4 ms and solves in 0.027 / 0.16 ms, against PARDISO's 2.3 / 9.2 ms and 0.39 / 0.46 ms and SuperLU's
    2.5 / 8.0 ms and 0.05 / 0.19 ms. Its cost grows as `n β²` (β ∝ √n on a 2-D mesh), so a wide band is
    PARDISO's (`rhjax.rop.solve.BAND_FLOPS_MAX`). The layout (ordering, bandwidths, where each CSR value goes in
    LAPACK's packed array) is made once per pattern, when the handle is made.
    """

    name = "banded"

    def __init__(self, pattern: CSRPattern):
        from .band import BandLayout  # noqa: PLC0415

        n = pattern.n
        layout = BandLayout.from_pattern(pattern.rows, pattern.indices, n)
        self.perm, self.kl, self.ku, self.ldab = layout.perm, layout.kl, layout.ku, layout.ldab
        self._flat = layout.places(pattern.rows, pattern.indices)  # each CSR value's place in the packed array
        self.flops = layout.flops  # `n·kl·(kl + ku)`: the cost of one factorisation in this ordering
        self.n = n
        self._lu = self._piv = None

    def refactor(self, data):
        from .band import host_band_factor  # noqa: PLC0415  (the one wrapper of LAPACK's band LU)

        buf = np.zeros(self.ldab * self.n)
        buf[self._flat] = np.asarray(data, float)
        lu, piv, info = host_band_factor(buf.reshape(self.n, self.ldab), self.kl, self.ku, overwrite=True)
        if info > 0:  # an exactly zero pivot: singular (the caller turns this into NaN)
            raise RuntimeError(f"banded LU: the matrix is singular (zero pivot at row {info})")
        self._lu, self._piv = lu, piv
        return self

    def solve(self, b, transpose: bool = False):
        from .band import host_band_solve  # noqa: PLC0415

        # a reordered copy (Fortran-ordered for a block `(n, k)`), which LAPACK then overwrites in place
        b = np.asarray(b, float)
        bp = b[self.perm] if b.ndim == 1 else np.asfortranarray(b.T[:, self.perm].T)
        y = host_band_solve(self._lu, self._piv, bp, self.kl, self.ku, int(transpose), overwrite=True)
        x = np.empty_like(y)
        x[self.perm] = y
        return x


def pardiso_available() -> bool:
    """MKL PARDISO importable (`pip install pypardiso`; x86-64)."""
    try:
        import pypardiso  # noqa: F401,PLC0415
    except Exception:  # noqa: BLE001  (missing wheel or MKL library: fall back to SuperLU)
        return False
    return True


_MKL_LOCK = threading.Lock()
_MKL_LIMITS: list[int] = []  # the limits of the `pardiso_threads` blocks running now (any thread)
_MKL_SAVED = [0]  # MKL's own setting before the first of them


@lru_cache(maxsize=1)
def _mkl_runtime():
    """pypardiso's MKL runtime library (ctypes), the one every `PyPardisoSolver` calls; None without PARDISO."""
    return _pardiso_solver(11).libmkl if pardiso_available() else None


@contextlib.contextmanager
def pardiso_threads(n: int):
    """At most `n` MKL threads for PARDISO's factorisations and solves while the block runs, in the whole process.

    For work that runs several host solves side by side (`rhjax.scan.batched` on several CPU devices: one slice
    of the batch per device, each in its own thread): MKL otherwise gives every solve all the cores, and its
    threads, spinning between calls, take the cores the other slices' programs are computing on. MKL's global
    setting, since the threads that run a program's host solves are XLA's. Blocks may nest and overlap (in any
    thread): the smallest limit holds, and MKL's own setting returns when the last one ends. A no-op without
    PARDISO.
    """
    lib = _mkl_runtime()
    if lib is None:
        yield
        return
    n = max(1, int(n))
    with _MKL_LOCK:
        if not _MKL_LIMITS:
            _MKL_SAVED[0] = int(lib.MKL_Get_Max_Threads())
        _MKL_LIMITS.append(n)
        lib.MKL_Set_Num_Threads(ctypes.c_int(min(_MKL_LIMITS)))
    try:
        yield
    finally:
        with _MKL_LOCK:
            _MKL_LIMITS.remove(n)
            lib.MKL_Set_Num_Threads(ctypes.c_int(min(_MKL_LIMITS) if _MKL_LIMITS else _MKL_SAVED[0]))


SOLVERS = ("pardiso", "superlu", "banded", "dense")
#: Largest system `solver="dense"` takes: its matrix is `n²` float64 (1.2 GB at this size) and its LU `n³`.
DENSE_MAX_N = 12_000


def resolve_solver(solver: str = "auto") -> str:
    """The direct solver that will run: `"auto"` is PARDISO where importable, else SuperLU (always works);
    `"banded"` (LAPACK's band LU, `BandFactorization`) and `"dense"` (the in-program LU of `_dense_solve`) only
    when asked for."""
    if solver == "auto":
        return "pardiso" if pardiso_available() else "superlu"
    if solver not in SOLVERS:
        raise ValueError(f"unknown sparse solver {solver!r}; choose 'auto', {', '.join(map(repr, SOLVERS))}")
    if solver == "pardiso" and not pardiso_available():
        raise ValueError("solver 'pardiso' needs pypardiso (pip install pypardiso; x86-64)")
    return solver


def _same(held, data) -> bool:
    """`held` (a slot's matrix values, or None) equals `data` exactly. An exact comparison, not a digest: a
    memory-bound compare with a cheap first look at the leading entries costs ~0.03 ms where a blake2b digest of
    the same 0.5 MB cost 0.56 ms (8,000 unknowns), and a Rosenbrock step asks six times."""
    # (`np.array_equal` costs ~4 µs of Python checks a call: twice that per look was 1/3 of a stage solve's overhead)
    return (held is not None and held.shape == data.shape
            and (held.size == 0 or (held[0] == data[0] and held[-1] == data[-1] and bool((held == data).all()))))


class _Slot:
    def __init__(self):
        self.factor, self.values, self.busy = None, None, False
        self.handles = {}  # per-pattern solver handles (PARDISO's analysis, the band layout), made once


class _FactorPool:
    """Factorisations kept between callbacks: keyed by (pattern, solver), each slot keeps a copy of the values
    of the matrix it holds.

    Why a cache: a callback is stateless, but (1) PARDISO's symbolic analysis belongs to the pattern and is
    reused by every Newton step's numeric factorisation, and (2) the adjoint's transposed solve reuses the
    forward's last factorisation (found by its values) instead of factorising again. Bounded:
    `slots` handles per pattern (one per concurrent batch member; the least recently used is refactored),
    `patterns` patterns (least recently used dropped). A slot is checked out while a thread uses it.
    """

    def __init__(self, slots: int, patterns: int = 4):
        self.slots, self.patterns = slots, patterns
        self._lock = threading.Lock()
        self._pools: OrderedDict = OrderedDict()
        self.counts = {"factorizations": 0, "refined_solves": 0}  # for tests and benchmarks

    def reserve(self, slots: int):
        """Keep at least `slots` factorisations per pattern (e.g. one per member of every chunk of a batch that
        runs at once, so that no stage evicts the factorisation the next stage of another member needs)."""
        with self._lock:
            self.slots = max(self.slots, int(slots))

    def count(self, key, k=1):
        with self._lock:
            self.counts[key] += k

    def _pool(self, key):
        pool = self._pools.get(key)
        if pool is None:
            pool = self._pools[key] = []
            while len(self._pools) > self.patterns:
                self._pools.popitem(last=False)
        self._pools.move_to_end(key)
        return pool

    def checkout(self, pattern, solver, values):
        """`(slot, hit)`: the free slot holding `values` (hit) or one to factorise into (LRU or new)."""
        with self._lock:
            pool = self._pool((pattern.digest, solver))  # by digest: bytes compare, no Python __hash__/__eq__ calls
            for i in range(len(pool) - 1, -1, -1):  # most recently used first: a step's later stages find it at once
                sl = pool[i]
                if not sl.busy and _same(sl.values, values):
                    pool.append(pool.pop(i))  # most recently used last
                    sl.busy = True
                    return sl, True
            free = [sl for sl in pool if not sl.busy]
            if free and len(pool) >= self.slots:
                sl = free[0]
                pool.remove(sl)
            else:
                sl = _Slot()
                if len(pool) >= self.slots:  # all busy: a temporary slot, not kept
                    sl.busy = True
                    return sl, False
            pool.append(sl)
            sl.busy = True
            return sl, False

    def has(self, pattern, solver, values) -> bool:
        with self._lock:
            return any(_same(sl.values, values) for sl in self._pools.get((pattern.digest, solver), ()))

    def release(self, sl):
        with self._lock:
            sl.busy = False

    def clear(self):
        with self._lock:
            self._pools.clear()


POOL = _FactorPool(slots=max(4, os.cpu_count() or 1))


def _factorize_into(sl, data, pattern, solver, symmetric):
    POOL.count("factorizations")
    if solver == "pardiso":
        # a singular matrix shows as a non-finite solution (`_solve_group`), not by a test solve here: that
        # cost one more solve per factorisation (105 of 585 host solves of a 1,000-compartment ROP run);
        # symmetric values (the conservative shell tangent) take the symmetric factorisation
        if ("pardiso", symmetric) not in sl.handles:
            sl.handles["pardiso", symmetric] = PardisoFactorization(pattern, symmetric=symmetric)
        sl.factor = sl.handles["pardiso", symmetric].refactor(data)
    elif solver == "banded":  # the layout is the pattern's: made once per slot, like PARDISO's analysis
        if "banded" not in sl.handles:
            sl.handles["banded"] = BandFactorization(pattern)
        sl.factor = sl.handles["banded"].refactor(data)
    else:
        sl.factor = Factorization(data, pattern, symmetric_values=symmetric)
    sl.values = np.array(data, float)  # a copy: the caller's buffer may be reused


def _refine(pattern, data, b, factor, transpose, tol=1e-13, sweeps=12):
    """Solve with the matrix `data` by iterative refinement on the factors of a nearby matrix; None when the
    sweeps do not contract (then the caller factorises `data` itself)."""
    A = to_scipy(data, pattern)
    A = A.T if transpose else A
    x = factor.solve(b, transpose=transpose)
    bn, prev = np.linalg.norm(b), np.inf
    for _ in range(sweeps):
        r = b - A @ x
        rn = np.linalg.norm(r)
        if rn <= tol * bn:
            return x
        if not np.isfinite(rn) or rn > 0.5 * prev:
            return None
        prev = rn
        x = x + factor.solve(r, transpose=transpose)
    return None


def _solve_group(pattern, solver, transpose, mat, sym, rhs, near):
    """Solutions for the right-hand sides `rhs (k, n)` that share the matrix `mat` (module docstring)."""
    if near is not None and np.any(near):
        if POOL.has(pattern, solver, near):
            sl, hit = POOL.checkout(pattern, solver, near)
            try:
                if hit:
                    xs = [_refine(pattern, mat, r, sl.factor, transpose) for r in rhs]
                    if all(x is not None for x in xs):
                        POOL.count("refined_solves", len(xs))
                        return np.stack(xs)
            finally:
                POOL.release(sl)
    sl, hit = POOL.checkout(pattern, solver, mat)
    try:
        if not hit:
            try:
                _factorize_into(sl, mat, pattern, solver, sym)
            except Exception as err:  # a singular matrix gives NaN (the Newton's failure flag)
                sl.values = None
                if not isinstance(err, RuntimeError) and type(err).__name__ != "PyPardisoError":
                    raise
                return np.full_like(rhs, np.nan)
        # one call for every right-hand side (LAPACK, PARDISO and SuperLU all take a block `(n, k)`): a Python
        # loop and `np.stack` cost ~3 µs more per call than LAPACK's own 0.015 ms band solve of a fig2a ROP stage
        x = sl.factor.solve(rhs[0] if len(rhs) == 1 else rhs.T, transpose=transpose).T.reshape(rhs.shape)
        if not hit and not np.all(np.isfinite(x)):  # singular: NaN out, and these factors are not kept
            sl.values = None
            return np.full_like(rhs, np.nan)
        return x
    finally:
        POOL.release(sl)


def _host_solve(pattern, transpose, solver, data, b, where, symmetric, near):
    """Solve every (matrix, right-hand side) pair of the broadcast leading axes; one factorisation per
    distinct matrix (in parallel threads: both solvers release the GIL), none for pairs with `where` False
    (their solution is 0). A singular matrix gives NaN."""
    data, b, where = np.asarray(data, float), np.asarray(b, float), np.asarray(where, bool)
    if data.ndim == 1 and b.ndim == 1 and near is None:  # one system (e.g. each stage of a Rosenbrock step)
        if not where:
            return np.zeros_like(b)
        return _solve_group(pattern, solver, transpose, data, bool(symmetric), b[None], None)[0]
    lead = np.broadcast_shapes(data.shape[:-1], b.shape[:-1], where.shape)
    mats = data.reshape(-1, data.shape[-1])
    which = np.broadcast_to(np.arange(mats.shape[0]).reshape(data.shape[:-1]), lead).ravel()
    rhs = np.broadcast_to(b, lead + b.shape[-1:]).reshape(-1, b.shape[-1])
    active = np.broadcast_to(where, lead).ravel()
    sym = np.broadcast_to(np.asarray(symmetric, bool), lead).ravel()
    nears = None
    if near is not None:
        near = np.asarray(near, float)
        nears = np.broadcast_to(near, lead + near.shape[-1:]).reshape(-1, near.shape[-1])
    out = np.zeros_like(rhs)
    groups = [np.flatnonzero((which == m) & active) for m in np.unique(which[active])]

    def run(members):
        i0 = members[0]
        out[members] = _solve_group(pattern, solver, transpose, mats[which[i0]], bool(sym[i0]), rhs[members],
                                    None if nears is None else nears[i0])

    if len(groups) > 1:
        with ThreadPoolExecutor(max_workers=min(len(groups), POOL.slots)) as ex:
            list(ex.map(run, groups))
    else:
        for g in groups:
            run(g)
    return out.reshape(lead + b.shape[-1:])


def solve(pattern: CSRPattern, data, b, *, transpose: bool = False, symmetric=False, where=True,
          solver: str = "auto", near=None):
    """Solve `A x = b` (or `Aᵀ x = b`) for the CSR matrix `A = (data, pattern)` inside `jit` (not differentiable).

    **Main arguments:** `pattern` (static), `data (..., nnz)`, `b (..., n)`; under `vmap` either may be batched.

    **Other arguments:**

    - `transpose`: solve with `Aᵀ` (static).
    - `symmetric`: bool, may be traced: the values are symmetric — PARDISO then factorises the upper triangle
      only (symmetric indefinite), SuperLU pivots on the diagonal only. Pass it only for a matrix that is.
    - `where`: bool (broadcast against the leading axes): systems with False are skipped and return 0.
    - `solver`: `"auto"` (PARDISO where importable, else SuperLU), `"pardiso"`, `"superlu"` or `"banded"`
      (LAPACK's band LU after an RCM ordering: narrow-band systems) — the host solvers, through the one custom
      call (or callback) — or `"dense"`: the matrix scattered into a
      dense `(n, n)` array and LU-factorised *in the program* (static; `resolve_solver`). The dense solve costs
      `n³` per matrix and is meant for small systems (≲ 1,000 unknowns on a CPU, more on an accelerator): it
      leaves nothing to the host, so it runs wherever JAX runs (a GPU, where the host solve would be a
      `pure_callback` with its copies and a program the persistent cache does not keep). It factorises every
      matrix it is given (no pool; `where` only zeroes the result) and takes `n ≤ DENSE_MAX_N`.
    - `near`: values `(..., nnz)` of a nearby matrix on the same pattern (e.g. the last factorised Newton
      tangent): if its factorisation is still kept, `A` is solved by iterative refinement on it instead of
      being factorised (falling back to a factorisation when the refinement does not contract). Ignored by
      `"dense"`.
    """
    solver = resolve_solver(solver)
    if solver == "dense":
        return _dense_solve(pattern, data, b, bool(transpose), jnp.asarray(where, bool))
    args = (jnp.asarray(data, jnp.float64), jnp.asarray(b, jnp.float64), jnp.asarray(where, jnp.int8),
            jnp.asarray(symmetric, jnp.int8)) + (() if near is None else (jnp.asarray(near, jnp.float64),))
    callback = partial(_callback_solve, pattern, bool(transpose), solver)
    if _CUSTOM_CALL is None:  # ctypes could not make the entry point: the plain callback everywhere
        x = callback(*args)
    else:
        x = jax.lax.platform_dependent(*args, cpu=partial(_custom_call_solve, pattern, bool(transpose), solver),
                                       default=callback)
    return x.astype(b.dtype)


def _lead(data, b, where):
    return tuple(np.broadcast_shapes(tuple(data.shape[:-1]), tuple(b.shape[:-1]), tuple(where.shape)))


def _callback_solve(pattern, transpose, solver, data, b, where, symmetric, near=None):
    """`_host_solve` through `jax.pure_callback` (any platform; its program is never in the persistent cache)."""
    shape = jax.ShapeDtypeStruct(_lead(data, b, where) + (pattern.n,), jnp.float64)
    fn = partial(_host_solve, pattern, transpose, solver)
    if near is None:
        return jax.pure_callback(lambda *a: fn(*a, None), shape, data, b, where, symmetric, vmap_method="expand_dims")
    return jax.pure_callback(fn, shape, data, b, where, symmetric, near, vmap_method="expand_dims")


_CUSTOM_CALL_TARGET = "rhjax_sparse_solve"
_log = logging.getLogger(__name__)


class _XlaBuffer:
    """A numpy view of an XLA buffer through the array interface (valid during the call only: the host routine
    copies what it keeps); 4× cheaper than `np.ctypeslib.as_array`."""

    def __init__(self, ptr, shape, typestr):
        self.__array_interface__ = {"data": (ptr or 0, False), "shape": shape, "typestr": typestr, "version": 3}


@lru_cache(maxsize=256)
def _call_config(opaque: bytes):
    """The custom call's JSON (its pattern, transpose, solver and buffer shapes), parsed once per program."""
    cfg = json.loads(opaque)
    return (cfg["pattern"], bool(cfg["transpose"]), cfg["solver"], tuple(cfg["out"]),
            tuple((tuple(shape), "<f8" if code == "f8" else "|i1") for shape, code in cfg["inputs"]))


_VIEWS: dict = {}
_VIEWS_MAX = 4096


def _buffer_views(out, ins, out_shape, inputs):
    """numpy views of a call's output and input buffers, kept by their addresses and shapes: inside a compiled loop
    XLA hands a call the same buffers at every iteration, and making five views cost ~4 µs of a 0.04 ms ROP stage
    solve. A view owns nothing (an address, a shape, a dtype), so a kept one is the same as a new one."""
    addresses = (out,) + tuple(ins[i] for i in range(len(inputs)))
    key = (addresses, out_shape, inputs)
    views = _VIEWS.get(key)
    if views is None:
        if len(_VIEWS) >= _VIEWS_MAX:  # bounded: programs come and go
            _VIEWS.clear()
        views = _VIEWS[key] = (np.asarray(_XlaBuffer(out, out_shape, "<f8")),
                               *(np.asarray(_XlaBuffer(a, shape, typestr))
                                 for a, (shape, typestr) in zip(addresses[1:], inputs)))
    return views


def _custom_call_entry(out, ins, opaque, opaque_len, status):
    """The C entry point XLA calls (custom-call API "status returning, unified": out, inputs, opaque, status).
    The opaque string is the call's JSON: the pattern's digest, transpose, solver and every buffer's shape.
    No Python exception may leave a ctypes callback: a failure gives NaN (the Newton's failure flag) and is
    logged; a Ctrl-C is passed on to the main thread (`_interrupt_main_later`)."""
    x = None
    try:
        key, transpose, solver, out_shape, inputs = _call_config(ctypes.string_at(opaque, opaque_len))
        x, *arrays = _buffer_views(out, ins, out_shape, inputs)
        pattern = _find_pattern(key)
        if pattern is None:
            raise RuntimeError(f"sparse pattern {key[:12]}… is not alive in this process: build the mesh "
                               "(the model) before calling a program compiled for it")
        data, b, where, sym = arrays[:4]
        x[...] = _host_solve(pattern, transpose, solver, data, b, where.astype(bool), sym.astype(bool),
                             arrays[4] if len(arrays) > 4 else None)
    except BaseException as err:  # noqa: BLE001  (see the docstring)
        if x is not None:
            x[...] = np.nan
        if isinstance(err, KeyboardInterrupt):
            threading.Thread(target=_interrupt_main_later, daemon=True).start()
        else:
            _log.error("rhjax sparse solve failed inside the compiled program", exc_info=True)


def _interrupt_main_later(delay: float = 0.01):
    """Raise the Ctrl-C caught inside a custom call again in the main thread, once the call has returned: a
    signal handler runs at the main thread's next Python instruction, which (when XLA ran the call on the main
    thread) would still be inside the call, where ctypes would swallow it. If it lands in a later call of the
    same program, that call returns NaN (the solve fails fast) and passes it on again."""
    time.sleep(delay)
    _thread.interrupt_main()


def _register_custom_call():
    """The ctypes entry point registered as an XLA CPU custom-call target; None where that is not possible."""
    try:
        proto = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(ctypes.c_void_p), ctypes.c_char_p,
                                 ctypes.c_size_t, ctypes.c_void_p)
        entry = proto(_custom_call_entry)
        new_capsule = ctypes.pythonapi.PyCapsule_New
        new_capsule.restype = ctypes.py_object
        new_capsule.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p]
        capsule = new_capsule(ctypes.cast(entry, ctypes.c_void_p).value, b"xla._CUSTOM_CALL_TARGET", None)
        jax.ffi.register_ffi_target(_CUSTOM_CALL_TARGET, capsule, platform="cpu", api_version=0)
    except Exception:  # noqa: BLE001  (an unusual Python or jaxlib: the pure_callback still works)
        _log.warning("rhjax: the sparse solve's custom call could not be registered; using jax.pure_callback",
                     exc_info=True)
        return None
    return entry  # kept alive for as long as the module: XLA holds only its address


_CUSTOM_CALL = _register_custom_call()


def _custom_call_solve(pattern, transpose, solver, *args):
    """`_host_solve` as the custom call (CPU): the shapes go into the call's opaque string, so batching is a
    `custom_vmap` rule that makes the batch axes explicit (the same `expand_dims` semantics as the callback)."""
    _register_pattern(pattern)  # how the call finds it when it runs (`_PATTERNS`)

    @jax.custom_batching.custom_vmap
    def call(*args):
        out = jax.ShapeDtypeStruct(_lead(args[0], args[1], args[2]) + (pattern.n,), jnp.float64)
        cfg = json.dumps({"pattern": pattern.digest.hex(), "transpose": transpose, "solver": solver,
                          "out": list(out.shape),
                          "inputs": [[list(a.shape), "i1" if a.dtype == jnp.int8 else "f8"] for a in args]})
        return jax.ffi.ffi_call(_CUSTOM_CALL_TARGET, out, custom_call_api_version=3, legacy_backend_config=cfg,
                                has_side_effect=False)(*args)

    @call.def_vmap
    def _batched(axis_size, in_batched, *args):
        return call(*(a if batched else a[None] for a, batched in zip(args, in_batched))), True

    return call(*args)


def check_dense_size(n: int, *, what: str = "systems", unit: str = "unknowns") -> None:
    """`solver="dense"` holds an `n × n` matrix: refuse `n > DENSE_MAX_N` (`ParameterError`; callers check it on
    the host before tracing, `_dense_solve` again while tracing)."""
    if n > DENSE_MAX_N:
        raise ParameterError(f"parameter 'solver' = 'dense' takes {what} of at most {DENSE_MAX_N} {unit} (an n² "
                             f"matrix and an n³ factorisation), this one has {n}: use 'auto' or a coarser mesh")


def _dense_solve(pattern: CSRPattern, data, b, transpose: bool, where):
    """`solve(solver="dense")`: LU with partial pivoting of the densified matrix, in the program. One
    factorisation per distinct matrix: an unbatched matrix under a batched right-hand side (the rows of a
    `jacrev`, an explicit `(k, n)` block) is factorised once."""
    n = pattern.n
    check_dense_size(n)
    rows, cols = jnp.asarray(pattern.rows), jnp.asarray(pattern.indices)

    def one(d, rhs):  # d (nnz,), rhs (k, n)
        A = jnp.zeros((n, n), d.dtype).at[rows, cols].set(d)
        return lu_solve(lu_factor(A), rhs.T, trans=1 if transpose else 0).T

    lead = jnp.broadcast_shapes(data.shape[:-1], b.shape[:-1], where.shape)  # as the host solve's
    if data.ndim == 1:
        x = one(data, b.reshape(-1, n)).reshape(b.shape)
    else:
        k = int(np.prod(lead, dtype=int))
        x = jax.vmap(lambda d, r: one(d, r[None])[0])(
            jnp.broadcast_to(data, lead + data.shape[-1:]).reshape(k, -1),
            jnp.broadcast_to(b, lead + (n,)).reshape(k, n)).reshape(lead + (n,))
    x = jnp.broadcast_to(x, lead + (n,))
    return jnp.where(jnp.broadcast_to(where, lead)[..., None], x, 0.0)


@partial(jax.custom_vjp, nondiff_argnums=(0, 1, 2))
def _sparse_solve(pattern, transpose, symmetric, data, b):
    return solve(pattern, data, b, transpose=transpose, symmetric=symmetric)


def _solve_fwd(pattern, transpose, symmetric, data, b):
    x = solve(pattern, data, b, transpose=transpose, symmetric=symmetric)
    return x, (data, x)


def _solve_bwd(pattern, transpose, symmetric, res, xbar):
    data, x = res
    bbar = solve(pattern, data, xbar, transpose=not transpose, symmetric=symmetric)
    rows, cols = jnp.asarray(pattern.rows), jnp.asarray(pattern.indices)
    # A x = b: Ā = −b̄ xᵀ; Aᵀ x = b: Ā = −x b̄ᵀ (on the stored entries only).
    left, right = (x, bbar) if transpose else (bbar, x)
    dbar = -jnp.take(left, rows, axis=-1) * jnp.take(right, cols, axis=-1)
    if dbar.ndim > data.ndim:  # several right-hand sides share one matrix
        dbar = dbar.reshape(-1, dbar.shape[-1]).sum(axis=0)
    return dbar, bbar


_sparse_solve.defvjp(_solve_fwd, _solve_bwd)


def sparse_solve(pattern: CSRPattern, data, b, *, transpose: bool = False, symmetric: bool = False):
    """`solve` with a reverse-mode rule: `b̄ = A⁻ᵀ x̄` (one transposed solve, one factorisation for all
    right-hand sides) and `Ā_ij = −b̄_i x_j` on the stored entries. `b (k, n)` solves k right-hand sides."""
    return _sparse_solve(pattern, bool(transpose), bool(symmetric), data, b)
