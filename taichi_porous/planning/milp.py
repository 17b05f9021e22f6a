"""Globally optimal MILP baseline (scipy.optimize.milp / HiGHS) for small teams (paper section 6.1.1).

The reference of the paper's Table 1: normalized cost of a planner = its total length / this one's.

Model. Decision times tau_0 < ... < tau_K lie on the scenario's time base (a regular stride plus every
agent's start and deadline sample); motion is linear between them, so the plan sampled on the time
base is exactly the model's trajectory. Agent i has positions p_i(k) (planar: R^2, else R^3), fixed
at its start up to its start step and at its goal from its deadline step on; d_i(k) = p_i(k+1) - p_i(k).

* polygon norm |d|_M of a regular M-gon (M = polygon_sides, a power of two), in the lifted form of
  Ben-Tal and Nemirovski (O(log M) rows): cos(pi/M) |d| <= |d|_M <= |d|; 3D nests it on
  (|d_xy|_M, d_z), factor cos^2. Speed |d|_M <= v_max dt cos(pi/M) (so the true speed <= v_max);
  climb_max bounds |d_z| exactly. Objective sum_ik l_i(k) with l >= |d|_M: the true length of the
  result exceeds the objective by at most 1/cos(pi/M) (5e-6 at the default M = 1024).
* disjunctions: separation of every pair and avoidance of every obstacle are "some face f holds at
  both ends of the interval", n_f . r(tau_k) >= b_f and n_f . r(tau_k+1) >= b_f with r = p_i - p_j
  (or p_i). r is linear in t on the interval, so the face holds in continuous time, and each face
  of a polygon circumscribing the separation disc (or the dilated obstacle) keeps the true distance.
  One binary per face and interval (big-M from reachable sets); no margin argument is needed.

Solution. Lazy constraint generation: solve without the disjunctions, add those the solution
violates (with their neighbouring intervals), repeat; each round is a relaxation, so its dual bound
is a valid lower bound and the first conflict-free solution is the model's optimum (within the gap).
The incumbent's faces are then fixed and the LP re-solved (no big-M: constraints hold to LP tolerance).

Not modelled: turn rate and v_min (non-convex); events; mesh and grid-map obstacles. Cylinders and
spheres are replaced by circumscribing polytopes (conservative).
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
from .result import PlanResult, time_base

_WINDOW = 1  # a violated disjunction enters the model with this many neighbouring intervals each side
_SCOUT_GAP = 1e-2  # relative MIP gap of the scouting rounds
NOTE = "point-mass model: no turn-rate or v_min constraint"
_KEYS = ("time_limit", "steps", "polygon_sides", "separation_sides", "obstacle_sides", "mip_rel_gap", "lazy")


def plan(scenario: Scenario, options=None, progress=None, *, time_limit: float = 60.0, steps: int | None = None,
         polygon_sides: int = 1024, separation_sides: int = 4, obstacle_sides: int = 8, mip_rel_gap: float = 1e-4,
         lazy: bool = True) -> PlanResult:
    """Minimum total path length plan of all agents; metrics["milp"] reports the solve.

    ``options``: the planners' common argument; a mapping may override any keyword below, anything
    else (e.g. the PDE planners' PlannerOptions) is ignored. ``time_limit`` (s) bounds the whole MILP
    phase; ``steps``: regular decision intervals over the horizon (default 24); ``polygon_sides``
    (power of two): regular polygon of the speed / length norm, lifted (O(log sides) rows); ``separation_sides`` (even, planar; 3D uses the 6 axis
    faces) and ``obstacle_sides`` (cylinders, sphere slices): circumscribing polygons;
    ``mip_rel_gap``: HiGHS relative gap; ``lazy``: constraint generation (else all at once).
    """
    kw = dict(time_limit=time_limit, steps=steps, polygon_sides=polygon_sides, separation_sides=separation_sides,
              obstacle_sides=obstacle_sides, mip_rel_gap=mip_rel_gap, lazy=lazy)
    if isinstance(options, Mapping):
        unknown = set(options) - set(_KEYS)
        if unknown:
            raise ValueError(f"unknown MILP options {sorted(unknown)}; known: {', '.join(_KEYS)}")
        kw.update(options)
    m = kw["polygon_sides"]
    if m < 8 or m & (m - 1):
        raise ValueError("polygon_sides must be a power of two, at least 8")
    if kw["separation_sides"] < 4 or kw["separation_sides"] % 2 or kw["obstacle_sides"] < 4:
        raise ValueError("separation_sides must be even >= 4 and obstacle_sides >= 4")
    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    phases: dict[str, float] = {}
    fine = time_base(scenario.horizon, scenario.time_step)
    failures = _unsupported(scenario)
    info = {"status": "infeasible", "gap": None, "objective": None, "lower_bound": None, "seconds": 0.0,
            "binaries": 0, "decision_steps": 0, "rounds": 0, "note": NOTE,
            "separation_model": (f"{kw['separation_sides']}-gon" if scenario.planar else "cube") +
            f" circumscribing the {scenario.separation:g} m disc, per decision interval"}
    P = tl = None
    if not failures:
        t0 = time.perf_counter()
        model = _Model(scenario, fine, kw)
        tl = model.tl
        info["decision_steps"] = len(tl.tau) - 1
        failures = model.failures
        phases["model"] = time.perf_counter() - t0
        if not failures:
            P, failures = _solve(model, kw, info, phases, say)
    result = _result(scenario, fine, tl, P, failures, info, phases, t_start)
    return result


# ---------------------------------------------------------------- decision times and variables


@dataclass(frozen=True)
class _Timeline:
    index: np.ndarray  # (K+1,) fine-sample index of each decision time
    tau: np.ndarray  # (K+1,) decision times (s)
    first: np.ndarray  # (N,) decision step of each agent's start: at its start up to it
    last: np.ndarray  # (N,) decision step of its deadline: at its goal from it
    end: np.ndarray  # (N,) it is in the airspace on intervals first <= k < end

    @staticmethod
    def build(scn: Scenario, fine: np.ndarray, steps: int) -> "_Timeline":
        h, n = scn.time_step, len(fine) - 1
        s_idx = np.array([math.ceil(a.start_time / h - 1e-9) for a in scn.agents])
        t_idx = np.minimum([math.floor(a.arrival_time / h + 1e-9) for a in scn.agents], n)
        stride = max(1, round(n / steps))
        idx = np.unique(np.concatenate([np.arange(0, n + 1, stride), [n], s_idx, t_idx]))
        first, last = np.searchsorted(idx, s_idx), np.searchsorted(idx, t_idx)
        end = last if scn.after_arrival == "remove" else np.full_like(last, len(idx) - 1)
        return _Timeline(idx, fine[idx], first, last, end)


class _Layout:
    """Continuous columns: free positions, length l_i(k), then auxiliaries (``alloc``).

    p_i(k)[a] = x[col[i, k, a]] where col >= 0, else const[i, k, a] (start or goal)."""

    def __init__(self, starts: np.ndarray, goals: np.ndarray, tl: _Timeline):
        n_agents, dim, steps = len(starts), starts.shape[1], len(tl.tau)
        k = np.arange(steps)
        free = (k > tl.first[:, None]) & (k < tl.last[:, None])  # (N, K+1)
        self.col = np.full((n_agents, steps, dim), -1)
        self.col[free] = np.arange(free.sum() * dim).reshape(-1, dim)
        self.const = np.where((k <= tl.first[:, None])[..., None], starts[:, None], goals[:, None])
        self.const[free] = 0.0
        self.moving = (k[:-1] >= tl.first[:, None]) & (k[:-1] < tl.last[:, None])  # (N, K) intervals
        n = free.sum() * dim
        self.n_pos = n
        self.lcol = np.full(self.moving.shape, -1)
        self.lcol[self.moving] = n + np.arange(self.moving.sum())
        self.n_cont = n + self.moving.sum()

    def alloc(self, shape) -> np.ndarray:
        """New continuous columns (auxiliary variables) of the given shape."""
        cols = self.n_cont + np.arange(int(np.prod(shape))).reshape(shape)
        self.n_cont += cols.size
        return cols

    def terms(self, i, k, normals, sign=1.0):
        """Terms of sign * normals . p_i(k) for R rows: cols (R, dim), coefs (R, dim), const (R,)."""
        normals = np.broadcast_to(normals, (len(i), self.col.shape[2]))
        return self.col[i, k], sign * normals, sign * np.einsum("rd,rd->r", normals, self.const[i, k])

    def positions(self, x: np.ndarray) -> np.ndarray:
        """(N, K+1, dim) positions of a solution vector."""
        return np.where(self.col >= 0, x[np.maximum(self.col, 0)], self.const)


def _var(cols, coef):
    cols = np.asarray(cols)
    return cols[:, None], np.broadcast_to(np.asarray(coef, float), cols.shape)[:, None], np.zeros(len(cols))


class _Rows:
    """Sparse constraint rows lo <= sum of terms <= hi, accumulated in blocks."""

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

    def merged(self, other: "_Rows") -> "_Rows":
        out = _Rows()
        out.parts, out.lo, out.hi = self.parts + [(r + self.count, c, v) for r, c, v in other.parts], \
            self.lo + other.lo, self.hi + other.hi
        out.count = self.count + other.count
        return out

    def constraint(self, n_cols: int) -> LinearConstraint:
        r, c, v = (np.concatenate([p[k] for p in self.parts]) for k in range(3))
        a = sp.csr_array((v, (r, c)), shape=(self.count, n_cols))
        return LinearConstraint(a, np.concatenate(self.lo), np.concatenate(self.hi))


def _directions(m: int) -> np.ndarray:
    a = 2.0 * np.pi * np.arange(m) / m
    u = np.stack([np.cos(a), np.sin(a)], axis=1)
    return np.where(np.abs(u) < 1e-12, 0.0, u)  # exact zeros on the axes


def _cone_rows(rows: "_Rows", lay: "_Layout", x1, x2, levels: int):
    """Ben-Tal--Nemirovski lifted regular 2^(levels+1)-gon: adds rows and returns the column of
    xi_levels, with  cos(pi / 2^(levels+1)) |(x1, x2)| <= xi_levels  always and  xi_levels <= |(x1, x2)|
    attainable (any upper bound put on it bounds the norm within that factor).

    x1, x2: terms of R linear expressions; O(levels) rows per expression instead of 2^levels.
    The construction folds the angle of (|x1|, |x2|) by reflections: after j folds it lies in
    [0, pi / 2^(j+1)], and the first coordinate is the norm times the cosine of that angle."""
    r = len(x1[0])
    xi, eta = lay.alloc((r, levels + 1)), lay.alloc((r, levels + 1))
    for sign in (1.0, -1.0):  # xi_0 >= |x1|, eta_0 >= |x2|
        neg = (x1[0], -sign * x1[1], -sign * x1[2])
        rows.add([_var(xi[:, 0], 1.0), neg], lo=0.0)
        neg = (x2[0], -sign * x2[1], -sign * x2[2])
        rows.add([_var(eta[:, 0], 1.0), neg], lo=0.0)
    for j in range(1, levels + 1):
        c, s = math.cos(math.pi / 2 ** (j + 1)), math.sin(math.pi / 2 ** (j + 1))
        rows.add([_var(xi[:, j], 1.0), _var(xi[:, j - 1], -c), _var(eta[:, j - 1], -s)], lo=0.0, hi=0.0)
        for sign in (1.0, -1.0):  # eta_j >= |-s xi_{j-1} + c eta_{j-1}|
            rows.add([_var(eta[:, j], 1.0), _var(xi[:, j - 1], sign * s), _var(eta[:, j - 1], -sign * c)], lo=0.0)
    rows.add([_var(eta[:, levels], 1.0), _var(xi[:, levels], -math.tan(math.pi / 2 ** (levels + 1)))], hi=0.0)
    return xi[:, levels]


# ---------------------------------------------------------------- disjunctions


@dataclass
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
    group: np.ndarray  # (Q,) pair or agent index: neighbours share it

    def take(self, keep):
        j = None if self.j is None else self.j[keep]
        return _Family(self.label, self.normals, self.offsets, self.i[keep], j, self.k[keep], self.lo[keep],
                       self.possible[keep], self.group[keep])

    def slack(self, P: np.ndarray) -> np.ndarray:
        """(Q, F): min over both ends of n_f . r - b_f for positions P (N, K+1, dim)."""
        out = None
        for t in (0, 1):
            r = P[self.i, self.k + t] - (0.0 if self.j is None else P[self.j, self.k + t])
            s = r @ self.normals.T - self.offsets
            out = s if out is None else np.minimum(out, s)
        return out

    def face_rows(self, lay: _Layout, faces, z_cols=None) -> _Rows:
        """Rows n_f . r_t - (b_f - lo) z >= lo for (member, face) pairs ``faces`` = (q, f) arrays, both
        ends t; with z_cols None the faces are imposed (n_f . r_t >= b_f)."""
        q, f = faces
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


class _Model:
    """Everything but the binaries: timeline, layout, core rows, disjunction families, pre-checks."""

    def __init__(self, scn: Scenario, fine: np.ndarray, kw: dict):
        self.scn = scn
        self.dim = dim = 2 if scn.planar else 3
        lo, hi = np.array(scn.domain.min[:dim]), np.array(scn.domain.max[:dim])
        self.box = (lo, hi)
        self.margin = 1e-6 * float(np.max(hi - lo))  # absorbs LP tolerances: the plan keeps d_c exactly
        self.starts = np.array([a.start[:dim] for a in scn.agents])
        self.goals = np.array([a.goal[:dim] for a in scn.agents])
        self.vmax = np.array([a.v_max for a in scn.agents])
        self.tl = tl = _Timeline.build(scn, fine, kw["steps"] or 24)
        self.lay = _Layout(self.starts, self.goals, tl)
        self.levels = int(round(math.log2(kw["polygon_sides"]))) - 1
        self.speed_factor = math.cos(math.pi / kw["polygon_sides"]) ** (dim - 1) * (1.0 - 1e-7)
        self.failures = self._reachability()
        self.core = self._core()
        # reachable balls: |p_i(k) - start| <= rs, |p_i(k) - goal| <= rg (true speed <= v_max)
        t_first, t_last = tl.tau[tl.first][:, None], tl.tau[tl.last][:, None]
        self.rs = self.vmax[:, None] * np.clip(tl.tau[None] - t_first, 0.0, None)
        self.rg = self.vmax[:, None] * np.clip(t_last - tl.tau[None], 0.0, None)
        self.families = [self._family("separation", *self._separation_faces(kw["separation_sides"]), pair=True)]
        for o, (normals, offsets) in enumerate(_obstacle_faces(scn, dim, kw["obstacle_sides"])):
            if len(normals):
                self.families.append(self._family(f"obstacles[{o}] ({scn.obstacles[o].kind})", normals, offsets))

    def _reachability(self) -> list[dict]:
        tl, out = self.tl, []
        for n, a in enumerate(self.scn.agents):
            span = tl.tau[tl.last[n]] - tl.tau[tl.first[n]]
            need = float(np.linalg.norm(self.goals[n] - self.starts[n]))
            if need > a.v_max * span:
                out.append({"agent": a.id, "reason": f"milp: goal out of reach: {need:.4g} m in {span:g} s (start "
                            f"and deadline on the time base) needs {need / max(span, 1e-12):.4g} m/s > v_max "
                            f"{a.v_max:g} m/s"})
            elif self.dim == 3 and a.climb_max is not None and abs(self.goals[n, 2] - self.starts[n, 2]) > a.climb_max * span:
                out.append({"agent": a.id, "reason": f"milp: climb of {abs(self.goals[n, 2] - self.starts[n, 2]):.4g} m "
                            f"in {span:g} s exceeds climb_max {a.climb_max:g} m/s"})
        return out

    def _core(self) -> _Rows:
        """Speed, length and climb rows of every moving interval: norm(d) <= l and norm(d) <= cap with
        the lifted polygon norm (nested in 3D: norm of (norm of d_xy, d_z))."""
        lay, tl, dim = self.lay, self.tl, self.dim
        rows = _Rows()
        i, k = np.nonzero(lay.moving)
        cap = self.vmax[i] * (tl.tau[k + 1] - tl.tau[k]) * self.speed_factor

        def disp(axis):  # d_i(k)[axis]
            e = np.zeros((len(i), dim))
            e[:, axis] = 1.0
            return lay.terms(i, k + 1, e), lay.terms(i, k, e, -1.0)

        def join(pair):  # two term triples -> one (cols, coefs, const) of the difference
            (c1, v1, k1), (c2, v2, k2) = pair
            return np.hstack([c1, c2]), np.hstack([v1, v2]), k1 + k2

        norm = _cone_rows(rows, lay, join(disp(0)), join(disp(1)), self.levels)
        if dim == 3:
            norm = _cone_rows(rows, lay, _var(norm, 1.0), join(disp(2)), self.levels)
            climb = np.array([a.climb_max if a.climb_max is not None else np.inf for a in self.scn.agents])[i]
            lim = climb * (tl.tau[k + 1] - tl.tau[k])
            ok = np.isfinite(lim)
            dz = join(disp(2))
            rows.add([tuple(t[ok] for t in dz)], lo=-lim[ok], hi=lim[ok])
        rows.add([_var(norm, 1.0)], hi=cap)
        rows.add([_var(norm, 1.0), _var(lay.lcol[i, k], -1.0)], hi=0.0)
        return rows

    def _separation_faces(self, sides):
        normals = _directions(sides) if self.dim == 2 else np.vstack([np.eye(3), -np.eye(3)])
        return normals, np.full(len(normals), self.scn.separation + self.margin)

    def _support(self, normals):
        """(N, K+1, F) lower and upper bounds of n_f . p_i(k) over each agent's reachable set."""
        lo_box, hi_box = self.box
        box_lo = np.minimum(normals * lo_box, normals * hi_box).sum(axis=1)
        box_hi = np.maximum(normals * lo_box, normals * hi_box).sum(axis=1)
        ns, ng = self.starts @ normals.T, self.goals @ normals.T  # (N, F)
        rs, rg = self.rs[..., None], self.rg[..., None]
        lo = np.maximum(np.maximum(ns[:, None] - rs, ng[:, None] - rg), box_lo)
        hi = np.minimum(np.minimum(ns[:, None] + rs, ng[:, None] + rg), box_hi)
        return lo, hi

    def _family(self, label, normals, offsets, pair=False) -> _Family:
        """Members (pairs or agents x intervals in the airspace), minus those every feasible plan
        satisfies; a member no face can satisfy is a failure."""
        n, tl = len(self.scn.agents), self.tl
        k_all = np.arange(len(tl.tau) - 1)
        if pair:
            pi, pj = np.triu_indices(n, 1)
            inside = (k_all >= np.maximum(tl.first[pi], tl.first[pj])[:, None]) & \
                     (k_all < np.minimum(tl.end[pi], tl.end[pj])[:, None])
            g, k = np.nonzero(inside)
            i, j = pi[g], pj[g]
        else:
            g, k = np.nonzero((k_all >= tl.first[:, None]) & (k_all < tl.end[:, None]))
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
        always = (lo >= offsets).any(axis=1)
        never = ~fam.possible.any(axis=1)
        for q in np.flatnonzero(never)[:1]:  # one line per family is enough to say why
            who = self.scn.agents[i[q]].id + ("" if j is None else f" and {self.scn.agents[j[q]].id}")
            self.failures.append({"agent": self.scn.agents[i[q]].id, "reason":
                                  f"milp: {label} cannot hold for {who} on [{tl.tau[k[q]]:g}, {tl.tau[k[q] + 1]:g}] s "
                                  f"(fixed start/goal or out of reach in the MILP's polygonal model)"})
        return fam.take(~always & ~never)


def _obstacle_faces(scn: Scenario, dim: int, sides: int):
    """Per obstacle (normals (F, dim), offsets (F,)): outside iff some n_f . p >= b_f, which keeps
    the obstacle clearance from the true shape (the polytope circumscribes the dilated shape)."""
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
            centre = np.array(o.center)
            off = ring @ centre + o.radius + c
            if dim == 2:
                out.append((ring, off))
            else:
                z0, z1 = o.z or (z_lo, z_hi)
                n3 = np.vstack([np.hstack([ring, np.zeros((sides, 1))]), [[0, 0, 1], [0, 0, -1]]])
                out.append((n3, np.concatenate([off, [z1 + c, -(z0 - c)]])))
        elif isinstance(o, Sphere):
            centre = np.array(o.center)
            if dim == 2:
                dz = z_lo - centre[2]
                r2 = (o.radius + c) ** 2 - dz**2  # the dilated ball's slice by the plane
                out.append((ring, ring @ centre[:2] + math.sqrt(r2)) if r2 > 0 else (np.zeros((0, 2)), np.zeros(0)))
            else:
                corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) / math.sqrt(3.0)
                n3 = np.vstack([axes, corners])
                out.append((n3, n3 @ centre + o.radius + c))
    return out


def _unsupported(scn: Scenario) -> list[dict]:
    out = [{"agent": "*", "reason": f"milp: obstacles[{n}] of kind {o.kind!r} is not modelled "
            "(box, cylinder and sphere only)"} for n, o in enumerate(scn.obstacles)
           if not isinstance(o, (Box, Cylinder, Sphere))]
    out += [{"agent": e.agent, "reason": f"milp: event {e.kind!r} is not modelled"} for e in scn.events]
    return out


# ---------------------------------------------------------------- solve


def _bounds(model: _Model, n_bin: int, z_ub=None) -> Bounds:
    lay = model.lay
    lo = np.zeros(lay.n_cont + n_bin)
    hi = np.full(lay.n_cont + n_bin, np.inf)
    free = lay.col >= 0
    axis = np.broadcast_to(np.arange(model.dim), lay.col.shape)[free]
    lo[lay.col[free]], hi[lay.col[free]] = model.box[0][axis], model.box[1][axis]
    if n_bin:
        hi[lay.n_cont:] = 1.0 if z_ub is None else z_ub
    return Bounds(lo, hi)


def _objective(model: _Model, n_bin: int) -> np.ndarray:
    c = np.zeros(model.lay.n_cont + n_bin)
    c[model.lay.lcol[model.lay.moving]] = 1.0
    return c


def _binary_rows(model: _Model, families: list[_Family]):
    """Big-M rows of the given members: (rows, binary count, binary upper bounds)."""
    rows, base, ubs = _Rows(), model.lay.n_cont, []
    for fam in families:
        nq, nf = fam.possible.shape
        z = base + np.arange(nq * nf).reshape(nq, nf)
        q, f = np.nonzero(fam.possible)
        rows = rows.merged(fam.face_rows(model.lay, (q, f), z[q, f]))
        rows.add([(z, np.ones((nq, nf)), np.zeros(nq))], lo=1.0)  # some face holds
        ubs.append(fam.possible.astype(float).ravel())
        base += nq * nf
    n_bin = base - model.lay.n_cont
    return rows, n_bin, (np.concatenate(ubs) if ubs else np.zeros(0))


def _solve(model: _Model, kw: dict, info: dict, phases: dict, say):
    """Lazy rounds of MILPs, then the polish; returns (positions (N, K+1, dim) or None, failures).

    Scouting rounds use a loose gap (their solutions only serve to find violated disjunctions);
    once one is conflict-free its active set is re-solved at ``mip_rel_gap``. Every round is a
    relaxation of the full model, so the best of their dual bounds is a valid lower bound, and the
    best conflict-free incumbent is returned with its gap to it when time runs out."""
    t0 = time.perf_counter()
    deadline = t0 + kw["time_limit"]
    fams = model.families
    active = [np.full(len(f.i), not kw["lazy"]) for f in fams]
    tol = 0.5 * model.margin
    gap = max(kw["mip_rel_gap"], _SCOUT_GAP)
    best, bound, rnd, res = None, -np.inf, 0, None
    while (left := deadline - time.perf_counter()) > 0:
        rnd += 1
        sub = [f.take(a) for f, a in zip(fams, active)]
        rows, n_bin, z_ub = _binary_rows(model, sub)
        say(f"milp round {rnd}: {sum(int(a.sum()) for a in active)} disjunctions, {n_bin} binaries, gap {gap:g}")
        integrality = np.concatenate([np.zeros(model.lay.n_cont), np.ones(n_bin)])
        res = milp(_objective(model, n_bin), integrality=integrality, bounds=_bounds(model, n_bin, z_ub),
                   constraints=model.core.merged(rows).constraint(model.lay.n_cont + n_bin),
                   options={"time_limit": left, "mip_rel_gap": gap, "disp": False})
        info.update(rounds=rnd, binaries=n_bin)
        if res.x is None:
            break
        dual = getattr(res, "mip_dual_bound", None)  # absent when there are no binaries (an LP)
        bound = max(bound, res.fun if dual is None else dual)
        P = model.lay.positions(res.x)
        slack = [f.slack(P).max(axis=1) for f in fams]
        if not any(((s < -tol) & ~a).any() for s, a in zip(slack, active)):
            if best is None or res.fun < best[0]:
                best = (res.fun, P)
            if gap <= kw["mip_rel_gap"] or res.status != 0:
                break
            gap = kw["mip_rel_gap"]  # the scouting set is complete: now solve it tightly
            continue
        for f, a, s in zip(fams, active, slack):  # add the violated members and their neighbours in time
            b = (s < -tol) & ~a
            grid = np.zeros((f.group.max() + 1 if len(f.group) else 0, len(model.tl.tau) + 1), bool)
            for dk in range(-_WINDOW, _WINDOW + 1):
                grid[f.group[b], np.clip(f.k[b] + dk, 0, None)] = True
            a |= grid[f.group, f.k]
    info["seconds"] = time.perf_counter() - t0
    phases["milp"] = info["seconds"]
    if best is None:
        infeasible = res is not None and res.status == 2
        reason = ("the MILP is infeasible (in its conservative model: polygonal separation and speed, "
                  f"{len(model.tl.tau) - 1} decision steps)") if infeasible else \
            f"no conflict-free solution within the time limit of {kw['time_limit']:g} s ({rnd} rounds)"
        return None, [{"agent": "*", "reason": "milp: " + reason}]
    objective = float(best[0])
    rel = max(objective - bound, 0.0) / max(abs(objective), 1e-12)
    info.update(status="solved", optimal=bool(rel <= kw["mip_rel_gap"] + 1e-12), objective=objective,
                lower_bound=float(bound), gap=float(rel))
    t1 = time.perf_counter()
    P = _polish(model, best[1])
    phases["polish"] = time.perf_counter() - t1
    return P, []


def _polish(model: _Model, P: np.ndarray) -> np.ndarray:
    """Fix every disjunction at the incumbent's best face and re-solve the LP: no big-M, so no
    integrality-tolerance slack in the constraints, and a length no worse than the incumbent's."""
    lay = model.lay
    fixed = _Rows()
    for f in model.families:
        if len(f.i):
            best = np.where(f.possible, f.slack(P), -np.inf).argmax(axis=1)
            fixed = fixed.merged(f.face_rows(lay, (np.arange(len(f.i)), best)))
    cons = model.core.merged(fixed)
    res = milp(_objective(model, 0), integrality=np.zeros(lay.n_cont), bounds=_bounds(model, 0),
               constraints=cons.constraint(lay.n_cont), options={"disp": False})
    return P if res.x is None else lay.positions(res.x)


def _lengths(P: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(P, axis=1), axis=2).sum(axis=1)


# ---------------------------------------------------------------- output


def _result(scn, fine, tl, P, failures, info, phases, t_start) -> PlanResult:
    """Sample the decision polyline on the time base (exact: decision times are samples)."""
    t1 = time.perf_counter()
    n_t, z0, tolerance = len(fine), scn.domain.min[2], scn.resolved_goal_tolerance()
    agents, slow = [], []
    for n, a in enumerate(scn.agents):
        pos = np.full((n_t, 3), np.nan)
        arrived = None
        if P is not None:
            dim = P.shape[2]
            for ax in range(dim):
                pos[:, ax] = np.interp(np.arange(n_t), tl.index, P[n, :, ax])
            if dim == 2:
                pos[:, 2] = z0
            pos[fine < a.start_time - 1e-9] = np.nan
            away = np.linalg.norm(pos - np.asarray(a.goal), axis=1) > tolerance
            away_idx = np.flatnonzero(away & np.isfinite(pos[:, 0]))
            k_arr = (away_idx[-1] + 1) if len(away_idx) else int(np.argmax(np.isfinite(pos[:, 0])))
            arrived = float(fine[k_arr]) if k_arr < n_t else None
            if arrived is not None and scn.after_arrival == "remove":
                pos[k_arr + 1:] = np.nan
            speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) / np.diff(fine)
            flying = speed[: k_arr] if arrived is not None else speed
            flying = flying[np.isfinite(flying)]
            if a.v_min > 0 and len(flying) and flying.min() < a.v_min - 1e-9:
                slow.append({"agent": a.id, "min_speed": float(flying.min()), "v_min": a.v_min})
        seg = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        agents.append(AgentPlan(a.id, pos, arrived, float(np.nansum(seg))))
    phases["sample"] = time.perf_counter() - t1
    total = float(sum(a.length for a in agents))
    if P is not None:
        info["certified_gap"] = total / info["lower_bound"] - 1.0 if info["lower_bound"] else None
        info["v_min_violations"] = slow
    metrics = {"total_length": total, "compute_seconds": time.perf_counter() - t_start,
               "phases": {k: round(v, 4) for k, v in phases.items()}, "milp": info}
    status = "infeasible" if failures else "solved"
    plan_ = Plan(scn.name, "milp", status, fine, tuple(agents), tuple(failures), metrics, {})
    return PlanResult(plan_, dict(phases))
