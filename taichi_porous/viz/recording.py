"""A plan as a Rerun recording (.rrd, rerun-sdk 0.41): the airspace in 3D over a ``time`` timeline.

Entities (metres, seconds; x east, y north, z up):

* ``world/domain``                      the planning domain (wireframe box), static
* ``world/obstacles/<i>``               each obstacle as a triangle mesh, static
* ``world/solid``                       the planner's solid mask (dilated), merged voxel boxes, static
* ``world/agents/<id>/path``            the trajectory (line strip), static
* ``world/agents/<id>/endpoints``       start and goal of the scenario, static
* ``world/agents/<id>/position``        the UAV centre over ``time`` (sphere of radius separation/2:
                                        two touch exactly when they are ``separation`` apart)
* ``world/agents/<id>/prediction``      its prediction set per time slab (merged cell boxes), from
                                        the slab's start edge on ``time``
* ``world/agents/<id>/pressure``        the Darcy potential u on the slice through its start altitude
* ``world/agents/<id>/candidates``      its candidate streamlines, static
* ``separation/<id>``                   distance to the nearest other agent over ``time``
* ``separation/min``, ``separation/required``   the minimum over all pairs against the scenario's
* ``plan``                              a text summary; ``events`` the scenario's events on ``time``

Temporal data goes through ``send_columns`` (one chunk per entity, no per-sample ``log`` calls);
the optional :class:`Inspection` carries what only the planner knows (fields, prediction sets).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ..errors import InputError
from ..grid import Grid
from ..io.atomic import atomic_path
from ..io.plan import Plan
from ..scenario import Scenario

TIMELINE = "time"
APPLICATION_ID = "taichi-porous"


@dataclass(frozen=True)
class AgentInspection:
    """What the planner saw for one agent (every array optional).

    pressure_slice: (nx, ny) float, Darcy potential u (1 at the start, 0 at the goal) on the cell
        layer through the agent's start altitude (the plane itself when planar); NaN where undefined.
    slice_z: world z of that layer (m).
    streamlines: (M, S, 3) float, candidate paths (m), each padded at its end with NaN rows.
    prediction: (n, 4) int32 rows [slab, i, j, k]: the cells its prediction set marks in each slab.
    """

    id: str
    pressure_slice: np.ndarray | None
    slice_z: float
    streamlines: np.ndarray | None
    prediction: np.ndarray | None


@dataclass(frozen=True)
class Inspection:
    """grid: the planning grid; solid: (nx, ny, nz) bool, the solid mask the planner used (obstacles
    dilated by the clearance); slab_edges: (K+1,) s, the time slabs of every ``prediction``."""

    grid: Grid
    solid: np.ndarray
    slab_edges: np.ndarray
    agents: tuple[AgentInspection, ...]

    def agent(self, agent_id: str) -> AgentInspection | None:
        return next((a for a in self.agents if a.id == agent_id), None)

    def validate(self) -> None:
        """Raise ValueError when an array does not have the documented shape or range."""
        shape = tuple(self.grid.shape)
        if np.shape(self.solid) != shape:
            raise ValueError(f"Inspection.solid: shape {np.shape(self.solid)}, expected {shape}")
        edges = np.asarray(self.slab_edges, float)
        if edges.ndim != 1 or len(edges) < 2 or np.any(np.diff(edges) <= 0):
            raise ValueError(f"Inspection.slab_edges: expected (K+1,) increasing times, got shape {edges.shape}")
        for a in self.agents:
            if a.pressure_slice is not None and np.shape(a.pressure_slice) != shape[:2]:
                raise ValueError(f"agent {a.id!r}: pressure_slice shape {np.shape(a.pressure_slice)}, "
                                 f"expected {shape[:2]}")
            if a.streamlines is not None and (np.ndim(a.streamlines) != 3 or np.shape(a.streamlines)[2] != 3):
                raise ValueError(f"agent {a.id!r}: streamlines shape {np.shape(a.streamlines)}, expected (M, S, 3)")
            if a.prediction is not None:
                p = np.asarray(a.prediction)
                hi = np.array([len(edges) - 1, *shape])
                if p.ndim != 2 or p.shape[1] != 4 or not np.issubdtype(p.dtype, np.integer):
                    raise ValueError(f"agent {a.id!r}: prediction {p.dtype} {p.shape}, expected (n, 4) int")
                if len(p) and (p.min() < 0 or np.any(p.max(axis=0) >= hi)):
                    raise ValueError(f"agent {a.id!r}: prediction rows outside [0, {hi.tolist()})")


# ----------------------------------------------------------------------------- plan geometry
# Shared with viz/picture.py: one definition of "separation over time" and "densest time".


def positions(plan: Plan) -> np.ndarray:
    """(N, T, 3) agent centres (m), NaN where absent."""
    if not plan.agents:
        return np.zeros((0, len(plan.time), 3))
    return np.stack([np.asarray(a.positions, float) for a in plan.agents])


def nearest_distances(plan: Plan) -> np.ndarray:
    """(N, T) distance (m) from each agent to the nearest other agent present at the same sample;
    NaN when the agent is absent or alone. One pass per agent: O(N T) memory."""
    p = positions(plan)
    out = np.full(p.shape[:2], np.inf)
    for i in range(len(p)):
        d = np.linalg.norm(p - p[i], axis=-1)  # (N, T), NaN where either is absent
        d[i] = np.inf
        out[i] = np.min(np.where(np.isnan(d), np.inf, d), axis=0)
    out[~np.isfinite(out)] = np.nan
    return out


def min_separation(plan: Plan) -> np.ndarray:
    """(T,) smallest pairwise centre distance (m) at each sample; NaN where fewer than two are present."""
    d = nearest_distances(plan)
    if d.size == 0:
        return np.full(len(plan.time), np.nan)
    finite = np.isfinite(d).any(axis=0)
    return np.where(finite, np.min(np.where(np.isfinite(d), d, np.inf), axis=0), np.nan)


def densest_index(plan: Plan) -> int | None:
    """Sample index of the smallest pairwise distance (the first one on ties); None if never two."""
    m = min_separation(plan)
    return None if not np.isfinite(m).any() else int(np.nanargmin(m))


def agent_colors(n: int) -> np.ndarray:
    """(n, 4) uint8 RGBA, one distinct colour per agent (matplotlib tab10, then tab20)."""
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    return np.round(cmap(np.arange(n) % cmap.N) * 255).astype(np.uint8)


def merge_cells(cells: np.ndarray, axes=(0, 1, 2)) -> tuple[np.ndarray, np.ndarray]:
    """Unit cells (n, d) int -> boxes (lo, hi) (B, d) int, half-open, covering exactly those cells.

    Greedy: cells that are neighbours along ``axes[0]`` merge into runs, runs of equal extent that
    are neighbours along ``axes[1]`` merge into rectangles, and so on. Columns not in ``axes``
    (e.g. a slab index) never merge. Vectorised: one sort per axis.
    """
    lo = np.asarray(cells, np.int64).reshape(len(cells), -1)
    hi = lo + 0
    hi[:, list(axes)] += 1
    for ax in axes:
        if len(lo) < 2:
            break
        others = np.delete(np.concatenate([lo, hi], axis=1), [ax, ax + lo.shape[1]], axis=1)
        order = np.lexsort((lo[:, ax], *others.T[::-1]))
        lo, hi, others = lo[order], hi[order], others[order]
        joined = np.all(others[1:] == others[:-1], axis=1) & (lo[1:, ax] == hi[:-1, ax])
        first = np.flatnonzero(np.concatenate([[True], ~joined]))
        last = np.concatenate([first[1:] - 1, [len(lo) - 1]])
        lo, hi = lo[first], hi[last]
    return lo, hi


def voxel_boxes(grid: Grid, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index boxes (B, 3) half-open -> (centres, half sizes) (B, 3) float32 in metres. A planar
    grid's layer is drawn as a thin slab at its plane."""
    h = np.asarray(grid.spacing, float)
    o = np.asarray(grid.origin, float)
    a, b = o + lo * h, o + hi * h
    if grid.planar:
        thin = 0.02 * min(h[:2])
        a[:, 2], b[:, 2] = grid.z_plane - thin, grid.z_plane + thin
    return (0.5 * (a + b)).astype(np.float32), (0.5 * (b - a)).astype(np.float32)


# ----------------------------------------------------------------------------- logging


def _entity(*parts: str) -> str:
    return "/".join(rr.escape_entity_path_part(p) if i else p for i, p in enumerate(parts))


def _log_static_scene(rec: rr.RecordingStream, scenario: Scenario, inspection: Inspection | None) -> None:
    from ..obstacles import obstacle_meshes

    d = scenario.domain
    lo, hi = np.asarray(d.min, float), np.asarray(d.max, float)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/domain", rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=[[160, 160, 160, 255]],
                                       fill_mode=rr.components.FillMode.MajorWireframe), static=True)
    for i, m in enumerate(obstacle_meshes(scenario)):
        tri = np.asarray(m.triangles, np.float32)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        rec.log(f"world/obstacles/{i}", rr.Mesh3D(vertex_positions=tri.reshape(-1, 3),
                                                  vertex_normals=np.repeat(n, 3, axis=0),
                                                  albedo_factor=[150, 150, 165, 255]), static=True)
    if inspection is not None and np.any(inspection.solid):
        c, h = voxel_boxes(inspection.grid, *merge_cells(np.argwhere(inspection.solid)))
        rec.log("world/solid", rr.Boxes3D(centers=c, half_sizes=h, colors=[[110, 110, 120, 70]],
                                          fill_mode=rr.components.FillMode.Solid), static=True)


def _log_agent(rec, scenario: Scenario, plan: Plan, k: int, color: np.ndarray,
               inspection: Inspection | None) -> None:
    a = plan.agents[k]
    base = _entity("world/agents", a.id)
    t = np.asarray(plan.time, float)
    p = np.asarray(a.positions, float)
    present = np.all(np.isfinite(p), axis=1)
    faint = np.array([*color[:3], 90], np.uint8)

    if present.any():  # contiguous stretches of presence are separate strips
        cuts = np.flatnonzero(np.diff(present.astype(np.int8)) != 0) + 1
        strips = [s for s in np.split(p, cuts) if np.isfinite(s).all() and len(s) > 1]
        if strips:
            rec.log(f"{base}/path", rr.LineStrips3D(strips, colors=[color], radii=[-1.5]), static=True)
    spec = scenario.agent(a.id)
    rec.log(f"{base}/endpoints", rr.Points3D([spec.start, spec.goal], colors=[color],
                                             labels=[f"{a.id} start", f"{a.id} goal"], radii=[-6.0]),
            static=True)

    # moving centre: an empty batch where absent, so the sphere disappears
    rec.log(f"{base}/position", rr.Points3D.from_fields(radii=[0.5 * scenario.separation], colors=[color],
                                                        labels=[a.id]), static=True)
    rec.send_columns(f"{base}/position", indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                     columns=rr.Points3D.columns(positions=p[present]).partition(present.astype(np.int64)))

    ins = inspection.agent(a.id) if inspection is not None else None
    if ins is None:
        return
    grid = inspection.grid
    if ins.prediction is not None and len(ins.prediction):
        lo, hi = merge_cells(np.asarray(ins.prediction), axes=(1, 2, 3))  # column 0 (slab) never merges
        order = np.argsort(lo[:, 0], kind="stable")
        lo, hi = lo[order], hi[order]
        c, h = voxel_boxes(grid, lo[:, 1:], hi[:, 1:])
        counts = np.bincount(lo[:, 0], minlength=len(inspection.slab_edges) - 1)
        rec.log(f"{base}/prediction", rr.Boxes3D.from_fields(colors=[faint], fill_mode=rr.components.FillMode.Solid),
                static=True)
        rec.send_columns(f"{base}/prediction",
                         indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(inspection.slab_edges[:-1], float))],
                         columns=rr.Boxes3D.columns(centers=c, half_sizes=h).partition(counts))
    if ins.pressure_slice is not None:
        import matplotlib

        u = np.asarray(ins.pressure_slice, float)
        ok = np.isfinite(u)
        xs, ys = grid.axis_centers(0), grid.axis_centers(1)
        ii, jj = np.nonzero(ok)
        pts = np.column_stack([xs[ii], ys[jj], np.full(len(ii), ins.slice_z)])
        rgba = np.round(matplotlib.colormaps["viridis"](np.clip(u[ok], 0.0, 1.0)) * 255).astype(np.uint8)
        rec.log(f"{base}/pressure", rr.Points3D(pts, colors=rgba, radii=[0.5 * min(grid.spacing[:2])]),
                static=True)
    if ins.streamlines is not None and len(ins.streamlines):
        s = np.asarray(ins.streamlines, float)
        ok = np.all(np.isfinite(s), axis=2)  # (M, S): a finite prefix per streamline
        counts = ok.sum(axis=1)
        strips = [x for x in np.split(s[ok], np.cumsum(counts)[:-1]) if len(x) > 1]
        if strips:
            rec.log(f"{base}/candidates", rr.LineStrips3D(strips, colors=[faint], radii=[-0.75]), static=True)


def _log_separation(rec, scenario: Scenario, plan: Plan, colors: np.ndarray) -> None:
    t = np.asarray(plan.time, float)
    near = nearest_distances(plan)
    for k, a in enumerate(plan.agents):
        ok = np.isfinite(near[k])
        path = _entity("separation", a.id)
        rec.log(path, rr.SeriesLines(colors=[colors[k]], names=[a.id], widths=[1.0]), static=True)
        if ok.any():
            rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t[ok])],
                             columns=rr.Scalars.columns(scalars=near[k][ok]))
    m = min_separation(plan)
    ok = np.isfinite(m)
    rec.log("separation/min", rr.SeriesLines(colors=[[0, 0, 0, 255]], names=["min over pairs"], widths=[2.5]),
            static=True)
    if ok.any():
        rec.send_columns("separation/min", indexes=[rr.TimeColumn(TIMELINE, duration=t[ok])],
                         columns=rr.Scalars.columns(scalars=m[ok]))
    rec.log("separation/required", rr.SeriesLines(colors=[[220, 30, 30, 255]], widths=[2.0],
                                                  names=[f"required {scenario.separation:g} m"]), static=True)
    ends = np.array([t[0], t[-1]]) if len(t) else np.zeros(0)
    rec.send_columns("separation/required", indexes=[rr.TimeColumn(TIMELINE, duration=ends)],
                     columns=rr.Scalars.columns(scalars=np.full(len(ends), scenario.separation)))


def _summary(scenario: Scenario, plan: Plan) -> str:
    m = min_separation(plan)
    worst = f"{np.nanmin(m):.4g} m" if np.isfinite(m).any() else "n/a"
    lines = [f"# {plan.scenario or scenario.name}: {plan.method}, {plan.status}", "",
             f"* agents: {len(plan.agents)}, samples: {len(plan.time)}, time step {scenario.time_step:g} s",
             f"* min separation at samples: {worst} (required {scenario.separation:g} m)"]
    for key in ("total_length", "compute_seconds"):
        if key in plan.metrics:
            lines.append(f"* {key.replace('_', ' ')}: {plan.metrics[key]:.4g}")
    for f in plan.failures:
        lines.append(f"* failure: {f.get('agent', '?')}: {f.get('reason', '')}")
    return "\n".join(lines) + "\n"


def blueprint() -> rrb.Blueprint:
    """Default layout: the 3D airspace beside the separation plot and the plan summary."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="airspace", origin="/world"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="separation (m)", origin="/separation"),
                rrb.TextDocumentView(name="plan", origin="/plan"),
                rrb.TextLogView(name="events", origin="/events"),
                row_shares=[4, 2, 1]),
            column_shares=[3, 2]),
        rrb.TimePanel(state="expanded"),
        collapse_panels=False)


def _check_ids(scenario: Scenario, plan: Plan) -> None:
    known = {a.id for a in scenario.agents}
    for i, a in enumerate(plan.agents):
        if a.id not in known:
            raise InputError("<plan>", f"agents[{i}].id", a.id,
                             f"an agent of scenario {scenario.name!r} ({', '.join(sorted(known))})")


def _log_all(rec, scenario: Scenario, plan: Plan, inspection: Inspection | None) -> None:
    colors = agent_colors(len(plan.agents))
    _log_static_scene(rec, scenario, inspection)
    for k in range(len(plan.agents)):
        _log_agent(rec, scenario, plan, k, colors[k], inspection)
    _log_separation(rec, scenario, plan, colors)
    rec.log("plan", rr.TextDocument(_summary(scenario, plan), media_type="text/markdown"), static=True)
    if scenario.events:
        rec.send_columns("events", indexes=[rr.TimeColumn(TIMELINE, duration=[e.at for e in scenario.events])],
                         columns=rr.TextLog.columns(
                             text=[f"{e.kind} of {e.agent}: on the ground within {e.within:g} s"
                                   for e in scenario.events],
                             level=["WARN"] * len(scenario.events)))


def record(scenario: Scenario, plan: Plan, inspection: Inspection | None = None, path=None,
           spawn: bool = False) -> Path | None:
    """Write the recording to ``path`` (.rrd, atomically) and/or stream it to a spawned viewer.

    Returns the path written, or None when only a viewer was fed. Raises InputError when the plan
    names an agent the scenario does not have, ValueError when ``inspection`` is malformed.
    """
    if path is None and not spawn:
        raise ValueError("record: give a path, spawn=True, or both")
    _check_ids(scenario, plan)
    if inspection is not None:
        inspection.validate()
    rec = rr.RecordingStream(APPLICATION_ID)
    bp = blueprint()
    if spawn:
        rec.spawn(connect=False)
    try:
        if path is None:
            rec.set_sinks(rr.GrpcSink(), default_blueprint=bp)
            _log_all(rec, scenario, plan, inspection)
            return None
        path = Path(path)
        with atomic_path(path) as tmp:
            sinks = [rr.FileSink(str(tmp))] + ([rr.GrpcSink()] if spawn else [])
            rec.set_sinks(*sinks, default_blueprint=bp)
            _log_all(rec, scenario, plan, inspection)
            rec.flush()
            rec.disconnect()  # closes the file: footer written before the rename
        return path
    finally:
        rec.disconnect()


def view(plan_path, scenario_path, rrd=None, spawn: bool = False) -> Path | None:
    """``taichi-porous view``: record a plan file against its scenario file. Without ``rrd`` and
    without ``spawn`` the recording goes beside the plan (``<plan>.rrd``)."""
    from ..io import plan as plan_io
    from ..scenario import load

    scenario = load(scenario_path)
    plan = plan_io.read(plan_path)
    if rrd is None and not spawn:
        rrd = Path(plan_path).with_suffix(".rrd")
    try:
        return record(scenario, plan, path=rrd, spawn=spawn)
    except InputError as e:  # name the plan file rather than "<plan>"
        raise InputError(plan_path, e.key, e.value, e.expected) from None
