"""Where a planning run spends its time, and what one agent's onboard replan costs.

``profile(scenario, method)`` plans the scenario twice in a fresh spawned process with Taichi's
kernel profiler on (``runtime.init`` turns it on when ``TAICHI_POROUS_PROFILE=1``, and it can only be
chosen at ``ti.init``). The first run pays the first-call overhead: JIT compilation or offline-cache
loading of every kernel, and the allocation of fields per grid shape. The second run is warm;
``compile_seconds`` is first minus second (in total and per phase) and everything else is measured
on the warm run: the planner's phase timers (``PlanResult.phases``, exclusive wall seconds with a sync at
each phase end), the host time outside every phase ("other"), and per-kernel device time summed over
launches. Planning is deterministic, so both runs do the same work. The kernel profiler syncs after
every launch, which makes the profiled wall time an upper bound of an unprofiled run's.

``onboard(scenario, agent_id)`` is what a UAV's own computer does at a decentralized replan: from the
shared information alone (starts, goals or goal candidates, deadlines, limits, map) it rebuilds every
other agent's candidate family and prediction set, aggregates them into the count grid, then builds
its own family and picks its trajectory. It runs on the CPU with one thread in a spawned process and
reports wall time (warm, and the first run apart) and peak resident memory (``resources.peak_rss_bytes``, which
includes the interpreter, numpy, Taichi and its compiler; the resident size right after
initialisation is given as ``baseline_rss_bytes``). It replays the first family round of
``planning.decentralized`` (families from the map alone); each later round re-solves the fields it
steers (a sequential round at most every field once; with updates the one priority round those
whose sets meet the ones above them), at most multiplying the field time by the rounds.

Both return plain dicts (JSON-ready); ``format_profile`` renders either as a table.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import re
import time
import traceback

from .children import exit_with_parent
from .resources import peak_rss_bytes

TOP_KERNELS = 15
PROFILE_ENV = "TAICHI_POROUS_PROFILE"

# Taichi names a record "<kernel>_c<id>_<instance>_kernel_<task>_<type>" (one per offloaded task)
_RECORD = re.compile(r"^(?P<kernel>.+?)_c\d+_(?P<instance>\d+)(?:_kernel_(?P<task>\d+)_\w+)?$")


# ------------------------------------------------------------------------------------ helpers
def _phase_rows(seconds: dict, wall: float, first: dict | None = None) -> list:
    """[{name, seconds, share[, compile_seconds]}], largest first, plus "other" = wall time outside
    every phase; shares are of the listed total, so they sum to 1."""
    rows = {k: float(v) for k, v in seconds.items()}
    rest = wall - sum(rows.values())
    if rest > 0:
        rows["other"] = rest
    total = sum(rows.values()) or 1.0
    out = []
    for name, sec in sorted(rows.items(), key=lambda kv: -kv[1]):
        row = {"name": name, "seconds": sec, "share": sec / total}
        if first is not None and name in first:
            row["compile_seconds"] = max(0.0, float(first[name]) - sec)
        out.append(row)
    return out


def _kernel_rows(top: int = TOP_KERNELS) -> tuple[list, float, int]:
    """Per-kernel totals of the kernel profiler since its last clear: (rows of the ``top`` kernels
    by time, total kernel seconds, number of distinct kernels).

    Taichi 1.7 exposes all records only through its ``KernelProfiler`` object (the public
    ``query_kernel_profiler_info`` needs a record name): ``get_kernel_profiler_total_time`` refreshes
    its per-record statistics, which are then read. The tasks of one launch are summed; calls count
    launches (the most records of any one task), summed over the template instances of a kernel.
    """
    import taichi as ti
    from taichi.profiler import kernel_profiler

    total = ti.profiler.get_kernel_profiler_total_time()
    stats = getattr(kernel_profiler.get_default_kernel_profiler(), "_statistical_results", None)
    if stats is None:
        raise RuntimeError(f"taichi {ti.__version__}: the kernel profiler has no per-record statistics")
    kernels: dict[str, dict] = {}
    launches: dict[tuple, int] = {}
    for name, rec in stats.items():
        m = _RECORD.match(name)
        kernel, instance = (m["kernel"], m["instance"]) if m else (name, "0")
        row = kernels.setdefault(kernel, {"name": kernel, "seconds": 0.0, "calls": 0})
        row["seconds"] += rec.total_time / 1000.0  # ms -> s
        key = (kernel, instance)
        launches[key] = max(launches.get(key, 0), int(rec.counter))
    for (kernel, _), n in launches.items():
        kernels[kernel]["calls"] += n
    total = float(total) or sum(r["seconds"] for r in kernels.values()) or 1.0
    rows = sorted(kernels.values(), key=lambda r: -r["seconds"])
    for r in rows:
        r["share"] = r["seconds"] / total
    return rows[:top], total, len(rows)


def _child(target, conn, args) -> None:
    exit_with_parent()
    try:
        conn.send(("ok", target(*args)))
    except BaseException:  # noqa: BLE001 - everything goes back to the parent as text
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


def _spawned(target, *args):
    """Run ``target(*args)`` in a fresh spawned process (Taichi is initialised once per process and
    must never be forked) and return its result; an exception there is raised here as RuntimeError."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_child, args=(target, child, args), daemon=True)
    p.start()
    child.close()
    try:
        while not parent.poll(0.2):
            if not p.is_alive() and not parent.poll(0.2):
                raise RuntimeError(f"profiling process died (exit code {p.exitcode})")
        status, value = parent.recv()
    finally:
        p.join(timeout=10)
        if p.is_alive():
            p.kill()
    if status != "ok":
        raise RuntimeError(f"profiling process failed:\n{value}")
    return value


def _default_options(options):
    if options is not None:
        return options
    from .planning.single import PlannerOptions

    return PlannerOptions()


def _arch_precision(arch, precision):
    """The parent's choice when it has initialised Taichi (x64/arm64 -> cpu), else None (env/auto)."""
    from . import runtime

    info = runtime._info  # noqa: SLF001 - read-only peek: whether this process has initialised Taichi
    if info is not None:
        arch = arch or ("cpu" if info.cpu else info.arch)
        precision = precision or info.precision
    return arch, precision


# ------------------------------------------------------------------------------------ profile
def _plan_once(scenario, method: str, options):
    from importlib import import_module

    planner = import_module(f"taichi_porous.planning.{method}").plan
    t0 = time.perf_counter()
    result = planner(scenario, options)
    return time.perf_counter() - t0, result


def _profile_worker(scenario, method, options, arch, precision) -> dict:
    os.environ[PROFILE_ENV] = "1"  # read by runtime.init: the kernel profiler is an init option
    import taichi as ti

    from . import runtime

    info = runtime.init(arch, precision)
    if not ti.lang.impl.current_cfg().kernel_profiler:
        raise RuntimeError("Taichi was initialised without its kernel profiler")
    cold_wall, cold = _plan_once(scenario, method, options)
    ti.profiler.clear_kernel_profiler_info()
    wall, result = _plan_once(scenario, method, options)
    plan = result.plan
    kernels, kernel_total, kernel_count = _kernel_rows()
    cold_phases = dict(cold.phases)  # unrounded (the plan's metrics round to 0.1 ms)
    cold_phases["other"] = cold_wall - sum(cold_phases.values())
    return {
        "scenario": scenario.name, "method": method, "status": plan.status,
        "arch": info.arch, "precision": info.precision, "threads": info.threads,
        "grid": list(scenario.grid.shape), "agents": len(scenario.agents),
        "init_seconds": info.init_seconds,
        "wall_seconds": wall, "first_run_seconds": cold_wall, "compile_seconds": max(0.0, cold_wall - wall),
        "phases": _phase_rows(result.phases, wall, cold_phases),
        "kernel_seconds": kernel_total, "kernel_share_of_wall": kernel_total / wall if wall > 0 else 0.0,
        "kernel_count": kernel_count, "kernels": kernels,
        "peak_rss_bytes": peak_rss_bytes(),
    }


def profile(scenario, method: str = "decentralized", options=None, onboard_agent: str | None = None, *,
            arch: str | None = None, precision: str | None = None) -> dict:
    """Profile planning ``scenario`` (a ``Scenario``) with ``method``; see the module docstring.

    Returns {"wall_seconds", "first_run_seconds", "compile_seconds", "phases": [{name, seconds, share,
    compile_seconds}], "kernels": [{name, seconds, calls, share}] (top 15 by time), "kernel_seconds",
    "kernel_share_of_wall", "status", "arch", ...}; seconds are wall or kernel seconds of the warm
    run. With ``onboard_agent`` the result is ``onboard(scenario, onboard_agent, options)`` instead.
    ``arch``/``precision`` default to this process's runtime choice (or the environment).
    """
    if onboard_agent is not None:
        return onboard(scenario, onboard_agent, options, precision=precision)
    from importlib.util import find_spec

    if find_spec(f"taichi_porous.planning.{method}") is None:
        raise ValueError(f"method {method!r}: no module taichi_porous.planning.{method}")
    arch, precision = _arch_precision(arch, precision)
    return _spawned(_profile_worker, scenario, method, _default_options(options), arch, precision)


# ------------------------------------------------------------------------------------ onboard
def _onboard_once(scenario, agent_id: str, options) -> dict:
    """Replan ``agent_id`` at t = 0 from shared information only (module docstring)."""
    from .planning.decentralized import hard_end_slab
    from .planning.prediction import epoch_times
    from .planning.single import AgentState, Context, choose, flight_slabs, forbidden_for, mark, shared_family

    t0 = time.perf_counter()
    me = scenario.agent(agent_id)
    ctx = Context.build(scenario, options)
    state = {a.id: AgentState(ctx.planar_point(a.start), 0.0) for a in scenario.agents}
    occ = ctx.occupancy
    occ.reset()
    for other in scenario.agents:
        if other.id == me.id:
            continue
        fam, _ = shared_family(ctx, other, state[other.id])
        with ctx.timer.phase("aggregation"):
            mark(ctx, other, state[other.id], fam)  # an empty family clears the scratch: nothing stale is added
            occ.add_scratch(+1, clear=True)
    _, own = shared_family(ctx, me, state[me.id])
    first, end = flight_slabs(ctx, me, state[me.id])
    if options.update_interval:  # as the planner's first epoch: hard over the commit window and the next
        interval, epochs = epoch_times(scenario, options.update_interval)
        t_end = epochs[1] if len(epochs) > 1 else scenario.horizon  # the next update or event
        end = min(end, hard_end_slab(ctx.slabs, t_end, interval, scenario.horizon))
    with ctx.timer.phase("prediction_sets"):
        # the scratch is empty and the agent is not in the count
        forbidden = forbidden_for(ctx, own, slabs=(first, end))
    choice, reason = choose(ctx, me, state[me.id], own, forbidden)
    wall = time.perf_counter() - t0
    return {"wall_seconds": wall, "phases": dict(ctx.timer.seconds), "solved": choice is not None,
            "reason": reason, "arrival_time": None if choice is None else float(choice.arrival_time),
            "candidates": int(own.size), "length": None if choice is None else float(choice.length),
            "count_grid_bytes": int(occ.memory_bytes()), "slabs": int(ctx.slabs.count),
            "hard_until_seconds": float(ctx.slabs.edges[end]) if end > first else None,
            "neighbours": len(scenario.agents) - 1}


def _onboard_worker(scenario, agent_id, options, precision) -> dict:
    from . import runtime

    info = runtime.init("cpu", precision, threads=1)
    baseline = peak_rss_bytes()
    cold = _onboard_once(scenario, agent_id, options)
    warm = _onboard_once(scenario, agent_id, options)
    cold_phases = dict(cold["phases"])
    cold_phases["other"] = cold["wall_seconds"] - sum(cold_phases.values())
    out = {k: v for k, v in warm.items() if k != "phases"}
    out.update({
        "scenario": scenario.name, "agent": agent_id, "mode": "onboard", "arch": info.arch,
        "precision": info.precision, "threads": 1, "grid": list(scenario.grid.shape),
        "first_run_seconds": cold["wall_seconds"],
        "compile_seconds": max(0.0, cold["wall_seconds"] - warm["wall_seconds"]),
        "phases": _phase_rows(warm["phases"], warm["wall_seconds"], cold_phases),
        "peak_rss_bytes": peak_rss_bytes(), "baseline_rss_bytes": baseline,
    })
    return out


def onboard(scenario, agent_id: str, options=None, *, precision: str | None = None) -> dict:
    """One agent's decentralized replan on one CPU thread, from shared information alone.

    Returns {"agent", "neighbours", "wall_seconds" (warm), "first_run_seconds", "compile_seconds",
    "peak_rss_bytes", "baseline_rss_bytes", "phases": [{name, seconds, share, compile_seconds}],
    "solved", "reason", "arrival_time", "candidates", ...}. KeyError for an unknown agent id.
    """
    scenario.agent(agent_id)  # KeyError before a process is spawned
    _, precision = _arch_precision(None, precision)
    return _spawned(_onboard_worker, scenario, agent_id, _default_options(options), precision)


# ------------------------------------------------------------------------------------ text
def _mib(b) -> str:
    return f"{b / 2**20:,.0f} MiB"


def format_profile(d: dict) -> str:
    """A profile or onboard dict as a plain-text table."""
    lines = []
    if d.get("mode") == "onboard":
        lines.append(f"{d['scenario']}: onboard replan of {d['agent']} ({d['neighbours']} neighbours), "
                     f"grid {'x'.join(map(str, d['grid']))}, {d['arch']} 1 thread")
        verdict = f"solved, arrives {d['arrival_time']:.2f} s" if d["solved"] else f"no plan: {d['reason']}"
        lines.append(f"  wall {d['wall_seconds']:.3f} s warm, {d['first_run_seconds']:.3f} s first run "
                     f"(first-call overhead {d['compile_seconds']:.3f} s); peak RSS {_mib(d['peak_rss_bytes'])} "
                     f"(after init {_mib(d['baseline_rss_bytes'])}); {verdict}")
    else:
        lines.append(f"{d['scenario']} [{d['method']}]: {d['status']}; grid {'x'.join(map(str, d['grid']))}, "
                     f"{d['agents']} agents, {d['arch']} {d['threads']} threads, {d['precision']}")
        lines.append(f"  wall {d['wall_seconds']:.3f} s warm, {d['first_run_seconds']:.3f} s first run "
                     f"(compile and first-call overhead {d['compile_seconds']:.3f} s); kernels "
                     f"{d['kernel_seconds']:.3f} s = {d['kernel_share_of_wall']:.0%} of wall; "
                     f"peak RSS {_mib(d['peak_rss_bytes'])}")
    lines.append("")
    lines.append(f"  {'phase':<18} {'seconds':>9} {'share':>7} {'compile':>9}")
    for r in d["phases"]:
        comp = f"{r['compile_seconds']:>9.3f}" if "compile_seconds" in r else f"{'':>9}"
        lines.append(f"  {r['name']:<18} {r['seconds']:>9.3f} {r['share']:>7.1%} {comp}")
    if d.get("kernels"):
        lines.append("")
        lines.append(f"  {'kernel (top ' + str(len(d['kernels'])) + ' of ' + str(d['kernel_count']) + ')':<40} "
                     f"{'seconds':>9} {'calls':>8} {'share':>7}")
        for r in d["kernels"]:
            lines.append(f"  {r['name'][:40]:<40} {r['seconds']:>9.3f} {r['calls']:>8d} {r['share']:>7.1%}")
    return "\n".join(lines)
