"""A planner's output: trajectories sampled on the scenario's time step, metrics, failures."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..io.plan import AgentPlan, Plan


@dataclass(frozen=True)
class PlanResult:
    plan: Plan
    phases: dict  # phase name -> wall seconds
    inspection: object = None  # viz.recording.Inspection when the planner was asked to collect it


def inspection_of(ctx):
    if not ctx.inspect:
        return None
    from ..viz.recording import AgentInspection, Inspection

    agents = tuple(AgentInspection(a.id, **ctx.inspection[a.id]) for a in ctx.scenario.agents if a.id in ctx.inspection)
    return Inspection(ctx.grid, ctx.solid, ctx.slabs.edges, agents)


def unmodelled_events(scenario, method: str) -> list[dict]:
    """Failures naming each of the scenario's events, for a planner that plans every trajectory
    once and so cannot replan at an event: its plan ignores the event (an emergency landing's
    agent flies on to its goal), which ``verify`` would reject anyway; this says why."""
    return [{"agent": e.agent, "time": float(e.at),
             "reason": f"{method}: event {e.kind!r} at t={e.at:g}s is not modelled (the plan ignores it); "
                       "--method decentralized replans every agent at it"} for e in scenario.events]


def time_base(horizon: float, step: float) -> np.ndarray:
    n = int(np.ceil(horizon / step - 1e-9))
    return np.round(np.arange(n + 1) * step, 9)


def assemble(ctx, method: str, pieces: dict, states: dict, failures: list) -> PlanResult:
    """Sample each agent's pieces (t_from, t_to, Choice) on the common time base."""
    scn = ctx.scenario
    t = time_base(scn.horizon, scn.time_step)
    agents = []
    for a in scn.agents:
        pos = np.full((len(t), 3), np.nan)
        for t_from, t_to, choice in pieces[a.id]:
            sel = np.flatnonzero((t >= t_from - 1e-9) & (t <= t_to + 1e-9))
            p = choice.positions(t[sel])
            fine = np.isfinite(p[:, 0])  # a later piece may start with a hover: keep what is known
            pos[sel[fine]] = p[fine]
        st = states[a.id]
        # gaps between pieces while airborne are hovers (an emergency landing turning in place)
        present = np.flatnonzero(np.isfinite(pos[:, 0]))
        if present.size:
            idx = np.maximum.accumulate(np.where(np.isfinite(pos[:, 0]), np.arange(len(t)), 0))
            gap = (np.arange(len(t)) > present[0]) & (np.arange(len(t)) < present[-1]) & ~np.isfinite(pos[:, 0])
            pos[gap] = pos[idx[gap]]
        arrived_at = st.arrived_at if st.arrived else None
        if st.arrived:
            # motion is linear between samples (the plan contract), so an arrival between two
            # samples is reached at the next one: report that, unless it would pass the deadline
            k = min(int(np.searchsorted(t, arrived_at - 1e-9)), len(t) - 1)
            if t[k] <= a.arrival_time + 1e-9 or t[k] <= arrived_at + 1e-9:
                arrived_at = float(t[k])
                pos[k] = ctx.planar_point(st.position)
            after = t > arrived_at + 1e-9
            pos[after] = np.nan if scn.after_arrival == "remove" else ctx.planar_point(st.position)
        if ctx.grid.planar:
            pos[:, 2] = np.where(np.isfinite(pos[:, 0]), scn.domain.min[2], np.nan)
        seg = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        agents.append(AgentPlan(a.id, pos, arrived_at, float(np.nansum(seg))))
    metrics = {
        "total_length": float(sum(a.length for a in agents)),
        "compute_seconds": float(sum(ctx.timer.seconds.values())),
        "phases": {k: round(v, 4) for k, v in ctx.timer.seconds.items()},
        "solver": {"solves": len(ctx.solver_iterations),
                   "iterations": int(max(ctx.solver_iterations, default=0)),  # the most of one solve
                   "total_iterations": int(sum(ctx.solver_iterations)),
                   "residual": float(max(ctx.solver_residuals, default=0.0))},
        "slabs": ctx.slabs.count, "slab_seconds": ctx.slabs.duration,
        "prediction_radius": ctx.radius,
    }
    if any(ctx.steering.values()):  # decentralized rounds: fields re-solved (steered) or kept
        metrics["steering"] = dict(ctx.steering)
    if ctx.mark_counts["restored"]:  # sets put back from their copies instead of marked again
        metrics["marks"] = dict(ctx.mark_counts)
    status = "infeasible" if failures else "solved"
    plan = Plan(scn.name, method, status, t, tuple(agents), tuple(failures), metrics, {})
    return PlanResult(plan, dict(ctx.timer.seconds), inspection_of(ctx))
