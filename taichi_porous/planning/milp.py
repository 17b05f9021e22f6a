"""MILP baseline (scipy.optimize.milp / HiGHS) for small teams: the reference of paper section 6.1.1.

Table 1's normalized cost of a planner is its total length / this planner's on the same scenario.

Model. Decision times tau_0 < ... < tau_K lie on the scenario's time base (a regular stride plus
every agent's start and deadline sample) and motion is linear between them, so the plan sampled on
the time base *is* the model's trajectory. Agent i has positions p_i(k) (planar: R^2, else R^3),
at its start up to its start step and at its goal from its deadline step on (held there, or gone
with ``after_arrival = "remove"``); d_i(k) = p_i(k+1) - p_i(k).

* Norm: |d|_M of the regular M-gon (M a power of two) in the lifted form of Ben-Tal and Nemirovski
  (O(log M) rows and columns): cos(pi/M) |d| <= |d|_M <= |d|; 3D nests it on (|d_xy|_M, d_z). Each
  agent's polygon is turned to have a face normal on its start-goal line: straight flight is exact.
* Speed: |d|_M <= v_max dt c with c such that the true speed stays <= v_max; climb_max bounds
  |d_z| exactly. v_min and the turn rate are not modelled (non-convex); speeds below v_min before
  arrival are reported in metrics["milp"]["v_min_violations"].
* Objective: sum of l_i(k) >= |d_i(k)|_M (a lower bound of the true length).
* Disjunctions: every pair's separation and every agent's obstacle avoidance is "some face f holds
  at both ends of the interval": n_f . r(tau_k) >= b_f and n_f . r(tau_k+1) >= b_f, r = p_i - p_j
  (or p_i). r is linear in t on the interval, so the face holds in continuous time; the faces are
  those of a polygon circumscribing the separation disc (or the dilated obstacle), so the true
  distance holds too. One binary per face and interval, big-M from reachable sets: no margin
  argument about what happens between decision times is needed.

Solution. (1) A priority plan of the same model (each agent's MILP against the trajectories of
those before it) gives an upper bound. (2) Lazy constraint generation on the full model: solve
without disjunctions, add those the solution violates (with their neighbouring intervals), repeat;
every round is a relaxation, so its dual bound is a lower bound of the model, and a conflict-free
solution is optimal within the gap. Scouting rounds use a loose gap, the complete set is then solved
at ``mip_rel_gap``; the rounds stop once the bound is within the gap of a known plan or at the time
limit. (3) The better plan's faces are fixed and the LP re-solved with a 1024-gon norm
(``_POLISH_SIDES``): no big-M slack, and a length within 5e-6 of Euclidean-optimal for that
homotopy class and timing pattern. ``lower_bound`` (and ``gap``, ``certified_gap`` = total length /
lower_bound - 1) hold for the model with speed limit v_max cos(pi/M) cos(pi/1024) (squared in 3D),
polygonal separation and these decision steps.

Obstacles: boxes exactly (dilated by the clearance), cylinders and spheres through circumscribing
polytopes (conservative); mesh and grid-map obstacles and events are reported as failures.
"""
from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import Bounds, LinearConstraint, milp

from ..io.plan import AgentPlan, Plan
from ..scenario import Box, Cylinder, Scenario, Sphere
from .result import PlanResult, time_base, unmodelled_events

NOTE = "point-mass model: no turn-rate or v_min constraint"
UNMODELLED = ("turn_rate", "speed_min")  # the verifier's checks this model does not try to meet
_KEYS = ("time_limit", "steps", "polygon_sides", "separation_sides", "obstacle_sides", "mip_rel_gap", "lazy")
_POLISH_SIDES = 1024
_WINDOW = 1  # a violated disjunction enters the model with this many neighbouring intervals each side
_SCOUT_GAP = 1e-2  # relative MIP gap of the scouting rounds
_SEQUENTIAL_GAP = 1e-3  # relative MIP gap of the priority plan's single-agent problems
_DESCENT_SWEEPS = 3  # at most, over all agents, after the priority plan


def plan(scenario: Scenario, options=None, progress=None, *, time_limit: float = 60.0, steps: int | None = None,
         polygon_sides: int = 256, separation_sides: int = 4, obstacle_sides: int = 8, mip_rel_gap: float = 1e-4,
         lazy: bool = True) -> PlanResult:
    """Minimum total path length plan of all agents; ``metrics["milp"]`` reports the solve.

    ``options``: the planners' common argument; a mapping may override any keyword below; anything
    else (e.g. the PDE planners' PlannerOptions) is ignored. ``time_limit`` (s) bounds the priority
    plan and the MILP rounds (the polish LP comes after); ``steps``: regular decision intervals over
    the horizon (default 12); ``polygon_sides``: the MILP's norm polygon (power of two >= 8);
    ``separation_sides`` (even, planar; 3D uses the 6 axis faces) and ``obstacle_sides`` (cylinders,
    sphere slices): circumscribing polygons; ``mip_rel_gap``: the final rounds' relative gap;
    ``lazy``: constraint generation (else all disjunctions at once).
    """
    kw = dict(time_limit=time_limit, steps=steps, polygon_sides=polygon_sides, separation_sides=separation_sides,
              obstacle_sides=obstacle_sides, mip_rel_gap=mip_rel_gap, lazy=lazy)
    if isinstance(options, Mapping):
        unknown = set(options) - set(_KEYS)
        if unknown:
            raise ValueError(f"unknown MILP options {sorted(unknown)}; known: {', '.join(_KEYS)}")
        kw.update(options)
    m = kw["polygon_sides"]
    if m < 8 or m & (m - 1) or m > _POLISH_SIDES:
        raise ValueError(f"polygon_sides must be a power of two in [8, {_POLISH_SIDES}]")
    if kw["separation_sides"] < 4 or kw["separation_sides"] % 2 or kw["obstacle_sides"] < 4:
        raise ValueError("separation_sides must be even >= 4 and obstacle_sides >= 4")
    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    phases: dict[str, float] = {}
    fine = time_base(scenario.horizon, scenario.time_step)
    info = {"status": "infeasible", "gap": None, "objective": None, "lower_bound": None, "seconds": 0.0,
            "binaries": 0, "decision_steps": 0, "rounds": 0, "note": NOTE, "unmodelled_checks": UNMODELLED,
            "separation_model": (f"{kw['separation_sides']}-gon" if scenario.planar else "cube") +
            f" circumscribing the {scenario.separation:g} m disc, face held over each decision interval"}
    P = tl = None
    failures = _unsupported(scenario)
    if not failures:
        t0 = time.perf_counter()
        tl = _Timeline.build(scenario, fine, kw["steps"] or 12)
        model = _Model(scenario, tl, kw)
        info["decision_steps"] = len(tl.tau) - 1
        failures = model.failures
        phases["model"] = time.perf_counter() - t0
        if not failures:
            P, failures = _solve(model, kw, info, phases, say)
    return _result(scenario, fine, tl, P, failures, info, phases, t_start)


# ---------------------------------------------------------------- decision times, columns, rows


@dataclass(frozen=True)
class _Timeline:
    index: np.ndarray  # (K+1,) time-base sample index of each decision time
    tau: np.ndarray  # (K+1,) decision times (s)
    first: np.ndarray  # (N,) decision step of each agent's start: at its start up to it
    last: np.ndarray  # (N,) decision step of its deadline: at its goal from it
    begin: np.ndarray  # (N,) first, or the step before if start_time is off the time base (rows begin there)
    end: np.ndarray  # (N,) it is in the airspace on intervals begin <= k < end

    @staticmethod
    def build(scn: Scenario, fine: np.ndarray, steps: int) -> "_Timeline":
        h, n = scn.time_step, len(fine) - 1
        appear = np.array([math.floor(a.start_time / h + 1e-9) for a in scn.agents])
        s_idx = np.array([math.ceil(a.start_time / h - 1e-9) for a in scn.agents])
        t_idx = np.minimum([math.floor(a.arrival_time / h + 1e-9) for a in scn.agents], n)
        stride = max(1, round(n / steps))
        idx = np.unique(np.concatenate([np.arange(0, n + 1, stride), [n], appear, s_idx, t_idx]))
        first, last = np.searchsorted(idx, s_idx), np.searchsorted(idx, t_idx)
        end = last if scn.after_arrival == "remove" else np.full_like(last, len(idx) - 1)
        return _Timeline(idx, fine[idx], first, last, np.searchsorted(idx, appear), end)


FREE, FROZEN, IGNORED = 0, 1, 2  # an agent's role in a model: planned, a fixed trajectory, absent


class _Layout:
    """Base columns: free positions, then one length l_i(k) per moving interval of a free agent.

    p_i(k)[a] = x[col[i, k, a]] where col >= 0, else const[i, k, a] (start, goal, or the frozen
    trajectory (N, K+1, dim) of a FROZEN agent)."""

    def __init__(self, starts: np.ndarray, goals: np.ndarray, tl: _Timeline, role: np.ndarray, frozen=None):
        n_agents, dim, steps = len(starts), starts.shape[1], len(tl.tau)
        k = np.arange(steps)
        planned = (role == FREE)[:, None]
        free = (k > tl.first[:, None]) & (k < tl.last[:, None]) & planned  # (N, K+1)
        self.col = np.full((n_agents, steps, dim), -1)
        self.col[free] = np.arange(free.sum() * dim).reshape(-1, dim)
        self.const = np.where((k <= tl.first[:, None])[..., None], starts[:, None], goals[:, None])
        if frozen is not None:
            self.const[role == FROZEN] = frozen[role == FROZEN]
        self.const[free] = 0.0
        self.moving = (k[:-1] >= tl.first[:, None]) & (k[:-1] < tl.last[:, None]) & planned  # (N, K)
        self.lcol = np.full(self.moving.shape, -1)
        self.lcol[self.moving] = free.sum() * dim + np.arange(self.moving.sum())
        self.n_base = free.sum() * dim + self.moving.sum()

    def terms(self, i, k, normals, sign=1.0):
        """Terms of sign * normals . p_i(k) for R rows: cols (R, dim), coefs (R, dim), const (R,)."""
        normals = np.broadcast_to(normals, (len(i), self.col.shape[2]))
        return self.col[i, k], sign * normals, sign * np.einsum("rd,rd->r", normals, self.const[i, k])

    def positions(self, x: np.ndarray) -> np.ndarray:
        """(N, K+1, dim) positions of a solution vector."""
        return np.where(self.col >= 0, x[np.maximum(self.col, 0)], self.const)


def _var(cols, coef):
    """Terms coef * x[cols] (one per row)."""
    cols = np.asarray(cols)
    return cols[:, None], np.broadcast_to(np.asarray(coef, float), cols.shape)[:, None], np.zeros(len(cols))


class _Rows:
    """Sparse constraint rows lo <= sum of terms <= hi, accumulated in blocks; a term is
    (cols (R, E), coefs (R, E), const (R,)), with cols < 0 for entries folded into const."""

    def __init__(self):
        self.parts, self.lo, self.hi, self.count = [], [], [], 0

    def add(self, terms, lo=-np.inf, hi=np.inf):
        cols = np.concatenate([t[0] for t in terms], axis=1)
        coefs = np.concatenate([t[1] for t in terms], axis=1)
        const = sum(t[2] for t in terms)
        r = len(cols)
        rows = np.broadcast_to(np.arange(self.count, self.count + r)[:, None], cols.shape)
        keep = cols >= 0
        self.parts.append((rows[keep], cols[keep], coefs[keep]))
        self.lo.append(np.broadcast_to(lo, (r,)) - const)
        self.hi.append(np.broadcast_to(hi, (r,)) - const)
        self.count += r

    def __add__(self, other: "_Rows") -> "_Rows":
        out = _Rows()
        out.parts = self.parts + [(r + self.count, c, v) for r, c, v in other.parts]
        out.lo, out.hi, out.count = self.lo + other.lo, self.hi + other.hi, self.count + other.count
        return out

    def constraint(self, n_cols: int) -> LinearConstraint:
        r, c, v = (np.concatenate([p[k] for p in self.parts]) for k in range(3))
        a = sp.csr_array((v, (r, c)), shape=(self.count, n_cols))
        return LinearConstraint(a, np.concatenate(self.lo), np.concatenate(self.hi))


def _scale(term, w):
    """A term (cols, coefs, const) times per-row weights w (R,)."""
    return term[0], term[1] * np.asarray(w)[:, None], term[2] * w


def _sum(*terms):
    """One term (cols, coefs, const) of the sum of terms."""
    return (np.hstack([t[0] for t in terms]), np.hstack([t[1] for t in terms]), sum(t[2] for t in terms))


def _directions(m: int, offset: float = 0.0) -> np.ndarray:
    """(m, 2) unit vectors at angles (2 pi j + offset) / m."""
    a = (2.0 * np.pi * np.arange(m) + offset) / m
    u = np.stack([np.cos(a), np.sin(a)], axis=1)
    return np.where(np.abs(u) < 1e-12, 0.0, u)  # exact zeros on the axes


def _cone(rows: _Rows, alloc, x1, x2, sides: int):
    """Lifted regular ``sides``-gon norm of R expressions (x1, x2) (Ben-Tal and Nemirovski): adds
    rows, returns the columns t with  cos(pi / sides) |(x1, x2)| <= t  on every feasible point, and
    t = |(x1, x2)|_sides attainable. The angle of (|x1|, |x2|) is folded by reflections: after j folds
    it lies in [0, pi / 2^(j+1)] and the first coordinate is the norm times its cosine. The polygon
    has its vertices on the axes: |x|_sides = max_j u_j . x, u_j at angles (2j + 1) pi / sides.
    ``alloc(shape)`` gives new column indices."""
    levels = int(round(math.log2(sides))) - 1
    r = len(x1[0])
    xi, eta = alloc((r, levels + 1)), alloc((r, levels + 1))
    for sign in (1.0, -1.0):  # xi_0 >= |x1|, eta_0 >= |x2|
        rows.add([_var(xi[:, 0], 1.0), (x1[0], -sign * x1[1], -sign * x1[2])], lo=0.0)
        rows.add([_var(eta[:, 0], 1.0), (x2[0], -sign * x2[1], -sign * x2[2])], lo=0.0)
    for j in range(1, levels + 1):
        c, s = math.cos(math.pi / 2 ** (j + 1)), math.sin(math.pi / 2 ** (j + 1))
        rows.add([_var(xi[:, j], 1.0), _var(xi[:, j - 1], -c), _var(eta[:, j - 1], -s)], lo=0.0, hi=0.0)
        for sign in (1.0, -1.0):  # eta_j >= |-s xi_{j-1} + c eta_{j-1}|
            rows.add([_var(eta[:, j], 1.0), _var(xi[:, j - 1], sign * s), _var(eta[:, j - 1], -sign * c)], lo=0.0)
    rows.add([_var(eta[:, levels], 1.0), _var(xi[:, levels], -math.tan(math.pi / 2 ** (levels + 1)))], hi=0.0)
    return xi[:, levels]


@dataclass(frozen=True)
class _Core:
    """Speed, length and climb rows over the base columns plus ``n_cols - n_base`` auxiliaries."""

    rows: _Rows
    n_cols: int


# ---------------------------------------------------------------- disjunctions


@dataclass(frozen=True)
class _Family:
    """Disjunctions "some face f holds at both ends of interval k": n_f . r >= b_f, r = p_i - p_j or p_i."""

    label: str
    normals: np.ndarray  # (F, dim) unit
    offsets: np.ndarray  # (F,) m
    i: np.ndarray  # (Q,) agent
    j: np.ndarray | None  # (Q,) other agent; None for a static obstacle
    k: np.ndarray  # (Q,) interval
    lo: np.ndarray  # (Q, F) lower bound of n_f . r at both ends (big-M = b_f - lo)
    possible: np.ndarray  # (Q, F) bool: the face can hold at both ends
    group: np.ndarray  # (Q,) pair or agent index: members of a group differ in k only

    def take(self, keep) -> "_Family":
        j = None if self.j is None else self.j[keep]
        return _Family(self.label, self.normals, self.offsets, self.i[keep], j, self.k[keep], self.lo[keep],
                       self.possible[keep], self.group[keep])

    def slack(self, P: np.ndarray) -> np.ndarray:
        """(Q, F): min over both ends of n_f . r - b_f for positions P (N, K+1, dim)."""
        ends = [P[self.i, self.k + t] - (0.0 if self.j is None else P[self.j, self.k + t]) for t in (0, 1)]
        return np.minimum(*(r @ self.normals.T - self.offsets for r in ends))

    def face_rows(self, lay: _Layout, q, f, z_cols=None) -> _Rows:
        """Rows of (member, face) pairs (q, f) at both ends: n_f . r >= b_f when z_cols is None,
        else the big-M form n_f . r - (b_f - lo) z >= lo."""
        rows = _Rows()
        for t in (0, 1):
            terms = [lay.terms(self.i[q], self.k[q] + t, self.normals[f])]
            if self.j is not None:
                terms.append(lay.terms(self.j[q], self.k[q] + t, self.normals[f], -1.0))
            if z_cols is None:
                rows.add(terms, lo=self.offsets[f])
            else:
                rows.add(terms + [_var(z_cols, -(self.offsets[f] - self.lo[q, f]))], lo=self.lo[q, f])
        return rows


def _obstacle_faces(scn: Scenario, dim: int, sides: int):
    """Per obstacle (normals (F, dim), offsets (F,)): outside iff some n_f . p >= b_f, which keeps
    the clearance from the true shape (the polytope circumscribes the shape dilated by it)."""
    c = scn.obstacle_clearance
    z_lo, z_hi = scn.domain.min[2], scn.domain.max[2]
    axes = np.vstack([np.eye(dim), -np.eye(dim)])
    ring = _directions(sides)
    out = []
    for o in scn.obstacles:
        if isinstance(o, Box):
            lo, hi = np.array(o.min[:dim]), np.array(o.max[:dim])
            out.append((axes, np.concatenate([hi + c, -(lo - c)])))
        elif isinstance(o, Cylinder):
            off = ring @ np.array(o.center) + o.radius + c
            if dim == 2:
                out.append((ring, off))
            else:
                z0, z1 = o.z or (z_lo, z_hi)
                n3 = np.vstack([np.hstack([ring, np.zeros((sides, 1))]), [[0, 0, 1], [0, 0, -1]]])
                out.append((n3, np.concatenate([off, [z1 + c, -(z0 - c)]])))
        elif isinstance(o, Sphere):
            centre = np.array(o.center)
            if dim == 2:  # the dilated ball's slice by the plane, if any
                r2 = (o.radius + c) ** 2 - (z_lo - centre[2]) ** 2
                out.append((ring, ring @ centre[:2] + math.sqrt(r2)) if r2 > 0 else (np.zeros((0, 2)), np.zeros(0)))
            else:
                corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) / math.sqrt(3.0)
                n3 = np.vstack([axes, corners])
                out.append((n3, n3 @ centre + o.radius + c))
    return out


def _margin(scn: Scenario) -> float:
    """Distances the model keeps above separation and clearance (m): absorbs LP tolerances."""
    return 1e-6 * max(h - l for h, l in zip(scn.domain.max, scn.domain.min))


def _unsupported(scn: Scenario) -> list[dict]:
    out = [{"agent": "*", "reason": f"milp: obstacles[{n}] of kind {o.kind!r} is not modelled "
            "(box, cylinder and sphere only)"} for n, o in enumerate(scn.obstacles)
           if not isinstance(o, (Box, Cylinder, Sphere))]
    return out + unmodelled_events(scn, "milp")


# ---------------------------------------------------------------- the model


class _Model:
    """Everything but the binaries: timeline, columns, cores, disjunction families, pre-checks."""

    def __init__(self, scn: Scenario, tl: _Timeline, kw: dict, role=None, frozen=None):
        """``role`` (N,) FREE / FROZEN / IGNORED (default: all FREE); ``frozen`` (N, K+1, dim)
        positions of the FROZEN agents."""
        n = len(scn.agents)
        self.scn, self.tl = scn, tl
        self.role = np.full(n, FREE) if role is None else np.asarray(role)
        self.dim = dim = 2 if scn.planar else 3
        self.box = np.array(scn.domain.min[:dim]), np.array(scn.domain.max[:dim])
        self.margin = _margin(scn)
        self.starts = np.array([a.start[:dim] for a in scn.agents])
        self.goals = np.array([a.goal[:dim] for a in scn.agents])
        self.vmax = np.array([a.v_max for a in scn.agents])
        self.lay = _Layout(self.starts, self.goals, tl, self.role, frozen)
        self.failures = self._reachability()
        # true speed <= v_max: the polish's cap covers its own polygon, the MILP's cap both, so
        # every MILP incumbent is feasible for the polish
        self.sides = kw["polygon_sides"]
        fine_c = math.cos(math.pi / _POLISH_SIDES) ** (dim - 1) * (1.0 - 1e-6)  # 1e-6: LP tolerance
        coarse_c = math.cos(math.pi / self.sides) ** (dim - 1)
        self.milp_core = self._core(self.sides, fine_c * coarse_c)
        self.polish_core = self._core(_POLISH_SIDES, fine_c)
        # where each agent can be (true speed <= v_max): balls around centres cs, cg (N, K+1, dim)
        # of radii rs, rg (N, K+1); a frozen agent is exactly at its trajectory
        self.cs = np.broadcast_to(self.starts[:, None], self.lay.const.shape).copy()
        self.cg = np.broadcast_to(self.goals[:, None], self.lay.const.shape).copy()
        self.rs = self.vmax[:, None] * np.clip(tl.tau[None] - tl.tau[tl.first][:, None], 0.0, None)
        self.rg = self.vmax[:, None] * np.clip(tl.tau[tl.last][:, None] - tl.tau[None], 0.0, None)
        fz = self.role == FROZEN
        self.cs[fz] = self.cg[fz] = self.lay.const[fz]
        self.rs[fz] = self.rg[fz] = 0.0
        sep = _directions(kw["separation_sides"]) if dim == 2 else np.vstack([np.eye(3), -np.eye(3)])
        self.families = [self._family("separation", sep, np.full(len(sep), scn.separation + self.margin), pair=True)]
        for o, (normals, offsets) in enumerate(_obstacle_faces(scn, dim, kw["obstacle_sides"])):
            if len(normals):
                label = f"clearance from obstacles[{o}] ({scn.obstacles[o].kind})"
                self.families.append(self._family(label, normals, offsets + self.margin))

    def _reachability(self) -> list[dict]:
        tl, out = self.tl, []
        for n, a in enumerate(self.scn.agents):
            if self.role[n] != FREE:
                continue
            span = tl.tau[tl.last[n]] - tl.tau[tl.first[n]]
            need = float(np.linalg.norm(self.goals[n] - self.starts[n]))
            rise = abs(self.goals[n, -1] - self.starts[n, -1]) if self.dim == 3 else 0.0
            if need > a.v_max * span:
                out.append({"agent": a.id, "reason": f"milp: goal out of reach: {need:.4g} m in {span:g} s (start "
                            f"and deadline on the time base) needs {need / max(span, 1e-12):.4g} m/s > v_max "
                            f"{a.v_max:g} m/s"})
            elif a.climb_max is not None and rise > a.climb_max * span:
                out.append({"agent": a.id, "reason": f"milp: climb of {rise:.4g} m in {span:g} s exceeds "
                            f"climb_max {a.climb_max:g} m/s"})
        return out

    def _core(self, sides: int, factor: float) -> _Core:
        """|d|_sides <= l and |d|_sides <= v_max dt factor for every moving interval (3D: nested
        norm of (|d_xy|, d_z)), and |d_z| <= climb_max dt."""
        lay, tl, dim = self.lay, self.tl, self.dim
        rows, n = _Rows(), [lay.n_base]

        def alloc(shape):
            cols = n[0] + np.arange(int(np.prod(shape))).reshape(shape)
            n[0] += cols.size
            return cols

        i, k = np.nonzero(lay.moving)
        dt = tl.tau[k + 1] - tl.tau[k]

        def disp(axis):  # d_i(k)[axis] as one term
            e = np.zeros((len(i), dim))
            e[:, axis] = 1.0
            return _sum(lay.terms(i, k + 1, e), lay.terms(i, k, e, -1.0))

        def rotated(x1, x2, angle):  # R(-angle) (x1, x2), per row
            c, s = np.cos(angle), np.sin(angle)
            return _sum(_scale(x1, c), _scale(x2, s)), _sum(_scale(x1, -s), _scale(x2, c))

        turn, tilt = self._turns(sides)
        norm = _cone(rows, alloc, *rotated(disp(0), disp(1), turn[i]), sides)
        if dim == 3:
            norm = _cone(rows, alloc, *rotated(_var(norm, 1.0), disp(2), tilt[i]), sides)
            climb = np.array([np.inf if a.climb_max is None else a.climb_max for a in self.scn.agents])[i] * dt
            ok = np.isfinite(climb)
            rows.add([tuple(t[ok] for t in disp(2))], lo=-climb[ok], hi=climb[ok])
        rows.add([_var(norm, 1.0)], hi=self.vmax[i] * dt * factor)
        rows.add([_var(norm, 1.0), _var(lay.lcol[i, k], -1.0)], hi=0.0)
        return _Core(rows, n[0])

    def _turns(self, sides: int):
        """(N,) rotations of each agent's norm polygon (inner, and outer in 3D) that put a face normal
        on its straight start-goal direction: straight flight is then measured exactly."""
        d = self.goals - self.starts
        turn = np.arctan2(d[:, 1], d[:, 0]) - np.pi / sides
        tilt = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])) - np.pi / sides if self.dim == 3 else None
        return turn, tilt

    def _support(self, normals):
        """(N, K+1, F) lower and upper bounds of n_f . p_i(k) over each agent's reachable set."""
        lo_box, hi_box = self.box
        box_lo = np.minimum(normals * lo_box, normals * hi_box).sum(axis=1)
        box_hi = np.maximum(normals * lo_box, normals * hi_box).sum(axis=1)
        ns, ng = self.cs @ normals.T, self.cg @ normals.T  # (N, K+1, F)
        rs, rg = self.rs[..., None], self.rg[..., None]
        lo = np.maximum(np.maximum(ns - rs, ng - rg), box_lo)
        hi = np.minimum(np.minimum(ns + rs, ng + rg), box_hi)
        return lo, hi

    def _family(self, label, normals, offsets, pair=False) -> _Family:
        """Members: pairs (or agents) x intervals in the airspace, less those that every plan
        satisfies by reachability; a member that no face can satisfy is a failure."""
        n, tl = len(self.scn.agents), self.tl
        k_all = np.arange(len(tl.tau) - 1)
        role = self.role
        if pair:
            pi, pj = np.triu_indices(n, 1)
            flown = (k_all >= np.maximum(tl.begin[pi], tl.begin[pj])[:, None]) & \
                    (k_all < np.minimum(tl.end[pi], tl.end[pj])[:, None]) & \
                    (((role[pi] == FREE) | (role[pj] == FREE)) & (role[pi] != IGNORED) & (role[pj] != IGNORED))[:, None]
            g, k = np.nonzero(flown)
            i, j = pi[g], pj[g]
        else:
            g, k = np.nonzero((k_all >= tl.begin[:, None]) & (k_all < tl.end[:, None]) & (role == FREE)[:, None])
            i, j = g, None
        lo_p, hi_p = self._support(normals)
        lo = hi = None
        for t in (0, 1):
            a_lo, a_hi = lo_p[i, k + t], hi_p[i, k + t]
            if j is not None:
                a_lo, a_hi = a_lo - hi_p[j, k + t], a_hi - lo_p[j, k + t]
            lo = a_lo if lo is None else np.minimum(lo, a_lo)
            hi = a_hi if hi is None else np.minimum(hi, a_hi)
        fam = _Family(label, normals, offsets, i, j, k, lo, hi >= offsets, g)
        always, never = (lo >= offsets).any(axis=1), ~fam.possible.any(axis=1)
        for q in np.flatnonzero(never)[:1]:  # the first one says why
            who = self.scn.agents[i[q]].id + ("" if j is None else f" and {self.scn.agents[j[q]].id}")
            self.failures.append({"agent": self.scn.agents[i[q]].id, "reason":
                                  f"milp: {label} cannot hold for {who} on [{tl.tau[k[q]]:g}, {tl.tau[k[q] + 1]:g}] s "
                                  "(at a fixed start or goal, or out of reach, in the MILP's polygonal model)"})
        return fam.take(~always & ~never)

    def bounds(self, n_cols: int, z_ub=None) -> Bounds:
        """Positions in the domain, auxiliaries >= 0, binaries in [0, z_ub] after n_cols."""
        lay = self.lay
        n_bin = 0 if z_ub is None else len(z_ub)
        lo, hi = np.zeros(n_cols + n_bin), np.full(n_cols + n_bin, np.inf)
        free = lay.col >= 0
        axis = np.broadcast_to(np.arange(self.dim), lay.col.shape)[free]
        lo[lay.col[free]], hi[lay.col[free]] = self.box[0][axis], self.box[1][axis]
        if n_bin:
            hi[n_cols:] = z_ub
        return Bounds(lo, hi)

    def objective_value(self, P: np.ndarray) -> float:
        """The MILP's objective at positions P (N, K+1, dim): sum of the polygon norms |d|_M."""
        i, k = np.nonzero(self.lay.moving)
        d = P[i, k + 1] - P[i, k]
        u = _directions(self.sides, np.pi)  # the lifted polygon's face normals (vertices on the axes)
        turn, tilt = self._turns(self.sides)

        def norm(x1, x2, angle):
            c, s = np.cos(angle), np.sin(angle)
            return (np.stack([c * x1 + s * x2, -s * x1 + c * x2], axis=1) @ u.T).max(axis=1)

        out = norm(d[:, 0], d[:, 1], turn[i])
        if self.dim == 3:
            out = norm(out, d[:, 2], tilt[i])
        return float(out.sum())

    def objective(self, n: int) -> np.ndarray:
        c = np.zeros(n)
        c[self.lay.lcol[self.lay.moving]] = 1.0
        return c


# ---------------------------------------------------------------- solve


def _binary_rows(model: _Model, families: list[_Family], base: int):
    """Big-M rows of the members given, binaries from column ``base``: (rows, binary upper bounds)."""
    rows, ubs = _Rows(), []
    for fam in families:
        nq, nf = fam.possible.shape
        z = base + np.arange(nq * nf).reshape(nq, nf)
        q, f = np.nonzero(fam.possible)
        rows = rows + fam.face_rows(model.lay, q, f, z[q, f])
        rows.add([(z, np.ones((nq, nf)), np.zeros(nq))], lo=1.0)  # some face holds
        ubs.append(fam.possible.astype(float).ravel())
        base += nq * nf
    return rows, (np.concatenate(ubs) if ubs else np.zeros(0))


@dataclass
class _Run:
    best: tuple | None = None  # (objective, positions (N, K+1, dim)) of the best conflict-free incumbent
    bound: float = -np.inf  # best dual bound of the rounds (a lower bound of the full model)
    rounds: int = 0
    binaries: int = 0
    infeasible: bool = False


def _lazy(model: _Model, kw: dict, deadline: float, say, upper: float = np.inf) -> _Run:
    """Lazy MILP rounds on ``model`` until a round's solution is conflict-free.

    Scouting rounds use a loose gap (their solutions only serve to find violated disjunctions);
    once one is conflict-free its set is re-solved at ``mip_rel_gap``. Each round is a relaxation of
    the full model, so every dual bound is a lower bound of it; the rounds stop early once that
    bound is within the gap of ``upper`` (the objective of a known plan)."""
    fams, core = model.families, model.milp_core
    active = [np.full(len(f.i), not kw["lazy"]) for f in fams]
    tol = 0.5 * model.margin
    gap = max(kw["mip_rel_gap"], _SCOUT_GAP)
    run = _Run()
    while (left := deadline - time.perf_counter()) > 0:
        run.rounds += 1
        rows, z_ub = _binary_rows(model, [f.take(a) for f, a in zip(fams, active)], core.n_cols)
        n = core.n_cols + len(z_ub)
        say(f"round {run.rounds}: {sum(int(a.sum()) for a in active)} disjunctions, {len(z_ub)} binaries, gap {gap:g}")
        res = milp(model.objective(n), integrality=(np.arange(n) >= core.n_cols).astype(int),
                   bounds=model.bounds(core.n_cols, z_ub), constraints=(core.rows + rows).constraint(n),
                   options={"time_limit": left, "mip_rel_gap": gap, "disp": False})
        run.binaries = len(z_ub)
        dual = getattr(res, "mip_dual_bound", None)  # absent without binaries (an LP)
        if dual is None and res.status == 0:
            dual = res.fun
        if dual is not None and np.isfinite(dual):
            run.bound = max(run.bound, dual)
        if res.x is None:
            run.infeasible = res.status == 2
            break
        P = model.lay.positions(res.x)
        bad = [(f.slack(P).max(axis=1) < -tol) & ~a for f, a in zip(fams, active)]
        clean = not any(b.any() for b in bad)
        if clean and (run.best is None or res.fun < run.best[0]):
            run.best = (res.fun, P)
        if run.bound >= min(upper, run.best[0] if run.best else np.inf) * (1.0 - kw["mip_rel_gap"]):
            break  # a known plan is proven within the gap
        if clean:
            if gap <= kw["mip_rel_gap"] or res.status != 0:
                break
            gap = kw["mip_rel_gap"]  # the scouting set is complete: solve it tightly
            continue
        for f, a, b in zip(fams, active, bad):  # add the violated members and their neighbours in time
            grid = np.zeros((f.group.max() + 1 if len(f.group) else 0, len(model.tl.tau) + _WINDOW), bool)
            for dk in range(-_WINDOW, _WINDOW + 1):
                grid[f.group[b], np.clip(f.k[b] + dk, 0, None)] = True
            a |= grid[f.group, f.k]
    return run


def _sequential(model: _Model, kw: dict, deadline: float, say):
    """A conflict-free plan of the same model, or None: priority planning (each agent, by priority
    or else the longest first, against the trajectories of those before it), then block descent
    (each agent re-planned against all the others, the joint polish after each sweep; the total
    never increases). Single-agent problems at a looser gap, within half the time limit."""
    scn, n = model.scn, len(model.scn.agents)
    kw = dict(kw, mip_rel_gap=max(kw["mip_rel_gap"], _SEQUENTIAL_GAP))
    deadline = min(deadline, time.perf_counter() + 0.5 * kw["time_limit"])
    straight = np.linalg.norm(model.goals - model.starts, axis=1)
    order = sorted(range(n), key=lambda i: (scn.agents[i].priority or math.inf, -straight[i]))
    role, P = np.full(n, IGNORED), model.lay.const.copy()

    def replan(i, upper=np.inf):
        r = role.copy()
        r[i] = FREE
        sub = _Model(scn, model.tl, kw, r, P)
        if sub.failures:
            return None
        run = _lazy(sub, kw, deadline, lambda m: say(f"milp sequential {scn.agents[i].id} {m}"), upper)
        return None if run.best is None else _polish(sub, run.best[1])[i]

    for i in order:
        path = replan(i)
        if path is None:
            return None
        P[i], role[i] = path, FROZEN
    P = _polish(model, P)
    for _ in range(_DESCENT_SWEEPS):
        before = _lengths(P).sum()
        for i in np.argsort(straight - _lengths(P)):  # the longest detours first
            mine = _lengths(P[i:i + 1])[0]
            if mine <= straight[i] * (1 + kw["mip_rel_gap"]) or time.perf_counter() >= deadline:
                continue  # straight already (or no time left)
            path = replan(i, upper=mine)
            if path is not None and _lengths(path[None])[0] < mine:
                P[i] = path
        P = _polish(model, P)
        if _lengths(P).sum() > before * (1 - kw["mip_rel_gap"]):
            break
    return P


def _solve(model: _Model, kw: dict, info: dict, phases: dict, say):
    """Priority plan (an upper bound), lazy MILP rounds on the full model, polish of the better
    plan; returns (positions (N, K+1, dim) or None, failures)."""
    t0 = time.perf_counter()
    deadline = t0 + kw["time_limit"]
    seq = _sequential(model, kw, deadline, say) if len(model.scn.agents) > 1 else None
    t1 = time.perf_counter()
    phases["sequential"] = t1 - t0
    upper = np.inf if seq is None else model.objective_value(seq)
    run = _lazy(model, kw, deadline, lambda m: say("milp " + m), upper)
    phases["milp"] = time.perf_counter() - t1
    info.update(seconds=time.perf_counter() - t0, rounds=run.rounds, binaries=run.binaries,
                sequential_length=None if seq is None else float(_lengths(seq).sum()))
    plans = [(name, p) for name, p in (("sequential", seq), ("milp", run.best and run.best[1])) if p is not None]
    if not plans:
        reason = ("the MILP is infeasible (in its conservative model: polygonal separation and speed, "
                  f"{len(model.tl.tau) - 1} decision steps)") if run.infeasible else \
            f"no conflict-free solution within the time limit of {kw['time_limit']:g} s ({run.rounds} rounds)"
        return None, [{"agent": "*", "reason": "milp: " + reason}]
    t2 = time.perf_counter()
    source, P = min(((name, _polish(model, p)) for name, p in plans), key=lambda c: _lengths(c[1]).sum())
    phases["polish"] = time.perf_counter() - t2
    objective = model.objective_value(P)
    bound = run.bound if np.isfinite(run.bound) else None
    gap = None if bound is None else max(objective - bound, 0.0) / max(objective, 1e-12)
    info.update(status="solved", optimal=gap is not None and gap <= kw["mip_rel_gap"] * (1 + 1e-9),
                objective=objective, lower_bound=bound, gap=gap, source=source)
    return P, []


def _polish(model: _Model, P: np.ndarray) -> np.ndarray:
    """Fix every disjunction at the incumbent's best face and solve the LP with the fine norm: no
    big-M (no integrality-tolerance slack), a length no worse than the incumbent's."""
    lay, core = model.lay, model.polish_core
    fixed = _Rows()
    for f in model.families:
        if len(f.i):
            best = np.where(f.possible, f.slack(P), -np.inf).argmax(axis=1)
            fixed = fixed + f.face_rows(lay, np.arange(len(f.i)), best)
    res = milp(model.objective(core.n_cols), bounds=model.bounds(core.n_cols),
               constraints=(core.rows + fixed).constraint(core.n_cols), options={"disp": False})
    return P if res.x is None else lay.positions(res.x)


def _lengths(P: np.ndarray) -> np.ndarray:
    """(N,) Euclidean lengths of decision polylines P (N, K+1, dim)."""
    return np.linalg.norm(np.diff(P, axis=1), axis=2).sum(axis=1)


# ---------------------------------------------------------------- output


def _result(scn, fine, tl, P, failures, info, phases, t_start) -> PlanResult:
    """Sample the decision polyline on the time base (exact: decision times are samples)."""
    t1 = time.perf_counter()
    n_t = len(fine)
    agents, slow = [], []
    for n, a in enumerate(scn.agents):
        pos = np.full((n_t, 3), np.nan)
        arrived = None
        if P is not None:
            for ax in range(P.shape[2]):
                pos[:, ax] = np.interp(np.arange(n_t), tl.index, P[n, :, ax])
            if P.shape[2] == 2:
                pos[:, 2] = scn.domain.min[2]
            pos[: math.floor(a.start_time / scn.time_step + 1e-9)] = np.nan  # rows from the sample at or before it
            # arrival: from this sample on it is at its goal (to LP precision: snapped to it exactly,
            # a shift well inside the model's margin); it is there from its deadline step at the latest
            away = np.flatnonzero(np.linalg.norm(pos - np.asarray(a.goal), axis=1) > 0.1 * _margin(scn))
            k_arr = away[-1] + 1 if len(away) else 0
            if k_arr < n_t:
                arrived = float(fine[k_arr])
                pos[k_arr:] = np.nan if scn.after_arrival == "remove" else a.goal
                pos[k_arr] = a.goal
            # v_min is not modelled: report the segments the verifier holds to it (from the start
            # time to the one that reaches the goal, exclusive)
            cruise = (fine[:-1] >= a.start_time - 1e-9) & (fine[1:] < (arrived or np.inf) - 1e-9)
            speed = (np.linalg.norm(np.diff(pos, axis=0), axis=1) / np.diff(fine))[cruise]
            if a.v_min > 0 and len(speed) and speed.min() < a.v_min * (1 - 1e-6):
                slow.append({"agent": a.id, "min_speed": float(speed.min()), "v_min": a.v_min})
        seg = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        agents.append(AgentPlan(a.id, pos, arrived, float(np.nansum(seg))))
    phases["sample"] = time.perf_counter() - t1
    total = float(sum(a.length for a in agents))
    if P is not None:
        lb = info["lower_bound"]
        info["certified_gap"] = total / lb - 1.0 if lb else None
        info["v_min_violations"] = slow
    metrics = {"total_length": total, "compute_seconds": time.perf_counter() - t_start,
               "phases": {k: round(v, 4) for k, v in phases.items()}, "milp": info}
    status = "infeasible" if failures else "solved"
    return PlanResult(Plan(scn.name, "milp", status, fine, tuple(agents), tuple(failures), metrics, {}), dict(phases))
