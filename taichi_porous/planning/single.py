"""The single-agent step shared by every planner (DESIGN section 4, "Coordination"): an agent's
candidate family from its Darcy field, its prediction set, and the best candidate + speed profile
against a set of forbidden (slab, cell) pairs. Planners differ only in what they mark forbidden.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from .. import obstacles
from ..errors import SolverError
from ..grid import Grid
from ..kernels import occupancy as occ
from ..kernels import speed_profile as sp
from ..runtime import Timer
from ..scenario import Agent, Scenario
from .field import FieldOptions, field_grid, solve_field
from .paths import Family, arc_lengths, build_family, resample
from .prediction import Slabs, mark_radius, plan_slabs, windows


MARKS_BUDGET = 1 << 30  # bytes of sets ``mark`` keeps (one per agent: ~0.2-0.3 MB each on the bench cities)


@dataclass(frozen=True)
class PlannerOptions:
    field: FieldOptions = FieldOptions()
    family_slack: float = 0.1  # family = candidates no longer than (1 + slack) x the shortest
    max_candidates: int = 24
    slab_count: int | None = None  # target number of time slabs over the horizon (None: prediction.slab_target)
    update_interval: float | None = None  # s; None: one prediction-set computation at t = 0
    # family rounds per planning epoch: from round 2 on, each field is steered by the others'
    # current sets ("priority" rounds: one such round; a second would repeat it). Of sequential
    # rounds with updates, 2 took 0.68-0.73 of the time of 3 and landed about as many agents on the
    # 100-agent bench scale city (588 against 598 over seeds 0-7), but at 300 agents (seed 0) an
    # agent in the air was left covered at t = 120 s and planning stopped (38 arrived, against 147)
    rounds: int = 3
    # None: "priority" with updates and yield_to "priority", else "sequential".
    # "priority" (needs yield_to "priority"): in the placement's order, each field is steered by
    # the sets of the agents above it only, as they stand after their own steering: the sets it
    # must keep out of when placed (priority planning of the families; one round). Without updates
    # the choices are final and made together, and only mutual rounds let a higher agent make room
    # (the shipped city3d: its agent north covered under a priority round, before the placement
    # re-steered, solved under sequential ones); with updates every choice is revised at the
    # next one. "sequential": a
    # round's fields see every other set, as already replaced in it (Gauss-Seidel, in agent order);
    # "simultaneous": every field of a round sees the previous round's (Jacobi: independent, so an
    # engine runs them in parallel); "batched": sequential, except that consecutive steered agents
    # whose sets are apart (no slab of the steering window where their boxes meet), at most
    # round_batch of them, are steered together (block Gauss-Seidel: a batch runs in parallel)
    round_update: str | None = None
    round_batch: int = 8
    risk_gain: float = 3.0
    # when a priority round steers an agent's field: "blocked", when no speed profile on its
    # family keeps out of the sets above it over the rest of its flight; "overlap", when a vertex
    # of its family lies in a cell those sets hold in a slab in which it can be there (the test of
    # the other rounds with updates). On the 1000-agent bench scale city "blocked" steers 1510
    # agent-epochs against 5396, in 0.61x the time, and arrives 451 against 453 (README, Planning
    # at scale)
    priority_steer_when: str = "blocked"
    risk_lookahead: float | None = None  # s of others' prediction sets that steer a field (default: 2 updates or a quarter of the horizon)
    inspect: bool = False  # collect fields, streamlines and prediction sets for the viewer
    # decentralized: whom an agent avoids. "priority": the prediction sets of higher-priority agents
    # only (one side of each pair suffices for separation); "all": every other agent's (the paper's)
    yield_to: str = "priority"
    # each solve starts from the agent's previous potential (rounds, updates): a function of
    # shared information like everything else, and the same solution to the solver's tolerance.
    # MGPCG needs as many iterations from it as from zero (the risk changes kappa by 1e3 and the
    # source moves), but turning it off gives other plans, and on the 1000-agent bench scale city
    # (seed 0) that plan stopped at t = 150 s (an agent in the air left covered): README, Solver notes
    warm_start: bool = True
    # an agent's set marked once is copied out by the ``add`` after it and put back while its family
    # and state stay (the decentralized planner's rounds and placement passes mark each family
    # several times; the other planners do not ``add``, so nothing is copied); the same plans
    cache_marks: bool = True
    # a decentralized placement pass that repeats the last one up to an agent (the same agents in
    # the same order, with the same sets) keeps the count the last one built up to there (the sets
    # it put after that taken out, not the count zeroed and built again) and the placements made
    # there, instead of searching again: the same plans (a pass after a ground agent's promotion
    # repeats every agent in the air)
    repeat_choices: bool = True
    # with updates, an agent in the air starts each epoch from the rest of its last path (a
    # one-candidate family every agent can rebuild, ``continuation``) instead of a map-only field
    # from where it is: its field is solved again only when a round steers it
    continue_in_air: bool = True


@dataclass
class AgentState:
    """Where an agent is at the start of an epoch (shared information at an update)."""

    position: np.ndarray  # (3,) m
    time: float  # s
    heading: np.ndarray | None = None  # (3,) unit, None at the very start
    arrived: bool = False
    arrived_at: float | None = None
    airborne: bool = False  # in the airspace already (hovering until its start_time if later)


@dataclass(frozen=True)
class Choice:
    """One agent's pick: the candidate (P, 3) with its arc step, and the speed profile nodes."""

    vertices: np.ndarray
    arc_step: float
    length: float
    node_times: np.ndarray
    node_index: np.ndarray
    arrival_time: float

    def positions(self, times: np.ndarray) -> np.ndarray:
        return sp.positions_at(self.vertices, self.arc_step, self.node_times, self.node_index,
                               self.arrival_time, times)

    def heading_at(self, t: float) -> np.ndarray:
        """Unit tangent of the polyline where the UAV is at time t."""
        p = self.positions(np.array([t - 1e-6, t]))
        d = p[1] - p[0]
        n = np.linalg.norm(d)
        if n < 1e-12:
            d = self.vertices[-1] - self.vertices[-2]
            n = np.linalg.norm(d)
        return d / max(n, 1e-12)


@dataclass
class Context:
    """Everything shared by all agents of one planning run; arrays are allocated once."""

    scenario: Scenario
    options: PlannerOptions
    grid: Grid
    solid: np.ndarray  # bool (nx, ny, nz): obstacles dilated by clearance + vertex margin
    slabs: Slabs
    arc_step: float  # target vertex spacing (m)
    radius: float  # prediction-set dilation (m)
    occupancy: occ.Occupancy
    timer: Timer = field(default_factory=Timer)
    inspect: bool = False  # collect fields, streamlines and prediction sets for viewing
    inspection: dict = field(default_factory=dict)  # agent id -> dict of AgentInspection fields
    solver_iterations: list = field(default_factory=list)
    solver_residuals: list = field(default_factory=list)
    # family rounds: fields re-solved against the others' sets, and families kept (clear of them)
    steering: dict = field(default_factory=lambda: {"steered": 0, "kept": 0, "adopted": 0})
    warm_starts: dict = field(default_factory=dict)  # (agent id, goal index) -> float32 last potential
    components: np.ndarray | None = None  # int labels of the free cells' connected components (lazy)
    # ``mark`` keeps each agent's last marked set (``occ.Marks``, copied out by the ``add`` after
    # it) and puts it back instead of marking it again while the family and state are the same
    # (``PlannerOptions.cache_marks``)
    marks: dict = field(default_factory=dict)  # agent id -> (family, agent, state key, Marks)
    marks_bytes: int = 0  # held by ``marks``, at most MARKS_BUDGET
    mark_counts: dict = field(default_factory=lambda: {"marked": 0, "restored": 0})
    pending_marks: tuple | None = None  # (agent id, family, agent, state key, occupancy version) of the last mark

    @staticmethod
    def build(scenario: Scenario, options: PlannerOptions, method: str = "decentralized") -> "Context":
        grid = scenario.grid
        slabs = plan_slabs(scenario, options.slab_count, method, options.update_interval)
        # vertex spacing: half a cell, and fine enough that the speed lattice of one slab resolves
        # [v_min, v_max] (at least 4 admissible vertex counts per slab)
        arc_step = 0.5 * min(grid.spacing[: grid.ndim])
        for a in scenario.agents:
            if a.v_max > a.v_min:
                arc_step = min(arc_step, (a.v_max - a.v_min) * slabs.duration / 4.0)
        timer = Timer()
        with timer.phase("rasterize"):
            # pad by half a vertex spacing (points between vertices) plus the chord sagitta
            sag = max(a.v_max * a.omega_max for a in scenario.agents) * scenario.time_step**2 / 4.0
            solid = obstacles.solid_mask(scenario, grid, extra_radius=0.5 * arc_step + sag)
            solid.flags.writeable = False  # shared by every agent (kernels keep a read-only map uploaded)
        radius = max(mark_radius(scenario.separation, arc_step, a.v_max, a.omega_max, scenario.time_step)
                     for a in scenario.agents)
        with timer.phase("allocate"):
            occupancy = occ.occupancy_for(grid, slabs.count)
        return Context(scenario, options, grid, solid, slabs, arc_step, radius, occupancy, timer,
                       inspect=options.inspect)

    def planar_point(self, p) -> np.ndarray:
        p = np.asarray(p, float).copy()
        if self.grid.planar:
            p[2] = self.grid.z_plane
        return p


def goals_known_to_others(agent: Agent) -> list:
    """The goals the others plan this agent's prediction set over (paper eq. 7)."""
    return list(agent.goal_candidates) if agent.goal_candidates else [agent.goal]


def family(ctx: Context, agent: Agent, state: AgentState, goal, goal_index: int = 0, risk=None) -> Family:
    """Candidate family of ``agent`` from ``state`` to ``goal``: a deterministic function of shared
    information (state, goal, deadline, limits, map, and the risk field)."""
    if state.arrived:
        return Family.stationary(state.position)
    o = ctx.options
    t0 = max(state.time, agent.start_time)
    max_length = agent.v_max * (agent.arrival_time - t0)
    start = ctx.planar_point(state.position)
    goal = ctx.planar_point(goal)
    if max_length <= 0:
        return Family.empty()
    key = (agent.id, goal_index)
    with ctx.timer.phase("fields"):
        try:
            f = solve_field(ctx.grid, ctx.solid, start, goal, max_length=max_length, risk=risk, options=o.field,
                            x0=ctx.warm_starts.get(key) if o.warm_start else None)
        except SolverError as exc:  # no field, no candidate: the agent's failure says why (not a crash)
            ctx.warm_starts.pop(key, None)
            return Family.empty(f"the Darcy solve from {np.round(start, 2).tolist()} failed ({exc})")
    if o.warm_start:
        ctx.warm_starts[key] = f.u.astype(np.float32)
    if ctx.inspect and agent.id not in ctx.inspection:
        kz = int(f.grid.cell_of(start)[2])
        fx, fy, _ = field_grid(ctx.grid, o.field)[1]  # grid cells per field cell
        pressure = np.repeat(np.repeat(f.u[:, :, kz], fx, axis=0), fy, axis=1)
        ctx.inspection[agent.id] = {"pressure_slice": pressure, "slice_z": float(start[2]),
                                    "streamlines": f.lines.points.copy(), "prediction": None}
    ctx.solver_iterations.append(f.solve.iterations)
    ctx.solver_residuals.append(f.solve.relres)
    with ctx.timer.phase("candidates"):
        # |dz/ds| <= climb_max / v_max keeps |vz| <= climb_max at any speed up to v_max (none if >= 1)
        slope_max = None
        if not ctx.grid.planar and agent.climb_max is not None and agent.climb_max < agent.v_max:
            slope_max = agent.climb_max / agent.v_max
        fam = build_family(ctx.grid, ctx.solid, f.lines.points.astype(float), f.lines.status == 1, start, goal,
                           arc_step=ctx.arc_step, curvature_max=agent.omega_max / agent.v_max,
                           slope_max=slope_max, max_length=max_length, slack=o.family_slack,
                           max_candidates=o.max_candidates, heading=state.heading, goal_index=goal_index)
    return fam


def shared_family(ctx: Context, agent: Agent, state: AgentState, risk=None):
    """(shared, own): the family over every goal the others know (paper eq. 7, their union) and its
    true-goal part, from which the agent itself chooses."""
    goals = goals_known_to_others(agent)
    fams = [family(ctx, agent, state, g, i, risk) for i, g in enumerate(goals)]
    shared = Family.concat(fams)
    true_idx = next(i for i, g in enumerate(goals) if np.allclose(g, agent.goal))
    own = shared.take(np.flatnonzero(shared.goal_index == true_idx)) if shared.size else shared
    return shared, own


def continuation(ctx: Context, choice: Choice, t: float) -> Family:
    """The rest of ``choice``'s path from where its UAV is at time t (s), as a one-candidate
    family at the context's vertex spacing: a path the UAV can still fly from its state (it flies
    it now, on its current heading, within the limits it was built to)."""
    goal = int(choice.node_index[-1])
    s0 = float(sp.arc_at(choice.arc_step, choice.node_times, choice.node_index, choice.arrival_time,
                         np.array([t]))[0])
    k = min(int(np.floor(s0 / choice.arc_step)) + 1, goal)
    here = choice.positions(np.array([t]))
    pts = np.concatenate([here, choice.vertices[k:goal + 1]])
    length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    if length <= 1e-9:
        return Family.stationary(pts[-1])
    v = resample(pts[None], max(int(np.ceil(length / ctx.arc_step)) + 1, 3))
    length = float(np.nanmax(arc_lengths(v)))
    return Family(v, np.array([length / (v.shape[1] - 1)]), np.array([length]), np.zeros(1, int))


def mark(ctx: Context, agent: Agent, state: AgentState, fam: Family) -> None:
    """Mark the agent's prediction set for ``fam`` into the occupancy scratch (which it replaces);
    with ``cache_marks``, put back the copy of the same set when there is one (``add``)."""
    ctx.pending_marks = None
    if fam.size == 0:
        ctx.occupancy.clear_scratch()  # an empty set: the scratch must not keep the previous agent's
        return
    kept = _kept_marks(ctx, agent, state, fam)
    if kept is not None:
        ctx.occupancy.restore(kept)
        ctx.mark_counts["restored"] += 1
        return
    state_key = _state_key(state)
    p = fam.vertices.shape[1]
    arc = (fam.arc_step[:, None] * np.arange(p)[None, :]).astype(np.float32)
    ctx.occupancy.mark(fam.vertices.astype(np.float32), np.full(fam.size, p, np.int32), arc,
                       family_windows(ctx, agent, state, fam), ctx.radius)
    ctx.mark_counts["marked"] += 1
    if ctx.options.cache_marks and ctx.occupancy.can_snapshot:
        ctx.pending_marks = (agent.id, fam, agent, state_key, ctx.occupancy.version)


def _state_key(state: AgentState) -> tuple:
    """What of the state a set depends on besides the family (through its windows)."""
    return state.time, state.airborne, state.arrived


def _kept_marks(ctx: Context, agent: Agent, state: AgentState, fam: Family):
    """The copy of the agent's set for ``fam`` from ``state`` (``occ.Marks``) if one is kept."""
    kept = ctx.marks.get(agent.id) if ctx.options.cache_marks else None
    if kept is not None and kept[0] is fam and kept[1] is agent and kept[2] == _state_key(state):
        return kept[3]
    return None


def put(ctx: Context, agent: Agent, state: AgentState, fam: Family, sign: int) -> None:
    """count += sign x the agent's set for ``fam``: from its kept copy when there is one (the
    scratch is left as it was), else marked (``mark``, then ``add``: the scratch is left clear)."""
    kept = _kept_marks(ctx, agent, state, fam) if fam.size else None
    if kept is not None:
        ctx.occupancy.add_marks(kept, sign)
        ctx.mark_counts["restored"] += 1
        return
    mark(ctx, agent, state, fam)
    add(ctx, sign)


def add(ctx: Context, sign: int) -> None:
    """count += sign x scratch, the scratch cleared; a set ``mark`` has just marked is copied out
    in the same pass, for ``mark`` to put back."""
    pending, ctx.pending_marks = ctx.pending_marks, None
    copy = (pending is not None and pending[4] == ctx.occupancy.version  # the scratch is still that set
            and ctx.marks_bytes < MARKS_BUDGET)
    marks = ctx.occupancy.add_scratch(sign, clear=True, snapshot=copy)
    if copy:
        old = ctx.marks.get(pending[0])
        ctx.marks_bytes += marks.nbytes - (old[3].nbytes if old is not None else 0)
        ctx.marks[pending[0]] = (*pending[1:4], marks)


def forget_marks(ctx: Context) -> None:
    """Drop every kept set (``mark``)."""
    ctx.marks.clear()
    ctx.marks_bytes = 0


def family_windows(ctx: Context, agent: Agent, state: AgentState, fam: Family) -> np.ndarray:
    """(C, K, 2) arc windows (m) of ``fam`` flown from ``state`` at any admissible speed."""
    t0 = max(state.time, agent.start_time)
    return windows(fam, ctx.slabs, t0, agent.arrival_time if not state.arrived else t0, agent.v_min, agent.v_max,
                   ctx.scenario.after_arrival, present_from=state.time if state.airborne else None)


def choose(ctx: Context, agent: Agent, state: AgentState, fam: Family, forbidden: np.ndarray):
    """Best candidate (shortest, then earliest arrival) of ``fam`` under ``forbidden`` (C, K, P).

    Returns (Choice | None, reason | None); the reason states the failed condition of paper
    Theorem 2 (own prediction set empty, or covered by the others' at a slab)."""
    t0 = max(state.time, agent.start_time)
    if fam.size == 0:
        return None, "own prediction set is empty: " + why_no_candidates(ctx, agent, state, fam)
    times, slab_of_step = ctx.slabs.nodes(t0, agent.arrival_time)
    slab_shown = slab_of_step  # for the reason: the global slab, not the merged one below
    if len(times) > 2 and times[1] - times[0] < 0.5 * ctx.slabs.duration:
        # a sliver of a first step (an event off the slab grid) cannot resolve [v_min, v_max] on
        # the vertex lattice: merge it into the next step, which then avoids both slabs
        k0, k1 = slab_of_step[0], slab_of_step[1]
        forbidden = np.concatenate([forbidden, forbidden[:, k0:k0 + 1] | forbidden[:, k1:k1 + 1]], axis=1)
        times = np.delete(times, 1)
        slab_of_step = np.concatenate([[forbidden.shape[1] - 1], slab_of_step[2:]]).astype(np.int32)
        slab_shown = np.concatenate([[k1], slab_shown[2:]])
    p = fam.vertices.shape[1]
    lo_stretch, hi_stretch = fam.stretch()
    v_floor = chord_speed_floor(agent, ctx.scenario.time_step, float(fam.arc_step.max()) * hi_stretch)
    if v_floor / lo_stretch > agent.v_max / hi_stretch:
        # typically v_min = v_max (one cruise speed): no index speed keeps every chord within both
        return None, (f"no admissible speed on the {fam.size} candidates: none keeps every sampled chord "
                      f"({ctx.scenario.time_step:g} s) within [v_min, v_max] = [{agent.v_min:g}, {agent.v_max:g}] "
                      f"m/s, a chord across a bend being shorter than the arc (the least path speed that keeps "
                      f"the chords at v_min: {v_floor:.6g} m/s); one cruise speed needs v_min a little below v_max")
    with ctx.timer.phase("speed_profiles"):
        prof = sp.speed_profiles(forbidden, np.full(fam.size, p, np.int32), fam.arc_step.astype(np.float32),
                                 times, slab_of_step, v_floor / lo_stretch, agent.v_max / hi_stretch,
                                 hold=ctx.scenario.after_arrival == "hold")
        best = sp.best(prof, fam.length)
    if best < 0:
        blocked = prof.first_blocked[prof.first_blocked >= 0]
        if not blocked.size:  # every candidate ran out of time, none was walled in
            return None, (f"deadline: no speed profile in [v_min, v_max] on the {fam.size} candidates (shortest "
                          f"{float(fam.length.min()):.4g} m, against v_max x (arrival_time - t) = "
                          f"{agent.v_max * (agent.arrival_time - t0):.4g} m) reaches the goal by "
                          f"t={agent.arrival_time:g}s" + (" clear of the others' sets" if forbidden.any() else ""))
        step = int(blocked.max())
        t = float(times[min(step, len(times) - 1)])
        return None, f"own prediction set covered by the others' at t={t:.2f}s (slab {int(slab_shown[min(step, len(slab_shown) - 1)])})"
    return Choice(fam.vertices[best], float(fam.arc_step[best]), float(fam.length[best]), times,
                  prof.node_index[best], float(prof.arrival_time[best])), None


def chord_speed_floor(agent: Agent, time_step: float, segment: float) -> float:
    """Least path speed (m/s) at which every sampled chord (``time_step`` s apart) of a candidate is
    flown at ``agent.v_min`` at least: the plan's motion is linear between samples, and a chord
    across a bend is shorter than its arc. A path of curvature <= kappa = omega_max / v_max (the
    families' limit) turns by at most Theta = kappa (ds + segment) over an arc ds between two
    samples (its turns are at its vertices, ``segment`` m apart, at most ds / segment + 1 of them
    inside the arc, each of at most kappa x segment), and a chord of total turning
    Theta is at least ds cos(Theta / 2) long; so the floor is the fixed point of
    v = v_min / cos(Theta(v dt) / 2), at most v_max (a time step too long for any speed to keep
    the chords at v_min leaves v_max). The prediction sets keep v_min: a set for a wider speed
    range holds every trajectory of the narrower one."""
    if agent.v_min <= 0.0:
        return 0.0
    kappa = agent.omega_max / agent.v_max
    v = agent.v_min
    for _ in range(8):  # the map is a contraction for any turn the families allow
        half = 0.5 * kappa * (v * time_step + segment)
        if half >= 0.5 * np.pi:
            return agent.v_max
        v = min(agent.v_min / np.cos(half), agent.v_max)
    return float(min(v * (1.0 + 1e-9), agent.v_max))


def why_no_candidates(ctx: Context, agent: Agent, state: AgentState, fam: Family) -> str:
    """The first failed condition that leaves ``agent`` without a candidate: the deadline (the
    straight flight longer than ``v_max (T - t0)``, paper Theorem 2), a start or goal in the solid
    (obstacles dilated by the clearance and the planner's margin), a goal in another free component
    than the start, else the limits on the streamlines (turn rate, climb, length)."""
    t0 = max(state.time, agent.start_time)
    start, goal = ctx.planar_point(state.position), ctx.planar_point(agent.goal)
    reach = agent.v_max * (agent.arrival_time - t0)
    straight = float(np.linalg.norm(goal - start))
    if straight > reach:
        return (f"deadline: the straight flight from t={t0:g}s is {straight:.4g} m, more than v_max x "
                f"(arrival_time - t) = {agent.v_max:g} x {agent.arrival_time - t0:g} = {reach:.4g} m")
    cells = ctx.grid.cell_of(np.stack([start, goal]))
    for name, p, c in (("start", start, cells[0]), ("goal", goal, cells[1])):
        if ctx.solid[tuple(c)]:
            return (f"{name} {np.round(p, 4).tolist()} lies in solid: inside an obstacle or within "
                    f"obstacle_clearance ({ctx.scenario.obstacle_clearance:g} m) plus the planner's margin of it")
    if ctx.components is None:
        # 26- (8-) connected free components, computed once per run and only on a failure
        ctx.components = ndimage.label(~ctx.solid, structure=np.ones((3,) * 3, bool))[0]
    if ctx.components[tuple(cells[0])] != ctx.components[tuple(cells[1])]:
        return f"goal {np.round(goal, 4).tolist()} is walled in: no obstacle-free path joins it to the start"
    return (f"no candidate path (curvature <= omega_max / v_max = {agent.omega_max / agent.v_max:.3g} /m"
            + (f", slope <= climb_max / v_max = {agent.climb_max / agent.v_max:.3g}" if agent.climb_max else "")
            + f", length <= {reach:.4g} m)" + (f": {fam.note}" if fam.note else ""))


def trajectory_windows(ctx: Context, agent: Agent, choice: Choice, since: float | None = None) -> np.ndarray:
    """(1, K, 2) arc windows of an actual trajectory: slab k holds [s(t_k), s(t_k+1)] (tight);
    with ``since`` (s) the slabs that end by then are empty (the past, which nobody reads)."""
    edges = ctx.slabs.edges
    t0 = float(choice.node_times[0])
    s = sp.arc_at(choice.arc_step, choice.node_times, choice.node_index, choice.arrival_time,
                  np.clip(edges, t0, None))
    lo, hi = s[:-1], s[1:]
    empty = edges[1:] <= max(t0, since if since is not None else t0)
    if ctx.scenario.after_arrival == "remove":
        empty |= edges[:-1] >= choice.arrival_time
    lo = np.where(empty, 1.0, lo)
    hi = np.where(empty, 0.0, hi)
    return np.stack([lo, hi], axis=-1)[None].astype(np.float32)


def mark_choice(ctx: Context, agent: Agent, choice: Choice, since: float | None = None) -> None:
    """Mark an actual trajectory (as a one-candidate family with tight windows, from ``since``)
    into the scratch."""
    p = choice.vertices.shape[0]
    arc = (choice.arc_step * np.arange(p)[None, :]).astype(np.float32)
    ctx.occupancy.mark(choice.vertices[None].astype(np.float32), np.array([p], np.int32), arc,
                       trajectory_windows(ctx, agent, choice, since), ctx.radius)


def conflict_slab(ctx: Context, choice: Choice, own: bool = True, first: int = 0, last: int | None = None):
    """First slab in [first, last) in which ``choice`` passes a vertex cell the others hold (the
    count minus the scratch, or with ``own=False`` the count), with the speed search's margin of
    one vertex each side of a slab's arc window; None if there is none."""
    one = Family(choice.vertices[None], np.array([choice.arc_step]), np.array([choice.length]), np.zeros(1, int))
    forb = forbidden_for(ctx, one, own, slabs=(first, ctx.slabs.count if last is None else last))[0]  # (K, P)
    hit = (forb & reachable(trajectory_windows(ctx, None, choice), one)[0]).any(axis=1)[first:last]
    k = np.flatnonzero(hit)
    return int(first + k[0]) if k.size else None


def reachable(windows: np.ndarray, fam: Family) -> np.ndarray:
    """(C, K, P) bool: the vertices of ``fam`` inside each candidate's arc window per slab
    ``windows`` (C, K, 2) (m), with the speed search's margin of one vertex either side."""
    step = np.maximum(fam.arc_step, 1e-12).astype(windows.dtype)[:, None, None]  # in the windows' precision
    idx = np.arange(fam.vertices.shape[1])[None, None, :]
    lo, hi = windows[:, :, 0:1], windows[:, :, 1:2]
    return (idx >= np.floor(lo / step) - 1) & (idx <= np.ceil(hi / step) + 1) & (lo <= hi)


def forbidden_for(ctx: Context, fam: Family, own: bool = True, agent: Agent | None = None,
                  state: AgentState | None = None, slabs: tuple[int, int] | None = None) -> np.ndarray:
    """(C, K, P) bool: vertex cells marked by others per slab: count minus the scratch (``own``: the
    scratch holds the agent's own set, which the count includes), or the count (the agent is not in it).
    Only the slabs ``choose`` reads for ``agent`` flying from ``state`` (``flight_slabs``), or
    ``slabs`` = (first, end), are read when given; the others are False."""
    if fam.size == 0:
        return np.zeros((0, ctx.slabs.count, 2), bool)
    if agent is not None:
        slabs = flight_slabs(ctx, agent, state)
    return ctx.occupancy.forbidden(fam.vertices.astype(np.float32),
                                   np.full(fam.size, fam.vertices.shape[1], np.int32), own, slabs)


def flight_slabs(ctx: Context, agent: Agent, state: AgentState) -> tuple[int, int]:
    """(first, end) of the slabs ``choose`` reads for ``agent`` from ``state``: those of its speed
    profile's steps, and with ``after_arrival = "hold"`` every later one (its goal must stay free)."""
    t0 = max(state.time, agent.start_time)
    _, slab_of_step = ctx.slabs.nodes(t0, agent.arrival_time)
    if slab_of_step.size == 0:
        return 0, ctx.slabs.count
    end = ctx.slabs.count if ctx.scenario.after_arrival == "hold" else int(slab_of_step.max()) + 1
    return int(slab_of_step.min()), end


def record_prediction(ctx: Context, agent: Agent) -> None:
    """Keep the scratch (the agent's just-marked prediction set) as sparse [slab, i, j, k] rows."""
    if ctx.inspect and ctx.inspection.get(agent.id, {}).get("prediction") is None:
        ctx.inspection.setdefault(agent.id, {"pressure_slice": None, "slice_z": float(agent.start[2]),
                                             "streamlines": None})
        ctx.inspection[agent.id]["prediction"] = np.argwhere(ctx.occupancy.scratch_numpy()).astype(np.int32)
