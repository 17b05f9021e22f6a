"""Streamlines -> a candidate family of kinematically feasible paths (DESIGN section 4, "Candidates").

A candidate is a polyline from the agent's start to its goal with uniformly spaced vertices
(``arc_step`` metres apart) whose discrete curvature (turn angle / arc step) is at most
``curvature_max`` (1/m) and whose slope |dz/ds| is at most ``slope_max``. All candidates of a family
share one vertex count P, so the family is a dense (C, P, 3) array.

Why the curvature limit is ``omega_max / v_max`` and not ``omega_max / v_min`` (as DESIGN says): the
turn rate is speed x curvature, and the speed profile may fly a candidate at up to v_max anywhere.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..grid import Grid


@dataclass(frozen=True)
class Family:
    """vertices: (C, P, 3) float64 (m); arc_step: (C,) m between vertices; length: (C,) m;
    goal_index: (C,) int index into the list of goals this family was built for (unknown goals)."""

    vertices: np.ndarray
    arc_step: np.ndarray
    length: np.ndarray
    goal_index: np.ndarray

    def stretch(self) -> tuple[float, float]:
        """(min, max) over the family of segment length / arc_step. The kernels index arc length by
        vertex (s = n * arc_step); the physical speed is the index speed times this stretch, so the
        speed profile is searched within [v_min / min, v_max / max]."""
        if self.size == 0 or float(self.length.max()) == 0.0:
            return 1.0, 1.0
        seg = np.linalg.norm(np.diff(self.vertices, axis=1), axis=-1) / np.maximum(self.arc_step, 1e-12)[:, None]
        moving = self.length > 0
        return float(seg[moving].min()), float(seg[moving].max())

    @property
    def size(self) -> int:
        return int(self.vertices.shape[0])

    def take(self, idx) -> "Family":
        idx = np.asarray(idx, int)
        return Family(self.vertices[idx], self.arc_step[idx], self.length[idx], self.goal_index[idx])

    @staticmethod
    def concat(families) -> "Family":
        families = [f for f in families if f.size]
        if not families:
            return Family.empty()
        p = max(f.vertices.shape[1] for f in families)
        return Family(np.concatenate([resample(f.vertices, p) for f in families]),
                      np.concatenate([f.length / (p - 1) for f in families]),
                      np.concatenate([f.length for f in families]),
                      np.concatenate([f.goal_index for f in families]))

    @staticmethod
    def empty() -> "Family":
        return Family(np.zeros((0, 2, 3)), np.zeros(0), np.zeros(0), np.zeros(0, int))

    @staticmethod
    def stationary(point) -> "Family":
        """A UAV holding at ``point``: one candidate of length 0."""
        v = np.repeat(np.asarray(point, float)[None, None, :], 2, axis=1)
        return Family(v, np.zeros(1), np.zeros(1), np.zeros(1, int))


def arc_lengths(polylines: np.ndarray) -> np.ndarray:
    """(C, S, 3) NaN-padded polylines -> (C, S) cumulative arc length (NaN where padded)."""
    seg = np.linalg.norm(np.diff(polylines, axis=1), axis=-1)
    cum = np.concatenate([np.zeros((polylines.shape[0], 1)), np.cumsum(np.nan_to_num(seg), axis=1)], axis=1)
    return np.where(np.isfinite(polylines[..., 0]), cum, np.nan)


def resample(polylines: np.ndarray, count: int) -> np.ndarray:
    """(C, S, 3) NaN-padded polylines -> (C, count, 3) with vertices uniform in arc length.

    One batched searchsorted over all rows (rows are offset so they never interleave)."""
    c, s, _ = polylines.shape
    cum = arc_lengths(polylines)
    total = np.nanmax(cum, axis=1)
    valid = np.isfinite(cum)
    # strictly increasing key per row; padded entries pushed beyond the row's end
    eps = 1e-12 * (1 + np.arange(s))[None, :]
    key = np.where(valid, cum + eps, total[:, None] + 1 + eps)
    offset = (np.arange(c) * (np.nanmax(total) + 10.0))[:, None]
    targets = np.linspace(0.0, 1.0, count)[None, :] * total[:, None]
    flat_key = (key + offset).ravel()
    pos = np.searchsorted(flat_key, (targets + offset).ravel(), side="right") - 1
    pos = np.clip(pos, 0, flat_key.size - 2).reshape(c, count)
    row0 = (np.arange(c) * s)[:, None]
    local = np.clip(pos - row0, 0, np.maximum(valid.sum(1) - 2, 0)[:, None])
    i0 = local + row0
    a = key.ravel()[i0]
    b = key.ravel()[i0 + 1]
    w = np.clip((targets - a) / np.maximum(b - a, 1e-15), 0, 1)[..., None]
    flat = polylines.reshape(-1, 3)
    out = flat[i0] * (1 - w) + flat[i0 + 1] * w
    out[:, -1] = flat[row0[:, 0] + np.maximum(valid.sum(1) - 1, 0)]
    return out


def turn_curvature(v: np.ndarray) -> np.ndarray:
    """(C, P, 3) -> (C, P) discrete curvature (turn angle / mean adjacent segment length), 0 at ends."""
    d = np.diff(v, axis=1)
    n = np.linalg.norm(d, axis=-1)
    u = d / np.maximum(n, 1e-12)[..., None]
    cos = np.clip(np.sum(u[:, 1:] * u[:, :-1], axis=-1), -1, 1)
    k = np.arccos(cos) / np.maximum(0.5 * (n[:, 1:] + n[:, :-1]), 1e-12)
    return np.pad(k, ((0, 0), (1, 1)))


def slope(v: np.ndarray) -> np.ndarray:
    """(C, P, 3) -> (C, P-1) |dz| / segment length."""
    d = np.diff(v, axis=1)
    return np.abs(d[..., 2]) / np.maximum(np.linalg.norm(d, axis=-1), 1e-12)


def smooth(v: np.ndarray, curvature_max: float, slope_max: float | None, *, heading=None,
           iterations: int = 600, rate: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Locally smooth (C, P, 3) paths until curvature <= 0.9 curvature_max (slope <= 0.9 slope_max).

    Endpoints stay fixed. Only vertices near a violation move (Laplacian step weighted by the
    excess), so feasible stretches are not straightened. ``heading`` (3,) fixes the initial
    direction: the first segment is bent onto it (blended over one turn radius) and then held.
    Returns (paths, ok (C,) bool); paths are re-resampled to uniform arc length every few steps.
    """
    v = v.copy()
    p = v.shape[1]
    target = 0.9 * curvature_max
    head = 1
    if heading is not None:
        h = np.asarray(heading, float)
        h = h / max(np.linalg.norm(h), 1e-12)
        step = np.linalg.norm(v[:, 1] - v[:, 0], axis=-1)
        m = max(2, int(np.ceil(1.0 / (curvature_max * max(step.mean(), 1e-12)))))
        k = np.arange(p)[None, :, None]
        blend = np.clip(1 - k / m, 0, 1) ** 2
        straight = v[:, :1] + h * (k * step[:, None, None])
        v = v + blend * (straight - v)
        head = 2

    def pin(x):
        if heading is not None:
            x[:, 1] = x[:, 0] + h * np.linalg.norm(x[:, 1] - x[:, 0], axis=-1)[:, None]
        return x

    def excess(x):
        e = np.clip(turn_curvature(x) / target - 1.0, 0, None)
        if slope_max is not None:
            es = np.clip(slope(x) / (0.9 * slope_max) - 1.0, 0, None)
            e[:, 1:] = np.maximum(e[:, 1:], es)
            e[:, :-1] = np.maximum(e[:, :-1], es)
        return e

    for it in range(iterations):
        e = excess(v)
        bad = e.max(axis=1) > 0
        if not bad.any():
            break
        w = np.minimum(1.0, 4 * e)
        # spread the weight to neighbours so a kink is smoothed over a stretch, not a point
        w = np.maximum(w, 0.7 * np.maximum(np.roll(w, 1, axis=1), np.roll(w, -1, axis=1)))
        w[:, :head] = 0
        w[:, -1] = 0
        mid = 0.5 * (np.concatenate([v[:, :1], v[:, :-1]], 1) + np.concatenate([v[:, 1:], v[:, -1:]], 1))
        v = np.where(bad[:, None, None], v + rate * w[..., None] * (mid - v), v)
        if it % 10 == 9:
            v = pin(resample(v, p))
    e = excess(v)
    return v, e.max(axis=1) <= 0.1  # at most 0.99 of the limit (target 0.9 plus resampling slack)


def dedupe(v: np.ndarray, length: np.ndarray, tol: float) -> np.ndarray:
    """Indices of candidates kept, shortest first, dropping any within ``tol`` (max vertex distance,
    same arc parametrisation) of a kept one."""
    order = np.argsort(length, kind="stable")
    kept: list[int] = []
    for i in order:  # loop over candidates (tens), vectorised over vertices
        if not kept or np.min(np.max(np.linalg.norm(v[kept] - v[i], axis=-1), axis=1)) > tol:
            kept.append(int(i))
    return np.asarray(kept, int)


def in_solid(grid: Grid, solid: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(C, P, 3) -> (C,) whether any vertex lies in a solid cell or outside the domain."""
    idx = grid.cell_of(v)
    hit = solid[idx[..., 0], idx[..., 1], idx[..., 2]]
    return hit.any(axis=1) | ~grid.contains(v).all(axis=1)


def build_family(grid: Grid, solid: np.ndarray, points: np.ndarray, reached: np.ndarray, start, goal, *,
                 arc_step: float, curvature_max: float, slope_max: float | None, max_length: float,
                 slack: float, max_candidates: int, heading=None, goal_index: int = 0) -> Family:
    """Candidate family from traced streamlines.

    points: (M, S, 3) NaN-padded streamlines starting on the start ball; reached: (M,) bool.
    solid: the mask the paths must avoid (already padded by the vertex spacing). Paths are
    start -> streamline -> goal, resampled to ``arc_step``, smoothed, checked against ``solid``,
    limited to ``max_length`` and to ``(1 + slack)`` times the shortest, de-duplicated (half a cell)
    and capped at ``max_candidates`` (shortest first).
    """
    lines = points[reached]
    if lines.shape[0] == 0:
        return Family.empty()
    start = np.asarray(start, float)[None, None, :]
    goal = np.asarray(goal, float)[None, None, :]
    c = lines.shape[0]
    # append the goal right after each line's last valid point
    full = np.concatenate([np.repeat(start, c, 0), lines, np.full((c, 1, 3), np.nan)], axis=1)
    last = np.isfinite(full[..., 0]).sum(axis=1)
    full[np.arange(c), last] = goal[0, 0]
    rough = arc_lengths(full)
    total = np.nanmax(rough, axis=1)
    count = int(np.ceil(np.max(total) / arc_step)) + 1
    v = resample(full, max(count, 3))
    v, ok = smooth(v, curvature_max, slope_max, heading=heading)
    length = np.nanmax(arc_lengths(v), axis=1)
    ok &= ~in_solid(grid, solid, v) & (length <= max_length)
    v, length = v[ok], length[ok]
    if v.shape[0] == 0:
        return Family.empty()
    keep = length <= (1.0 + slack) * length.min()
    v, length = v[keep], length[keep]
    idx = dedupe(v, length, 0.5 * min(grid.spacing[: grid.ndim]))[:max_candidates]
    v = v[idx]
    for _ in range(3):  # resampling a smooth polyline converges to equal chords
        v = resample(v, v.shape[1])
    length = np.nanmax(arc_lengths(v), axis=1)
    return Family(v, length / (v.shape[1] - 1), length, np.full(len(idx), goal_index, int))
