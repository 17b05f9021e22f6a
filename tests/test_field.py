"""One agent's field on blocks of cells (``FieldOptions.coarsen``): the blocks tile the domain, the
upscaled medium keeps its streamlines out of the scenario grid's solid, and its families are
close to those of the full-resolution field."""
from dataclasses import replace

import numpy as np
import pytest

from taichi_porous import scenario
from taichi_porous.bench.scenarios import random_city
from taichi_porous.cli import _planner_options, run_plan
from taichi_porous.grid import Grid
from taichi_porous.planning.field import FieldOptions, field_grid, solve_field
from taichi_porous.planning.paths import in_solid
from taichi_porous.planning.single import AgentState, Context, shared_family

from conftest import SCENARIOS, block_mean


@pytest.mark.parametrize("planar", [False, True])
def test_blocks_tile_the_domain_and_split_only_divisible_axes(planar):
    g = Grid.from_bounds((0, 0, 0), (4.0, 3.0, 0.0 if planar else 2.0), cells=(16, 9, 1 if planar else 8))
    coarse, f = g.blocks(2)
    assert f == ((2, 1, 1) if planar else (2, 1, 2))  # 9 cells do not split in 2
    assert np.allclose(coarse.lo, g.lo) and np.allclose(coarse.hi, g.hi)
    a = np.random.default_rng(0).normal(size=g.shape)
    m = block_mean(a, f)
    assert m.shape == coarse.shape and np.isclose(m.sum() * np.prod(f), a.sum())
    assert np.isclose(m[1, 2, 0], a[2:4, 2, 0:f[2]].mean())
    assert field_grid(g, FieldOptions()) == (g, (1, 1, 1))


def test_coarse_field_families_avoid_the_fine_solid_and_stay_close_to_the_fine_ones():
    """On a 3D city (64 x 64 x 16 cells, 14 agents) fields on 2 x 2 x 2 blocks (8x fewer unknowns):
    no streamline point and no candidate vertex in the scenario grid's solid, the same agents get
    candidates, and each shortest candidate is within 10 % of the full-resolution one."""
    s = scenario.from_dict(random_city(14, 3, cells=(64, 64, 16), size=(600.0, 600.0, 120.0), towers=14))
    fine_opts = replace(_planner_options(32, None, 0.1), warm_start=False)
    coarse_opts = replace(fine_opts, field=replace(fine_opts.field, coarsen=2))
    shortest = {}
    for name, opts in (("fine", fine_opts), ("coarse", coarse_opts)):
        ctx = Context.build(s, opts)
        lengths = []
        for a in s.agents:
            own = shared_family(ctx, a, AgentState(np.array(a.start), 0.0))[1]
            assert not in_solid(ctx.grid, ctx.solid, own.vertices).any() if own.size else True
            lengths.append(own.length.min() if own.size else np.nan)
        shortest[name] = np.array(lengths)
        if name == "coarse":
            a = s.agents[0]
            f = solve_field(ctx.grid, ctx.solid, a.start, a.goal, max_length=2000.0, options=opts.field)
            assert f.grid.shape == (32, 32, 8) and f.u.shape == f.grid.shape
            p = f.lines.points.reshape(-1, 3)
            p = p[np.isfinite(p[:, 0])]
            assert len(p) and not ctx.solid[tuple(ctx.grid.cell_of(p).T)].any()
    assert np.array_equal(np.isnan(shortest["fine"]), np.isnan(shortest["coarse"]))
    ok = ~np.isnan(shortest["fine"])
    assert ok.sum() >= 10
    assert np.all(np.abs(shortest["coarse"][ok] / shortest["fine"][ok] - 1) <= 0.10), shortest


def test_decentralized_plan_on_coarse_fields_verifies():
    """The 3D city on fields of 48 x 48 x 10 blocks is planned and verified. (Coarse fields are a
    trade: the paper's tight Fig. 6 crossing, 128 x 128 cells, is solved at full resolution only.)"""
    s = scenario.load(SCENARIOS / "city3d.toml")
    options = _planner_options(64, None, 0.1, field_coarsen=2)
    p, report, _ = run_plan(s, "decentralized", options, None)
    assert p.status == "solved" and report.ok, p.failures


def test_continuation_is_the_rest_of_the_flown_path():
    """An agent without a new candidate at an update keeps flying the rest of its last path: the
    continuation starts where the UAV is, ends at its goal, is as long as what is left, and keeps
    within the turn limit the path was built to."""
    from taichi_porous.kernels import speed_profile as sp
    from taichi_porous.planning.paths import turn_curvature
    from taichi_porous.planning.single import choose, continuation, forbidden_for

    s = scenario.load(SCENARIOS / "paper-fig6.toml")
    ctx = Context.build(s, _planner_options(64, None, 0.1))
    ctx.occupancy.reset()
    a = s.agents[0]
    state = AgentState(ctx.planar_point(a.start), 0.0)
    own = shared_family(ctx, a, state)[1]
    choice, _ = choose(ctx, a, state, own, forbidden_for(ctx, own, own=False))
    for t in (0.37 * choice.arrival_time, 0.8 * choice.arrival_time):
        fam = continuation(ctx, choice, t)
        assert fam.size == 1
        v = fam.vertices[0]
        assert np.allclose(v[0], choice.positions(np.array([t]))[0])
        assert np.allclose(v[-1], choice.vertices[int(choice.node_index[-1])])  # the path's goal vertex
        left = choice.length - sp.arc_at(choice.arc_step, choice.node_times, choice.node_index,
                                         choice.arrival_time, np.array([t]))[0]
        assert abs(fam.length[0] - left) <= choice.arc_step
        assert turn_curvature(fam.vertices)[0, 1:-1].max() <= 1.1 * a.omega_max / a.v_max
