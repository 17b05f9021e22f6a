"""Trajectories for other tools: CSV, QGroundControl ``.plan`` missions, ``QGC WPL 110`` waypoints.

World frame: x east, y north, z up (m), the local east-north-up frame at ``geo_origin``
(lat, lon in degrees, alt in m), converted to WGS84 with pymap3d.

Missions (``qgc-plan``, ``wpl``), one per agent:

* The path is thinned by Ramer-Douglas-Peucker on the 3D polyline of its samples: every sample lies
  within ``tolerance`` (m) of the thinned polyline (and so does the linear motion between them).
* Each waypoint is MAV_CMD_NAV_WAYPOINT (16) in MAV_FRAME_GLOBAL_RELATIVE_ALT (3); params
  [hold (s), acceptance radius = tolerance (m), pass radius 0, yaw NaN (autopilot's choice), lat,
  lon, alt above home]. The home is the ground point (z = 0) below the start.
* Timing. A waypoint where the plan hovers gets that hover as its hold time; the first waypoint
  holds until the plan's departure time counted from the plan's t = 0, so missions started together
  keep the plan's relative timing. Before each leg whose mean ground speed differs by more than 5 %
  from the previous one, a MAV_CMD_DO_CHANGE_SPEED (178) item sets it. Autopilots still smooth
  corners and accelerate at their own limits: the mission reproduces the path and its pace, not
  the time-parametrised trajectory; fly the CSV as setpoints where timing is safety-critical.
"""
from __future__ import annotations

import io
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pymap3d

from ..errors import MISSING, InputError
from .atomic import write_text
from .plan import AgentPlan, Plan

FORMATS = {"csv": ".csv", "qgc-plan": ".plan", "wpl": ".waypoints"}
CSV_HEADER = "t,agent,x,y,z,vx,vy,vz,heading"

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_FRAME_GLOBAL = 0
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_GENERIC = 0
MAV_TYPE_QUADROTOR = 2
QGC_ALTITUDE_MODE_RELATIVE = 1
SPEED_CHANGE = 0.05  # relative change of leg speed that earns a DO_CHANGE_SPEED item
STILL = 1e-6  # m: consecutive samples closer than this are one hover point


# ----------------------------------------------------------------------------- CSV


def velocities(time: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T,) s and (T, 3) m (NaN rows where absent) -> velocity (T, 3) m/s of the segment starting
    at each sample (zero at the last sample and before an absence) and heading (T,) rad,
    atan2(vy, vx) (east = 0, counter-clockwise); while not moving horizontally the heading of the
    last horizontal motion is kept (before any, the first one)."""
    t = np.asarray(time, float)
    p = np.asarray(positions, float)
    v = np.zeros_like(p)
    if len(t) > 1:
        v[:-1] = np.diff(p, axis=0) / np.diff(t)[:, None]
    v[~np.isfinite(v)] = 0.0
    moving = np.hypot(v[:, 0], v[:, 1]) > 1e-9
    if not moving.any():
        return v, np.zeros(len(t))
    last = np.maximum.accumulate(np.where(moving, np.arange(len(t)), -1))
    last[last < 0] = np.argmax(moving)
    return v, np.arctan2(v[last, 1], v[last, 0])


def _csv_field(text: str) -> str:
    """RFC 4180 quoting of a text field."""
    return '"' + text.replace('"', '""') + '"' if re.search(r'[,"\r\n]', text) else text


def csv_text(plan: Plan, agents=None) -> str:
    """CSV of ``agents`` (default: all): header ``t,agent,x,y,z,vx,vy,vz,heading`` and one row per
    agent and sample where present, in agent order then time. Units s, m, m/s, rad."""
    parts = [CSV_HEADER + "\n"]
    t = np.asarray(plan.time, float)
    for a in plan.agents if agents is None else agents:
        p = np.asarray(a.positions, float)
        v, heading = velocities(t, p)
        ok = np.all(np.isfinite(p), axis=1)
        if not ok.any():
            continue
        buf = io.StringIO()
        data = np.column_stack([t[ok], p[ok], v[ok], heading[ok]])
        np.savetxt(buf, data, fmt=["%.9g"] + ["%.6f"] * 7, delimiter=",")
        # the agent's id goes in after the first field: one vectorised replace over the rows
        rows = np.char.replace(np.array(buf.getvalue().splitlines()), ",", f",{_csv_field(a.id)},", count=1)
        parts.append("\n".join(rows.tolist()) + "\n")
    return "".join(parts)


def write_csv(plan: Plan, path, agents=None) -> Path:
    """Write :func:`csv_text` atomically; ``io.plan.write_csv`` should delegate here."""
    write_text(path, csv_text(plan, agents))
    return Path(path)


# ----------------------------------------------------------------------------- waypoints


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, 3) points -> (n,) distance to the segment [a, b] (m)."""
    ab = b - a
    den = float(ab @ ab)
    s = np.zeros(len(p)) if den == 0.0 else np.clip((p - a) @ ab / den, 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * ab), axis=1)


def rdp(points: np.ndarray, tolerance: float, keep: np.ndarray | None = None) -> np.ndarray:
    """Ramer-Douglas-Peucker: indices (sorted) of the points of an (n, 3) polyline to keep so that
    every point is within ``tolerance`` of the kept polyline's segment spanning it. ``keep``: (n,)
    bool, points kept regardless (the ends always are). One vectorised pass per kept point."""
    p = np.asarray(points, float)
    n = len(p)
    kept = np.zeros(n, bool) if keep is None else np.asarray(keep, bool).copy()
    if n == 0:
        return np.zeros(0, np.int64)
    kept[[0, -1]] = True
    anchors = np.flatnonzero(kept)
    stack = list(zip(anchors[:-1], anchors[1:]))
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        d = _segment_distance(p[a + 1:b], p[a], p[b])
        j = int(np.argmax(d))
        if d[j] > tolerance:
            m = a + 1 + j
            kept[m] = True
            stack += [(a, m), (m, b)]
    return np.flatnonzero(kept)


@dataclass(frozen=True)
class Waypoints:
    """A thinned path: sample (T,) indices ``index`` (W,), ``positions`` (W, 3) m (local ENU),
    ``hold`` (W,) s to wait at each, ``speed`` (W - 1,) m/s mean ground speed of each leg,
    ``arrive`` (W,) s plan time of arrival at each."""

    index: np.ndarray
    positions: np.ndarray
    hold: np.ndarray
    speed: np.ndarray
    arrive: np.ndarray


def waypoints(time: np.ndarray, positions: np.ndarray, tolerance: float) -> Waypoints:
    """Thin one agent's samples (NaN rows where absent) to mission waypoints (module docstring)."""
    if not tolerance > 0:
        raise ValueError(f"tolerance {tolerance}: expected > 0 m")
    t = np.asarray(time, float)
    present = np.flatnonzero(np.all(np.isfinite(positions), axis=1))
    if not len(present):
        raise ValueError("no sample where the agent is present")
    p, tt = np.asarray(positions, float)[present], t[present]
    # runs of (nearly) equal samples are hover points: keep the first of each, with its duration
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    first = np.flatnonzero(np.concatenate([[True], step > STILL]))
    last = np.concatenate([first[1:] - 1, [len(p) - 1]])
    q, arrive, hover = p[first], tt[first], tt[last] - tt[first]
    hover[-1] = 0.0  # a mission ends at its last waypoint: no hold after arrival
    keep = rdp(q, tolerance, keep=hover > 0)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])[keep]
    arrive, hover = arrive[keep], hover[keep]
    dur = arrive[1:] - (arrive + hover)[:-1]
    speed = np.diff(arc) / np.where(dur > 0, dur, np.inf)
    hold = hover.copy()
    hold[0] += tt[0] - t[0]  # wait from the plan's t = 0 until the first departure
    return Waypoints(present[first[keep]], q[keep], hold, speed, arrive)


def resolve_geo_origin(geo_origin=None, scenario=None) -> tuple[float, float, float]:
    """(lat, lon, alt): the argument, else the scenario's ``geo_origin``, else InputError."""
    if geo_origin is None and scenario is not None:
        geo_origin = scenario.geo_origin
    if geo_origin is None:
        where = scenario.path if scenario is not None and scenario.path else "<export>"
        raise InputError(where, "geo_origin", MISSING,
                         "[lat, lon, alt] (deg, deg, m) of the world origin: set geo_origin in the "
                         "scenario or pass it to the export (--geo-origin LAT LON ALT)")
    try:
        g = tuple(float(v) for v in geo_origin)
    except (TypeError, ValueError):
        g = ()
    if len(g) != 3 or not all(map(math.isfinite, g)) or abs(g[0]) > 90 or abs(g[1]) > 180:
        raise InputError("<export>", "geo_origin", geo_origin,
                         "[lat, lon, alt] with lat in [-90, 90] and lon in [-180, 180] (deg, deg, m)")
    return g


@dataclass(frozen=True)
class Mission:
    """One agent's mission in WGS84: ``home`` (lat, lon, alt) deg, deg, m (ellipsoidal, as the
    geo_origin's); ``lat``, ``lon`` (W,) deg and ``alt`` (W,) m above home of each waypoint."""

    agent: str
    home: tuple[float, float, float]
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    waypoints: Waypoints
    tolerance: float


def mission(agent: AgentPlan, time: np.ndarray, origin, tolerance: float) -> Mission:
    """Thin ``agent``'s samples on ``time`` (T,) s to waypoints and place them in WGS84 around
    ``origin`` (lat, lon, alt of the world origin); altitudes are relative to the home, the point
    (start x, start y, z = 0), in the origin's altitude datum."""
    w = waypoints(time, agent.positions, tolerance)
    lat0, lon0, h0 = origin
    e, n, u = w.positions.T
    lat, lon, h = pymap3d.enu2geodetic(e, n, u, lat0, lon0, h0)
    hl = pymap3d.enu2geodetic(e[0], n[0], 0.0, lat0, lon0, h0)
    home = tuple(float(v) for v in hl)
    return Mission(agent.id, home, np.atleast_1d(lat), np.atleast_1d(lon), np.atleast_1d(h) - home[2], w,
                   tolerance)


def _items(m: Mission, speed_items: bool):
    """Mission items in order: (command, frame, [p1 .. p7]); yaw NaN."""
    w = m.waypoints
    out = []
    current = None
    for i in range(len(w.index)):
        if speed_items and i > 0:  # a DO item runs once the previous waypoint is reached
            v = float(w.speed[i - 1])
            if v > 0 and (current is None or abs(v - current) > SPEED_CHANGE * current):
                out.append((MAV_CMD_DO_CHANGE_SPEED, MAV_FRAME_MISSION, [1.0, v, -1.0, 0.0, 0.0, 0.0, 0.0]))
                current = v
        out.append((MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL_RELATIVE_ALT,
                    [float(w.hold[i]), m.tolerance, 0.0, math.nan, float(m.lat[i]), float(m.lon[i]),
                     float(m.alt[i])]))
    return out


def _cruise_speed(m: Mission) -> float:
    """Mean ground speed (m/s) over the legs flown: the mission's default speed."""
    w = m.waypoints
    legs = np.linalg.norm(np.diff(w.positions, axis=0), axis=1)
    moving = w.speed > 0
    seconds = float(np.sum(legs[moving] / w.speed[moving]))
    return float(np.sum(legs[moving]) / seconds) if seconds > 0 else 0.0


def qgc_plan(m: Mission, fence=None, speed_items: bool = True) -> dict:
    """QGroundControl plan document (file format version 1, mission version 2). ``fence``:
    optional (P, 2) lat, lon polygon, clockwise: an inclusion geofence."""
    items = []
    for n, (cmd, frame, params) in enumerate(_items(m, speed_items), start=1):
        item = {"autoContinue": True, "command": cmd, "doJumpId": n, "frame": frame,
                "params": [None if math.isnan(v) else v for v in params], "type": "SimpleItem"}
        if cmd == MAV_CMD_NAV_WAYPOINT:
            item.update({"AMSLAltAboveTerrain": None, "Altitude": params[6],
                         "AltitudeMode": QGC_ALTITUDE_MODE_RELATIVE})
        items.append(dict(sorted(item.items())))
    speed = round(_cruise_speed(m), 3)
    polygons = [] if fence is None else [{"inclusion": True, "polygon": np.asarray(fence, float).tolist(),
                                           "version": 1}]
    return {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": polygons, "version": 2},
        "groundStation": "taichi-porous",
        "mission": {"cruiseSpeed": speed, "firmwareType": MAV_AUTOPILOT_GENERIC,
                    "globalPlanAltitudeMode": QGC_ALTITUDE_MODE_RELATIVE, "hoverSpeed": speed, "items": items,
                    "plannedHomePosition": list(m.home), "vehicleType": MAV_TYPE_QUADROTOR, "version": 2},
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }


def wpl_text(m: Mission, speed_items: bool = True) -> str:
    """``QGC WPL 110``: tab-separated index, current, frame, command, param1..4, lat, lon, alt,
    autocontinue; line 0 is the home (absolute altitude), current = 1."""
    rows = [(MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL, [0.0, 0.0, 0.0, 0.0, *m.home])] + _items(m, speed_items)
    lines = ["QGC WPL 110"]
    for i, (cmd, frame, params) in enumerate(rows):  # one line per waypoint (a few dozen), not per sample
        fields = [i, int(i == 0), frame, cmd, *("nan" if math.isnan(v) else repr(float(v)) for v in params), 1]
        lines.append("\t".join(map(str, fields)))
    return "\n".join(lines) + "\n"


def domain_fence(scenario, origin) -> np.ndarray:
    """(4, 2) lat, lon of the domain's corners at z = 0, clockwise seen from above (north up)."""
    (x0, y0, _), (x1, y1, _) = scenario.domain.min, scenario.domain.max
    e, n = np.array([x0, x0, x1, x1], float), np.array([y0, y1, y1, y0], float)
    lat, lon, _ = pymap3d.enu2geodetic(e, n, np.zeros(4), *origin)
    return np.column_stack([lat, lon])


def _file_names(ids) -> dict:
    """Agent id -> a safe file stem (no path separators, no leading dot), unique."""
    out, used = {}, set()
    for a in ids:
        stem = re.sub(r"[^A-Za-z0-9._-]", "_", a).lstrip(".") or "agent"
        base, k = stem, 1
        while stem.lower() in used:
            k += 1
            stem = f"{base}-{k}"
        used.add(stem.lower())
        out[a] = stem
    return out


def export(plan: Plan, fmt: str, out, agent: str | None = None, geo_origin=None, tolerance: float = 0.5,
           scenario=None, speed_items: bool = True) -> list[Path]:
    """Write ``plan`` as ``fmt`` (csv | qgc-plan | wpl). With ``agent``, one file at ``out`` for
    that agent; without, one file per agent in the folder ``out`` (``<agent>.csv`` / ``.plan`` /
    ``.waypoints``). Missions need ``geo_origin`` (lat, lon, alt) from the argument or from
    ``scenario.geo_origin``; ``tolerance`` (m) bounds the thinning (module docstring); the scenario,
    if given, also adds its domain as an inclusion geofence. Agents that are never present are
    skipped in folder mode. Returns the paths written. Raises InputError on a bad choice."""
    if fmt not in FORMATS:
        raise InputError("<export>", "format", fmt, f"one of {', '.join(FORMATS)}")
    if not (isinstance(tolerance, (int, float)) and math.isfinite(tolerance) and tolerance > 0):
        raise InputError("<export>", "tolerance", tolerance, "a distance > 0 (m)")
    ids = [a.id for a in plan.agents]
    if agent is not None and agent not in ids:
        raise InputError("<plan>", "agent", agent, f"one of the plan's agents ({', '.join(ids)})")
    chosen = [a for a in plan.agents if agent is None or a.id == agent]
    flying = [a for a in chosen if np.isfinite(np.asarray(a.positions, float)).all(axis=1).any()]
    if agent is not None and not flying:
        raise InputError("<plan>", "agent", agent, "an agent that is present at some time of the plan")
    origin = resolve_geo_origin(geo_origin, scenario) if fmt != "csv" else None
    fence = domain_fence(scenario, origin) if origin is not None and scenario is not None else None
    names = _file_names(ids)
    out = Path(out)
    written = []
    for a in flying:
        target = out if agent is not None else out / f"{names[a.id]}{FORMATS[fmt]}"
        if fmt == "csv":
            text = csv_text(plan, [a])
        else:
            m = mission(a, plan.time, origin, float(tolerance))
            text = (json.dumps(qgc_plan(m, fence, speed_items), indent=4, allow_nan=False) + "\n"
                    if fmt == "qgc-plan" else wpl_text(m, speed_items))
        write_text(target, text)
        written.append(target)
    return written
