"""Seeded random scenarios for benchmarks and property tests (as TOML-equivalent dicts)."""
from __future__ import annotations

import numpy as np


def random_city(agents: int, seed: int = 0, cells=(128, 128, 32), size=(1000.0, 1000.0, 120.0),
                towers: int = 24, v=(8.0, 15.0), omega: float = 0.6, separation: float = 10.0,
                map_seed: int | None = None, pads: int = 0, start_spacing: float | None = None,
                departure_window: float = 0.0, after_arrival: str = "hold") -> dict:
    """A 3D city: ``towers`` box buildings and ``agents`` UAVs between random free points at 20-100 m.

    Deadlines leave 60-100 % slack over the straight flight at v_max. Deterministic in ``seed``;
    with ``map_seed`` the towers come from that seed alone (one city, many fleets), and with
    ``pads`` > 0 so do that many vertiports, between which the agents fly. Departures are drawn
    in [0, ``departure_window``] s; two starts closer than ``start_spacing`` (default 3 x
    separation) depart at least ``start_spacing / v_min`` apart (the first is gone by then).
    ValueError when the agents cannot be placed so.
    """
    if pads and (map_seed is None or pads < agents):
        raise ValueError(f"pads {pads}: expected a map_seed and at least as many pads as agents ({agents})")
    rng = np.random.default_rng(seed if map_seed is None else map_seed)
    sx, sy, sz = size
    boxes = []
    for _ in range(towers):
        c = rng.uniform([0.1 * sx, 0.1 * sy], [0.9 * sx, 0.9 * sy])
        half = rng.uniform(0.02, 0.05, 2) * np.array([sx, sy])
        boxes.append({"kind": "box", "min": [*(c - half), 0.0], "max": [*(c + half), float(rng.uniform(0.3, 0.9) * sz)]})
    clearance = 5.0
    # the planner's solid is the clearance rounded out to whole cells: keep a cell more away
    margin = clearance + separation + max(sx / cells[0], sy / cells[1], sz / cells[2])

    def free(p):
        for b in boxes:
            if all(b["min"][a] - margin <= p[a] <= b["max"][a] + margin for a in range(3)):
                return False
        return True

    def free_point(gen):
        while True:
            p = gen.uniform([0.03 * sx, 0.03 * sy, 0.2 * sz], [0.97 * sx, 0.97 * sy, 0.8 * sz])
            if free(p):
                return [float(x) for x in p]

    pad_points = [free_point(rng) for _ in range(pads)]  # drawn with the map
    if map_seed is not None:
        rng = np.random.default_rng(seed)

    def draw():
        return pad_points[int(rng.integers(pads))] if pads else free_point(rng)

    spacing = 3 * separation if start_spacing is None else float(start_spacing)
    gap = spacing / v[0]  # s for the earlier of two close starts to leave at v_min
    starts = np.zeros((agents, 3))
    departures = np.zeros(agents)
    out = []
    tries = 0
    while len(out) < agents:
        tries += 1
        if tries > 200 * agents + 10_000:
            raise ValueError(f"cannot place {agents} agents {spacing:g} m apart within a departure window of "
                             f"{departure_window:g} s in this city")
        s, g = draw(), draw()
        t0 = float(np.round(rng.uniform(0.0, departure_window) * 2) / 2) if departure_window > 0 else 0.0
        if np.linalg.norm(np.subtract(s, g)) < 0.3 * sx:
            continue
        n = len(out)
        if np.any((np.linalg.norm(starts[:n] - s, axis=1) < spacing) & (np.abs(departures[:n] - t0) < gap)):
            continue
        starts[n] = s
        departures[n] = t0
        dist = float(np.linalg.norm(np.subtract(s, g)))
        agent = {"id": f"u{len(out)}", "start": s, "goal": g, "v_min": v[0], "v_max": v[1],
                 "omega_max": omega, "climb_max": 4.0,
                 "arrival_time": t0 + float(np.ceil(dist / v[1] * rng.uniform(1.6, 2.0)))}
        if t0 > 0:
            agent["start_time"] = t0
        out.append(agent)
    return {"version": 1, "name": f"random-city-{agents}-{seed}", "separation": separation,
            "obstacle_clearance": clearance, "time_step": 0.5, "after_arrival": after_arrival,
            "domain": {"min": [0.0, 0.0, 0.0], "max": [sx, sy, sz], "cells": list(cells)},
            "agents": out, "obstacles": boxes}


def random_planar(agents: int, seed: int = 0, cells=(96, 96, 1), size: float = 4.0, v=(0.5, 1.0),
                  omega: float = 1.0, separation: float = 0.2, deadline: float = 20.0, boxes: int = 2) -> dict:
    """The paper's 2D setting (section 6.1.1): random starts and goals in a square, optional boxes."""
    rng = np.random.default_rng(seed)
    half = size / 2
    obst = []
    for _ in range(boxes):
        c = rng.uniform(-0.5 * half, 0.5 * half, 2)
        w = rng.uniform(0.1, 0.3, 2)
        obst.append({"kind": "box", "min": [*(c - w), 0.0], "max": [*(c + w), 0.0]})

    def free(p, others):
        inside = any(all(b["min"][a] - 0.3 <= p[a] <= b["max"][a] + 0.3 for a in range(2)) for b in obst)
        return not inside and all(np.linalg.norm(np.subtract(p[:2], q[:2])) > 3 * separation for q in others)

    pts = []
    while len(pts) < 2 * agents:
        p = [float(x) for x in rng.uniform(-0.9 * half, 0.9 * half, 2)] + [0.0]
        if free(p, pts):
            pts.append(p)
    out = [{"id": f"a{i}", "start": pts[2 * i], "goal": pts[2 * i + 1], "v_min": v[0], "v_max": v[1],
            "omega_max": omega, "arrival_time": deadline} for i in range(agents)]
    return {"version": 1, "name": f"random-planar-{agents}-{seed}", "separation": separation,
            "obstacle_clearance": 0.05, "time_step": 0.1,
            "domain": {"min": [-half, -half, 0.0], "max": [half, half, 0.0], "cells": list(cells)},
            "agents": out, "obstacles": obst}
