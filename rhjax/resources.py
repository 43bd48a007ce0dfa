"""Cost known before it is paid: memory and time of a scene or a scan estimated from its size, checked against
the machine before anything is built.

**Memory.** ROP with RK4 (and the other dense paths; the ROP half of a coupled scene, whose Newton is dense):
the dense operators of `N` compartments — the auxin matrix, the densified Laplacian and its LU (`3 N²` float64)
— and the dense `2N × 2N` Jacobian of the stability check with `numpy.linalg.eigvals`' copy and workspace
(`3 (2N)²`). ROP with Rodas4 (the scenes' default) builds no `2N × 2N` matrix: its steps factorise on the
Jacobian's pattern (a band LU while the band is narrow, `rhjax.rop.solve.BAND_FLOPS_MAX` — LAPACK's on the host,
`(3β + 1)·2N` values, or `BandedLU` in the program, `⌈2N/β⌉` blocks of `β × β`, `3·2N·β` values; the host
sparse LU from there on, whose fill is below that band: SuperLU 0.90 M entries at
N = 4000 against 2.7 M) and its stability check is Arnoldi on a sparse LU. `rop_rodas4_storage` counts
`ROP_BAND_COPIES` copies of the band with `β = ROP_BANDWIDTH √N` (reverse Cuthill–McKee on the cell meshes:
β = 23, 54, 73, 111 at N = 286, 1000, 2000, 4000, i.e. 1.36–1.76 √N). What stays dense is the auxin:
`auxin_equilibrium` densifies the Laplacian and solves by a dense LU, `ROP_AUXIN_MATRICES["direct"]` = 4 `N × N`
float64 alive at once (measured +434 MB, 3.4 N², at N = 4000); `auxin_method="time"` 6 (the same plus
`eigvals`' copy and workspace; counted, not measured); none for constant auxin (fig2b–d). Peak resident memory
of `run_scene` in a fresh process, compiled cold (`python benchmarks/rop_memory.py`, 2-core machine, PARDISO),
against the dense estimate this replaced and this one (MB):

    scene   N      measured   dense (old)   Rodas4 (new)
    fig2a   286      548         760           754
    fig2a   1000     569         870           793
    fig2a   2000     760        1230           909
    fig2a   4000     767        2670          1349
    fig2c   286      531         760           752
    fig2c   1000     533         870           761
    fig2c   2000     531        1230           781
    fig2c   4000     566        2670           837

The runtime and its compiles (`BASE_MEMORY`) dominate up to a few thousand compartments; at the largest cell
the scenes allow (20,000) fig2a needs about 14.5 GB (12.8 GB of it the dense auxin), fig2c 1.7 GB, against
48.8 GB densely, so on a 16 or 24 GiB machine no Rodas4 ROP scene in range is refused any more unless
`auxin_method="time"` (20.9 GB at 20,000).

Wall: free dofs from the mesh size (below), the tangent in CSR with `CSR_NNZ_PER_ROW` entries per row (measured:
774k entries at 7281 dofs, benchmarks/README.md §2), its sparse LU with `LU_FILL` × that many entries (value +
index: 12 bytes each), and `ELEMENT_COPIES` arrays of one `36 × 36` float64 element tangent per triangle (12-node
stencil, 3 dofs each; the copies are autodiff intermediates and element data), plus `BASE_MEMORY` for the runtime.
`ELEMENT_COPIES` and `BASE_MEMORY` are calibrated to the peak resident memory measured here (`/usr/bin/time -v rhjax
run uniform --set h=H --no-figure`: 942 MB at h = 2, 2343 dofs; 1345 MB at h = 1, 7281 dofs: 82 kB per dof). Refused
(`ResourceError`) when the sum exceeds the available memory.

**Time.** Measured on the project's 2-core machine (benchmarks/README.md): RK4 `ROP_SECONDS_PER_STEP` per step at
286 compartments (34 200 steps in 6.9 s, §1b), scaling with `N`; the default step shrinks as `1/N` (the diffusion
limit) and a run reaches its steady state at about `ROP_T_EQUILIBRIUM` s of simulated time (fig2a: 1675 s, §1b); the
dense stability check `ROP_EIG_SECONDS` at 286 compartments, scaling as `N³`. Rodas4 (the scenes' default): 0.1–0.2
s at 286 compartments, t ∝ N^1.3 up to 4000 (§1c scaling: banded LU below 1,000 compartments, the host sparse LU
from there), plus `ROP_COMPILE_SECONDS`. Both add the cell mesh (`rop_mesh_seconds`: 200 Lloyd sweeps, N^1.15,
3.2 s at 286 compartments and 46 s at 3000 — at large N more than the solve; once per mesh in `scenes_cost`). Wall: `SHELL_SECONDS_PER_DOF_STEP` per free dof and Newton step (0.98 s for
5 steps at 7281 dofs, §2b, rounded up), `SHELL_NEWTON_STEPS` steps a solve, plus the compile (`COMPILE_SECONDS`:
forward 6 s, gradient 16 s at h = 1, §2b). Warned above `WARN_SECONDS`.

Free dofs of a wall mesh: `rhjax.mesh.wall.patch_free_dofs` / `rect_free_dofs`, from the mesh's arguments without
meshing: `FREE_DOFS_PER_SIZE_INTEGRAL` × ∫ dA / s(x)² of the mesh's target edge length (far field h, h/grading on
the outline and the circles, growing with slope 1/2, the patch annulus at h/grading throughout). An upper bound
of the real count, within 1.3× above 10,000 dofs (338 meshes measured; at the default h = 1, grading 4: 8,413 for
7,281). The formula it replaces, `4161 (size/20)² / h² + 3120 (size/20)(grading/4) / h`, fitted at grading 4 only,
was linear in grading where the annulus grows as grading²: 43,161 for the 408,585 dofs of `patch_mesh(h=1,
grading=50)`, 94,644 for the 1,492,098 of h = 0.5, so the memory check let a 116 GB solve start.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import sys

from .errors import ParameterError, ResourceError, check_bool, check_call, check_choice, check_int, check_real

CSR_NNZ_PER_ROW = 106
LU_FILL = 5.5
ELEMENT_COPIES = 10
BASE_MEMORY = 0.75e9
ROP_SECONDS_PER_STEP = 2.0e-4
ROP_REFERENCE_N = 286
ROP_REFERENCE_DT = 0.05
ROP_T_EQUILIBRIUM = 2000.0
ROP_EIG_SECONDS = 0.4
ROP_RODAS4_SECONDS = 0.2
ROP_RODAS4_EXPONENT = 1.3
ROP_COMPILE_SECONDS = 5.0
ROP_BANDWIDTH = 1.8
# Building the cell mesh (`cell_mesh`: 200 Lloyd sweeps of a centroidal Voronoi tessellation), measured on the
# 2-core box (2026-12-18, idle): 3.2 / 12.7 / 29.5 / 45.9 s at 286 / 1000 / 2000 / 3000 compartments, N^1.13.
ROP_MESH_SECONDS = 3.3
ROP_MESH_EXPONENT = 1.15
ROP_BAND_COPIES = 4
ROP_AUXIN_MATRICES = {"direct": 4, "time": 6, "constant": 0}
SHELL_SECONDS_PER_DOF_STEP = 3.0e-5
# solver="dense": the matrix, its LU and a scatter buffer; one LU per Newton step, chord steps included (no pool);
# 834 dofs, 8 steps: 0.58-0.66 s a solve on the 2-core box (benchmarks/results/first_result_quick.json) ≈ 5 GFLOP/s
DENSE_COPIES = 3
DENSE_FACTORISATIONS = 8
DENSE_FLOPS = 5.0e9
SHELL_NEWTON_STEPS = 6
# A strongly graded wall mesh needs the load continuation: `rhjax run ... --json` newton_iterations / load_steps on
# the 2-core box (2026-12-25): 8 / 1 at grading 4 and 6 (uniform, h = 1), 9 / 1 at 2 (fig3a), but 54-56 / 6 at
# grading 10 (uniform and fig3a, h = 1; uniform h = 2 at 20) and 63 / 10 at 25 (fig3a, 54,312 dofs, 59.9 s): ten
# times SHELL_NEWTON_STEPS, which had fig3a at grading 50 estimated at 41 s and running past 280 s. The seconds per
# dof and Newton step there (1.75-2.2e-5 from 24,639 to 54,312 dofs) stay below SHELL_SECONDS_PER_DOF_STEP: linear in
# the dofs, the exponent holds; the step count was what was missing.
SHELL_CONTINUATION_GRADING = 6.0
SHELL_CONTINUATION_NEWTON_STEPS = 65
COMPILE_SECONDS = 20.0
WARN_SECONDS = 180.0


class CostWarning(UserWarning):
    """A run is estimated to take longer than `WARN_SECONDS`."""


@dataclasses.dataclass(frozen=True)
class Cost:
    """Estimated peak memory (bytes) and wall time (s) of a run, and what they were estimated from."""

    memory: float
    seconds: float
    basis: str

    def __post_init__(self):
        # a NaN memory compares False with the memory available, so check_cost let it through; checked here, every
        # cost that reaches check_cost or progress is finite
        check_real("memory", self.memory, 0.0)
        check_real("seconds", self.seconds, 0.0)
        if not isinstance(self.basis, str):
            raise ParameterError(f"parameter 'basis' = {self.basis!r}: must be a string (what the cost was estimated "
                                 "from)")

    def __add__(self, other: "Cost") -> "Cost":
        # the two halves of a coupled scene run one after the other, on one runtime
        return Cost(max(self.memory, other.memory), self.seconds + other.seconds, f"{self.basis}; {other.basis}")


def _gb(b: float) -> str:
    return f"{b / 1e9:.3g} GB"


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.3g} h"


def rop_cost(n: int, dt: float = 0.0, t_max: float = 2e5, solver: str = "rk4", auxin: str = "direct") -> Cost:
    """Cost of one ROP solve on `n` compartments: RK4 with step `dt` (0: automatic), or `solver="rodas4"`
    (adaptive steps: `ROP_RODAS4_SECONDS (n/286)^ROP_RODAS4_EXPONENT` plus its compile); the other solvers of
    `rhjax.rop.solve.SOLVERS` are costed as RK4. `auxin`: how the auxin field is found (`"direct"`: one dense
    solve, `"time"`: dense RK4 with a dense eigenvalue bound, `"constant"`: none); it counts only for Rodas4, whose
    own storage is sparse (module docstring). Bad arguments: `ParameterError`."""
    # n = -5 made complex seconds (a fractional power of a negative) and n = 0 a ZeroDivisionError; an unknown
    # auxin method was a KeyError
    n = check_int("n", n, 1)
    dt = check_real("dt", dt, 0.0)
    t_max = check_real("t_max", t_max, 0.0, lo_open=True)
    if not isinstance(solver, str):  # the names are the scene's and solve_rop's to check (rhjax.scenes.cost)
        raise ParameterError(f"parameter 'solver' = {solver!r}: must be a solver name")
    check_choice("auxin", auxin, ROP_AUXIN_MATRICES)
    if solver == "rodas4":
        memory = BASE_MEMORY + rop_rodas4_storage(n) + 8.0 * ROP_AUXIN_MATRICES[auxin] * n**2
        seconds = (rop_mesh_seconds(n) + ROP_COMPILE_SECONDS
                   + ROP_RODAS4_SECONDS * (n / ROP_REFERENCE_N) ** ROP_RODAS4_EXPONENT)
        dense = f", dense auxin ({auxin})" if ROP_AUXIN_MATRICES[auxin] else ""
        return Cost(memory, seconds, f"{n} compartments, Rodas4{dense}")
    memory = BASE_MEMORY + 8.0 * (3 * n**2 + 3 * (2 * n) ** 2)
    dt_auto = ROP_REFERENCE_DT * ROP_REFERENCE_N / n
    steps = min(t_max, ROP_T_EQUILIBRIUM) / (dt if dt > 0 else dt_auto)
    seconds = (rop_mesh_seconds(n) + steps * ROP_SECONDS_PER_STEP * max(1.0, n / ROP_REFERENCE_N)
               + ROP_EIG_SECONDS * (n / ROP_REFERENCE_N) ** 3)
    return Cost(memory, seconds, f"{n} compartments, ~{steps:.3g} RK4 steps of dt = {dt if dt > 0 else dt_auto:.3g} s")


def rop_mesh_seconds(n: int) -> float:
    """Seconds to build the cell mesh of `n` compartments (`ROP_MESH_SECONDS (n/286)^ROP_MESH_EXPONENT`): at
    4,000 compartments about a minute, more than the Rodas4 solve; built once per process and mesh."""
    n = check_int("n", n, 1)
    return ROP_MESH_SECONDS * (n / ROP_REFERENCE_N) ** ROP_MESH_EXPONENT


def rop_rodas4_storage(n: int) -> float:
    """Bytes of the Rodas4 path's own storage on `n` compartments beyond `BASE_MEMORY`: `ROP_BAND_COPIES` float64
    copies of the block-tridiagonal band `3 (2n) β` with half-bandwidth `β = ROP_BANDWIDTH √n` (module
    docstring; it also bounds the sparse LU's fill and the Arnoldi check's sparse LU)."""
    n = check_int("n", n, 1)
    beta = ROP_BANDWIDTH * math.sqrt(n)
    return 8.0 * ROP_BAND_COPIES * 3 * (2 * n) * beta


def shell_cost(dofs: int, solves: int = 1, batch: int = 1, solver: str = "auto", grading: float | None = None) -> Cost:
    """Cost of `solves` wall solves of `dofs` free dofs, `batch` of them held in memory at once (a scan batch).
    `solver="dense"` (the in-program LU) adds `DENSE_COPIES` `n × n` float64 arrays per member and
    `DENSE_FACTORISATIONS` LUs of `2n³/3` flops at `DENSE_FLOPS` per solve. `solver`: `"auto"` or one of
    `rhjax.linalg.sparse.SOLVERS`. `grading`: the mesh's; above `SHELL_CONTINUATION_GRADING` a solve is costed at
    `SHELL_CONTINUATION_NEWTON_STEPS` Newton steps (the load continuation; one LU each with `"dense"`). Bad
    arguments: `ParameterError` (a NaN `dofs` made a NaN memory, which the memory check let through)."""
    from .linalg.sparse import SOLVERS  # noqa: PLC0415 - the wall's solvers; not imported by a ROP run

    dofs = check_int("dofs", dofs, 1)
    solves = check_int("solves", solves, 1)
    batch = check_int("batch", batch, 1)
    check_choice("solver", solver, ("auto", *SOLVERS))
    continuation = grading is not None and check_real("grading", grading, 1.0) > SHELL_CONTINUATION_GRADING
    steps = SHELL_CONTINUATION_NEWTON_STEPS if continuation else SHELL_NEWTON_STEPS
    nnz = CSR_NNZ_PER_ROW * dofs
    triangles = 2 * dofs / 3
    memory = BASE_MEMORY + batch * (12.0 * nnz * (1 + LU_FILL) + ELEMENT_COPIES * 8.0 * 36**2 * triangles)
    seconds = COMPILE_SECONDS + solves * steps * dofs * SHELL_SECONDS_PER_DOF_STEP
    dense = ""
    if solver == "dense":
        memory += batch * DENSE_COPIES * 8.0 * dofs**2
        factorisations = SHELL_CONTINUATION_NEWTON_STEPS if continuation else DENSE_FACTORISATIONS
        seconds += solves * factorisations * (2.0 / 3.0) * dofs**3 / DENSE_FLOPS
        dense = ", dense LU"
    at_once = f", {batch} at once" if batch > 1 else ""
    graded = f", ~{steps} Newton steps (load continuation at grading {grading:g})" if continuation else ""
    return Cost(memory, seconds,
                f"{dofs:,} free wall dofs, {nnz:.3g} tangent entries, {solves} solve(s){at_once}{dense}{graded}")


def usable_cores() -> list[int]:
    """The CPU cores this process may run on: its affinity (Linux), else `0 … os.cpu_count() − 1`."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def available_memory() -> float:
    """Bytes of memory available now: `MemAvailable` of /proc/meminfo, else free physical pages (`os.sysconf`)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return math.inf


def check_cost(what: str, cost: Cost, warn=None, hint: str = "use a coarser mesh or fewer compartments") -> Cost:
    """Refuse `cost` (`ResourceError`) when it needs more memory than is available; call `warn(message)` when it
    is estimated above `WARN_SECONDS` (default: `warnings.warn(message, CostWarning)`)."""
    if not isinstance(cost, Cost):
        check_call("check_cost", cost=(cost, Cost))
    avail = available_memory()
    if cost.memory > avail:
        raise ResourceError(f"{what} needs about {_gb(cost.memory)} of memory ({cost.basis}), more than the "
                            f"{_gb(avail)} available: {hint}")
    if cost.seconds > WARN_SECONDS:
        message = (f"{what} is estimated to take about {_duration(cost.seconds)} ({cost.basis}; "
                   f"{_gb(cost.memory)} of memory)")
        if warn is None:
            import warnings

            warnings.warn(message, CostWarning, stacklevel=3)
        else:
            warn(message)
    return cost


@contextlib.contextmanager
def progress(seconds: float, desc: str, enabled: bool = True, minimum: float = 10.0):
    """A tqdm bar on stderr over the estimated `seconds` of a run that reports no progress of its own (one
    compiled solve): elapsed time against the estimate, so a long run is told from a hang. Off when not
    `enabled` (`--json`) or for runs estimated under `minimum` seconds. `seconds` must be a finite estimate (a
    `Cost` is): NaN failed in `round` and inf overflowed it, after the run had been started."""
    seconds = check_real("seconds", seconds, 0.0)
    minimum = check_real("minimum", minimum, 0.0)
    enabled = check_bool("enabled", enabled)
    if not enabled or seconds < minimum:
        yield
        return
    import threading
    import time

    from tqdm.auto import tqdm

    bar = tqdm(total=round(seconds), desc=f"{desc} (estimated)", unit="s", file=sys.stderr,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed} of ~{total} s")
    stop = threading.Event()

    def tick():
        t0 = time.monotonic()
        while not stop.wait(1.0):
            bar.n = min(round(time.monotonic() - t0), bar.total)  # never past the estimate: it may be low
            bar.refresh()

    thread = threading.Thread(target=tick, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        bar.close()
