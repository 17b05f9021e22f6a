"""Centralized planning (paper Algorithm 1): all trajectories known.

Guarantee: sweeps over the agents; an agent whose trajectory conflicts with the others' current
(dilated) trajectories re-plans against them, first on its static family, then on a family whose
field is steered by the multiphase level-set density of the others' paths (paper eq. 10). When a
sweep ends with every agent re-planned or conflict-free, every pair is separated: of two agents, the
one that moved (or was checked) last did so against the other's current trajectory. Sweeps that do
not converge within the cap fall back to one priority pass (``planning.sequential``) with the agents
that got stuck first, then the rest in priority order; its guarantee is the sequential one. The plan
says so in ``metrics["fallback"]``.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..kernels.levelset import LevelSetDensity
from ..scenario import Scenario
from ..engine import FamilyTask, Local
from .result import PlanResult, assemble, unmodelled_events
from .sequential import plan as priority_plan
from .sequential import priority_order
from .single import (AgentState, Context, PlannerOptions, choose, conflict_slab, family, forbidden_for,
                     mark_choice, record_prediction)


def _density_risk(ctx: Context, levelset, others: list, gain: float) -> np.ndarray:
    """Risk (nx, ny, nz) in [0, 1] from the level-set density of the others' paths as phases."""
    p = max(c.vertices.shape[0] for c in others)
    lines = np.full((len(others), p, 3), np.nan, np.float32)
    for k, c in enumerate(others):
        lines[k, : c.vertices.shape[0]] = c.vertices
    sep = ctx.scenario.separation
    rho = levelset.density(lines, sep, 0.5 * sep, np.ones(len(others), np.float32), 0.0)
    return np.clip(gain * rho, 0.0, 1.0).astype(np.float32)


def plan(scenario: Scenario, options: PlannerOptions = PlannerOptions(), progress=None,
         max_sweeps: int = 8, engine=None) -> PlanResult:
    """Plan all agents with shared trajectories; ``engine`` computes the initial (map-only)
    families, the sweeps run in this process."""
    ctx = Context.build(scenario, options, "centralized")
    say = progress or (lambda msg: None)
    agents = scenario.agents
    states = {a.id: AgentState(ctx.planar_point(a.start), 0.0) for a in agents}
    static = {}
    choices = {}
    failures = []
    none_forbidden = lambda fam: np.zeros((fam.size, ctx.slabs.count, fam.vertices.shape[1]), bool)  # noqa: E731
    tasks = [FamilyTask(a, states[a.id], own_only=True) for a in agents]
    for a, (fam, _) in zip(agents, (engine or Local()).families(ctx, tasks, lambda aid: say(f"centralized: field {aid}"))):
        static[a.id] = fam
        c, reason = choose(ctx, a, states[a.id], static[a.id], none_forbidden(static[a.id]))
        if c is None:
            failures.append({"agent": a.id, "time": 0.0, "reason": reason})
        choices[a.id] = c
    if failures:
        return assemble(ctx, "centralized", {a.id: [] for a in agents}, states,
                        failures + unmodelled_events(scenario, "centralized"))
    ctx.occupancy.reset()
    for a in agents:
        mark_choice(ctx, a, choices[a.id])
        ctx.occupancy.add_scratch(+1, clear=True)
    levelset = None
    history = []
    stuck_ids = []  # in the order they first got stuck
    stuck = None
    for sweep in range(max_sweeps):
        conflicts = 0
        stuck = None
        for a in agents:
            say(f"centralized sweep {sweep + 1}: {a.id}")
            st = states[a.id]
            ctx.occupancy.clear_scratch()
            mark_choice(ctx, a, choices[a.id])  # scratch = own trajectory: forbidden = the others
            with ctx.timer.phase("conflicts"):
                bad = conflict_slab(ctx, choices[a.id]) is not None
            if not bad:
                ctx.occupancy.clear_scratch()
                continue
            conflicts += 1
            new, reason = choose(ctx, a, st, static[a.id], forbidden_for(ctx, static[a.id], agent=a, state=st))
            if new is None:
                points = max(c.vertices.shape[0] for c in choices.values())
                if levelset is None or levelset.max_points < points:  # re-planned paths may be longer
                    levelset = LevelSetDensity(ctx.grid, len(agents), 2 * points)
                with ctx.timer.phase("levelset"):
                    risk = _density_risk(ctx, levelset, [choices[b.id] for b in agents if b.id != a.id],
                                         options.risk_gain)
                steered = family(ctx, a, st, a.goal, risk=risk)
                new, reason = choose(ctx, a, st, steered, forbidden_for(ctx, steered, agent=a, state=st))
            if new is None:
                stuck = {"agent": a.id, "time": 0.0, "reason": f"sweep {sweep + 1}: {reason}"}
                if a.id not in stuck_ids:
                    stuck_ids.append(a.id)
                ctx.occupancy.clear_scratch()
                continue
            ctx.occupancy.add_scratch(-1, clear=True)
            mark_choice(ctx, a, new)
            ctx.occupancy.add_scratch(+1, clear=True)
            choices[a.id] = new
        history.append(conflicts)
        if conflicts == 0:
            break
    if not history or history[-1] != 0:  # no sweep allowed (max_sweeps 0), or conflicts left
        order = stuck_ids + [a.id for a in priority_order(scenario) if a.id not in stuck_ids]
        why = f"conflicts remain after {max_sweeps} sweeps" if max_sweeps else "no sweep allowed"
        say(f"centralized: {why}; priority pass {','.join(order)}")
        fallback = priority_plan(scenario, options, progress, order=order, engine=engine, method="centralized")
        sweeps = stuck or {"agent": "*", "time": 0.0, "reason": why}
        plan = replace(fallback.plan, method="centralized",
                       failures=tuple(fallback.plan.failures) + ((sweeps,) if fallback.plan.failures else ()),
                       metrics={**fallback.plan.metrics, "conflicts_per_sweep": history,
                                "fallback": f"priority pass, order {','.join(order)}"})
        phases = {k: ctx.timer.seconds.get(k, 0.0) + fallback.phases.get(k, 0.0)
                  for k in {*ctx.timer.seconds, *fallback.phases}}
        return replace(fallback, plan=plan, phases=phases)
    for a in agents:
        if ctx.inspect:
            mark_choice(ctx, a, choices[a.id])
            record_prediction(ctx, a)
    ctx.occupancy.clear_scratch()
    pieces = {a.id: [(0.0, choices[a.id].arrival_time, choices[a.id])] for a in agents}
    for a in agents:
        states[a.id].arrived, states[a.id].arrived_at = True, choices[a.id].arrival_time
        states[a.id].position = ctx.planar_point(choices[a.id].vertices[-1])
    result = assemble(ctx, "centralized", pieces, states, failures + unmodelled_events(scenario, "centralized"))
    result.plan.metrics["conflicts_per_sweep"] = history
    return result
