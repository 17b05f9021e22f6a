"""Where the per-agent work of a plan runs: in this process (``Local``), on worker processes of this
machine (``process_engine.ProcessEngine``) or on Ray workers (``RayEngine``).

Guarantee: an engine changes where an agent's candidate family is computed, never what it is. A
family is a deterministic function of (scenario, options, agent, state, risk field, warm start),
every engine evaluates it with the same function (``planning.single.shared_family``), and the warm
start (with ``PlannerOptions.warm_start``) travels with the task and comes back with the result, so
the planner sees the same families with either engine, up to the order of the solver's
floating-point sums.

Ray workers are separate processes that the raylet starts (never forked from a process that ran
``ti.init``); each calls ``runtime.init`` itself, with ``threads_per_worker`` CPU threads. The map,
the solid mask and the options go to every worker once, through the object store; a task carries
one agent, its state, its risk field (float32 (nx, ny, nz), or None) and its warm starts, if on.
"""
from __future__ import annotations

import os
import time
import weakref
from dataclasses import dataclass

import numpy as np

from .resources import peak_rss_bytes

ENGINES = ("local", "processes", "ray")


@dataclass(frozen=True)
class FamilyTask:
    """One agent's family to compute: ``risk`` float32 (nx, ny, nz) in [0, 1] or None (map only);
    ``own_only``: to its true goal alone (planners that share trajectories), else over every goal
    the others know (``single.shared_family``)."""

    agent: object  # scenario.Agent
    state: object  # planning.single.AgentState
    risk: np.ndarray | None = None
    own_only: bool = False

    def run(self, ctx) -> tuple:
        """(shared, own) families computed in ``ctx`` (its warm starts and records are updated)."""
        from .planning.single import family, shared_family

        if self.own_only:
            fam = family(ctx, self.agent, self.state, self.agent.goal, 0, self.risk)
            return fam, fam
        return shared_family(ctx, self.agent, self.state, self.risk)

    def warm_keys(self) -> list:
        """The keys of ``Context.warm_starts`` this task reads and writes."""
        from .planning.single import goals_known_to_others

        n = 1 if self.own_only else len(goals_known_to_others(self.agent))
        return [(self.agent.id, i) for i in range(n)]


class Local:
    """Every family in this process, one after the other (each solve uses all of Taichi's threads)."""

    name = "local"
    batch = 1  # tasks per call that keep it busy

    def start(self, ctx) -> None:
        pass

    def families(self, ctx, tasks: list[FamilyTask], progress=None) -> list[tuple]:
        """[(shared, own)] in the order of ``tasks``; fills ctx's warm starts and solver records.
        ``progress(agent_id)`` is called as each task starts."""
        out = []
        for t in tasks:
            if progress:
                progress(t.agent.id)
            out.append(t.run(ctx))
        return out

    def describe(self) -> dict:
        return {"name": self.name}

    def close(self) -> None:
        pass


def _jobs(ctx, tasks: list[FamilyTask]) -> list[tuple]:
    """(task, the warm starts it reads) for a worker: the driver's warm starts go out with each task."""
    return [(t, {k: ctx.warm_starts[k] for k in t.warm_keys() if k in ctx.warm_starts}) for t in tasks]


def _absorb(ctx, tasks: list[FamilyTask], results: list, worker_seconds: dict, map_wall: float,
            worker_peaks: dict) -> list[tuple]:
    """[(shared, own)] from workers' ``_Worker.family`` results, in task order (so the warm starts
    and records end as they would locally); adds the workers' phase seconds to ``worker_seconds``
    and keeps each worker's peak resident size (bytes) in ``worker_peaks`` (by process id)."""
    out = []
    for t, (shared, own, warm, iterations, residuals, inspection, seconds, (pid, peak)) in zip(tasks, results):
        worker_peaks[pid] = max(worker_peaks.get(pid, 0), peak)
        ctx.warm_starts.update(warm)
        ctx.solver_iterations.extend(iterations)
        ctx.solver_residuals.extend(residuals)
        if inspection is not None and ctx.inspect and t.agent.id not in ctx.inspection:
            ctx.inspection[t.agent.id] = inspection
        for k, v in seconds.items():
            worker_seconds[k] = worker_seconds.get(k, 0.0) + v
        out.append((shared, own))
    worker_seconds["map_wall"] = worker_seconds.get("map_wall", 0.0) + map_wall
    return out


def worker_report(worker_seconds: dict, worker_peaks: dict) -> dict:
    """``describe()``'s figures of the workers: phase seconds summed over them, the largest peak
    resident size of one (MB) and the sum of their peaks (MB, an upper bound of their joint peak)."""
    return {"worker_seconds": {k: round(v, 4) for k, v in worker_seconds.items()},
            "worker_peak_rss_mb": round(max(worker_peaks.values(), default=0) / 2**20, 1),
            "workers_peak_rss_sum_mb": round(sum(worker_peaks.values()) / 2**20, 1)}


class _Worker:
    """A Ray actor: one Taichi runtime (for its lifetime) and the context of the current plan,
    without a count grid."""

    def __init__(self, arch, precision, threads):
        from . import runtime

        runtime.init(arch, precision, threads)
        self.ctx = None

    def finish(self) -> None:
        from . import runtime

        self.ctx = None
        runtime.finish()  # so that the next workers on this node load the kernels, not compile them

    def setup(self, scenario, options, solid, slabs, arc_step, radius) -> None:
        from .planning.single import Context

        self.ctx = Context(scenario, options, scenario.grid, solid, slabs, arc_step, radius, occupancy=None,
                           inspect=options.inspect)

    def family(self, task: FamilyTask, warm: dict):
        ctx = self.ctx
        ctx.warm_starts = dict(warm)
        ctx.solver_iterations, ctx.solver_residuals, ctx.inspection = [], [], {}
        ctx.timer.seconds = {}
        shared, own = task.run(ctx)
        return (shared, own, ctx.warm_starts, ctx.solver_iterations, ctx.solver_residuals,
                ctx.inspection.get(task.agent.id), ctx.timer.seconds, (os.getpid(), peak_rss_bytes()))


class RayEngine:
    """Families as Ray actor calls, load-balanced over ``workers`` actors (default: one per CPU of the
    cluster, each on ``threads_per_worker`` threads). ``address`` None starts a local Ray instance
    (``num_cpus`` CPUs, default all); "auto" or "ray://host:10001" joins a running cluster."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, threads_per_worker: int = 1,
                 num_cpus: int | None = None):
        _reachable_or_fail(address)  # before any planning: Ray itself retries an absent head for minutes
        self.address, self.workers, self.threads = address, workers, int(threads_per_worker)
        self.num_cpus = num_cpus
        self.pool, self.actors = None, []
        self._started_ray = False
        self._plan = None  # weak reference to the context the workers are set up for
        self.worker_seconds: dict[str, float] = {}
        self.worker_peaks: dict[int, int] = {}  # process id -> peak resident bytes

    def start(self, ctx=None) -> None:
        """Start (or join) Ray and the workers; with ``ctx``, set them up for its plan."""
        import ray
        from ray.util import ActorPool

        from . import runtime

        if not ray.is_initialized():
            try:
                if self.address is None:
                    ray.init(num_cpus=self.num_cpus, include_dashboard=False, log_to_driver=False)
                else:
                    ray.init(address=self.address, log_to_driver=False)
            except Exception as exc:  # noqa: BLE001 - any failure to join is a bad address
                from .errors import InputError

                raise InputError("<command line>", "--address", self.address,
                                 f"a reachable Ray cluster ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})") from None
            self._started_ray = True
        info = runtime.ensure()
        resources = ray.cluster_resources()
        cpus, gpus = float(resources.get("CPU", 1)), float(resources.get("GPU", 0))
        n = self.workers or max(1, int(cpus // self.threads))
        # more actors than the cluster's CPUs share them (an actor that asks for more than is
        # free is never scheduled); on CUDA they share the cluster's GPUs, without one they run on CPU
        want = {"num_cpus": min(float(self.threads), cpus / n)}
        arch = "cpu"
        if info.arch == "cuda" and gpus > 0:
            arch, want["num_gpus"] = "cuda", gpus / n
        actor = ray.remote(**want)(_Worker)
        self.actors = [actor.remote(arch, info.precision, self.threads) for _ in range(n)]
        self.pool = ActorPool(self.actors)
        if ctx is not None:
            self._setup(ctx)

    def _setup(self, ctx) -> None:
        import ray

        shared = [ray.put(x) for x in (ctx.scenario, ctx.options, ctx.solid, ctx.slabs)]
        ray.get([a.setup.remote(*shared, ctx.arc_step, ctx.radius) for a in self.actors])
        self._plan = weakref.ref(ctx)

    @property
    def batch(self) -> int:
        return 2 * max(1, len(self.actors) or self.workers or 1)

    def families(self, ctx, tasks: list[FamilyTask], progress=None) -> list[tuple]:
        """As ``Local.families`` (``progress`` is called as each result arrives); the driver's warm
        starts go out with each task and come back with its result."""
        import ray

        t0 = time.perf_counter()
        if self.pool is None:
            self.start()
        if self._plan is None or self._plan() is not ctx:
            self._setup(ctx)
        jobs = _jobs(ctx, tasks)
        results = []
        with ctx.timer.phase("fields"):  # wall time of the whole map, candidates included
            try:
                for t, r in zip(tasks, self.pool.map(lambda w, job: w.family.remote(*job), jobs)):
                    if progress:
                        progress(t.agent.id)
                    results.append(r)
            except ray.exceptions.RayTaskError as exc:
                cause = getattr(exc, "cause", None)  # a solver failure is reported as it is locally
                raise (cause if isinstance(cause, Exception) else exc) from None
        return _absorb(ctx, tasks, results, self.worker_seconds, time.perf_counter() - t0, self.worker_peaks)

    def describe(self) -> dict:
        return {"name": self.name, "workers": len(self.actors), "threads_per_worker": self.threads,
                **worker_report(self.worker_seconds, self.worker_peaks)}

    def close(self) -> None:
        import ray

        if self.actors:
            ray.get([a.finish.remote() for a in self.actors])
        for a in self.actors:
            ray.kill(a)
        self.pool, self.actors, self._plan = None, [], None
        if self._started_ray:
            ray.shutdown()
            self._started_ray = False


def _reachable_or_fail(address: str | None, seconds: float = 5.0) -> None:
    """InputError unless a ``host:port`` or ``ray://host:port`` address accepts a TCP connection
    within ``seconds`` (Ray itself retries an absent head for minutes); None and "auto" pass."""
    import socket

    if address is None or address == "auto":
        return
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=seconds).close()
    except (OSError, ValueError) as exc:
        from .errors import InputError

        raise InputError("<command line>", "--address", address,
                         f"a reachable Ray head, host:port or ray://host:port ({type(exc).__name__}: {exc})") from None


def engine_for(name: str, address: str | None = None, workers: int | None = None, threads_per_worker: int = 1,
               num_cpus: int | None = None):
    """``Local()``, ``ProcessEngine(workers, threads_per_worker)`` or ``RayEngine(...)``; ValueError
    for another name, ImportError without Ray, InputError for an address that does not answer."""
    if name == "local":
        return Local()
    if name == "processes":
        from .process_engine import ProcessEngine

        return ProcessEngine(workers, threads_per_worker)
    if name != "ray":
        raise ValueError(f"engine {name!r}: expected one of {', '.join(ENGINES)}")
    from importlib.util import find_spec

    if find_spec("ray") is None:  # fail here, before any planning
        raise ImportError('the ray engine needs Ray: pip install "taichi-porous[ray]"')
    return RayEngine(address, workers, threads_per_worker, num_cpus)
