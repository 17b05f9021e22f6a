"""A one-page PNG summary of a plan (matplotlib, Agg; no display needed).

Panels: the top view (x-y) of the solid footprint, trajectories, starts and goals, every UAV at the
*densest time* (the sample of the smallest pairwise distance) drawn as a disc of radius
separation/2 (two discs touch exactly at the required separation), and their prediction sets of
that time's slab when an :class:`~taichi_porous.viz.recording.Inspection` is given; in 3D a side
view (x-z) of the same; and the smallest pairwise distance over time against ``separation``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PatchCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from ..io.atomic import atomic_path
from ..io.plan import Plan
from ..scenario import Scenario
from .recording import Inspection, agent_colors, densest_index, min_separation, positions


@dataclass(frozen=True)
class PictureSummary:
    """path: the PNG written; densest_time: s, sample of the smallest pairwise distance (None with
    fewer than two agents ever present); min_separation: that distance (m)."""

    path: Path
    densest_time: float | None
    min_separation: float | None


def _footprint(ax, mask2d: np.ndarray, extent, alpha=1.0) -> None:
    """(n_u, n_v) bool mask over axes (u, v) drawn as grey cells."""
    rgba = np.zeros(mask2d.T.shape + (4,))
    rgba[mask2d.T] = (0.45, 0.45, 0.5, alpha)
    ax.imshow(rgba, origin="lower", extent=extent, interpolation="nearest", zorder=0)


def _overlay(ax, mask2d: np.ndarray, extent, color) -> None:
    rgba = np.zeros(mask2d.T.shape + (4,))
    rgba[mask2d.T] = (*color[:3], 0.22)
    ax.imshow(rgba, origin="lower", extent=extent, interpolation="nearest", zorder=1)


def _view(ax, scenario: Scenario, plan: Plan, solid, inspection, k_dense, colors, u: int, v: int) -> None:
    """One projection onto world axes (u, v): 0 = x, 1 = y, 2 = z."""
    d = scenario.domain
    lo, hi = np.asarray(d.min, float), np.asarray(d.max, float)
    extent = (lo[u], hi[u], lo[v], hi[v])
    other = 3 - u - v
    if solid is not None and solid.any():
        _footprint(ax, solid.any(axis=other), extent)
    p = positions(plan)
    if inspection is not None and k_dense is not None:
        slab = int(np.clip(np.searchsorted(inspection.slab_edges, plan.time[k_dense], side="right") - 1,
                           0, len(inspection.slab_edges) - 2))
        shape = inspection.grid.shape
        for n, a in enumerate(plan.agents):
            ins = inspection.agent(a.id)
            if ins is None or ins.prediction is None or not len(ins.prediction):
                continue
            cells = np.asarray(ins.prediction)
            cells = cells[cells[:, 0] == slab]
            m = np.zeros((shape[u], shape[v]), bool)
            m[cells[:, 1 + u], cells[:, 1 + v]] = True
            _overlay(ax, m, extent, colors[n])
    for n, a in enumerate(plan.agents):
        ax.plot(p[n, :, u], p[n, :, v], "-", color=colors[n], lw=1.4, label=a.id, zorder=3)
        spec = scenario.agent(a.id)
        ax.plot(spec.start[u], spec.start[v], "o", color=colors[n], mec="k", ms=6, zorder=4)
        ax.plot(spec.goal[u], spec.goal[v], "*", color=colors[n], mec="k", ms=11, zorder=4)
    if k_dense is not None:
        here = p[:, k_dense]
        ok = np.all(np.isfinite(here), axis=1)
        discs = [Circle((q[u], q[v]), 0.5 * scenario.separation) for q in here[ok]]
        ax.add_collection(PatchCollection(discs, facecolors=colors[ok], edgecolors="k", alpha=0.8, zorder=5))
    ax.set_xlim(lo[u], hi[u])
    ax.set_ylim(lo[v], hi[v])
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[u] + " (m)")
    ax.set_ylabel("xyz"[v] + " (m)")


def picture(scenario: Scenario, plan: Plan, path, inspection: Inspection | None = None) -> PictureSummary:
    """Draw the summary of ``plan`` to ``path`` (PNG, written atomically)."""
    path = Path(path)
    if inspection is not None:
        inspection.validate()
        solid = np.asarray(inspection.solid, bool)
    elif scenario.obstacles:
        from ..obstacles import solid_mask

        solid = solid_mask(scenario)
    else:
        solid = None
    colors = agent_colors(len(plan.agents)) / 255.0
    k_dense = densest_index(plan)
    m = min_separation(plan)
    t = np.asarray(plan.time, float)

    planar = scenario.planar
    fig = Figure(figsize=(13, 7.5) if not planar else (13, 6.5), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    if planar:
        top, sep = fig.subplots(1, 2, width_ratios=[1.2, 1])
        side = None
    else:
        grid = fig.add_gridspec(2, 2, width_ratios=[1.2, 1], height_ratios=[1, 1])
        top = fig.add_subplot(grid[:, 0])
        side = fig.add_subplot(grid[0, 1])
        sep = fig.add_subplot(grid[1, 1])
    dense = "" if k_dense is None else f"; discs at densest time t = {t[k_dense]:.4g} s"
    _view(top, scenario, plan, solid, inspection, k_dense, colors, 0, 1)
    top.set_title(f"{plan.scenario or scenario.name}: {plan.method}, {plan.status}{dense}", fontsize=10)
    if len(plan.agents) <= 20:
        top.legend(loc="best", fontsize=7, ncols=2, framealpha=0.8)
    if side is not None:
        _view(side, scenario, plan, solid, inspection, k_dense, colors, 0, 2)
        ext = np.asarray(scenario.domain.max, float) - np.asarray(scenario.domain.min, float)
        if ext[2] < 0.2 * ext[0]:  # a flat domain: stretch z (discs then show as ellipses, true to scale)
            side.set_aspect("auto")
        side.set_title("side view (x-z)", fontsize=10)

    sep.plot(t, m, "k-", lw=1.5, label="min pairwise distance")
    sep.axhline(scenario.separation, color="tab:red", ls="--", lw=1.5, label=f"required {scenario.separation:g} m")
    if k_dense is not None:
        sep.axvline(t[k_dense], color="0.5", ls=":", lw=1)
        sep.plot(t[k_dense], m[k_dense], "o", color="tab:red" if m[k_dense] < scenario.separation else "k")
        sep.annotate(f"{m[k_dense]:.3g} m at {t[k_dense]:.3g} s", (t[k_dense], m[k_dense]),
                     textcoords="offset points", xytext=(6, 8), fontsize=8)
    sep.set_xlabel("time (s)")
    sep.set_ylabel("distance (m)")
    sep.set_ylim(bottom=0)
    sep.grid(alpha=0.3)
    sep.legend(fontsize=8)
    sep.set_title("separation at the samples", fontsize=10)

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return PictureSummary(path, None if k_dense is None else float(t[k_dense]),
                          None if k_dense is None else float(m[k_dense]))
