"""Decentralized planning: paper Algorithm 2 with information updates (paper section 8.2).

Guarantee: each agent's family is a deterministic function of shared information (states at the
last update, goals or goal candidates, deadlines, limits, map), so every agent computes every
prediction set identically. Each agent picks a trajectory from its own family, which lies inside
the prediction set the others computed for it, and avoids the others' prediction sets over the
commit window [t_u, t_u + update_interval] and the next one: separation holds window by window
whenever every agent finds a plan, and the trajectories flown at the next update are clear of
each other over its window (an agent clear only up to the update could be left head-on to another,
too close for any turn). Without updates the commit window is the whole horizon.

Whom an agent avoids (``PlannerOptions.yield_to``): with "all" (paper Algorithm 2) every other
agent's prediction set, so two agents whose sets overlap can block each other; with "priority" (the
default) only those of higher priority (the scenario's ``priority``, then file order, or
``order``), and an agent that has arrived and holds its goal above all that still fly. One side per
pair suffices: the lower agent flies outside the higher one's set dilated by the separation, and the
higher one flies inside its own set, so the pair stays separated. The order is shared information,
so the plan stays decentralized.

Families come in rounds (``PlannerOptions.rounds``, ``round_update``): the first from the map
alone, later ones steered by the others' sets as risk. With updates and by priority there is one
"priority" round, in the placement's order: each agent whose family has no speed profile clear of
the sets of those above it as they stand, over the rest of its flight, is steered by them alone
(``PlannerOptions.priority_steer_when``), so one pass steers each agent by what it must keep out
of; an agent that finds no speed profile in a later placement pass (the sets above it changed: a
promotion, a held trajectory) is steered by those placed above it then and tried again, once per
pass. An agent in the air starts each epoch from the rest of its last path
(``continue_in_air``): a one-candidate family every agent can rebuild, solved again only if the
round steers it. Without updates the choices are final and made together, and only mutual
(sequential) rounds, in which every field sees every other set, let a higher agent make room.

At an update, an agent in the air whose new set is covered by higher ones (two UAVs closer than
v_max x a slab overlap in slab sweeps, whatever their real distance) holds the trajectory it
flies: its last choice, which every agent can rebuild like the family it came from. It ranks above
every other flying agent, with that trajectory's tight sweep for its set, so the others give way
to it; two held trajectories are checked against each other exactly (closest approach of their
sampled linear motion, as flown, over the commit window and the next), since both are known. A
held trajectory that meets one held above it is refused and its agent plans from its family at
the top; if that fails too, it holds its trajectory when that is clear over the commit window
alone, else planning stops. An agent that departs after the next update is not placed (a plan
found now would not be flown) nor, in a priority round, steered: its map-only set counts for the
others, and it plans at that update, like every agent. One on the ground whose set is empty over
every slab an epoch reads (its steering window, its commit window and the next) is not planned in
that epoch at all: it bears on no choice made then. While an agent waits at its start its
map-only family is a function of the agent alone, so it is computed once. A placement pass that
repeats the last one up to an agent (the same agents in the same order, with the same sets: a
promotion of an agent on the ground leaves every one in the air where it was) keeps the last
pass's count and choices up to there (``PlannerOptions.repeat_choices``; the same plan).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..scenario import Scenario
from .prediction import epoch_times
from .result import PlanResult, assemble
from .sequential import priority_order
from ..engine import FamilyTask, Local
from .single import (AgentState, Context, PlannerOptions, add, choose, conflict_slab, continuation, family_windows,
                     flight_slabs, forbidden_for, forget_marks, mark, mark_choice, put, reachable, record_prediction,
                     shared_family)


_REORDERS = 8  # at most, per epoch, by priority: promotions of a blocked agent to the top
# a placement pass that repeats the last one up to an agent takes the last pass's later sets out
# of the count unless that is this many more puts than zeroing it (~0.1 s on the 1000-agent bench
# city, a put there ~1 ms) and putting the repeated ones back
_REBUILD_PUTS = 64


def _others_risk(ctx, first_slab: int, last_slab: int, gain: float) -> np.ndarray:
    """Risk (nx, ny, nz) in [0, 1]: the fraction of slabs [first, last) in which the count grid
    (the others' prediction sets: the caller has taken the agent's own out) holds a cell, x gain."""
    return ctx.occupancy.occupied_fraction(first_slab, last_slab, gain=gain)


def _boxes_meet(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two sets' per-slab boxes (S, 6) [i0, i1, j0, j1, l0, l1] (inclusive; empty: i0 > i1)
    meet in some slab."""
    return bool((np.maximum(a[:, 0::2], b[:, 0::2]) <= np.minimum(a[:, 1::2], b[:, 1::2])).all(axis=1).any())


def _same(a: tuple, b: tuple) -> bool:
    """Whether two signatures (``plan``'s ``signature``) are of the same objects."""
    return all(x is y for x, y in zip(a, b))


def _samples(ctx, choice, t0: float, t1: float) -> np.ndarray:
    """(T, 3) positions (m) of ``choice`` on the plan's time base over [t0, t1]; NaN once a UAV
    that leaves on arrival is gone (a sample later than its arrival)."""
    step = ctx.scenario.time_step
    t = np.arange(round(t0 / step), round(t1 / step) + 1) * step
    p = choice.positions(t)
    if ctx.scenario.after_arrival == "remove":
        p[t > choice.arrival_time + step] = np.nan
    return p


def _closest_approach(a: np.ndarray, b: np.ndarray) -> float:
    """Least distance (m) of two UAVs moving linearly between common samples a, b (T, 3) (NaN:
    not in the airspace); inf when they share no segment."""
    d0, e = a[:-1] - b[:-1], (a[1:] - b[1:]) - (a[:-1] - b[:-1])
    with np.errstate(invalid="ignore"):
        tau = np.clip(-np.einsum("ij,ij->i", d0, e) / np.maximum(np.einsum("ij,ij->i", e, e), 1e-300), 0.0, 1.0)
        dist = np.linalg.norm(d0 + tau[:, None] * e, axis=1)
    dist = dist[np.isfinite(dist)]
    return float(dist.min()) if dist.size else np.inf


def _mark_kept(ctx, held, t_u: float) -> None:
    """Add the tight sweeps from t_u of the kept trajectories ``held`` [(agent, choice, ...)] to the count."""
    with ctx.timer.phase("prediction_sets"):
        for a, choice, *_ in held:
            mark_choice(ctx, a, choice, since=t_u)
            ctx.occupancy.add_scratch(+1, clear=True)


def _count_back(ctx, states, stay, later, held, t_u: float) -> None:
    """Bring the count of a placement pass's end back to its first agents: it holds the sets
    ``stay`` and ``later`` [(position, agent, family)] that the pass put, and the kept
    trajectories ``held`` [(agent, choice, ...)] from t_u; afterwards only ``stay`` and ``held``.
    ``later`` is taken out, unless that is more than ``_REBUILD_PUTS`` puts beyond zeroing the
    count and putting ``held`` and ``stay`` back."""
    with ctx.timer.phase("prediction_sets"):
        if len(later) <= len(stay) + _REBUILD_PUTS:
            for _, a, fam in reversed(later):
                put(ctx, a, states[a.id], fam, -1)
            ctx.occupancy.clear_scratch()
        else:
            ctx.occupancy.reset()
            _mark_kept(ctx, held, t_u)
            for _, a, fam in stay:
                put(ctx, a, states[a.id], fam, +1)


def hard_end_slab(slabs, t_end: float, interval, horizon: float) -> int:
    """End (exclusive) of the slabs over which an epoch's choices must clear the others' sets: its
    commit window, which ends at ``t_end`` (s, the next update), and the next one (module
    docstring); without updates (``interval`` None) the whole horizon."""
    return slabs.index(min(t_end + (interval or 0.0), horizon) - 1e-9) + 1


def land(ctx: Context, agent, state: AgentState, event):
    """The agent after an emergency landing order at ``event.at``: its goal becomes the ground
    point below it, its deadline ``at + within``; descending, it flies no faster than its climb
    limit (one whose v_min exceeds that limit keeps its speeds: it must glide down, and the point
    below may then be out of its reach within the climb limit, which its failure says). A
    hover-capable UAV (v_min = 0) first hovers long enough to turn onto the descent at omega_max
    (its leg starts then, and it is in its prediction set meanwhile). In a planar problem it stops
    where it is (returns None: it holds there)."""
    if ctx.grid.planar:
        return None
    v_max = agent.v_max
    if agent.climb_max is not None and agent.climb_max >= agent.v_min:
        v_max = min(agent.v_max, agent.climb_max)
    ground = (float(state.position[0]), float(state.position[1]), ctx.scenario.domain.min[2])
    start = event.at
    if agent.v_min == 0 and state.heading is not None:
        down = np.array([0.0, 0.0, -1.0])
        turn = float(np.arccos(np.clip(np.dot(state.heading, down), -1, 1)))
        start = event.at + np.ceil(turn / agent.omega_max / ctx.scenario.time_step + 1) * ctx.scenario.time_step
        state.heading = None  # it turns while hovering
    return replace(agent, goal=ground, goal_candidates=(), arrival_time=event.at + event.within,
                   start_time=start, v_max=v_max, v_min=min(agent.v_min, v_max))


def plan(scenario: Scenario, options: PlannerOptions = PlannerOptions(), progress=None, order=None,
         engine=None) -> PlanResult:
    """Plan every agent (module docstring); ``engine`` (``engine.Local()`` by default, or a
    ``RayEngine``) computes the families, the planner does the rest in this process."""
    if options.yield_to not in ("priority", "all"):
        raise ValueError(f"yield_to must be 'priority' or 'all', not {options.yield_to!r}")
    if options.round_update not in (None, "priority", "sequential", "simultaneous", "batched"):
        raise ValueError("round_update must be 'priority', 'sequential', 'simultaneous', 'batched' or None, "
                         f"not {options.round_update!r}")
    if options.round_update == "priority" and options.yield_to != "priority":
        raise ValueError("round_update 'priority' steers each field by the sets of higher-priority agents: "
                         "it needs yield_to 'priority'")
    if options.priority_steer_when not in ("blocked", "overlap"):
        raise ValueError(f"priority_steer_when must be 'blocked' or 'overlap', not {options.priority_steer_when!r}")
    if options.round_batch < 1:
        raise ValueError(f"round_batch must be >= 1, not {options.round_batch}")
    engine = engine or Local()
    ctx = Context.build(scenario, options)
    by_priority = options.yield_to == "priority"
    rank = {a.id: r for r, a in enumerate(priority_order(scenario, order))}
    agents = list(scenario.agents)
    step = scenario.time_step
    horizon = scenario.horizon
    interval, epochs = epoch_times(scenario, options.update_interval)
    round_update = options.round_update or ("priority" if interval and by_priority else "sequential")
    states = {a.id: AgentState(ctx.planar_point(a.start), 0.0) for a in agents}
    pieces: dict[str, list] = {a.id: [] for a in agents}
    failures: list[dict] = []  # agents in the air without a plan: planning stops at the first
    grounded: dict[str, dict] = {}  # agent id -> why it never takes off
    waiting: dict[str, tuple] = {}  # agent id -> (agent, its round-0 (shared, own)) while on the ground
    planned_for: dict = {}  # agent id -> the agent (its goal, deadline, limits) its last piece was planned for

    def on_last_path(a):
        """Whether a is in the air on a path planned for it as it now is: a landing order makes
        another agent of it, whose goal the rest of that path does not lead to (a landing UAV that
        hovers to turn starts its descent after the next update, so its old path stays the last
        piece meanwhile)."""
        return states[a.id].airborne and bool(pieces[a.id]) and planned_for.get(a.id) is a
    say = progress or (lambda msg: None)

    for e, t_u in enumerate(epochs):
        t_end = epochs[e + 1] if e + 1 < len(epochs) else horizon

        def departs_later(a):
            """a departs after the next update: it plans there, from its start and the sets of
            then, and no choice made now would be flown (it is neither steered nor placed now)."""
            return t_end < a.start_time

        # agents ordered to land now: the rest of their last path leads to the old goal, so they
        # never keep to it (without a landing plan, planning stops). An order to one that arrived
        # and left the airspace before now reaches nobody (one arriving now is still there)
        landing = {ev.agent for ev in scenario.events if abs(round(ev.at / step) * step - t_u) < 1e-9
                   and not (states[ev.agent].arrived and scenario.after_arrival == "remove"
                            and states[ev.agent].arrived_at < t_u - 1e-9)}
        for ev in scenario.events:
            if ev.agent in landing:  # one order per agent (the scenario format)
                k = next(i for i, a in enumerate(agents) if a.id == ev.agent)
                landed = land(ctx, agents[k], states[ev.agent], ev)
                if landed is None:  # it stops where it is: one holding at its goal is there already
                    if not states[ev.agent].arrived:
                        states[ev.agent].arrived, states[ev.agent].arrived_at = True, t_u
                else:
                    agents[k] = landed
                    states[ev.agent].arrived = False
        active = [a for a in agents if not (states[a.id].arrived and scenario.after_arrival == "remove")
                  and a.id not in grounded]
        for s in states.values():
            s.time = t_u
        forget_marks(ctx)  # the sets of the last epoch (its states)
        commit_end_slab = ctx.slabs.index(t_end - 1e-9) + 1
        lookahead_end_slab = hard_end_slab(ctx.slabs, t_end, interval, horizon)
        # the near future whose prediction sets steer the fields: commit window and the next one
        look = options.risk_lookahead or max(2 * (interval or horizon), 0.25 * horizon)
        risk_end_slab = min(ctx.slabs.index(t_u + look - 1e-9) + 1, ctx.slabs.count)
        # This epoch reads the count over the slabs before read_end only (steering, speed profiles
        # and held trajectories, see below). An agent on the ground that departs after them has an
        # empty set there, so it bears on no choice now, and its own would not be flown: it is
        # planned from the update its set first reaches into (its family would be the same one:
        # it still waits at its start)
        read_end = max(lookahead_end_slab, risk_end_slab)
        if read_end < ctx.slabs.count:
            active = [a for a in active if states[a.id].airborne or states[a.id].arrived
                      or a.start_time < ctx.slabs.edges[read_end]]
        # Families in rounds: round 0 from the map alone; in later rounds each agent's field is
        # steered by the others' prediction sets (the count minus its own). "sequential" rounds
        # (Gauss-Seidel, in the shared agent order) see the sets as they are replaced; in
        # "simultaneous" rounds (Jacobi) every field sees the previous round's, so a round's fields
        # are independent and the engine may run them in parallel. Everything is a function of
        # shared information, so every agent can repeat it.
        shared, own = {}, {}
        continued = set()  # agents flying the rest of their last path this epoch (``continuation``)

        def hold_course(a):  # a keeps to the rest of its last path (every agent can rebuild it)
            shared[a.id] = own[a.id] = continuation(ctx, pieces[a.id][-1][2], t_u)
            continued.add(a.id)
            ctx.steering["continued"] = ctx.steering.get("continued", 0) + 1

        head = f"epoch {e + 1}/{len(epochs)} t={t_u:.1f}s round"
        # round 0 of an agent still waiting at its start is a function of the agent alone (its
        # state is its start, its flight starts at start_time): computed at its first epoch, reused
        # one in the air starts from the rest of its last path (``PlannerOptions.continue_in_air``)
        resumed = {a.id for a in active if options.continue_in_air and on_last_path(a) and not states[a.id].arrived}
        fresh = [a for a in active if a.id not in resumed
                 and (states[a.id].airborne or waiting.get(a.id, (None,))[0] is not a)]
        tasks = [FamilyTask(a, states[a.id]) for a in fresh]
        computed = dict(zip((a.id for a in fresh),
                            engine.families(ctx, tasks, lambda aid: say(f"{head} 1: field {aid}"))))
        for a in active:
            if a.id in resumed:
                waiting.pop(a.id, None)
                hold_course(a)
                continue
            sh, ow = computed[a.id] if a.id in computed else waiting[a.id][1]
            if states[a.id].airborne:
                waiting.pop(a.id, None)
            else:
                waiting[a.id] = (a, (sh, ow))
            shared[a.id], own[a.id] = sh, ow
            if ow.size == 0 and on_last_path(a) and not states[a.id].arrived:
                # no new candidate from its state (typically: none turns off its heading within the
                # limits): it keeps flying the rest of its last path, which every agent can rebuild
                # (the last choice is a function of shared information like the family it came from)
                hold_course(a)
        by_rank = round_update == "priority"
        with ctx.timer.phase("aggregation"):
            ctx.occupancy.reset()
            ctx.occupancy.track(ctx.slabs.index(t_u), risk_end_slab)  # the window every risk field reads
            for a in active if not by_rank else ():  # priority rounds build the count as they go
                put(ctx, a, states[a.id], shared[a.id], +1)

        risk_slabs = slice(ctx.slabs.index(t_u), risk_end_slab)

        def take_out(a, marked=False):  # the count without a's set (``marked``: the scratch holds it)
            if marked:
                add(ctx, -1)
            else:
                put(ctx, a, states[a.id], shared[a.id], -1)

        def put_in(a):
            put(ctx, a, states[a.id], shared[a.id], +1)

        def in_conflict(a, counted=True):
            """Whether a's field is steered this round. ``counted``: the count holds a's set, which
            is left in the scratch (the others' sets are the count minus the scratch); else the
            count holds the others' only. "Blocked": when no speed profile on its family keeps out
            of the others' current sets over the rest of its flight (steering serves to find one);
            without updates, and in priority rounds (``PlannerOptions.priority_steer_when``). In
            the other rounds with updates, "overlap": when a vertex of its family lies in a cell
            the others' sets hold in a slab of the steering window in which the agent can be at
            that vertex (its own window there, one vertex either side): the next epoch starts from
            where it then is, and families steered apart leave room for it (measured: keeping
            those that had a profile over the two windows a choice reads left the Fig. 11 pair
            covered at the first update). Either test is a function of shared information like
            the rest; an empty family is steered."""
            if counted:
                mark(ctx, a, states[a.id], shared[a.id])
            if interval and (options.priority_steer_when == "overlap" or not by_rank):
                fam = shared[a.id]
                if fam.size == 0:
                    return True
                forbidden = forbidden_for(ctx, fam, counted, slabs=(risk_slabs.start, risk_slabs.stop))
                return bool((forbidden & reachable(family_windows(ctx, a, states[a.id], fam), fam)).any())
            forbidden = forbidden_for(ctx, own[a.id], counted, agent=a, state=states[a.id])
            return own[a.id].size == 0 or choose(ctx, a, states[a.id], own[a.id], forbidden)[0] is None

        def steer_by_priority(r):
            """One "priority" round: in the placement's order (those holding at their goals, then
            those in the air, then by rank), each agent is tested against the sets of those above
            it as they now stand, which the count then holds, and steered by them alone; then its
            set joins the count. These are the sets it must keep out of when it is placed. One
            departing after the next update joins with its map-only set, untested: it is steered
            in the epoch it departs in, from the sets of then."""
            with ctx.timer.phase("aggregation"):
                for a in active:
                    if states[a.id].arrived:
                        put_in(a)
            for a in sorted(moving, key=lambda a: (not states[a.id].airborne, rank[a.id])):
                if departs_later(a):  # its family stays the map-only one
                    with ctx.timer.phase("aggregation"):
                        put_in(a)
                    continue
                with ctx.timer.phase("aggregation"):
                    conflict = in_conflict(a, counted=False)
                    if not conflict:
                        put_in(a)
                    else:
                        risk = others_risk()
                ctx.steering["steered" if conflict else "kept"] += 1
                if conflict:
                    say(f"{head} {r + 1}: field {a.id}")
                    keep(a, *shared_family(ctx, a, states[a.id], risk))
                    with ctx.timer.phase("aggregation"):
                        put_in(a)

        def others_risk():
            return _others_risk(ctx, risk_slabs.start, risk_slabs.stop, options.risk_gain)

        def keep(a, new_shared, new_own):
            # else keep the previous family: no candidate under this steering, or a detour so long
            # that no speed profile reaches the goal by the deadline even in an empty sky
            if new_own.size and flyable(a, new_own):
                shared[a.id], own[a.id] = new_shared, new_own
                continued.discard(a.id)
                ctx.steering["adopted"] += 1

        def flyable(a, fam):
            clear = np.zeros((fam.size, ctx.slabs.count, fam.vertices.shape[1]), bool)
            return choose(ctx, a, states[a.id], fam, clear)[0] is not None

        def steer_in_batches(r):
            """One "batched" round: agent by agent as "sequential", except that a steered agent
            waits in a batch (of at most round_batch) instead of being steered at once. An agent
            whose set is apart from the sets of all those waiting (their slab boxes over the
            steering window never meet) is tested, and joins, against the count as it stands; one
            whose set meets a waiting one's first lets the batch go: the batch's fields, each
            steered by the count with the batch's old sets in it, run together, and the sets are
            replaced in agent order. With batches of one this is the sequential round. Which
            agents share a batch is a function of shared information, so every agent forms the
            same batches."""
            batch = []  # (agent, slab boxes of its set, its risk field)

            def flush():
                if batch:
                    tasks = [FamilyTask(a, states[a.id], risk) for a, _, risk in batch]
                    new = engine.families(ctx, tasks, lambda aid: say(f"{head} {r + 1}: field {aid}"))
                    with ctx.timer.phase("aggregation"):
                        for (a, _, _), fam in zip(batch, new):
                            take_out(a)
                            keep(a, *fam)
                            put_in(a)
                    ctx.steering["batches"] = ctx.steering.get("batches", 0) + 1
                    batch.clear()

            for a in moving:
                while True:
                    with ctx.timer.phase("aggregation"):
                        conflict = in_conflict(a)
                        boxes = (ctx.occupancy.scratch_slab_boxes(risk_slabs.start, risk_slabs.stop)
                                 if conflict or batch else None)
                        wait = any(_boxes_meet(boxes, other) for _, other, _ in batch)
                        if conflict and not wait:  # the others' sets as they stand: the count minus a's
                            take_out(a, marked=True)
                            batch.append((a, boxes, others_risk()))
                            put_in(a)
                        ctx.occupancy.clear_scratch()
                    if not wait:
                        break
                    flush()  # a's set meets one waiting: the batch goes first, then a is tested again
                ctx.steering["steered" if conflict else "kept"] += 1
                if len(batch) >= options.round_batch:
                    flush()
            flush()

        moving = [a for a in active if not states[a.id].arrived]
        # a second priority round would test and steer every agent against the same sets again
        for r in range(1, min(options.rounds, 2) if by_rank else options.rounds):
            if by_rank:
                steer_by_priority(r)
            elif round_update == "simultaneous":
                new = {}
                with ctx.timer.phase("aggregation"):
                    steered = []
                    for a in moving:
                        if in_conflict(a):
                            steered.append(a)
                        ctx.occupancy.clear_scratch()
                ctx.steering["steered"] += len(steered)
                ctx.steering["kept"] += len(moving) - len(steered)
                for lo in range(0, len(steered), engine.batch):
                    chunk = steered[lo:lo + engine.batch]
                    tasks = []
                    with ctx.timer.phase("aggregation"):
                        for a in chunk:
                            take_out(a)
                            tasks.append(FamilyTask(a, states[a.id], others_risk()))
                            put_in(a)  # the others of this round still see it
                    new.update(zip((a.id for a in chunk),
                                   engine.families(ctx, tasks, lambda aid: say(f"{head} {r + 1}: field {aid}"))))
                with ctx.timer.phase("aggregation"):
                    for a in steered:
                        take_out(a)
                        keep(a, *new[a.id])
                        put_in(a)
            elif round_update == "batched":
                steer_in_batches(r)
            else:
                for a in moving:
                    with ctx.timer.phase("aggregation"):
                        conflict = in_conflict(a)
                        if not conflict:
                            ctx.occupancy.clear_scratch()
                    ctx.steering["steered" if conflict else "kept"] += 1
                    if not conflict:
                        continue
                    say(f"{head} {r + 1}: field {a.id}")
                    with ctx.timer.phase("aggregation"):
                        take_out(a, marked=True)
                        risk = others_risk()
                    keep(a, *shared_family(ctx, a, states[a.id], risk))
                    with ctx.timer.phase("aggregation"):
                        put_in(a)
        if ctx.inspect:  # the viewer's copy of each set (a mark per agent and epoch, for nothing otherwise)
            for a in active:
                mark(ctx, a, states[a.id], shared[a.id])
                record_prediction(ctx, a)
            ctx.occupancy.clear_scratch()
        # By priority, an agent in the air whose set is covered by higher ones keeps the trajectory
        # it flies (its last choice, which every agent can rebuild like the family it came from)
        # and ranks above every other flying agent, with that trajectory's tight sweep for its set:
        # the others now give way to it, and the kept ones are checked against each other. Another
        # agent whose set is covered moves to the top and the epoch's choices are made again (a
        # deterministic function of shared information, like the rest). When no order helps, one
        # last pass places the agents below the blocked one without it: an agent that departs
        # before the next update and has no plan stays on the ground for good (not in the
        # airspace; every agent knows it, by the same function of shared information; a later
        # take-off would leave its start_time); one departing later plans again then. One in the
        # air cannot stop: then planning stops.
        give_up = shrunk = False
        kept, refused = {}, set()  # agent id -> its last choice, held this epoch; ids that cannot hold it
        clear_now, short_hold = set(), set()  # refused ids clear over this window; those held over it only
        t_look = min(t_end + (interval or 0.0), horizon)
        n_commit = int(round(t_end / step) - round(t_u / step)) + 1  # samples of a held trajectory up to t_end
        first_slab = ctx.slabs.index(t_u)
        reorders = 0
        resteered = {}  # agent id -> the placement pass that steered its field again

        def signature(a):
            """What a's placement depends on besides those placed above it: itself, its families, and
            the trajectory it holds (and how), if it holds one. A pass repeats the last one while
            every agent so far has the signature it had then (compared by identity, ``_same``):
            then the count it is placed against is the same, and so is its placement."""
            return a, shared[a.id], own[a.id], kept.get(a.id), a.id in short_hold

        # per agent of the last pass, in order, up to its first miss: (signature, choice or None,
        # its entry in held or None)
        last_pass = []
        last_puts = []  # (position, agent, family) of every set the last pass put in the count, in order
        last_kept_at = None  # position at which the last pass marked the kept trajectories (None: none kept)
        for placement in range(2 * len(active) + _REORDERS + 3 if by_priority else 1):
            choices, epoch_failures, to_keep, waiting_now = {}, [], [], set()
            placed = False
            if by_priority:
                # an agent holding at its goal cannot give way: it ranks above every flying one;
                # then those keeping their trajectories; one in the air ranks above those still on
                # the ground, since it cannot stay out of the airspace (without a plan it stops the
                # planning; they would stay grounded)
                active.sort(key=lambda a: (not states[a.id].arrived, a.id not in kept, not states[a.id].airborne,
                                           rank[a.id]))
            # the count holds the sets of the agents already placed: the last pass's, taken out
            # back to the part of it this pass repeats (the first ``same`` agents), else none
            same = 0
            if by_priority and options.repeat_choices:
                while same < min(len(last_pass), len(active)) and _same(last_pass[same][0], signature(active[same])):
                    same += 1
                if last_kept_at is not None and last_kept_at >= same:
                    same = 0  # the kept trajectories' marks are not kept: the count is built anew
            puts = [x for x in last_puts if x[0] < same]  # positions rise: the rest come after
            if same:
                _count_back(ctx, states, puts, last_puts[len(puts):],
                            [x[2] for x in last_pass[:same] if x[2] is not None], t_u)
                ctx.steering["repeated"] = ctx.steering.get("repeated", 0) + same
            elif by_priority:
                ctx.occupancy.reset()
            held = []  # (agent, choice, samples, short) of the kept trajectories placed so far, marked after the last
            this_pass = last_pass[:same]
            kept_at = last_kept_at if same else None
            for i, a in enumerate(active):
                st = states[a.id]
                if i < same:  # placed as on the last pass: its set is in the count
                    _, choice, held_entry = this_pass[i]
                    if held_entry is not None:
                        held.append(held_entry)
                        choices[a.id] = choice
                        continue
                    placed = placed or bool(held)  # the kept ones' marks are in the count too
                    if choice is not None:
                        choices[a.id] = choice
                    elif not st.arrived:
                        waiting_now.add(a.id)
                    continue
                if a.id in kept:
                    # against those holding at their goals (the count so far) by their sets, against
                    # the kept ones above it exactly: both trajectories are known, and their slab
                    # sweeps would overlap for any two UAVs closer than v_max x a slab. Over this
                    # window and the next, like every choice (over this one only as a last resort)
                    short = a.id in short_hold
                    with ctx.timer.phase("prediction_sets"):
                        ctx.occupancy.clear_scratch()
                        samples = _samples(ctx, kept[a.id], t_u, t_look)
                        k = conflict_slab(ctx, kept[a.id], own=False, first=first_slab, last=lookahead_end_slab)
                        k_now = k is not None and k < commit_end_slab
                        near_now, near_later = [], []  # kept ones it meets before t_end, and only after
                        for b, _, other, _ in held:
                            if _closest_approach(samples[:n_commit], other[:n_commit]) < scenario.separation:
                                near_now.append(b.id)
                            # over the next window too, also against one held short: that one
                            # flies on along the same trajectory and is held again at the next
                            # update (the 1000-agent bench city stopped there, two held 6.7 m apart)
                            elif not short and _closest_approach(samples, other) < scenario.separation:
                                near_later.append(b.id)
                    later = not short and ((k is not None and not k_now) or bool(near_later))
                    if k_now or near_now or later:
                        if not (k_now or near_now):
                            clear_now.add(a.id)  # clear of them up to the next update
                        near = near_now or near_later
                        where = (f"meets those holding at their goals at t={ctx.slabs.edges[k]:.2f}s (slab {k})"
                                 if k_now or (k is not None and not near) else
                                 f"comes closer than the separation to the kept {near[0]}")
                        epoch_failures.append({"agent": a.id, "time": round(t_u, 6), "kept": True, "reason": (
                            "own prediction set covered by the higher-priority agents', and the trajectory it "
                            f"flies {where} before t={t_end if short else t_look:g}s")})
                        break
                    choices[a.id] = kept[a.id]
                    held.append((a, kept[a.id], samples, short))
                    this_pass.append((signature(a), kept[a.id], held[-1]))
                    continue
                if held and not placed:
                    _mark_kept(ctx, held, t_u)
                    placed, kept_at = True, i
                if not st.arrived and departs_later(a):  # its set counts for those below it
                    waiting_now.add(a.id)
                elif not st.arrived:
                    say(f"epoch {e + 1}/{len(epochs)} t={t_u:.1f}s: speed profile {a.id}")
                    with ctx.timer.phase("prediction_sets"):
                        if not by_priority:  # the count holds a's set: the scratch is subtracted
                            mark(ctx, a, st, shared[a.id])
                        fam = own[a.id]
                        # hard over the commit window and the next one (without updates, over the
                        # whole flight): a UAV clear of the others only up to the next update can be
                        # left there head-on to one, too close for any turn within its limits; so
                        # trajectories held at that update are clear of each other over its window.
                        # Later slabs are not read (False)
                        first, end = flight_slabs(ctx, a, st)
                        if interval:
                            end = min(end, lookahead_end_slab)
                        forbidden = forbidden_for(ctx, fam, own=not by_priority, slabs=(first, end))
                    choice, reason = choose(ctx, a, st, fam, forbidden)
                    if (choice is None and by_rank and placement > 0 and resteered.get(a.id) != placement
                            and options.rounds > 1):
                        # the sets above it changed since its priority round (an agent promoted or
                        # holding): it is steered by them as they now stand, and tried again
                        resteered[a.id] = placement
                        ctx.steering["resteered"] = ctx.steering.get("resteered", 0) + 1
                        with ctx.timer.phase("aggregation"):
                            risk = others_risk()
                        keep(a, *shared_family(ctx, a, st, risk))
                        fam = own[a.id]
                        with ctx.timer.phase("prediction_sets"):
                            forbidden = forbidden_for(ctx, fam, own=False, slabs=(first, end))
                        choice, reason = choose(ctx, a, st, fam, forbidden)
                    if choice is None:
                        if by_priority:
                            reason = reason.replace("covered by the others'", "covered by the higher-priority agents'")
                            if on_last_path(a):
                                if a.id not in refused:
                                    to_keep.append(a)  # placed on the next pass, above the flying ones
                                    this_pass.append(None)  # a miss: nothing below it repeats
                                    continue
                                if a.id in clear_now and a.id not in short_hold:
                                    # last resort: it holds its trajectory, clear up to the next update
                                    short_hold.add(a.id)
                                    to_keep.append(a)
                                    this_pass.append(None)
                                    continue
                        epoch_failures.append({"agent": a.id, "time": round(t_u, 6), "reason": reason})
                        if by_priority and (st.airborne or not give_up):
                            break
                        this_pass.append(None)
                        continue
                    else:
                        choices[a.id] = choice
                if by_priority:
                    with ctx.timer.phase("prediction_sets"):
                        put(ctx, a, st, shared[a.id], +1)
                    puts.append((i, a, shared[a.id]))
                this_pass.append((signature(a), choices.get(a.id), None))
            if held and not placed:
                _mark_kept(ctx, held, t_u)
                kept_at = len(active)
            # up to its first miss (an agent without a choice leaves its set out of the count)
            last_pass = this_pass[:this_pass.index(None)] if None in this_pass else this_pass
            last_puts, last_kept_at = puts, kept_at
            if to_keep:  # whatever else failed on this pass is tried again with them kept
                kept.update((a.id, pieces[a.id][-1][2]) for a in to_keep)
                ctx.steering["held_trajectories"] = ctx.steering.get("held_trajectories", 0) + len(to_keep)
                continue
            if not epoch_failures or not by_priority or give_up:
                break
            blocked = epoch_failures[0]["agent"]
            if epoch_failures[0].get("kept"):
                # its trajectory meets one kept above it: it plans from its family again, at the top
                del kept[blocked]
                refused.add(blocked)
                rank[blocked] = min(rank.values()) - 1
                continue
            flying = [a.id for a in active if not states[a.id].arrived and a.id not in kept]
            if own[blocked].size == 0 or flying[0] == blocked or reorders >= _REORDERS:
                # its own set is empty, nobody flying ranks above it, or the reorders are spent
                if states[blocked].airborne:
                    # last resort before planning stops: it and every airborne agent above it keep
                    # to the rest of their last paths, whose sets are a single path's sweep (a
                    # deterministic step like the reorders)
                    if shrunk:
                        break
                    shrunk = True
                    above = active[:next(i for i, a in enumerate(active) if a.id == blocked) + 1]
                    narrowed = [a for a in above if on_last_path(a) and not states[a.id].arrived
                                and a.id not in continued and a.id not in kept]
                    if not narrowed:
                        break
                    for a in narrowed:
                        hold_course(a)
                    continue
                give_up = True
                continue
            reorders += 1
            rank[blocked] = min(rank.values()) - 1
        if waiting_now:
            ctx.steering["later_departures"] = ctx.steering.get("later_departures", 0) + len(waiting_now)
        for f in epoch_failures:
            f.pop("kept", None)
            if not states[f["agent"]].airborne:
                grounded[f["agent"]] = f
        failures.extend(f for f in epoch_failures if states[f["agent"]].airborne)
        if failures:
            break
        for a in active:
            st = states[a.id]
            if a.id not in choices:
                continue  # as one that departs later: its state stays its start
            c = choices[a.id]
            stop = min(t_end, c.arrival_time)
            pieces[a.id].append((t_u, stop, c))
            planned_for[a.id] = a
            st.airborne = True
            if c.arrival_time <= t_end + 1e-9:
                st.arrived, st.arrived_at = True, c.arrival_time
                st.position = ctx.planar_point(c.vertices[-1])
            else:
                st.position = c.positions(np.array([t_end]))[0]
                st.heading = c.heading_at(t_end)
        if all(states[a.id].arrived or a.id in grounded for a in agents):
            break

    failures.extend(grounded.values())
    unfinished = [a.id for a in agents if not states[a.id].arrived and not any(f["agent"] == a.id for f in failures)]
    stopped = sorted({f["agent"] for f in failures})
    for aid in unfinished:
        why = (f"not planned past t={failures[0]['time']:g}s: planning stopped at the failure of {', '.join(stopped)}"
               if failures else "did not reach its goal by the horizon")
        failures.append({"agent": aid, "time": failures[0]["time"] if failures else horizon, "reason": why})
    return assemble(ctx, "decentralized", pieces, states, failures)
