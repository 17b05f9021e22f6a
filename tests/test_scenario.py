"""Valid scenario files load into the documented dataclasses (DESIGN section 2)."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from taichi_porous import scenario
from taichi_porous.scenario import Agent, Box, Cylinder, EmergencyLanding, GridMapObstacle, MeshObstacle, Sphere

tomllib = scenario.tomllib  # tomli on Python 3.10
SHIPPED = sorted({*Path(scenario.__file__).parent.glob("scenarios/*.toml"),
                  *(Path(__file__).resolve().parents[1] / "scenarios").glob("*.toml")})

PLANAR = """
version = 1
name = "paper-fig6"
separation = 0.2
obstacle_clearance = 0.1
time_step = 0.05
after_arrival = "remove"
goal_tolerance = 0.01
geo_origin = [52.52, 13.40, 34.0]

[domain]
min = [-2.0, -2.0, 0.5]
max = [ 2.0,  2.0, 0.5]
cells = [128, 64, 1]

[[agents]]
id = "red"
start = [-1.5, 1.0, 7.0]      # planar: z is replaced by the domain's
goal = [1.5, 0.7, 0.0]
arrival_time = 20.0
start_time = 1.5
v_min = 0.5
v_max = 1.0
omega_max = 1.0
priority = 2
goal_candidates = [[1.5, 0.7, 0.0], [0.0, -1.5, 3.0]]

[[agents]]
id = "blue"
start = [1.5, -1.0, 0.5]
goal = [-1.5, -0.7, 0.5]
arrival_time = 25
v_min = 0
v_max = 2
omega_max = 3

[[obstacles]]
kind = "box"
min = [-0.3, -0.3, 9.0]       # planar: z bounds ignored
max = [0.3, 0.3, 9.0]

[[obstacles]]
kind = "cylinder"
center = [1.0, 0.5]
radius = 0.2

[[events]]
kind = "emergency_landing"
agent = "blue"
at = 5.0
within = 7.0
"""

SPACE = """
version = 1
separation = 4.0

[domain]
min = [0.0, 0.0, 0.0]
max = [200.0, 100.0, 40.0]
cell_size = CELL_SIZE

[[agents]]
id = "north"
start = [100.0, 90.0, 20.0]
goal = [100.0, 10.0, 15.0]
arrival_time = 30.0
v_min = 5.0
v_max = 12.0
omega_max = 0.8
climb_max = 3.0

[[obstacles]]
kind = "sphere"
center = [50.0, 50.0, 10.0]
radius = 8.0

[[obstacles]]
kind = "cylinder"
center = [150.0, 50.0]
radius = 6.0
z = [0.0, 30.0]

[[obstacles]]
kind = "box"
min = [60.0, 20.0, 0.0]
max = [80.0, 40.0, 25.0]

[[obstacles]]
kind = "mesh"
path = "models/block.OBJ"

[[obstacles]]
kind = "grid_map"
path = "tiny.map"
cell_size = 10.0
"""


def write(folder: Path, text: str, name="s.toml") -> Path:
    f = folder / name
    f.write_text(text)
    return f


@pytest.fixture
def space_dir(tmp_path):
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "block.OBJ").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "tiny.map").write_text("type octile\nheight 2\nwidth 2\nmap\n.@\n..\n")
    return tmp_path


def test_planar_values(tmp_path):
    s = scenario.load(write(tmp_path, PLANAR))
    assert (s.name, s.separation, s.obstacle_clearance, s.time_step) == ("paper-fig6", 0.2, 0.1, 0.05)
    assert (s.after_arrival, s.goal_tolerance, s.geo_origin) == ("remove", 0.01, (52.52, 13.40, 34.0))
    assert s.planar and s.domain.cells == (128, 64, 1)
    assert s.path == tmp_path / "s.toml"
    red, blue = s.agents
    assert red == Agent("red", (-1.5, 1.0, 0.5), (1.5, 0.7, 0.5), 20.0, 0.5, 1.0, 1.0, start_time=1.5,
                        priority=2, goal_candidates=((1.5, 0.7, 0.5), (0.0, -1.5, 0.5)))
    # integers where numbers are expected become floats
    assert (blue.arrival_time, blue.v_min, blue.v_max, blue.omega_max) == (25.0, 0.0, 2.0, 3.0)
    assert all(type(v) is float for v in (blue.arrival_time, blue.v_min, *blue.start))
    assert s.obstacles == (Box((-0.3, -0.3, 9.0), (0.3, 0.3, 9.0)), Cylinder((1.0, 0.5), 0.2))
    assert s.events == (EmergencyLanding("blue", 5.0, 7.0),)
    assert s.horizon == 25.0 and s.agent("blue") is blue
    # a landing deadline past every arrival time extends the plan's time base to it
    late = dataclasses.replace(s, events=(EmergencyLanding("blue", 20.0, 9.5),))
    assert late.horizon == 29.5
    with pytest.raises(KeyError):
        s.agent("green")
    assert s.resolved_goal_tolerance() == 0.01


def test_planar_z_is_the_domain_plane(tmp_path):
    s = scenario.load(write(tmp_path, PLANAR))
    g = s.grid
    pts = np.array([p for a in s.agents for p in (a.start, a.goal, *a.goal_candidates)])
    assert np.all(pts[:, 2] == s.domain.min[2]) and g.z_plane == s.domain.min[2]
    assert np.all(g.contains(pts))
    assert np.allclose(g.spacing[:2], (4.0 / 128, 4.0 / 64)) and g.shape == (128, 64, 1)


def test_defaults(tmp_path):
    text = PLANAR.split("[[agents]]")[0]
    for line in ("name =", "obstacle_clearance", "time_step", "after_arrival", "goal_tolerance", "geo_origin"):
        text = "\n".join(x for x in text.splitlines() if not x.startswith(line))
    text += "\n[[agents]]\n" + PLANAR.split("[[agents]]")[2].split("[[obstacles]]")[0]
    s = scenario.load(write(tmp_path, text, "my-case.toml"))
    assert s.name == "my-case"  # the file's stem
    assert (s.obstacle_clearance, s.time_step, s.after_arrival, s.goal_tolerance, s.geo_origin) == (
        0.0, 0.1, "hold", None, None)
    assert s.obstacles == () and s.events == ()
    (a,) = s.agents
    assert (a.start_time, a.climb_max, a.priority, a.goal_candidates) == (0.0, None, None, ())
    # default goal tolerance: a tenth of the smallest cell, over x and y only when planar
    assert s.resolved_goal_tolerance() == pytest.approx(min(4.0 / 128, 4.0 / 64) / 10)


@pytest.mark.parametrize("cell_size, cells", [("5.0", (40, 20, 8)), ("[10.0, 5.0, 4.0]", (20, 20, 10))])
def test_3d_cell_size_forms_and_obstacles(space_dir, cell_size, cells):
    s = scenario.load(write(space_dir, SPACE.replace("CELL_SIZE", cell_size)))
    assert not s.planar and s.domain.cells == cells
    g = s.grid
    assert np.allclose(np.asarray(g.spacing) * g.shape, (200.0, 100.0, 40.0))
    (a,) = s.agents
    assert a.start == (100.0, 90.0, 20.0) and a.climb_max == 3.0  # 3D: z kept as given
    sphere, cyl, box, mesh, gmap = s.obstacles
    assert sphere == Sphere((50.0, 50.0, 10.0), 8.0)
    assert cyl == Cylinder((150.0, 50.0), 6.0, (0.0, 30.0))
    assert box == Box((60.0, 20.0, 0.0), (80.0, 40.0, 25.0))
    # data paths: resolved, absolute, inside the folder; mesh defaults; any-case extension
    assert mesh == MeshObstacle((space_dir / "models" / "block.OBJ").resolve())
    assert (mesh.up, mesh.offset, mesh.scale) == ("z", (0.0, 0.0, 0.0), 1.0)
    assert gmap == GridMapObstacle((space_dir / "tiny.map").resolve(), 10.0)
    assert (gmap.origin, gmap.height) == (None, None)
    assert s.resolved_goal_tolerance() == pytest.approx(min(g.spacing) / 10)


def test_cell_size_rounds_to_whole_cells(space_dir):
    s = scenario.load(write(space_dir, SPACE.replace("CELL_SIZE", "[30.0, 30.0, 15.0]")))
    assert s.domain.cells == (7, 3, 3)  # 200/30 = 6.67, 100/30 = 3.33, 40/15 = 2.67, rounded


def test_planar_cell_size_ignores_z(tmp_path):
    text = PLANAR.replace("cells = [128, 64, 1]", "cell_size = [0.05, 0.1, 123.0]")
    s = scenario.load(write(tmp_path, text))
    assert s.domain.cells == (80, 40, 1) and s.planar


def test_from_dict_matches_load(space_dir):
    f = write(space_dir, SPACE.replace("CELL_SIZE", "5.0"))
    doc = tomllib.loads(f.read_text())
    assert scenario.from_dict(doc, f) == scenario.load(f)
    # relative data paths resolve in data_dir when one is given
    other = space_dir / "copy"
    (other / "models").mkdir(parents=True)
    for rel in ("models/block.OBJ", "tiny.map"):
        (other / rel).write_bytes((space_dir / rel).read_bytes())
    moved = scenario.from_dict(doc, f, other)
    assert moved.obstacles[3].path == (other / "models" / "block.OBJ").resolve()


def test_results_are_frozen(tmp_path):
    s = scenario.load(write(tmp_path, PLANAR))
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.agents[0].v_max = 3.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.separation = 0.0
    hash(s.agents[0])  # hashable, usable as keys


def test_feasibility_is_not_an_input_error(tmp_path):
    # straight-line distance 3 m but only 1 m/s * 1 s: infeasible (planner, exit 3), still loads
    text = PLANAR.replace("arrival_time = 20.0", "arrival_time = 2.5")
    s = scenario.load(write(tmp_path, text))
    red = s.agent("red")
    assert math.dist(red.start, red.goal) > red.v_max * (red.arrival_time - red.start_time)


def test_utf8_bom_and_unicode_names(tmp_path):
    f = tmp_path / "s.toml"
    f.write_bytes("\ufeff".encode() + PLANAR.replace('"paper-fig6"', '"Zürich Süd"').encode())
    assert scenario.load(f).name == "Zürich Süd"


@pytest.mark.parametrize("f", SHIPPED, ids=lambda f: f.stem)
def test_shipped_scenarios_load(f):
    s = scenario.load(f)
    assert s.agents and s.grid.cells <= scenario.MAX_CELLS
    assert np.all(s.grid.contains(np.array([p for a in s.agents for p in (a.start, a.goal)])))
