"""Exports: CSV rows and velocities agree with the plan; QGroundControl missions round-trip to the
thinned waypoints through pymap3d (geodetic -> ENU) within 1e-6 m, stay within the thinning
tolerance of the plan and keep its timing; WPL files have the documented layout."""
import csv
import io
import json

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings, strategies as st

from taichi_porous.errors import InputError
from taichi_porous.io import export
from taichi_porous.io.plan import AgentPlan, Plan

from test_recording import make_plan, make_scenario

ORIGIN = (52.52, 13.40, 34.0)


def polyline_distance(points, poly):
    """(n, 3) points -> (n,) distance to the polyline (W, 3) (m), brute force over segments."""
    a, b = poly[:-1][None], poly[1:][None]
    p = points[:, None]
    ab = b - a
    s = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0, 1)
    return np.min(np.linalg.norm(p - (a + s[..., None] * ab), axis=-1), axis=1)


def curvy_plan(hover=None):
    """A climbing spiral sampled at 0.1 s; ``hover`` = (t_from, t_to): stays still in between.
    Agent 'b' starts at 2 s; 'odd,"id' needs CSV quoting."""
    t = np.round(np.arange(301) * 0.1, 9)
    tau = t.copy()
    if hover:
        h0, h1 = hover
        tau = np.where(t < h0, t, np.where(t < h1, h0, t - (h1 - h0)))
    spiral = np.column_stack([30 * np.cos(0.15 * tau), 30 * np.sin(0.15 * tau), 10 + 0.5 * tau])
    b = np.column_stack([-40 + 2.0 * t, 5 + 0 * t, 20 + 0 * t])
    b[t < 2.0] = np.nan
    agents = (AgentPlan("a", spiral, 30.0, 0.0), AgentPlan("b", b, 30.0, 0.0),
              AgentPlan('odd,"id', spiral[::-1] + [0, 0, 5], 30.0, 0.0))
    return Plan("exp", "test", "solved", t, agents, (), {}, {})


def test_csv_header_rows_and_velocities(tmp_path):
    plan = curvy_plan()
    path = export.write_csv(plan, tmp_path / "all.csv")
    text = path.read_text()
    assert text.splitlines()[0] == "t,agent,x,y,z,vx,vy,vz,heading"
    rows = list(csv.DictReader(io.StringIO(text)))
    present = {a.id: int(np.isfinite(a.positions).all(axis=1).sum()) for a in plan.agents}
    assert len(rows) == sum(present.values())
    for a in plan.agents:
        mine = [r for r in rows if r["agent"] == a.id]
        assert len(mine) == present[a.id]
        num = np.array([[float(r[k]) for k in ("t", "x", "y", "z", "vx", "vy", "vz", "heading")] for r in mine])
        t, p, v, hd = num[:, 0], num[:, 1:4], num[:, 4:7], num[:, 7]
        ok = np.isfinite(a.positions).all(axis=1)
        assert np.allclose(t, plan.time[ok]) and np.allclose(p, a.positions[ok], atol=1e-6)
        # each velocity carries its sample to the next one; the last is zero
        assert np.allclose(p[:-1] + v[:-1] * np.diff(t)[:, None], p[1:], atol=1e-5)
        assert np.all(v[-1] == 0)
        moving = np.hypot(v[:, 0], v[:, 1]) > 1e-6
        assert np.allclose(np.exp(1j * hd[moving]), np.exp(1j * np.arctan2(v[moving, 1], v[moving, 0])), atol=1e-5)
    # one agent per file in folder mode, names made safe
    files = export.export(plan, "csv", tmp_path / "per")
    assert [f.name for f in files] == ["a.csv", "b.csv", "odd__id.csv"]
    assert len(files[1].read_text().splitlines()) == 1 + present["b"]


def _waypoint_items(doc):
    return [i for i in doc["mission"]["items"] if i["command"] == 16]


@pytest.mark.parametrize("tolerance", [0.05, 0.5, 2.0])
def test_qgc_plan_round_trips_to_the_thinned_path(tmp_path, tolerance):
    plan = curvy_plan(hover=(10.0, 14.0))
    out = tmp_path / "a.plan"
    assert export.export(plan, "qgc-plan", out, agent="a", geo_origin=ORIGIN, tolerance=tolerance) == [out]
    doc = json.loads(out.read_text())
    assert doc["fileType"] == "Plan" and doc["version"] == 1 and doc["groundStation"] == "taichi-porous"
    assert set(doc) == {"fileType", "geoFence", "groundStation", "mission", "rallyPoints", "version"}
    m = doc["mission"]
    assert {"cruiseSpeed", "hoverSpeed", "firmwareType", "vehicleType", "globalPlanAltitudeMode", "items",
            "plannedHomePosition", "version"} <= set(m) and m["version"] == 2
    assert doc["geoFence"]["version"] == 2 and doc["rallyPoints"] == {"points": [], "version": 2}
    assert [i["doJumpId"] for i in m["items"]] == list(range(1, len(m["items"]) + 1))
    assert all(i["type"] == "SimpleItem" and len(i["params"]) == 7 for i in m["items"])
    assert {i["command"] for i in m["items"]} <= {16, 178}
    wps = _waypoint_items(doc)
    assert all(i["frame"] == 3 and i["params"][3] is None and i["params"][2] == 0 for i in wps)
    assert all(i["params"][1] == tolerance and i["Altitude"] == i["params"][6] for i in wps)

    a = plan.agent("a")
    w = export.waypoints(plan.time, a.positions, tolerance)
    lat, lon, alt = np.array([i["params"][4:7] for i in wps]).T
    home = m["plannedHomePosition"]
    enu = np.column_stack(pymap3d.geodetic2enu(lat, lon, home[2] + alt, *ORIGIN))
    assert len(enu) == len(w.positions) < len(plan.time)
    assert np.max(np.abs(enu - w.positions)) < 1e-6
    assert np.all(polyline_distance(a.positions, enu) <= tolerance + 1e-6)
    # the home is the ground point below the start
    assert np.allclose(pymap3d.geodetic2enu(*home, *ORIGIN), [a.positions[0, 0], a.positions[0, 1], 0], atol=1e-6)

    # timing: holds plus leg lengths at the commanded speeds give the plan's arrival time
    speed, elapsed = None, 0.0
    prev = None
    for item in m["items"]:
        if item["command"] == 178:
            speed = item["params"][1]
            continue
        k = wps.index(item)
        if prev is not None:
            elapsed += np.linalg.norm(enu[k] - enu[prev]) / speed
        elapsed += item["params"][0]
        prev = k
    arrival = plan.time[np.argmax(np.all(np.isclose(a.positions, a.positions[-1]), axis=1))]
    assert elapsed == pytest.approx(arrival, rel=0.06)  # speeds are updated at 5 % changes only
    assert max(i["params"][0] for i in wps) == pytest.approx(4.0, abs=1e-9)  # the hover


def test_late_start_holds_the_first_waypoint_and_fence_covers_domain(tmp_path):
    s = make_scenario()
    plan = make_plan(s, late_start="a1")
    files = export.export(plan, "qgc-plan", tmp_path, geo_origin=ORIGIN, scenario=s)
    doc = json.loads(files[1].read_text())
    assert _waypoint_items(doc)[0]["params"][0] == pytest.approx(1.0)  # absent for the first second
    (poly,) = doc["geoFence"]["polygons"]
    assert poly["inclusion"] is True
    lat, lon = np.array(poly["polygon"]).T
    e, n, _ = pymap3d.geodetic2enu(lat, lon, np.full(4, ORIGIN[2]), *ORIGIN)
    corners = np.column_stack([e, n])
    assert np.allclose(corners, [[0, 0], [0, 20], [20, 20], [20, 0]], atol=1e-3)
    area2 = np.sum(e * np.roll(n, -1) - np.roll(e, -1) * n)
    assert area2 < 0  # clockwise seen from above, as QGroundControl expects


def test_wpl_layout(tmp_path):
    plan = curvy_plan()
    out = tmp_path / "b.waypoints"
    export.export(plan, "wpl", out, agent="b", geo_origin=ORIGIN)
    lines = out.read_text().splitlines()
    assert lines[0] == "QGC WPL 110"
    rows = [ln.split("\t") for ln in lines[1:]]
    assert all(len(r) == 12 for r in rows)
    assert [int(r[0]) for r in rows] == list(range(len(rows)))
    assert [int(r[1]) for r in rows] == [1] + [0] * (len(rows) - 1)
    assert rows[0][2:4] == ["0", "16"]  # home: absolute frame
    nav = [r for r in rows[1:] if r[3] == "16"]
    assert all(r[2] == "3" and r[11] == "1" for r in nav)
    doc = export.qgc_plan(export.mission(plan.agent("b"), plan.time, ORIGIN, 0.5))
    assert np.allclose([[float(x) for x in r[8:11]] for r in nav], [i["params"][4:7] for i in _waypoint_items(doc)],
                       rtol=0, atol=1e-12)
    assert len(nav) == 2  # a straight line thins to its ends


def test_geo_origin_sources_and_errors(tmp_path):
    s = make_scenario()
    plan = make_plan(s)
    with pytest.raises(InputError, match=r"geo_origin is missing") as e:
        export.export(plan, "wpl", tmp_path / "x", scenario=s)
    assert "\n" not in str(e.value)
    with_origin = type(s)(**{**s.__dict__, "geo_origin": ORIGIN})
    assert len(export.export(plan, "wpl", tmp_path / "w", scenario=with_origin)) == 3
    with pytest.raises(InputError, match=r"agent = 'zz'"):
        export.export(plan, "csv", tmp_path / "c.csv", agent="zz")
    with pytest.raises(InputError, match=r"format = 'kml'"):
        export.export(plan, "kml", tmp_path / "k")
    assert not (tmp_path / "x").exists()


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, 80), st.floats(0.01, 3.0))
def test_rdp_keeps_every_point_within_tolerance(seed, n, tol):
    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(0, 1, (n, 3)), axis=0)
    keep = rng.random(n) < 0.1
    idx = export.rdp(p, tol, keep=keep)
    assert idx[0] == 0 and idx[-1] == n - 1 and np.all(np.diff(idx) > 0)
    assert set(np.flatnonzero(keep)) <= set(idx)
    for a, b in zip(idx[:-1], idx[1:]):  # each point against the segment that spans it
        assert np.all(polyline_distance(p[a:b + 1], p[[a, b]]) <= tol + 1e-12)
