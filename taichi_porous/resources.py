"""Memory needed by a planning run, estimated from the scenario and options before anything is
allocated, and a guard that refuses a run that would not fit (CLI exit 2, one line).

``estimate(scenario, options, method=...)`` returns bytes per component:

=============  ==================================================================================
kernels        Taichi's compiled kernels and runtime working memory (a constant, measured)
grid_fields    solid mask and rasteriser buffers; one field solve's host arrays (kappa, Dirichlet
               codes, u, velocity, risk) and the solver's input staging
solver         Poisson solver: 5 float64 Krylov vectors on the padded grid, u, kappa, codes; the
               multigrid hierarchy (all levels, from ``multigrid.layouts``); the Darcy-velocity
               buffers (face fluxes, cell velocity)
occupancy      count grid (int16) + scratch (uint8) over slabs x cells; the decentralized risk
               (``Occupancy.occupied_fraction``, one float32 per cell); inspection copies
streamlines    per cached tracer: padded 3-vector velocity, solid; per call the points written
families       candidate families (candidates x vertices x 3 float64) kept per agent, their
               build transients, forbidden (candidates x slabs x vertices) and the speed search;
               with ``warm_start``, each agent's last potential (float32, the next solve's start)
verification   the plan as JSON and Python lists, and the verifier's arrays (per agent and sample)
total          the sum
=============  ==================================================================================

Units: bytes; sizes of what a CPU run holds in host memory (on a GPU the fields live in device
memory instead: the total is then an upper bound of either). The model follows the allocations of
``planning.single.Context.build`` and the kernels, at their largest (every tracer of the cache
alive, streamline buffers of v_max x deadline); a 64 x 64 x 16 3D plan of 3 agents measures 1.2x
its peak RSS growth in a fresh process (``tests/test_robustness.py``). ``kernels`` is the figure
with a warm offline cache: the first run after an install compiles with LLVM and peaks ~150 MiB
higher, once. The MILP baseline (``milp``) has no grid: only its verification part is estimated,
not the HiGHS model (small teams only).
"""
from __future__ import annotations

import math
import os
import re

import numpy as np

from .errors import InputError

GIB = 2**30
KERNEL_BYTES = 48 * 2**20  # JIT-compiled kernels + Taichi runtime: peak RSS growth of a 32x32 plan (CPU, ~41 MiB)
VERIFY_BYTES_PER_SAMPLE = 640  # plan -> JSON -> lists -> verifier arrays, per agent and time sample
TRACER_CACHE = 8  # streamlines.tracer_for keeps this many tracers (one per max_points value)
FAMILY_COPIES = 4  # streamline points as float64, padded copy, arc lengths, smoothing output
PATH_EXTENTS = 4.0  # streamlines kept as candidates: at most this many times the sum of the domain's extents
METHODS = ("decentralized", "sequential", "centralized", "milp")


def _real_bytes(precision: str | None) -> int:
    p = (precision or os.environ.get("TAICHI_POROUS_PRECISION") or "f32").lower()
    return 8 if p == "f64" else 4


def _arc_step(grid, scenario, slab_seconds: float) -> float:
    """Candidate vertex spacing (m), as ``Context.build`` chooses it."""
    step = 0.5 * min(grid.spacing[: grid.ndim])
    for a in scenario.agents:
        if a.v_max > a.v_min:
            step = min(step, (a.v_max - a.v_min) * slab_seconds / 4.0)
    return step


def _max_lengths(scenario, epochs) -> np.ndarray:
    """(agents, epochs) streamline length cap v_max (T - t0) (m); <= 0 where nothing is traced."""
    out = np.zeros((len(scenario.agents), len(epochs)))
    for i, a in enumerate(scenario.agents):
        t0 = np.maximum(epochs, a.start_time)
        out[i] = a.v_max * (a.arrival_time - t0)
    return out


def _data_file_bytes(scenario, kind: str) -> int:
    total = 0
    for ob in scenario.obstacles:
        if getattr(ob, "kind", None) == kind:
            try:
                total += os.path.getsize(ob.path)
            except OSError:
                pass
    return total


def estimate(scenario, options, *, method: str = "decentralized", precision: str | None = None) -> dict:
    """Bytes per component (module docstring) of planning ``scenario`` with ``options``
    (``planning.single.PlannerOptions``) by ``method``; ``precision`` "f32" | "f64" (default: env
    TAICHI_POROUS_PRECISION, else f32). Pure arithmetic: nothing is allocated, Taichi is not
    initialised."""
    from .kernels.multigrid import layouts
    from .kernels.occupancy import slab_capacity
    from .planning.prediction import epoch_times, plan_slabs

    if method not in METHODS:
        raise ValueError(f"method {method!r}: expected one of {', '.join(METHODS)}")
    samples = int(math.ceil(scenario.horizon / scenario.time_step - 1e-9)) + 1
    verification = VERIFY_BYTES_PER_SAMPLE * len(scenario.agents) * samples
    if method == "milp":
        out = dict.fromkeys(("kernels", "grid_fields", "solver", "occupancy", "streamlines", "families"), 0)
        out["verification"] = int(verification)
        out["total"] = int(verification)
        return out
    r = _real_bytes(precision)
    grid = scenario.grid
    nx, ny, nz = grid.shape
    n = grid.cells
    planar = grid.planar
    agents = scenario.agents
    slabs = plan_slabs(scenario, options.slab_count, method, options.update_interval)
    k = slabs.count

    # grid fields: Context.solid (bool) + rasteriser mask (u8) and its to_numpy/astype copies;
    # one field solve's host arrays: kappa (real), codes (i8), u (f64), velocity (3 real), risk
    # (f32) and the solver's staging (fixed bool, values f64, start f64, int8 codes)
    rasterize = 4 * n
    if any(getattr(o, "kind", None) == "mesh" for o in scenario.obstacles):
        rasterize += int(1.2 * n) * (1 + 2 * r)  # exterior flood + two distance buffers, padded grid
    obstacle_data = 4 * _data_file_bytes(scenario, "mesh") + 64 * _data_file_bytes(scenario, "grid_map")
    field_host = n * (r + 1 + 8 + 3 * r + 4)
    staging = n * (1 + 8 + 8 + 1)
    grid_fields = rasterize + obstacle_data + field_host + staging

    # solver: PoissonSolver + multigrid.Hierarchy + DarcyVelocity
    levels = layouts(grid)
    padded0 = levels[0].size
    total_slots = levels[-1].offset + levels[-1].size
    coeffs = 2 if planar else 3
    rows = 0 if planar else 2  # the line smoother's factors (allocated in 3D)
    hierarchy = total_slots * ((3 + coeffs + rows) * r + 1)  # e, r, c0..c2, sink, rows (real) + mask (i8)
    poisson = 5 * 8 * padded0 + n * (8 + r + 1)
    z_faces = nx * ny * (2 if planar else nz + 1)
    darcy = n * (r + 8 + 3 * r) + r * ((nx + 1) * ny * nz + nx * (ny + 1) * nz + z_faces)
    solver = hierarchy + poisson + darcy

    # occupancy: count int16 + scratch u8 on device, for the instance's slab capacity;
    # decentralized risk: fraction + clipped copy
    occupancy = 3 * slab_capacity(k) * n
    if method == "decentralized" and options.rounds > 1:
        occupancy += 2 * 4 * n
    if options.inspect:
        occupancy += 2 * k * n  # scratch_numpy: u8 copy + bool

    # streamlines: one tracer per distinct max_points, the cache keeps TRACER_CACHE of them
    # the decentralized planner's epochs (every update and event), else one
    epochs = np.asarray(epoch_times(scenario, options.update_interval)[1] if method == "decentralized" else [0.0])
    lengths = _max_lengths(scenario, epochs)
    trace_step = 0.5 * min(grid.spacing[: grid.ndim])
    max_points = np.unique(np.ceil(lengths[lengths > 0] / trace_step).astype(np.int64) + 8)
    tracers = max_points[::-1][:TRACER_CACHE]
    padded_cells = (nx + 2) * (ny + 2) * (1 if planar else nz + 2)
    per_tracer = 3 * r * padded_cells + n
    widest = int(tracers[0]) if len(tracers) else 0
    # on a CPU the tracer writes into the array it returns: only the rows written count, below
    streamlines = len(tracers) * per_tracer

    # families: (candidates x vertices x 3) float64 per agent and goal, kept for every agent by the
    # decentralized and centralized planners; build transients over the streamlines; forbidden
    # (candidates x slabs x vertices) u8 + bool + the bit-packed speed search
    arc = _arc_step(grid, scenario, slabs.duration)
    c = options.max_candidates
    # a potential flow's streamlines do not loop: what is kept is far below a long deadline's cap
    plausible = np.minimum(lengths.max(axis=1, initial=0.0), PATH_EXTENTS * float(np.sum(grid.hi - grid.lo)))
    verts = [int(math.ceil(max(p, 0.0) / arc)) + 1 for p in plausible]
    goals = [max(1, len(a.goal_candidates)) if method == "decentralized" else 1 for a in agents]
    per_family = [c * p * 3 * 8 for p in verts]
    kept = sum(pf * (g + 1) for pf, g in zip(per_family, goals)) if method != "sequential" else max(per_family)
    traced = options.field.seeds * min(widest, int(max(plausible) / trace_step) + 8) * 3
    streamlines += traced * 4  # Streamlines.points (float32)
    build = FAMILY_COPIES * traced * 8
    pmax = max(verts)
    search = c * k * pmax * 2 + c * (k + 2) * ((pmax + 31) // 32 * 4 + 8) + c * (pmax + 1) * 4
    families = kept + build + search
    if options.warm_start:  # Context.warm_starts: one float32 potential per agent and goal solved
        families += 4 * n * (sum(goals) if method == "decentralized" else len(agents))

    out = {"kernels": KERNEL_BYTES, "grid_fields": int(grid_fields), "solver": int(solver),
           "occupancy": int(occupancy), "streamlines": int(streamlines), "families": int(families),
           "verification": int(verification)}
    out["total"] = int(sum(out.values()))
    return out


def peak_rss_bytes() -> int:
    """This process's peak resident size (bytes): VmHWM on Linux, else ``ru_maxrss``. Linux carries
    the parent's resident size at fork into ``ru_maxrss`` across exec, so a child started from a
    large process (a test session) would report the parent's size; VmHWM is the new image's own."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        import resource
        import sys

        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(rss) * (1 if sys.platform == "darwin" else 1024)  # bytes on macOS, KiB elsewhere


def physical_memory() -> int | None:
    """Bytes of physical memory (os.sysconf), None where unknown."""
    try:
        pages, size = os.sysconf("SC_PHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None
    return int(pages) * int(size) if pages > 0 and size > 0 else None


def default_budget() -> int | None:
    """Half the physical memory (bytes), None where unknown."""
    total = physical_memory()
    return None if total is None else total // 2


def _gib(x: float) -> str:
    return f"{x / GIB:.3g} GiB"


def _with_cells(scenario, cells):
    from dataclasses import replace

    return replace(scenario, domain=replace(scenario.domain, cells=tuple(int(c) for c in cells)))


def _fitting_cells(scenario, options, budget: int, **kw) -> int | None:
    """Cells of the largest uniformly coarsened grid (same aspect) whose estimate fits ``budget``;
    None when not even a grid of 2 cells per axis fits (the budget goes to something else)."""
    axes = 2 if scenario.planar else 3
    full = np.asarray(scenario.domain.cells)

    def cells_at(f):
        c = full.copy()
        c[:axes] = np.maximum(2, np.floor(full[:axes] * f))
        return c

    def fits(f):
        return estimate(_with_cells(scenario, cells_at(f)), options, **kw)["total"] <= budget

    lo, hi = 0.0, 1.0
    if not fits(lo):
        return None
    for _ in range(24):  # bisection on the coarsening factor (to 6e-8)
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return int(np.prod(cells_at(lo)))


def check(scenario, options, max_memory: int | None = None, *, method: str = "decentralized",
          precision: str | None = None) -> dict:
    """Raise ``InputError`` (CLI exit 2) when ``estimate`` exceeds ``max_memory`` bytes (default:
    half the physical memory; no check where that is unknown). Returns the estimate.

    The error names ``domain.cells`` with the largest cell count that fits (a uniformly coarsened
    grid); where not even a grid of 2 cells per axis fits, it names what takes the memory instead:
    ``time_step`` (agents x samples of the plan) or the longest agent's ``arrival_time``
    (streamline buffers of v_max x deadline)."""
    kw = dict(method=method, precision=precision)
    est = estimate(scenario, options, **kw)
    budget = default_budget() if max_memory is None else int(max_memory)
    if budget is None or est["total"] <= budget:
        return est
    where = scenario.path if scenario.path is not None else "<scenario>"
    tail = f"for the memory budget of {_gib(budget)} (the estimate is {_gib(est['total'])}; "
    fit = _fitting_cells(scenario, options, budget, **kw)
    if fit is not None:
        raise InputError(where, "domain.cells", list(scenario.domain.cells),
                         f"at most {fit} cells {tail}coarsen domain.cells or cell_size, or raise --max-memory)")
    tiny = estimate(_with_cells(scenario, [2, 2, 1 if scenario.planar else 2]), options, **kw)
    if tiny["verification"] >= tiny["streamlines"] + tiny["families"]:
        samples = int(math.ceil(scenario.horizon / scenario.time_step - 1e-9)) + 1
        raise InputError(where, "time_step", scenario.time_step,
                         f"a coarser step: {len(scenario.agents)} agents x {samples} samples need "
                         f"{_gib(tiny['verification'])} {tail}raise time_step, or raise --max-memory)")
    i = int(np.argmax([a.v_max * (a.arrival_time - a.start_time) for a in scenario.agents]))
    a = scenario.agents[i]
    raise InputError(where, f"agents[{i}].arrival_time", a.arrival_time,
                     f"an earlier deadline: streamlines up to v_max x (arrival_time - start_time) = "
                     f"{a.v_max * (a.arrival_time - a.start_time):g} m long need "
                     f"{_gib(tiny['streamlines'] + tiny['families'])} {tail}or raise --max-memory)")


_UNITS = {"": 1, "b": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40,
          "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12}
_SIZE = re.compile(r"\s*([0-9]+(?:\.[0-9]*)?|\.[0-9]+)\s*([kmgt]?)(i?)(b?)\s*", re.IGNORECASE)


def parse_size(text, key: str = "--max-memory") -> int:
    """Bytes of a size: ``8G``, ``8GiB``, ``512M``, ``1.5g``, ``1048576`` (K, M, G, T and KiB ..
    TiB are binary; kB, MB, GB, TB decimal). Bad text raises InputError naming ``key``."""
    m = _SIZE.fullmatch(str(text))
    if m:
        number, prefix, binary, b = m.groups()
        if binary and not prefix:
            raise InputError("<command line>", key, text, "a size such as 8G, 512M, 1.5GiB or 4000000000 (bytes, >= 1)")
        unit = prefix.lower() + ("b" if (b and not binary and prefix) else "")
        value = float(number) * _UNITS[unit]
        if value >= 1 and math.isfinite(value):
            return int(value)
    raise InputError("<command line>", key, text, "a size such as 8G, 512M, 1.5GiB or 4000000000 (bytes, >= 1)")
