"""Priority planning (paper section 6.3).

Guarantee: agents are planned one by one in priority order (the scenario's ``priority``, then file
order, or an explicit order); each avoids the actual trajectories of all higher-priority agents,
dilated by the separation, so every pair is separated whenever every agent finds a plan. One pass.
"""
from __future__ import annotations

from ..errors import InputError
from ..scenario import Scenario
from ..engine import FamilyTask, Local
from .result import PlanResult, assemble, unmodelled_events
from .single import (AgentState, Context, PlannerOptions, choose, forbidden_for, mark_choice,
                     record_prediction)


def priority_order(scenario: Scenario, order=None) -> list:
    if order:
        ids = {a.id: a for a in scenario.agents}
        missing = [i for i in order if i not in ids]
        if missing or len(set(order)) != len(ids):
            raise InputError("<command line>", "--priority-order", ",".join(order),
                             f"each of {', '.join(ids)} exactly once")
        return [ids[i] for i in order]
    indexed = list(enumerate(scenario.agents))
    indexed.sort(key=lambda ia: (ia[1].priority if ia[1].priority is not None else 1 << 30, ia[0]))
    return [a for _, a in indexed]


def plan(scenario: Scenario, options: PlannerOptions = PlannerOptions(), progress=None, order=None,
         engine=None, method: str = "sequential") -> PlanResult:
    """Plan agents one by one in priority order; ``engine`` computes the (map-only) families.
    ``method`` names the planner in the failures of the events it ignores (centralized's fallback
    pass is reported as centralized)."""
    ctx = Context.build(scenario, options, "sequential")
    say = progress or (lambda msg: None)
    states = {a.id: AgentState(ctx.planar_point(a.start), 0.0) for a in scenario.agents}
    pieces = {a.id: [] for a in scenario.agents}
    failures = []
    ordered = priority_order(scenario, order)
    tasks = [FamilyTask(a, states[a.id], own_only=True) for a in ordered]
    families = (engine or Local()).families(ctx, tasks, lambda aid: say(f"sequential: field {aid}"))
    ctx.occupancy.reset()
    for rank, (a, (fam, _)) in enumerate(zip(ordered, families)):
        say(f"sequential {rank + 1}/{len(scenario.agents)}: {a.id}")
        st = states[a.id]
        ctx.occupancy.clear_scratch()
        with ctx.timer.phase("prediction_sets"):
            forbidden = forbidden_for(ctx, fam, agent=a, state=st)
        choice, reason = choose(ctx, a, st, fam, forbidden)
        if choice is None:
            failures.append({"agent": a.id, "time": 0.0, "reason": reason.replace(
                "own prediction set covered by the others'", "blocked by higher-priority trajectories")})
            continue
        with ctx.timer.phase("aggregation"):
            mark_choice(ctx, a, choice)
            record_prediction(ctx, a)
            ctx.occupancy.add_scratch(+1, clear=True)
        pieces[a.id].append((0.0, choice.arrival_time, choice))
        st.arrived, st.arrived_at = True, choice.arrival_time
        st.position = ctx.planar_point(choice.vertices[-1])
    return assemble(ctx, "sequential", pieces, states, failures + unmodelled_events(scenario, method))
