"""Scenario files (TOML, version 1; DESIGN section 2) -> frozen dataclasses.

Every problem raises ``InputError`` naming the file, the key (dotted, with list indices, e.g.
``agents[1].v_max``), the value and what was expected. Nothing in a scenario is executed, and data
paths must resolve inside the scenario's folder (or an explicit ``data_dir``).
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from .errors import MISSING, InputError
from .grid import Grid

MAX_CELLS = 512**3  # absurd-size guard before any allocation; --max-memory refines it
MAX_SAMPLES = 10**6  # output time samples per agent (horizon / time_step)
MAX_FILE_BYTES = 8 * 2**20  # a scenario is a short text; anything bigger is a mistake


@dataclass(frozen=True)
class Agent:
    id: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    arrival_time: float  # deadline T (s)
    v_min: float  # m/s; 0 means hover-capable
    v_max: float  # m/s
    omega_max: float  # rad/s
    start_time: float = 0.0
    climb_max: float | None = None  # m/s, 3D only
    priority: int | None = None
    goal_candidates: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True)
class Box:
    min: tuple[float, float, float]
    max: tuple[float, float, float]
    kind: str = "box"


@dataclass(frozen=True)
class Cylinder:
    center: tuple[float, float]
    radius: float
    z: tuple[float, float] | None = None
    kind: str = "cylinder"


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    kind: str = "sphere"


@dataclass(frozen=True)
class MeshObstacle:
    path: Path
    up: str = "z"
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0
    kind: str = "mesh"


@dataclass(frozen=True)
class GridMapObstacle:
    path: Path
    cell_size: float
    origin: tuple[float, float] | None = None
    height: float | None = None
    kind: str = "grid_map"


@dataclass(frozen=True)
class EmergencyLanding:
    agent: str
    at: float
    within: float
    kind: str = "emergency_landing"


Obstacle = Box | Cylinder | Sphere | MeshObstacle | GridMapObstacle


@dataclass(frozen=True)
class Domain:
    min: tuple[float, float, float]
    max: tuple[float, float, float]
    cells: tuple[int, int, int]

    @property
    def planar(self) -> bool:
        return self.max[2] == self.min[2]

    def grid(self) -> Grid:
        return Grid.from_bounds(self.min, self.max, cells=self.cells)

    def default_goal_tolerance(self) -> float:
        """A tenth of the smallest cell size (m), over the axes that have cells."""
        n = 2 if self.planar else 3
        return min((self.max[a] - self.min[a]) / self.cells[a] for a in range(n)) / 10.0


@dataclass(frozen=True)
class Scenario:
    name: str
    separation: float  # d_c (m)
    obstacle_clearance: float  # m
    time_step: float  # s
    domain: Domain
    agents: tuple[Agent, ...]
    obstacles: tuple[Obstacle, ...] = ()
    events: tuple[EmergencyLanding, ...] = ()
    after_arrival: str = "hold"
    goal_tolerance: float | None = None
    geo_origin: tuple[float, float, float] | None = None
    path: Path | None = field(default=None, compare=False)

    @property
    def planar(self) -> bool:
        return self.domain.planar

    @property
    def grid(self) -> Grid:
        return self.domain.grid()

    @property
    def horizon(self) -> float:
        """Latest deadline (s), an emergency landing's (``at + within``) included: the end of the
        plan's time base."""
        return max([a.arrival_time for a in self.agents] + [e.at + e.within for e in self.events])

    def agent(self, agent_id: str) -> Agent:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise KeyError(agent_id)

    def resolved_goal_tolerance(self) -> float:
        if self.goal_tolerance is not None:
            return self.goal_tolerance
        return self.domain.default_goal_tolerance()


# ---------------------------------------------------------------- value parsers
# A parser maps one raw TOML value to its Python value or raises _Bad(expected); ``what`` says
# what it accepts. The section tables below pair every key with a parser and a default.


class _Bad(Exception):
    def __init__(self, expected: str, sub: str = "", value=MISSING) -> None:
        self.expected, self.sub, self.value = expected, sub, value  # sub: e.g. "[2]" of a list item


def _parser(what: str, convert):
    """Parser from ``convert(value) -> result``, where None or a raised error means 'bad value'."""

    def parse(v):
        try:
            out = convert(v)
        except (_Bad, TypeError, ValueError, OverflowError):  # OverflowError: float(10**400)
            out = None
        if out is None:
            raise _Bad(what)
        return out

    parse.what = what
    return parse


def _real(lo=-math.inf, *, strict=False, hi=math.inf):
    what = "a finite number" + (f" {'>' if strict else '>='} {lo:g}" if lo > -math.inf else "")
    what += f" <= {hi:g}" if hi < math.inf else ""

    def convert(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return None
        x = float(v)
        ok = math.isfinite(x) and (x > lo if strict else x >= lo) and x <= hi
        return x if ok else None

    return _parser(what, convert)


def _vector(n: int, item=None, what=None):
    item = item or _REAL
    what = what or f"a list of {n} finite numbers"
    return _parser(what, lambda v: tuple(item(x) for x in v) if isinstance(v, list) and len(v) == n else None)


def _text(choices=()):
    what = f"one of {', '.join(map(repr, choices))}" if choices else "a non-empty printable string"
    ok = (lambda v: v in choices) if choices else (lambda v: v.strip() and v.isprintable())
    return _parser(what, lambda v: v if isinstance(v, str) and ok(v) else None)


def _tables(name: str, nonempty=False):
    def convert(v):
        ok = isinstance(v, list) and all(isinstance(t, dict) for t in v) and (bool(v) or not nonempty)
        return v if ok else None

    return _parser(f"{'a non-empty' if nonempty else 'an'} array of tables ([[{name}]])", convert)


def _goal_candidates(v):
    """A non-empty list of points; a bad point is named by its index."""
    if not isinstance(v, list) or not v:
        raise _Bad(_goal_candidates.what)
    out = []
    for j, p in enumerate(v):
        try:
            out.append(_V3(p))
        except _Bad as e:
            raise _Bad(e.expected, f"[{j}]", p) from None
    return tuple(out)


def _geo(v):
    lat, lon, alt = _V3(v)
    return (lat, lon, alt) if abs(lat) <= 90 and abs(lon) <= 180 else None


def _count(v):  # an integer >= 1 (bool is not an integer here)
    return v if type(v) is int and v >= 1 else None


_goal_candidates.what = "a non-empty list of [x, y, z] points"
_REAL, _POS, _NONNEG = _real(), _real(0.0, strict=True), _real(0.0)
_V2, _V3, _TEXT = _vector(2), _vector(3), _text()
_VERSION = _parser("1 (the only scenario format version)", lambda v: v if type(v) is int and v == 1 else None)
_GEO = _parser("[lat, lon, alt] with lat in [-90, 90] and lon in [-180, 180] (deg, deg, m)", _geo)
_CELLS = _vector(3, _parser("", _count), "a list of 3 integers >= 1")
_CELL_SIZE = _parser("a number > 0 or a list of 3 numbers > 0 (m)",
                     lambda v: (_POS(v),) * 3 if not isinstance(v, list) else _vector(3, _POS)(v))
_PRIORITY = _parser("an integer >= 1 (1 = highest)", _count)
_TABLE = _parser("a table", lambda v: v if isinstance(v, dict) else None)

REQUIRED = object()  # default of a key that must be given
_FIELD = object()  # need(): show the parsed value of the key

# ---------------------------------------------------------------- section tables: key -> (parser, default)

_TOP = {
    "version": (_VERSION, REQUIRED),
    "name": (_TEXT, None),
    "separation": (_POS, REQUIRED),
    "obstacle_clearance": (_NONNEG, 0.0),
    "time_step": (_POS, 0.1),
    "after_arrival": (_text(("hold", "remove")), "hold"),
    "goal_tolerance": (_POS, None),
    "geo_origin": (_GEO, None),
    "domain": (_TABLE, REQUIRED),
    "agents": (_tables("agents", nonempty=True), REQUIRED),
    "obstacles": (_tables("obstacles"), ()),
    "events": (_tables("events"), ()),
}
COORDINATE_MAX = 1e7  # m
_DOMAIN = {"min": (_V3, REQUIRED), "max": (_V3, REQUIRED), "cells": (_CELLS, None), "cell_size": (_CELL_SIZE, None)}
_AGENT = {
    "id": (_TEXT, REQUIRED),
    "start": (_V3, REQUIRED),
    "goal": (_V3, REQUIRED),
    "arrival_time": (_POS, REQUIRED),
    "start_time": (_NONNEG, 0.0),
    "v_min": (_NONNEG, REQUIRED),
    "v_max": (_POS, REQUIRED),
    "omega_max": (_POS, REQUIRED),
    "climb_max": (_POS, None),
    "priority": (_PRIORITY, None),
    "goal_candidates": (_goal_candidates, ()),
}
_KIND = (_TEXT, REQUIRED)
_OBSTACLES = {  # kind -> (dataclass, keys)
    "box": (Box, {"kind": _KIND, "min": (_V3, REQUIRED), "max": (_V3, REQUIRED)}),
    "cylinder": (Cylinder, {"kind": _KIND, "center": (_V2, REQUIRED), "radius": (_POS, REQUIRED), "z": (_V2, None)}),
    "sphere": (Sphere, {"kind": _KIND, "center": (_V3, REQUIRED), "radius": (_POS, REQUIRED)}),
    "mesh": (MeshObstacle, {"kind": _KIND, "path": (_TEXT, REQUIRED), "up": (_text(("x", "y", "z")), "z"),
                            "offset": (_V3, (0.0, 0.0, 0.0)), "scale": (_POS, 1.0)}),
    "grid_map": (GridMapObstacle, {"kind": _KIND, "path": (_TEXT, REQUIRED), "cell_size": (_POS, REQUIRED),
                                   "origin": (_V2, None), "height": (_POS, None)}),
}
_MESH_SUFFIXES = (".obj", ".ply", ".stl")
_EVENTS = {
    "emergency_landing": (EmergencyLanding, {"kind": _KIND, "agent": (_TEXT, REQUIRED), "at": (_NONNEG, REQUIRED),
                                             "within": (_POS, REQUIRED)}),
}


def _join(prefix: str, key) -> str:
    return f"{prefix}.{key}" if prefix else str(key)


def _section(file: Path, table, prefix: str, spec: dict) -> dict:
    """Parse one TOML table against ``spec``; unknown keys, missing required keys and bad values raise."""
    if not isinstance(table, dict):
        raise InputError(file, prefix or "<root>", table, "a table")
    for key in table:
        if key not in spec:
            near = difflib.get_close_matches(str(key), list(spec), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise InputError(file, _join(prefix, key), table[key], f"one of the keys {', '.join(spec)}{hint}")
    out = {}
    for key, (parse, default) in spec.items():
        if key not in table:
            if default is REQUIRED:
                raise InputError(file, _join(prefix, key), MISSING, parse.what)
            out[key] = default
            continue
        try:
            out[key] = parse(table[key])
        except _Bad as e:
            value = table[key] if e.value is MISSING else e.value
            raise InputError(file, _join(prefix, key) + e.sub, value, e.expected) from None
    return out


def _kinded(file: Path, table, prefix: str, kinds: dict):
    """A table with a ``kind`` key: (dataclass, parsed fields without kind)."""
    kind = table.get("kind", MISSING) if isinstance(table, dict) else MISSING
    if not isinstance(table, dict) or not (isinstance(kind, str) and kind in kinds):
        raise InputError(file, _join(prefix, "kind"), kind, f"one of {', '.join(map(repr, kinds))}")
    cls, spec = kinds[kind]
    fields = _section(file, table, prefix, spec)
    del fields["kind"]
    return cls, fields


def _checker(file: Path, prefix: str, fields: dict):
    """``need(ok, key, expected[, value])``: raise InputError for ``prefix.key`` unless ok."""

    def need(ok, key: str, expected: str, value=_FIELD):
        if not ok:
            raise InputError(file, _join(prefix, key), fields.get(key) if value is _FIELD else value, expected)

    return need


def _data_path(raw: str, folder: Path, suffixes=()) -> Path:
    """``raw`` resolved (symlinks followed) inside ``folder``; raises _Bad otherwise."""
    try:
        root = folder.resolve()
        if Path(raw).is_absolute():
            raise _Bad(f"a path relative to the scenario folder {root}")
        full = (root / raw).resolve()
        inside, is_file = full.is_relative_to(root), full.is_file()
    except (OSError, RuntimeError, ValueError) as e:  # NUL byte, symlink loop, name too long
        raise _Bad(f"a usable file path ({e.__class__.__name__})") from None
    if not inside:
        raise _Bad(f"a path inside the scenario folder {root} (it resolves to {full})")
    if not is_file:
        raise _Bad(f"an existing file inside {root}" + (" (it is a directory)" if full.is_dir() else ""))
    if suffixes and full.suffix.lower() not in suffixes:
        raise _Bad(f"a {', '.join(suffixes)} file")
    return full


def _bounds(o, lo, hi):
    """Axis-aligned bounds (min, max) of a primitive obstacle (m)."""
    if isinstance(o, Box):
        return o.min, o.max
    if isinstance(o, Cylinder):
        z = o.z or (lo[2], hi[2])
        (x, y), r = o.center, o.radius
        return (x - r, y - r, z[0]), (x + r, y + r, z[1])
    return tuple(c - o.radius for c in o.center), tuple(c + o.radius for c in o.center)


# ---------------------------------------------------------------- loading


def load(path, data_dir=None) -> Scenario:
    """Read and validate a scenario file; raises InputError on any problem."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise InputError(path, "<file>", f"{size} bytes", f"a scenario file of at most {MAX_FILE_BYTES} bytes")
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "<file>", str(path), "an existing scenario file") from None
    except OSError as e:  # a directory, no permission, ...
        raise InputError(path, "<file>", str(path), f"a readable file ({e.strerror or e.__class__.__name__})") from None
    if not raw.strip():
        raise InputError(path, "<file>", "<empty>", "a TOML scenario (the file is empty)")
    try:
        if b"\0" in raw:  # valid UTF-8, but no text file has one
            raise UnicodeDecodeError("utf-8", raw, raw.index(b"\0"), raw.index(b"\0") + 1, "NUL byte")
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(path, "<file>", f"byte {raw[e.start]:#04x} at offset {e.start}", "UTF-8 TOML text") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(path, "<syntax>", str(e), "valid TOML") from None
    return from_dict(doc, path, Path(data_dir) if data_dir else path.parent)


def from_dict(doc: dict, path=Path("<scenario>"), data_dir: Path | None = None) -> Scenario:
    """Validate a parsed TOML document; ``path`` names it in errors, data paths resolve in ``data_dir``."""
    path = Path(path)
    data_dir = Path(data_dir) if data_dir else path.parent
    if not isinstance(doc, dict):
        raise InputError(path, "<root>", doc, "a TOML table")
    # the version first: a file of another version may well have keys this one does not know
    _section(path, {k: doc[k] for k in ("version",) if k in doc}, "", {"version": _TOP["version"]})
    top = _section(path, doc, "", _TOP)

    dom = _section(path, top["domain"], "domain", _DOMAIN)
    need = _checker(path, "domain", dom)
    lo, hi = dom["min"], dom["max"]
    ext = [h - l for l, h in zip(lo, hi)]
    need(all(math.isfinite(e) for e in ext) and ext[0] > 0 and ext[1] > 0 and ext[2] >= 0, "max",
         f"max > min on x and y, max >= min on z (equal: planar), finite extent; min is {list(lo)}")
    # a local frame: float64 cell centres lose metre precision far beyond it (a domain min of
    # -5.8e17 m put a start inside the domain outside its grid)
    for key, corner in (("min", lo), ("max", hi)):
        need(all(abs(x) <= COORDINATE_MAX for x in corner), key,
             f"coordinates within +-{COORDINATE_MAX:g} m (a local frame; see geo_origin)")
    planar = ext[2] == 0
    axes = 2 if planar else 3
    need((dom["cells"] is None) != (dom["cell_size"] is None), "cells", "exactly one of cells or cell_size",
         dom["cells"] or MISSING)
    if dom["cells"] is not None:
        size_key, n = "cells", list(dom["cells"])
        need(min(n[:2]) >= 2 and (n[2] == 1 if planar else n[2] >= 2), "cells",
             "at least 2 cells on x and y; on z 1 for a planar domain (min z == max z), else at least 2")
    else:
        size_key, cs = "cell_size", dom["cell_size"]
        n = [ext[a] / cs[a] for a in range(axes)] + [1.0] * (3 - axes)
        need(min(n[:axes]) >= 2, "cell_size", f"at most half the domain's extent {ext[:axes]} on each axis")
    need(math.prod(n) <= MAX_CELLS, size_key, f"at most {MAX_CELLS} cells in all (coarsen the grid)")
    domain = Domain(lo, hi, tuple(int(round(c)) for c in n))
    tolerance = top["goal_tolerance"] or domain.default_goal_tolerance()
    where = f"a point inside the domain [{list(lo)}, {list(hi)}]" + (" (z is ignored: planar)" if planar else "")

    def inside(p):
        return all(lo[a] <= p[a] <= hi[a] for a in range(axes))

    def on_plane(p):  # a planar problem's every z is the domain's
        return (p[0], p[1], lo[2]) if planar else p

    agents = []
    for i, table in enumerate(top["agents"]):
        a = _section(path, table, f"agents[{i}]", _AGENT)
        need = _checker(path, f"agents[{i}]", a)
        need(all(a["id"] != b.id for b in agents), "id", "an id that no earlier agent has")
        need(a["arrival_time"] > a["start_time"], "arrival_time",
             f"a deadline later than start_time = {a['start_time']:g} s")
        need(a["v_max"] >= a["v_min"], "v_max", f"a speed >= v_min = {a['v_min']:g} m/s")
        for key in ("start", "goal"):
            need(inside(a[key]), key, where)
            a[key] = on_plane(a[key])
        need(math.dist(a["start"], a["goal"]) > tolerance, "goal",
             f"a goal farther than the goal tolerance {tolerance:g} m from start {list(a['start'])}")
        for j, p in enumerate(a["goal_candidates"]):
            need(inside(p), f"goal_candidates[{j}]", where, p)
        a["goal_candidates"] = tuple(on_plane(p) for p in a["goal_candidates"])
        need(not a["goal_candidates"] or any(math.dist(p, a["goal"]) <= 1e-9 for p in a["goal_candidates"]),
             "goal_candidates", f"a list that contains the agent's goal {list(a['goal'])}")
        agents.append(Agent(**a))

    horizon = max(a.arrival_time for a in agents)
    need = _checker(path, "", top)
    need(horizon / MAX_SAMPLES <= top["time_step"] <= horizon, "time_step",
         f"a step between {horizon / MAX_SAMPLES:g} s and the horizon {horizon:g} s")

    obstacles = []
    for i, table in enumerate(top["obstacles"]):
        cls, f = _kinded(path, table, f"obstacles[{i}]", _OBSTACLES)
        need = _checker(path, f"obstacles[{i}]", f)
        if "path" in f:
            try:
                f["path"] = _data_path(f["path"], data_dir, _MESH_SUFFIXES if cls is MeshObstacle else ())
            except _Bad as e:
                need(False, "path", e.expected)
        if cls is Box:
            need(all(f["max"][a] > f["min"][a] for a in range(axes)), "max",
                 f"max > min on every axis{' but z (planar)' if planar else ''}; min is {list(f['min'])}")
        if cls is Cylinder and f["z"] is not None:
            need(f["z"][1] > f["z"][0], "z", "[z_low, z_high] with z_high > z_low")
        obstacle = cls(**f)
        if cls in (Box, Cylinder, Sphere):  # one wholly outside the domain is a mistake (units, frame)
            b_lo, b_hi = _bounds(obstacle, lo, hi)
            n_ax = 3 if cls is Sphere else axes  # z bounds of boxes and cylinders are ignored when planar
            need(all(b_lo[a] <= hi[a] and b_hi[a] >= lo[a] for a in range(n_ax)), "min" if cls is Box else "center",
                 f"an obstacle that overlaps the domain [{list(lo)}, {list(hi)}]")
        obstacles.append(obstacle)

    events = []
    for i, table in enumerate(top["events"]):
        cls, f = _kinded(path, table, f"events[{i}]", _EVENTS)
        need = _checker(path, f"events[{i}]", f)
        who = next((a for a in agents if a.id == f["agent"]), None)
        need(who is not None, "agent", f"the id of an agent ({', '.join(a.id for a in agents)})")
        need(all(e.agent != who.id for e in events), "agent", "an agent with no earlier emergency_landing")
        need(who.start_time <= f["at"] < who.arrival_time, "at",
             f"a time in [start_time, arrival_time) = [{who.start_time:g}, {who.arrival_time:g}) s of agent {who.id!r}")
        events.append(cls(**f))

    return Scenario(top["name"] or path.stem, top["separation"], top["obstacle_clearance"], top["time_step"],
                    domain, tuple(agents), tuple(obstacles), tuple(events), top["after_arrival"],
                    top["goal_tolerance"], top["geo_origin"], path)
