"""PNG summary of a plan: a valid PNG of the documented size, and the densest time it reports is
the sample of the smallest pairwise distance (checked against a brute-force loop over pairs)."""
import itertools
import struct

import numpy as np
import pytest

from taichi_porous.io.plan import AgentPlan, Plan
from taichi_porous.viz.picture import picture

from test_recording import make_inspection, make_plan, make_scenario


def png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    w, h = struct.unpack(">II", data[16:24])
    assert data[-8:-4] == b"IEND"
    return len(data), w, h


def brute_force_densest(plan):
    best, when = np.inf, None
    for k, t in enumerate(plan.time):
        for a, b in itertools.combinations(plan.agents, 2):
            p, q = a.positions[k], b.positions[k]
            if np.isfinite(p).all() and np.isfinite(q).all():
                d = float(np.sqrt(np.sum((p - q) ** 2)))
                if d < best:
                    best, when = d, float(t)
    return when, best


def wandering_plan(s, seed):
    """Random walks from each start, one agent absent early and one removed: crossings happen."""
    rng = np.random.default_rng(seed)
    t = np.round(np.arange(101) * s.time_step, 9)
    lo, hi = np.asarray(s.domain.min), np.asarray(s.domain.max)
    agents = []
    for n, a in enumerate(s.agents):
        p = np.asarray(a.start) + np.cumsum(rng.normal(0, 0.6, (len(t), 3)), axis=0)
        p = np.clip(p, lo, hi)
        if s.planar:
            p[:, 2] = lo[2]
        if n == 1:
            p[:20] = np.nan
        if n == 2:
            p[70:] = np.nan
        agents.append(AgentPlan(a.id, p, None, 0.0))
    return Plan(s.name, "test", "solved", t, tuple(agents), (), {}, {})


@pytest.mark.parametrize("planar", [False, True])
def test_picture_is_a_png_and_reports_the_densest_time(tmp_path, planar):
    if planar:
        s = make_scenario(n_agents=4, lo=(0.0, 0.0, 2.0), hi=(20.0, 20.0, 2.0), cells=(40, 40, 1))
    else:
        s = make_scenario(n_agents=4)
    for seed in range(3):
        plan = wandering_plan(s, seed)
        ins = make_inspection(s, plan, slabs=5) if seed == 0 else None
        out = tmp_path / f"p{seed}.png"
        summary = picture(s, plan, out, inspection=ins)
        when, best = brute_force_densest(plan)
        assert summary.path == out
        assert summary.densest_time == pytest.approx(when)
        assert summary.min_separation == pytest.approx(best)
        size, w, h = png_size(out)
        assert (w, h) == ((1430, 715) if planar else (1430, 825))  # figsize * dpi
        assert 30_000 < size < 5_000_000
    assert not list(tmp_path.glob(".*part"))


def test_picture_of_a_single_agent_has_no_densest_time(tmp_path):
    s = make_scenario(n_agents=1)
    summary = picture(s, make_plan(s), tmp_path / "one.png")
    assert summary.densest_time is None and summary.min_separation is None
    assert png_size(tmp_path / "one.png")[0] > 10_000
