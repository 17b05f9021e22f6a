"""Independent checker of a plan against its scenario (DESIGN sections 3 and 4, "Verifier").

The verifier trusts nothing the planner computed. It reads the plan JSON as a plain dict (no planner
code, no Taichi), rebuilds every figure from the positions (m) and the time base (s) and compares it
with the scenario. A check passes only if it was carried out: an obstacle kind without a distance
function here makes the clearance check "not checked", which is not a pass.

Motion model (the plan contract). ``time`` (K,) is the common time base; an agent's ``positions`` are
(K, 3) UAV centres, ``null`` where it is not in the airspace; between two samples motion is linear.
An agent is in the airspace on its *presence window*: from its ``start_time`` to the end of the plan
(``after_arrival = "hold"``) or to its ``arrived_at`` (``"remove"``). Rows must be non-null exactly
from the last sample at or before ``start_time`` (the one that brackets an off-grid start) to the last
sample (hold) or to the first sample at or after ``arrived_at`` (remove). With linear motion a UAV
reaches its goal at a sample, so ``arrived_at`` is normally a sample time.

Planar problems (as the solid mask, obstacles.py) measure in x, y: boxes, cylinders and grid maps are
infinite prisms, a mesh is its triangles' footprint; a sphere keeps its z, the UAV flying at the
plane's height. The plane's z itself is checked by ``domain``. Grid-map cells span [domain min z,
domain min z + height] in 3D (the whole domain height when ``height`` is not given).

Checks and their tolerances (``worst`` is the figure with the smallest margin over all agents):

========== ========================================================================= ====================
format     schema, each scenario agent exactly once, one row per time, finite          no issues
           numbers, uniform time step, rows null exactly outside the presence window
start      |p(start_time) - start| (interpolated when start_time is off the grid)      <= 1e-6 m
arrival    arrived_at                                                                  <= arrival_time + 1e-9 s
goal       |p(arrived_at) - goal| (an emergency landing moves goal and deadline)        <= goal tolerance
hold       |p(t) - goal| for samples after arrived_at (hold only)                      <= 1e-9 m
separation continuous-time closest approach of every pair, per time interval           >= separation - 1e-9 m
clearance  signed distance from every path segment to the true obstacle geometry       >= clearance - 1e-9 m
domain     distance outside the domain bounds (segments are convex: endpoints suffice) <= 1e-9 m
speed_max  |dp| / dt of every segment in the presence window                           <= v_max (1 + 1e-6)
speed_min  the same, for segments wholly inside [start_time, arrived_at), except the   >= v_min (1 - 1e-6)
           segment that contains an off-grid start_time or the arrival (motion is
           linear: a chord is flown at its own speed, even across a turn)
turn_rate  angle between consecutive non-zero displacements / time between their       <= omega_max (1 + 1e-6)
           midpoints (= time_step for adjacent segments)                                + rounding allowance
climb      |dz| / dt, 3D agents with climb_max                                         <= climb_max (1 + 1e-6)
========== ========================================================================= ====================

Exactness. Separation is exact (closed form). Clearance to boxes, cylinders, spheres and grid-map
cells (axis-aligned boxes) minimises the signed distance along each segment, a convex function, by
golden-section search: the result exceeds the true minimum by at most ``length * 0.618**64``
(~1e-13 x segment length), which is subtracted before comparing. Meshes use open3d's distance to
the triangles (float32) on points sampled along each segment, refined where the Lipschitz lower bound
``(f(a) + f(b) - |ab|) / 2`` of a sub-interval falls below the threshold; the remaining gap and a
float32 rounding bound are subtracted. Mesh distance is unsigned (meshes need not be watertight): a
path that enters a mesh must cross its surface and is caught there (in 3D; a path wholly inside a
closed mesh is not). Both obstacle searches are pruned with 1-Lipschitz bounds (k-d trees for grid
maps), so only segments that may come below the clearance, or hold the overall minimum, are refined.
"""
from __future__ import annotations

import functools
import itertools
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from . import scenario as scenario_mod
from .errors import InputError
from .io.gridmap import load_blocked
from .io.mesh import load_triangles
from .scenario import Box, Cylinder, GridMapObstacle, MeshObstacle, Scenario, Sphere

SCHEMA = "taichi-porous/plan@1"

START_TOL = 1e-6  # m
TIME_TOL = 1e-9  # s, deadline
HOLD_TOL = 1e-9  # m: plan files round positions to 1e-9 m
DIST_TOL = 1e-9  # m, separation / clearance / domain
RATE_RTOL = 1e-6  # relative, speed / turn / climb limits
STEP_RTOL = 1e-6  # relative to time_step: uniformity of the time base
POS_EPS = 1e-9  # m: rounding of positions in plan files, for the turn-angle allowance
ZERO_MOVE = 1e-6  # m: shorter displacements are hovering; their direction is rounding noise
GOLDEN_ITERS = 64
_MESH_ROUNDS, _MESH_SPLIT, _MESH_POINTS = 8, 8, 4_000_000  # refinement of mesh distance sampling
_GOLD = 0.6180339887498949


# ------------------------------------------------------------------------------------------ results


@dataclass(frozen=True)
class Check:
    """One line of the report. ``worst``: the figure with the smallest margin (NaN if nothing to
    check); ``limit``: the bound it is compared with (of the worst agent where limits differ);
    ``detail``: where the worst occurs, or why nothing was checked. ``checked`` is False when the
    check could not be carried out (then ``ok`` is False too)."""

    name: str
    ok: bool
    worst: float
    limit: float
    detail: str
    checked: bool = True

    @property
    def status(self) -> str:
        return "ok" if self.ok else ("FAIL" if self.checked else "not checked")


@dataclass(frozen=True)
class Report:
    ok: bool
    checks: tuple[Check, ...]

    def check(self, name: str) -> Check:
        return next(c for c in self.checks if c.name == name)

    @property
    def failed(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.checks if not c.ok)

    def to_dict(self) -> dict:
        def num(v):
            return float(v) if math.isfinite(v) else None

        return {"ok": self.ok,
                "checks": [{**asdict(c), "worst": num(c.worst), "limit": num(c.limit), "status": c.status}
                           for c in self.checks]}


def _na(name: str, detail: str, limit: float = math.nan) -> Check:
    return Check(name, True, math.nan, limit, detail)


def _skipped(name: str, detail: str) -> Check:
    return Check(name, False, math.nan, math.nan, detail, checked=False)


def _judge(name, values, limits, *, upper: bool, ok, where, unit_limit=None) -> Check:
    """Pick the entry with the smallest relative margin. values, limits: (M,) arrays; ok: (M,) bool
    (each entry's own verdict, tolerances applied by the caller); where(i) -> str."""
    values = np.asarray(values, float)
    if values.size == 0:
        return _na(name, "nothing to check", math.nan if unit_limit is None else unit_limit)
    limits = np.broadcast_to(np.asarray(limits, float), values.shape)
    scale = np.maximum(np.abs(limits), 1e-12)
    margin = (limits - values) / scale if upper else (values - limits) / scale
    margin = np.where(np.isnan(margin), -np.inf, margin)
    ok = np.asarray(ok, bool)
    bad = int(np.count_nonzero(~ok))
    if bad:  # show a failing entry even where a tolerance (turn-rate allowance) reorders margins
        margin = np.where(ok, np.inf, margin)
    i = int(np.argmin(margin))
    detail = where(i) + (f" ({bad} violations)" if bad > 1 else "")
    return Check(name, bad == 0, float(values[i]), float(limits[i]), detail)


# ------------------------------------------------------------------------------------ plan parsing


@dataclass(frozen=True)
class _RawAgent:
    index: int  # position in the plan's agents list
    id: str
    rows: np.ndarray  # (R, 3) float64, NaN rows where null
    null: np.ndarray  # (R,) bool
    arrived_at: float | None


_NAN3 = (math.nan,) * 3


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _rows(file, key: str, rows) -> tuple[np.ndarray, np.ndarray]:
    """JSON rows ([x, y, z] or null) -> ((R, 3) float with NaN rows, (R,) null mask)."""
    if not isinstance(rows, list):
        raise InputError(file, key, rows, "a list of [x, y, z] rows or null")
    if set(map(type, rows)) <= {list, type(None)}:  # type checks by map(): C speed on big plans
        filled = [_NAN3 if r is None else r for r in rows]
        if set(map(len, filled)) <= {3} and set(map(type, itertools.chain.from_iterable(filled))) <= {int, float}:
            null = np.fromiter((r is None for r in rows), bool, len(rows))
            return np.array(filled, float).reshape(len(rows), 3), null
    for k, r in enumerate(rows):  # only on malformed input: name the first bad row
        if r is not None and not (isinstance(r, list) and len(r) == 3 and all(_is_num(v) for v in r)):
            raise InputError(file, f"{key}[{k}]", r, "[x, y, z] (3 numbers) or null")
    raise AssertionError("unreachable")


def _parse(doc, file) -> tuple[object, np.ndarray, list[_RawAgent]]:
    """Structural reading: raises InputError (CLI exit 2) when the plan cannot be interpreted at all.
    Returns (schema value, time (K,), agents). Content problems are left to the format check."""
    if not isinstance(doc, dict):
        raise InputError(file, "<root>", type(doc).__name__, "a JSON object (a taichi-porous plan)")
    for key in ("time", "agents"):
        if key not in doc:
            raise InputError(file, key, "<missing>", "a list")
    time = doc["time"]
    if not isinstance(time, list) or not time or not all(_is_num(v) for v in time):
        raise InputError(file, "time", time, "a non-empty list of numbers (s)")
    agents = doc["agents"]
    if not isinstance(agents, list):
        raise InputError(file, "agents", agents, "a list of agent objects")
    out = []
    for i, a in enumerate(agents):
        key = f"agents[{i}]"
        if not isinstance(a, dict):
            raise InputError(file, key, a, "an object with id, positions, arrived_at")
        aid = a.get("id")
        if not isinstance(aid, str) or not aid:
            raise InputError(file, f"{key}.id", aid, "a non-empty string")
        if "positions" not in a:
            raise InputError(file, f"{key}.positions", "<missing>", "a list of [x, y, z] rows or null")
        rows, null = _rows(file, f"{key}.positions", a["positions"])
        arr = a.get("arrived_at", "<missing>")
        if arr is not None and not _is_num(arr):
            raise InputError(file, f"{key}.arrived_at", arr, "a number (s) or null")
        out.append(_RawAgent(i, aid, rows, null, None if arr is None else float(arr)))
    return doc.get("schema", "<missing>"), np.asarray(time, float), out


# --------------------------------------------------------------------------------------- the motion


@dataclass(frozen=True)
class _Motion:
    """Agents that passed the format check, in scenario order. t: (K,) s; pos: (N, K, 3) m, NaN
    rows where null; s, e: (N,) presence window (s); arrived: (N,) s, NaN when never arrived."""

    agents: tuple
    t: np.ndarray
    pos: np.ndarray
    s: np.ndarray
    e: np.ndarray
    arrived: np.ndarray
    tol_t: float

    def at(self, tq: np.ndarray) -> np.ndarray:
        """(N,) query times -> (N, 3) positions, linear between samples; NaN outside the time base
        or where a needed row is null. A time within tol_t of a sample takes that sample's row."""
        t, K, n = self.t, len(self.t), len(self.agents)
        out = np.full((n, 3), np.nan)
        inside = (tq >= t[0] - self.tol_t) & (tq <= t[-1] + self.tol_t)
        k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, max(K - 2, 0))
        rows = np.arange(n)
        if K == 1:
            out[inside] = self.pos[rows[inside], 0]
            return out
        a, b = self.pos[rows, k], self.pos[rows, k + 1]
        tau = np.clip((tq - t[k]) / (t[k + 1] - t[k]), 0.0, 1.0)[:, None]
        lerp = a + (b - a) * tau
        on_a = np.abs(tq - t[k]) <= self.tol_t
        on_b = np.abs(tq - t[k + 1]) <= self.tol_t
        val = np.where(on_a[:, None], a, np.where(on_b[:, None], b, lerp))
        out[inside] = val[inside]
        return out

    def segments(self):
        """Segments in the presence window (positive overlap), for the rate checks.
        Returns (mask (N, K-1) bool, disp (N, K-1, 3) m, dt (K-1,) s)."""
        t, p = self.t, self.pos
        disp = p[:, 1:] - p[:, :-1]
        finite = np.all(np.isfinite(disp), axis=-1)
        mask = finite & (t[None, :-1] < self.e[:, None] - self.tol_t) & (t[None, 1:] > self.s[:, None] + self.tol_t)
        return mask, disp, np.diff(t)

    @functools.cached_property
    def clipped_segments(self):
        """Segments clipped to the presence window (what the UAV sweeps in the airspace).
        Returns (agent (S,), a (S, 3), b (S, 3), t_lo (S,), t_hi (S,))."""
        t, p = self.t, self.pos
        if len(t) < 2:
            return np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0)
        mask, disp, dt = self.segments()
        i, k = np.nonzero(mask)
        lo = np.maximum(t[k], self.s[i])
        hi = np.minimum(t[k + 1], self.e[i])
        tau_lo = ((lo - t[k]) / dt[k])[:, None]
        tau_hi = ((hi - t[k]) / dt[k])[:, None]
        a = p[i, k] + disp[i, k] * tau_lo
        b = p[i, k] + disp[i, k] * tau_hi
        return i, a, b, lo, hi


def _format(scn: Scenario, schema, t: np.ndarray, raw: list[_RawAgent]) -> tuple[Check, _Motion | None]:
    issues: list[str] = []
    if schema != SCHEMA:
        issues.append(f"schema = {schema!r}, expected {SCHEMA!r}")
    K = len(t)
    if not np.all(np.isfinite(t)):
        issues.append("time has non-finite values")
    elif K > 1 and not np.all(np.diff(t) > 0):
        k = int(np.argmin(np.diff(t)))
        issues.append(f"time is not increasing at time[{k + 1}] = {t[k + 1]:.9g}")
    if issues and issues[-1].startswith("time"):  # nothing else can be measured on this time base
        return Check("format", False, len(issues), 0, "; ".join(issues)), None
    dt = np.diff(t)
    tol_t = STEP_RTOL * scn.time_step
    if K > 1 and np.any(np.abs(dt - scn.time_step) > tol_t):
        k = int(np.argmax(np.abs(dt - scn.time_step)))
        issues.append(f"time step time[{k + 1}] - time[{k}] = {dt[k]:.9g} s, expected time_step = {scn.time_step:g}")

    by_id: dict[str, list[_RawAgent]] = {}
    for a in raw:
        by_id.setdefault(a.id, []).append(a)
    known = {a.id for a in scn.agents}
    for aid in by_id:
        if aid not in known:
            issues.append(f"agent {aid!r} is not in the scenario")
    agents, pos, s, e, arrived = [], [], [], [], []
    for ag in scn.agents:
        entries = by_id.get(ag.id, [])
        if len(entries) != 1:
            issues.append(f"agent {ag.id!r} appears {len(entries)} times, expected once")
            continue
        r = entries[0]
        key = f"agents[{r.index}] ({ag.id})"
        if len(r.rows) != K:
            issues.append(f"{key}: {len(r.rows)} rows, expected {K} (one per time)")
            continue
        present = ~r.null
        if not np.all(np.isfinite(r.rows[present])):
            k = int(np.flatnonzero(present & ~np.all(np.isfinite(r.rows), axis=1))[0])
            issues.append(f"{key}: non-finite position at time[{k}]")
            continue
        if r.arrived_at is not None and not math.isfinite(r.arrived_at):
            issues.append(f"{key}: non-finite arrived_at")
            continue
        idx = np.flatnonzero(present)
        if idx.size == 0:
            issues.append(f"{key}: every row is null")
            continue
        first, last = int(idx[0]), int(idx[-1])
        if last - first + 1 != idx.size:
            issues.append(f"{key}: null rows inside its flight (time[{first}]..time[{last}])")
        expect_first = max(int(np.searchsorted(t, ag.start_time + tol_t, side="right")) - 1, 0)
        if first != expect_first:
            issues.append(f"{key}: first row at time[{first}], expected time[{expect_first}] (start_time = "
                          f"{ag.start_time:g} s; earlier rows are null)")
        removed = scn.after_arrival == "remove" and r.arrived_at is not None
        expect_last = min(int(np.searchsorted(t, r.arrived_at - tol_t, side="left")), K - 1) if removed else K - 1
        if last != expect_last:
            why = f"arrived_at = {r.arrived_at:g} s, after_arrival = remove" if removed else "held to the end"
            issues.append(f"{key}: last row at time[{last}], expected time[{expect_last}] ({why})")
        agents.append(ag)
        pos.append(r.rows)
        arr = math.nan if r.arrived_at is None else r.arrived_at
        arrived.append(arr)
        s.append(max(ag.start_time, t[first]))
        e.append(min(arr if removed else t[-1], t[last]))
    motion = _Motion(tuple(agents), t, np.asarray(pos, float).reshape(len(agents), K, 3), np.asarray(s, float),
                     np.asarray(e, float), np.asarray(arrived, float), tol_t)
    detail = "; ".join(issues[:3]) + (f"; +{len(issues) - 3} more" if len(issues) > 3 else "")
    return Check("format", not issues, len(issues), 0, detail or f"{len(agents)} agents x {K} times"), motion


# ------------------------------------------------------------------------------- per-agent checks


def _where_agent(m: _Motion, t=None):
    def where(i):
        s = m.agents[i].id
        return s if t is None else f"{s} at t={t[i]:.6g} s"
    return where


def _check_start(m: _Motion) -> Check:
    n = len(m.agents)
    start_t = np.array([a.start_time for a in m.agents])
    p = m.at(start_t)
    goal = np.array([a.start for a in m.agents]).reshape(n, 3)
    err = np.linalg.norm(p - goal, axis=1)
    err = np.where(np.isnan(err), np.inf, err)  # undefined at start_time
    return _judge("start", err, START_TOL, upper=True, ok=err <= START_TOL, where=_where_agent(m, start_t))


def _targets(scn: Scenario, m: _Motion) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) goals and (N,) deadlines after events: an emergency landing at ``at`` makes the agent's
    goal the ground point below its position then (domain min z; in a planar problem the plane is
    the ground, so the point itself) with deadline ``at + within``. An order to a UAV that arrived
    and left the airspace (``after_arrival = "remove"``) before ``at`` changes nothing (one that
    arrives at ``at`` is still there). Later events override earlier."""
    goal = np.array([a.goal for a in m.agents], float).reshape(-1, 3)
    deadline = np.array([a.arrival_time for a in m.agents], float)
    index = {a.id: i for i, a in enumerate(m.agents)}
    for ev in sorted(scn.events, key=lambda e: e.at):
        i = index.get(ev.agent)
        if i is None:
            continue
        if scn.after_arrival == "remove" and m.arrived[i] < ev.at - m.tol_t:
            continue  # gone (a NaN arrival compares False)
        p = m.at(np.full(len(m.agents), ev.at))[i]
        goal[i] = (p[0], p[1], scn.domain.min[2])
        deadline[i] = ev.at + ev.within
    return goal, deadline


def _check_arrival(scn: Scenario, m: _Motion) -> list[Check]:
    goal, deadline = _targets(scn, m)
    arr = m.arrived
    ok = np.isfinite(arr) & (arr <= deadline + TIME_TOL) & (arr >= m.s - m.tol_t) & (arr <= m.t[-1] + m.tol_t)

    def where(i):
        a = m.agents[i].id
        if not np.isfinite(arr[i]):
            return f"{a} never arrived (arrived_at = null)"
        if arr[i] < m.s[i] - m.tol_t or arr[i] > m.t[-1] + m.tol_t:
            return f"{a}: arrived_at = {arr[i]:.6g} s is outside its flight [{m.s[i]:.6g}, {m.t[-1]:.6g}] s"
        return f"{a} at t={arr[i]:.6g} s"

    # an arrival outside the flight counts as infinitely late; where() says why
    arrival = _judge("arrival", np.where(ok, arr, np.inf), deadline, upper=True, ok=ok, where=where)

    tol = scn.resolved_goal_tolerance()
    has = np.isfinite(arr)
    p = m.at(np.where(has, arr, m.t[0]))
    miss = np.linalg.norm(p - goal, axis=1)
    miss = np.where(np.isnan(miss), np.inf, miss)[has]
    sel = np.flatnonzero(has)
    goal_check = _judge("goal", miss, tol, upper=True, ok=miss <= tol * (1 + 1e-9),
                        where=lambda j: f"{m.agents[sel[j]].id} at t={arr[sel[j]]:.6g} s", unit_limit=tol)

    if scn.after_arrival != "hold":
        hold = _na("hold", "after_arrival = remove", 0.0)
    else:
        after = has[:, None] & (m.t[None, :] > arr[:, None] + m.tol_t)
        drift = np.linalg.norm(m.pos - goal[:, None, :], axis=-1)
        drift = np.where(np.isnan(drift), np.inf, drift)
        i, k = np.nonzero(after)
        d = drift[i, k]
        hold = _judge("hold", d, 0.0, upper=True, ok=d <= HOLD_TOL,
                      where=lambda j: f"{m.agents[i[j]].id} at t={m.t[k[j]]:.6g} s", unit_limit=0.0)
    return [arrival, goal_check, hold]


def _check_domain(scn: Scenario, m: _Motion) -> Check:
    lo, hi = np.asarray(scn.domain.min), np.asarray(scn.domain.max)
    i, a, b, t_lo, t_hi = m.clipped_segments
    pts = np.concatenate([a, b]) if len(i) else np.asarray(m.at(m.s))
    who = np.concatenate([i, i]) if len(i) else np.arange(len(m.agents))
    when = np.concatenate([t_lo, t_hi]) if len(i) else m.s
    out = np.max(np.maximum(np.maximum(lo - pts, pts - hi), 0.0), axis=1)
    out = np.where(np.isnan(out), 0.0, out)
    return _judge("domain", out, 0.0, upper=True, ok=out <= DIST_TOL,
                  where=lambda j: f"{m.agents[who[j]].id} at t={when[j]:.6g} s", unit_limit=0.0)


def _check_rates(scn: Scenario, m: _Motion) -> list[Check]:
    nd = 2 if scn.planar else 3
    t = m.t
    if len(t) < 2:
        return [_na(n, "a single time sample") for n in ("speed_max", "speed_min", "turn_rate", "climb")]
    mask, disp, dt = m.segments()
    moved = np.linalg.norm(disp[..., :nd], axis=-1)
    speed = moved / dt[None, :]
    t_mid = 0.5 * (t[:-1] + t[1:])
    v_max = np.array([a.v_max for a in m.agents])
    v_min = np.array([a.v_min for a in m.agents])
    i, k = np.nonzero(mask)
    w = lambda j: f"{m.agents[i[j]].id} at t=[{t[k[j]]:.6g}, {t[k[j] + 1]:.6g}] s"
    sp = speed[i, k]
    checks = [_judge("speed_max", sp, v_max[i], upper=True, ok=sp <= v_max[i] * (1 + RATE_RTOL), where=w)]

    start_t = np.array([a.start_time for a in m.agents])
    arr = np.where(np.isfinite(m.arrived), m.arrived, np.inf)
    cruise = mask & (t[None, :-1] >= start_t[:, None] - m.tol_t) & (t[None, 1:] < arr[:, None] - m.tol_t)
    ci, ck = np.nonzero(cruise)
    wc = lambda j: f"{m.agents[ci[j]].id} at t=[{t[ck[j]]:.6g}, {t[ck[j] + 1]:.6g}] s"
    sp = speed[ci, ck]
    # the plan's motion is linear between samples: a chord is flown at |dp| / dt, so that is the
    # speed v_min bounds (a UAV flying arcs at v_min would cover chords up to sinc(omega_max dt / 2) shorter)
    floor = v_min[ci]
    checks.append(_judge("speed_min", sp, floor, upper=False, ok=sp >= floor * (1 - RATE_RTOL), where=wc))

    # turn rate: consecutive non-zero displacements of the same agent (agent-major order)
    ti, tk = np.nonzero(mask & (moved > ZERO_MOVE))
    same = ti[1:] == ti[:-1]
    a_i, a_k, b_k = ti[:-1][same], tk[:-1][same], tk[1:][same]
    u, v = disp[a_i, a_k, :nd], disp[a_i, b_k, :nd]
    if nd == 2:
        cross = np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
    else:
        cross = np.linalg.norm(np.cross(u, v), axis=1)
    angle = np.arctan2(cross, np.einsum("ij,ij->i", u, v))
    gap = t_mid[b_k] - t_mid[a_k]
    rate = angle / gap
    omega = np.array([a.omega_max for a in m.agents])[a_i]
    allowance = 2 * POS_EPS * (1 / moved[a_i, a_k] + 1 / moved[a_i, b_k]) / gap  # rad/s from rounding
    checks.append(_judge("turn_rate", rate, omega, upper=True, ok=rate <= omega * (1 + RATE_RTOL) + allowance,
                         where=lambda j: f"{m.agents[a_i[j]].id} at t={t[b_k[j]]:.6g} s"))

    climb_max = np.array([math.nan if a.climb_max is None else a.climb_max for a in m.agents])
    if scn.planar:
        checks.append(_na("climb", "planar problem"))
    elif not np.any(np.isfinite(climb_max)):
        checks.append(_na("climb", "no agent sets climb_max"))
    else:
        sel = mask & np.isfinite(climb_max)[:, None]
        zi, zk = np.nonzero(sel)
        vz = np.abs(disp[zi, zk, 2]) / dt[zk]
        checks.append(_judge("climb", vz, climb_max[zi], upper=True, ok=vz <= climb_max[zi] * (1 + RATE_RTOL),
                             where=lambda j: f"{m.agents[zi[j]].id} at t=[{t[zk[j]]:.6g}, {t[zk[j] + 1]:.6g}] s"))
    return checks


# -------------------------------------------------------------------------------------- separation


def _pair_closest(a_i, b_i, a_j, b_j, lo, hi):
    """Closest approach of two linearly moving points over tau in [lo, hi] of one time interval.
    a_*, b_*: (P, D) positions at the interval's ends; lo, hi: (P,) in [0, 1]. Returns (dist, tau)."""
    d0 = a_i - a_j
    w = (b_i - a_i) - (b_j - a_j)
    ww = np.einsum("ij,ij->i", w, w)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(ww > 0, -np.einsum("ij,ij->i", d0, w) / ww, lo)
    tau = np.clip(tau, lo, hi)
    return np.linalg.norm(d0 + w * tau[:, None], axis=1), tau


def _near_pairs(mid, half, reach: float) -> np.ndarray:
    """(P, 2) index pairs i < j with |mid_i - mid_j| - half_i - half_j <= reach: the only segment
    pairs that can come within ``reach``. One k-d tree holds the short segments; the few long ones
    (over 4x the 90th percentile of half-lengths) query it with their own radius and are paired
    among themselves directly, so one fast (or teleporting) agent does not widen every query."""
    cap = max(4.0 * float(np.quantile(half, 0.9)), reach)
    long = half > cap
    short_idx, long_idx = np.flatnonzero(~long), np.flatnonzero(long)
    tree = cKDTree(mid[short_idx])
    h_short = float(half[short_idx].max())
    parts = [short_idx[tree.query_pairs(reach + 2 * h_short + 1e-12, output_type="ndarray")].reshape(-1, 2)]
    if long_idx.size:
        hits = tree.query_ball_point(mid[long_idx], reach + half[long_idx] + h_short + 1e-12)
        counts = np.fromiter((len(h) for h in hits), int, len(hits))  # a loop over the few long ones
        if counts.sum():
            parts.append(np.column_stack([np.repeat(long_idx, counts), short_idx[np.concatenate(hits).astype(int)]]))
        li, lj = np.triu_indices(long_idx.size, 1)
        parts.append(np.column_stack([long_idx[li], long_idx[lj]]))
    pairs = np.sort(np.concatenate(parts), axis=1)
    gap = np.linalg.norm(mid[pairs[:, 0]] - mid[pairs[:, 1]], axis=1) - half[pairs[:, 0]] - half[pairs[:, 1]]
    return pairs[gap <= reach]


def closest_approaches(t, pos, s, e, radius: float, *, ndim: int = 3):
    """Every (pair, time interval) whose continuous-time closest approach is below ``radius``, plus
    the overall minimum. Indexed per interval by a k-d tree over segment midpoints (``_near_pairs``):
    two segments with midpoints m_i, m_j and half-lengths h_i, h_j are never closer than
    |m_i - m_j| - h_i - h_j. The search radius is the larger of ``radius`` and the best distance
    so far (from each agent's nearest midpoint), so the overall minimum is always exact.

    t: (K,) s; pos: (N, K, 3) m (NaN where null); s, e: (N,) presence windows (s).
    Returns (pairs (P, 3) int [i, j, k] with i < j, dist (P,), when (P,) s, best (dist, i, j, time))."""
    found_p, found_d, found_t = [], [], []
    best = (math.inf, -1, -1, math.nan)
    for k in range(len(t) - 1):  # loop over time intervals; agents are vectorised
        t0, t1 = t[k], t[k + 1]
        a_all, b_all = pos[:, k, :ndim], pos[:, k + 1, :ndim]
        act = np.flatnonzero(np.all(np.isfinite(a_all), 1) & np.all(np.isfinite(b_all), 1) & (s <= t1) & (e >= t0))
        if act.size < 2:
            continue
        a, b = a_all[act], b_all[act]
        mid, half = 0.5 * (a + b), 0.5 * np.linalg.norm(b - a, axis=1)
        lo_w = np.clip((s[act] - t0) / (t1 - t0), 0, 1)
        hi_w = np.clip((e[act] - t0) / (t1 - t0), 0, 1)

        def exact(p):
            lo = np.maximum(lo_w[p[:, 0]], lo_w[p[:, 1]])
            hi = np.minimum(hi_w[p[:, 0]], hi_w[p[:, 1]])
            d, tau = _pair_closest(a[p[:, 0]], b[p[:, 0]], a[p[:, 1]], b[p[:, 1]], lo, hi)
            return np.where(lo <= hi, d, np.inf), tau

        # an upper bound of this interval's minimum from each agent's nearest midpoint neighbour
        _, nn = cKDTree(mid).query(mid, k=2)
        d_nn, _ = exact(np.stack([np.arange(act.size), nn[:, 1]], axis=1))
        reach = max(radius, min(float(d_nn.min()), best[0]))
        pairs = _near_pairs(mid, half, reach)
        if pairs.size == 0:
            continue
        d, tau = exact(pairs)
        if d.size and d.min() < best[0]:
            j = int(np.argmin(d))
            best = (float(d[j]), int(act[pairs[j, 0]]), int(act[pairs[j, 1]]), float(t0 + tau[j] * (t1 - t0)))
        close = d < radius
        if np.any(close):
            ij = np.sort(act[pairs[close]], axis=1)
            found_p.append(np.column_stack([ij, np.full(len(ij), k)]))
            found_d.append(d[close])
            found_t.append(t0 + tau[close] * (t1 - t0))
    if found_p:
        return np.concatenate(found_p), np.concatenate(found_d), np.concatenate(found_t), best
    return np.zeros((0, 3), int), np.zeros(0), np.zeros(0), best


def _check_separation(scn: Scenario, m: _Motion) -> Check:
    if len(m.agents) < 2:
        return _na("separation", "fewer than two agents", scn.separation)
    pairs, dist, _, (dmin, i, j, when) = closest_approaches(m.t, m.pos, m.s, m.e, scn.separation,
                                                         ndim=2 if scn.planar else 3)
    if i < 0:
        return _na("separation", "no two agents in the airspace at the same time", scn.separation)
    pairs = pairs[dist < scn.separation - DIST_TOL]
    n_bad = len(np.unique(pairs[:, :2], axis=0)) if len(pairs) else 0
    ok = dmin >= scn.separation - DIST_TOL
    detail = f"{m.agents[i].id} / {m.agents[j].id} at t={when:.6g} s"
    detail += f" ({n_bad} pairs too close)" if n_bad > 1 else ""
    return Check("separation", ok, dmin, scn.separation, detail)


# --------------------------------------------------------------------------------------- clearance


def _sdf_box(p, lo, hi):
    """Signed distance (m) from points p (P, D) to axis-aligned boxes [lo, hi] ((D,) or (P, D))."""
    q = np.maximum(lo - p, p - hi)
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


def _sdf_cylinder(p, center, radius, z):
    """Vertical cylinder: center (2,), radius, z: (z_low, z_high) or None (infinite); p (P, 2|3)."""
    q_r = np.linalg.norm(p[:, :2] - np.asarray(center), axis=1) - radius
    if z is None or p.shape[1] == 2:
        return q_r
    q_z = np.maximum(z[0] - p[:, 2], p[:, 2] - z[1])
    return np.hypot(np.maximum(q_r, 0), np.maximum(q_z, 0)) + np.minimum(np.maximum(q_r, q_z), 0)


def _sdf_sphere(p, center, radius, z_plane=None):
    """p (P, 3), or (P, 2) at height z_plane (a planar problem: the sphere stays 3D, as in the
    solid mask, so the distance is the true one of a UAV flying at the plane's height)."""
    c = np.asarray(center, float)
    if p.shape[1] == 2:
        return np.sqrt(np.sum((p - c[:2]) ** 2, axis=1) + (z_plane - c[2]) ** 2) - radius
    return np.linalg.norm(p - c, axis=1) - radius


def _convex_min(a, b, sdf, thr: float):
    """Per segment min of a convex, 1-Lipschitz signed distance along a -> b ((S, D) each).
    ``sdf(points (P, D), rows (P,))``: rows index the segments (for per-segment obstacles).

    Exact (golden-section, error <= |ab| * 0.618**GOLDEN_ITERS) where it can matter: for every
    segment whose bound min(f) >= f(mid) - |ab|/2 is below max(thr, best endpoint value); elsewhere
    that lower bound is returned (it is >= thr and not the overall minimum).
    Returns (value (S,), tau (S,), error bound (S,))."""
    rows = np.arange(len(a))
    fa, fb = sdf(a, rows), sdf(b, rows)
    half = 0.5 * np.linalg.norm(b - a, axis=1)
    lower = sdf(0.5 * (a + b), rows) - half
    value, tau, bound = lower.copy(), np.full(len(a), 0.5), np.zeros(len(a))
    if len(a) == 0:
        return value, tau, bound
    refine = np.flatnonzero(lower <= max(thr, float(np.minimum(fa, fb).min())))
    A, B = a[refine], b[refine]
    f = lambda x: sdf(A + (B - A) * x[:, None], refine)  # noqa: E731
    lo, hi = np.zeros(len(refine)), np.ones(len(refine))
    c, d = hi - _GOLD * (hi - lo), lo + _GOLD * (hi - lo)
    fc, fd = f(c), f(d)
    for _ in range(GOLDEN_ITERS):
        left = fc <= fd  # the minimum of a convex function lies in [lo, d]
        hi, lo = np.where(left, d, hi), np.where(left, lo, c)
        x = np.where(left, hi - _GOLD * (hi - lo), lo + _GOLD * (hi - lo))
        fx = f(x)
        c, d, fc, fd = (np.where(left, x, d), np.where(left, c, x), np.where(left, fx, fd), np.where(left, fc, fx))
    cand = np.stack([fa[refine], fb[refine], fc, fd])
    cand_tau = np.stack([np.zeros_like(c), np.ones_like(c), c, d])
    j = np.argmin(cand, axis=0)
    value[refine] = cand[j, np.arange(len(refine))]
    tau[refine] = cand_tau[j, np.arange(len(refine))]
    bound[refine] = 2 * half[refine] * _GOLD ** GOLDEN_ITERS
    return value, tau, bound


def _grid_map_clearance(scn: Scenario, index: int, obs: GridMapObstacle, a, b, thr):
    """Blocked cells of a MovingAI map as boxes, one per cell (uniform size, so one k-d tree
    radius bounds them all): x, y from the map's origin (default: the domain's min x, y), z over
    [domain min z, domain min z + height] (default: the whole domain height), as in the solid mask."""
    blocked = np.asarray(load_blocked(obs.path, key=f"obstacles[{index}].path"), bool)  # (W, H), [x, y up]
    nd = a.shape[1]
    d = scn.domain
    origin = np.asarray(obs.origin if obs.origin is not None else d.min[:2], float)
    cells = np.argwhere(blocked)
    S = len(a)
    if cells.size == 0 or S == 0:
        return np.full(S, np.inf), np.zeros(S), np.zeros(S)
    lo = np.zeros((len(cells), nd))
    lo[:, :2] = origin + cells * obs.cell_size
    hi = lo.copy()
    hi[:, :2] += obs.cell_size
    if nd == 3:
        lo[:, 2] = d.min[2]
        hi[:, 2] = d.max[2] if obs.height is None else d.min[2] + obs.height
    centres = lo[:, :2] + 0.5 * obs.cell_size
    half_cell = obs.cell_size / math.sqrt(2)
    cell_tree = cKDTree(centres)
    mid = 0.5 * (a[:, :2] + b[:, :2])
    half = 0.5 * np.linalg.norm(b[:, :2] - a[:, :2], axis=1)
    d_nn, nn = cell_tree.query(mid)
    upper = np.minimum(_sdf_box(a, lo[nn], hi[nn]), _sdf_box(b, lo[nn], hi[nn]))  # to the nearest cell
    reach = max(thr, float(upper.min()))
    near = np.flatnonzero(d_nn - half - half_cell <= reach)  # others cannot come closer than reach
    value, tau, bound = np.full(S, np.inf), np.zeros(S), np.zeros(S)
    if near.size == 0:
        return value, tau, bound
    pairs = cKDTree(mid[near]).sparse_distance_matrix(cell_tree, reach + half[near].max() + half_cell,
                                                       output_type="ndarray")
    si, ci = near[pairs["i"]], pairs["j"]
    keep = pairs["v"] - half[si] - half_cell <= reach
    si, ci = si[keep], ci[keep]
    lo_p, hi_p = lo[ci], hi[ci]
    v, t, bd = _convex_min(a[si], b[si], lambda p, r: _sdf_box(p, lo_p[r], hi_p[r]), thr)
    order = np.lexsort((v, si))  # per segment, its smallest value first
    first = order[np.r_[True, si[order][1:] != si[order][:-1]]]
    value[si[first]], tau[si[first]], bound[si[first]] = v[first], t[first], bd[first]
    return value, tau, bound


def _mesh_clearance(scn: Scenario, index: int, obs: MeshObstacle, a, b, thr):
    """Unsigned distance to the mesh triangles (open3d, float32), certified by Lipschitz refinement.
    A planar problem measures in x, y to the triangles' footprint (flattened), as the solid mask does."""
    import open3d as o3d  # heavy (about 1 s): only when a mesh is checked

    tri = np.asarray(load_triangles(obs.path, obs.up, obs.scale, obs.offset, key=f"obstacles[{index}].path"),
                     float).reshape(-1, 3, 3)
    if scn.planar:
        tri = tri.copy()
        tri[..., 2] = 0.0
    S = len(a)
    if len(tri) == 0 or S == 0:
        return np.full(S, np.inf), np.zeros(S), np.zeros(S)
    shift = 0.5 * (tri.reshape(-1, 3).min(0) + tri.reshape(-1, 3).max(0))  # float32 precision near the mesh
    scene = o3d.t.geometry.RaycastingScene()
    verts = (tri.reshape(-1, 3) - shift).astype(np.float32)
    scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(np.arange(len(verts), dtype=np.uint32).reshape(-1, 3)))
    extent = float(np.abs(verts).max())

    def f(p):
        q = p if p.shape[1] == 3 else np.column_stack([p, np.zeros(len(p))])
        q = (q - shift).astype(np.float32)
        return scene.compute_distance(o3d.core.Tensor(q)).numpy().astype(float)

    f32 = 8 * 2.0**-24 * (extent + float(np.abs(np.concatenate([a, b]) - shift[: a.shape[1]]).max()))
    value, tau, low = _lipschitz_min(a, b, f, thr, 1e-3 * max(thr, min(scn.grid.spacing[: scn.grid.ndim])))
    return value, tau, np.maximum(value - low, 0.0) + f32


def _lipschitz_min(a, b, f, thr, precision):
    """Per segment min of a 1-Lipschitz f along a -> b ((S, D) each), decided against ``thr``.

    On a sub-interval of length L with end values f0, f1, min f >= (f0 + f1 - L) / 2. Starting from
    the whole segments, every sub-interval that this bound cannot decide (bound below thr, yet no
    sample below it) is split in _MESH_SPLIT, for up to _MESH_ROUNDS rounds or _MESH_POINTS new
    evaluations per round; so is every sub-interval that may hold a value more than ``precision``
    below the smallest sample (to report the overall minimum that closely).
    Returns (value: min sample (S,), tau (S,), low: certified lower bound (S,))."""
    S = len(a)
    length = np.linalg.norm(b - a, axis=1)
    seg, t0, t1 = np.arange(S), np.zeros(S), np.ones(S)
    f0, f1 = f(a), f(b)
    value, tau, low = np.minimum(f0, f1), np.where(f0 <= f1, 0.0, 1.0), np.full(S, np.inf)
    frac = np.arange(1, _MESH_SPLIT) / _MESH_SPLIT
    for rnd in range(_MESH_ROUNDS + 1):
        lower = 0.5 * (f0 + f1 - length[seg] * (t1 - t0))
        undecided = (lower < thr - DIST_TOL) & (np.minimum(f0, f1) >= thr - DIST_TOL)
        keep = undecided | (lower < value.min() - precision)  # and pin down the overall minimum
        last = rnd == _MESH_ROUNDS or keep.sum() * (_MESH_SPLIT - 1) > _MESH_POINTS
        done = ~keep | last
        np.minimum.at(low, seg[done], lower[done])
        if last or not keep.any():
            break
        seg, t0, t1, f0, f1 = seg[keep], t0[keep], t1[keep], f0[keep], f1[keep]
        inner = t0[:, None] + (t1 - t0)[:, None] * frac  # (M, split - 1)
        s_in = np.repeat(seg, _MESH_SPLIT - 1)
        f_in = f(a[s_in] + (b[s_in] - a[s_in]) * inner.reshape(-1, 1)).reshape(inner.shape)
        np.minimum.at(value, s_in, f_in.ravel())
        hit = f_in.ravel() == value[s_in]
        tau[s_in[hit]] = inner.ravel()[hit]
        nodes_t = np.column_stack([t0, inner, t1])
        nodes_f = np.column_stack([f0, f_in, f1])
        seg = np.repeat(seg, _MESH_SPLIT)
        t0, t1 = nodes_t[:, :-1].ravel(), nodes_t[:, 1:].ravel()
        f0, f1 = nodes_f[:, :-1].ravel(), nodes_f[:, 1:].ravel()
    return value, tau, low


def _check_clearance(scn: Scenario, m: _Motion) -> Check:
    limit = scn.obstacle_clearance
    if not scn.obstacles:
        return _na("clearance", "no obstacles", limit)
    nd = 2 if scn.planar else 3
    who, a, b, t_lo, t_hi = m.clipped_segments
    if len(who) == 0:  # a single sample: the UAV is a point
        who = np.arange(len(m.agents))
        a = b = m.at(m.s)
        t_lo = t_hi = m.s
    a, b = a[:, :nd], b[:, :nd]
    z_plane = scn.domain.min[2]
    best = (math.inf, 0.0, "")
    unchecked, n_bad = [], 0
    for oi, obs in enumerate(scn.obstacles):
        if isinstance(obs, Box):
            lo, hi = np.asarray(obs.min[:nd]), np.asarray(obs.max[:nd])
            res = _convex_min(a, b, lambda p, _: _sdf_box(p, lo, hi), limit)
        elif isinstance(obs, Cylinder):
            res = _convex_min(a, b, lambda p, _, o=obs: _sdf_cylinder(p, o.center, o.radius, o.z), limit)
        elif isinstance(obs, Sphere):
            res = _convex_min(a, b, lambda p, _, o=obs: _sdf_sphere(p, o.center, o.radius, z_plane), limit)
        elif isinstance(obs, GridMapObstacle):
            res = _grid_map_clearance(scn, oi, obs, a, b, limit)
        elif isinstance(obs, MeshObstacle):
            res = _mesh_clearance(scn, oi, obs, a, b, limit)
        else:  # a kind added to scenario.py without a distance here is reported, never passed
            unchecked.append(f"obstacles[{oi}] ({obs.kind}: no distance function)")
            continue
        value, tau, bound = res
        certified = value - bound
        n_bad += int(np.count_nonzero(certified < limit - DIST_TOL))
        j = int(np.argmin(certified))
        if certified[j] < best[0] or not best[2]:
            when = t_lo[j] + tau[j] * (t_hi[j] - t_lo[j])
            extra = f" (+-{bound[j]:.1e} m)" if bound[j] > 1e-12 else ""
            best = (float(certified[j]), float(value[j]),
                    f"{m.agents[who[j]].id} at t={when:.6g} s, obstacles[{oi}] ({obs.kind}){extra}")
    tail = ("; not checked: " + ", ".join(unchecked)) if unchecked else ""
    if not best[2]:
        return Check("clearance", False, math.nan, limit, tail[2:], checked=False)
    violated = best[0] < limit - DIST_TOL
    detail = best[2] + (f" ({n_bad} segments too close)" if n_bad > 1 else "") + tail
    return Check("clearance", not violated and not unchecked, best[1], limit, detail, checked=violated or not unchecked)


# -------------------------------------------------------------------------------------- entry points


_ORDER = ("format", "start", "arrival", "goal", "hold", "separation", "clearance", "domain", "speed_max",
          "speed_min", "turn_rate", "climb")


def verify(scenario: Scenario, plan, *, file="<plan>") -> Report:
    """Check a plan (the parsed JSON dict of DESIGN section 3, or an object with ``to_dict()``)
    against its scenario. Raises InputError when the plan's structure cannot be read at all."""
    doc = plan.to_dict() if hasattr(plan, "to_dict") else plan
    schema, t, raw = _parse(doc, file)
    fmt, motion = _format(scenario, schema, t, raw)
    if motion is None:
        checks = [fmt] + [_skipped(n, "not checked: the time base is unusable") for n in _ORDER[1:]]
        return Report(False, tuple(checks))
    if not motion.agents:
        checks = [fmt] + [_skipped(n, "not checked: no well-formed agent") for n in _ORDER[1:]]
        return Report(False, tuple(checks))
    checks = [fmt, _check_start(motion), *_check_arrival(scenario, motion), _check_separation(scenario, motion),
              _check_clearance(scenario, motion), _check_domain(scenario, motion), *_check_rates(scenario, motion)]
    return Report(all(c.ok for c in checks), tuple(checks))


def read_plan_json(path) -> dict:
    """The plan file as a dict; unreadable files and invalid JSON raise InputError (exit 2)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "<file>", str(path), "an existing plan file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, "<file>", str(path), f"a readable UTF-8 file ({type(e).__name__})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(path, "<syntax>", f"line {e.lineno} column {e.colno}: {e.msg}", "valid JSON") from None


def verify_files(scenario_path, plan_path) -> Report:
    scn = scenario_mod.load(scenario_path)
    return verify(scn, read_plan_json(plan_path), file=Path(plan_path))


def _fmt(v: float) -> str:
    if isinstance(v, float) and math.isnan(v):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:.6g}"


def format_report(report: Report) -> str:
    """A small table: check, worst, limit, ok, where; then one verdict line."""
    rows = [("check", "worst", "limit", "ok", "where")]
    rows += [(c.name, _fmt(c.worst), _fmt(c.limit), c.status, c.detail) for c in report.checks]
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(r[i].ljust(widths[i]) for i in range(4)) + "  " + r[4] for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths) + "  " + "-" * 5)
    verdict = "PASS" if report.ok else "FAIL: " + ", ".join(
        c.name + ("" if c.checked else " (not checked)") for c in report.checks if not c.ok)
    return "\n".join(line.rstrip() for line in lines) + "\n" + verdict


def run_cli(scenario_path, plan_path, as_json: bool = False) -> int:
    """``taichi-porous verify SCENARIO PLAN [--json]``: 0 all checks pass, 1 a check fails,
    2 an unreadable or malformed scenario or plan (one line naming the file and the key)."""
    try:
        report = verify_files(scenario_path, plan_path)
    except InputError as e:
        print(str(e), file=sys.stderr)
        return 2
    print(json.dumps(report.to_dict(), indent=2) if as_json else format_report(report))
    return 0 if report.ok else 1
