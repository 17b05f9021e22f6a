"""Safety over many random scenarios: every plan is either solved AND independently verified, or
infeasible with a stated reason. A plan reported solved that fails verification is a violation
(must be 0); an exception is an error (must be 0).

Cases: ``case(seed)`` draws a small planar scenario (``bench.scenarios.random_planar``: 4 m square,
d_c = 0.2 m, v in [0.5, 1] m/s, deadline 20 s) with 2-4 agents, 32, 48 or 64 cells per axis and
0-3 boxes, all from ``seed``. ``--kind mixed`` mixes in hovering UAVs, second goal candidates,
landing orders, later departures and leaving on arrival (``mixed_case``). ``--kind city`` draws
3D ones instead (``city_case``: a 500 x 500 x 100 m city of 2-8 towers on 32 x 32 x 8 or 48 x 48
x 12 cells, 2-6 UAVs at 8-15 m/s with the climb limit, separation 10 m; some depart later, leave
on arrival, hover (v_min = 0), declare a second goal candidate or get an emergency landing
order). Methods: decentralized with information updates every tenth of the
horizon, sequential, centralized. The planner's own status is judged (not ``cli.run_plan``'s, which
turns a failed verification into "infeasible"): the verifier (``taichi_porous.verify``) reads the
plan as JSON, as a user's tools would.

Timing: each method plans one warm-up case per grid shape first (JIT compile or offline-cache
load, reported as ``warmup_seconds``); ``median_seconds`` (wall) and ``median_cpu_seconds``
(process CPU, all threads: the figure that survives a shared machine) are over the timed cases,
planner only. ``--verbose`` prints one line per case with the process's peak RSS.

    python benchmarks/safety.py --count 200 [--kind planar|mixed|city] [--json] [--methods decentralized,sequential]

Exit status 1 if any violation, unexplained infeasibility or error occurred.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass
from importlib import import_module

import numpy as np

SHAPES = (32, 48, 64)
METHODS = ("decentralized", "sequential", "centralized")
UPDATE_FRACTION = 0.1  # decentralized: information updates every tenth of the horizon
KINDS = ("solved", "infeasible", "violation", "unexplained", "error")


def case(seed: int) -> dict:
    """A random small planar scenario (TOML-equivalent dict), deterministic in ``seed``."""
    from taichi_porous.bench.scenarios import random_planar

    rng = np.random.default_rng([seed, 0x5AFE])
    cells = int(rng.choice(SHAPES))
    doc = random_planar(int(rng.integers(2, 5)), seed=seed, cells=(cells, cells, 1), boxes=int(rng.integers(0, 4)))
    doc["name"] = f"safety-{seed}"
    return doc


CITY_SHAPES = ((32, 32, 8), (48, 48, 12))


def _mix_in(doc: dict, rng, hover: float, goals: float, landing: float, lead: float, within: float,
            decimals: int) -> None:
    """With these probabilities, one UAV of ``doc`` may hover (v_min = 0), the others know only two
    candidate goals of one, and one gets an emergency landing order at a time at least ``lead`` s
    into its flight and before its deadline (rounded to ``decimals``), to land within ``within`` s."""
    fleet = doc["agents"]
    n = len(fleet)
    if rng.random() < hover:
        fleet[int(rng.integers(n))]["v_min"] = 0.0  # a multicopter
    if rng.random() < goals:
        a, b = (int(i) for i in rng.choice(n, 2, replace=False))
        fleet[a]["goal_candidates"] = [fleet[a]["goal"], fleet[b]["goal"]]
    if rng.random() < landing:
        a = fleet[int(rng.integers(n))]
        at = float(np.round(rng.uniform(a.get("start_time", 0.0) + lead, a["arrival_time"] - lead), decimals))
        if at > a.get("start_time", 0.0):
            doc["events"] = [{"kind": "emergency_landing", "agent": a["id"], "at": at, "within": within}]


def city_case(seed: int) -> dict:
    """A random small 3D city scenario (TOML-equivalent dict), deterministic in ``seed``: departures,
    arrivals, hovering, unknown goals and landing orders mixed in (module docstring)."""
    from taichi_porous.bench.scenarios import random_city

    rng = np.random.default_rng([seed, 0xC17E])
    cells = CITY_SHAPES[int(rng.integers(len(CITY_SHAPES)))]
    agents = int(rng.integers(2, 7))
    doc = random_city(agents, seed=seed, cells=cells, size=(500.0, 500.0, 100.0), towers=int(rng.integers(2, 9)),
                      departure_window=float(rng.choice([0.0, 20.0])),
                      after_arrival=str(rng.choice(["hold", "remove"])))
    _mix_in(doc, rng, hover=0.3, goals=0.3, landing=0.2, lead=5.0, within=30.0, decimals=0)
    doc["name"] = f"safety-city-{seed}"
    return doc


def mixed_case(seed: int) -> dict:
    """``case(seed)`` with what the paper's crossings lack, deterministic in ``seed``: a hovering
    UAV, a second goal candidate, a landing order, later departures, leaving on arrival."""
    doc = case(seed)
    rng = np.random.default_rng([seed, 0x2D])
    _mix_in(doc, rng, hover=0.4, goals=0.4, landing=0.4, lead=1.0, within=5.0, decimals=1)
    if rng.random() < 0.5:
        doc["after_arrival"] = "remove"
    if rng.random() < 0.4:
        for a in doc["agents"][1:]:
            a["start_time"] = float(np.round(rng.uniform(0, 3), 1))
    doc["name"] = f"safety-mixed-{seed}"
    return doc


# --kind: (cases, what they are, the grid sizes warm_up compiles for)
CASES = {"planar": (case, "planar", SHAPES), "mixed": (mixed_case, "mixed planar", SHAPES),
         "city": (city_case, "3D city", tuple(c[0] for c in CITY_SHAPES))}
KIND = "planar"


def draw(seed: int) -> dict:
    return CASES[KIND][0](seed)


YIELD_TO = "priority"  # decentralized: whom an agent avoids (--yield-to)


def options(scenario, method: str):
    from taichi_porous.planning.single import PlannerOptions

    interval = UPDATE_FRACTION * scenario.horizon if method == "decentralized" else None
    return PlannerOptions(update_interval=interval, yield_to=YIELD_TO)


@dataclass(frozen=True)
class Outcome:
    """One (case, method): ``kind`` solved | infeasible | violation | unexplained | error."""

    seed: int
    method: str
    kind: str
    seconds: float
    cpu_seconds: float = 0.0
    detail: str = ""


def judge(scenario, plan_doc: dict, report) -> tuple[str, str]:
    """(kind, detail) of a planner's plan (as JSON) and its verification report."""
    if plan_doc["status"] == "solved":
        if report.ok:
            return "solved", ""
        bad = [c for c in report.checks if not c.ok]
        return "violation", "; ".join(f"{c.name}: worst {c.worst:.4g} vs {c.limit:.4g} ({c.detail})" for c in bad)
    ids = {a.id for a in scenario.agents} | {"*"}
    failures = plan_doc.get("failures") or []
    explained = [f for f in failures if f.get("agent") in ids and str(f.get("reason") or "").strip()]
    if plan_doc["status"] == "infeasible" and failures and len(explained) == len(failures):
        return "infeasible", "; ".join(f"{f['agent']}: {f['reason']}" for f in failures)
    return "unexplained", f"status {plan_doc['status']!r}, failures {failures!r}"


def run_case(seed: int, method: str, doc: dict | None = None) -> Outcome:
    """Plan case ``seed`` (or ``doc``) with ``method`` and judge it; exceptions become errors."""
    from taichi_porous import scenario as scenario_mod
    from taichi_porous import verify

    s = scenario_mod.from_dict(doc or draw(seed))
    planner = import_module(f"taichi_porous.planning.{method}").plan
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        result = planner(s, options(s, method))
    except Exception as e:  # noqa: BLE001 - any exception is the finding
        return Outcome(seed, method, "error", time.perf_counter() - t0, time.process_time() - c0,
                       f"{type(e).__name__}: {e}"[:500])
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    plan_doc = json.loads(json.dumps(result.plan.to_dict()))
    try:
        report = verify.verify(s, plan_doc)
    except Exception as e:  # noqa: BLE001
        return Outcome(seed, method, "error", seconds, cpu, f"verify: {type(e).__name__}: {e}"[:500])
    kind, detail = judge(s, plan_doc, report)
    return Outcome(seed, method, kind, seconds, cpu, detail)


def warm_up(method: str) -> float:
    """Plan one case per grid shape (compile / cache load); returns the seconds taken."""
    t0 = time.perf_counter()
    for cells in CASES[KIND][2]:
        seed = next(s for s in range(10_000) if draw(s)["domain"]["cells"][0] == cells)
        run_case(-1, method, draw(seed))
    return time.perf_counter() - t0


def summary(outcomes: list[Outcome]) -> dict:
    n = max(len(outcomes), 1)
    count = {k: sum(o.kind == k for o in outcomes) for k in KINDS}
    timed = [o for o in outcomes if o.kind != "error"]
    return {"cases": len(outcomes),
            "solved_fraction": round(count["solved"] / n, 4),
            "infeasible_fraction": round(count["infeasible"] / n, 4),
            "violations": count["violation"], "unexplained": count["unexplained"], "errors": count["error"],
            "median_seconds": round(float(np.median([o.seconds for o in timed])), 4) if timed else None,
            "median_cpu_seconds": round(float(np.median([o.cpu_seconds for o in timed])), 4) if timed else None}


def _max_rss_mib() -> float:
    from taichi_porous.resources import peak_rss_bytes

    return peak_rss_bytes() / 2**20


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=200, help="random scenarios (seeds start..start+count-1)")
    ap.add_argument("--start", type=int, default=0, help="first seed")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--kind", default="planar", choices=list(CASES),
                    help="small planar crossings (the paper's setting), the same with hovering, unknown goals, "
                         "landing orders and departures mixed in, or small 3D cities")
    ap.add_argument("--yield-to", default="priority", choices=["priority", "all"],
                    help="decentralized: avoid higher-priority agents' prediction sets only, or all (paper)")
    ap.add_argument("--arch", default="cpu", choices=["auto", "cpu", "cuda", "vulkan"])
    ap.add_argument("--json", action="store_true", help="one JSON document on stdout")
    ap.add_argument("--verbose", action="store_true", help="one line per case on stderr (seed, kind, seconds, RSS)")
    args = ap.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    unknown = set(methods) - set(METHODS)
    if unknown or args.count < 1:
        ap.error(f"methods from {', '.join(METHODS)}; count >= 1")

    global YIELD_TO, KIND
    YIELD_TO, KIND = args.yield_to, args.kind
    from taichi_porous import runtime

    info = runtime.init(args.arch)
    seeds = range(args.start, args.start + args.count)
    result = {"arch": info.arch, "threads": info.threads, "kind": KIND, "seeds": [seeds.start, seeds.stop - 1],
              "yield_to": YIELD_TO, "methods": {}}
    bad = []
    for method in methods:
        warm = warm_up(method)
        outcomes = []
        for seed in seeds:
            o = run_case(seed, method)
            outcomes.append(o)
            if o.kind in ("violation", "unexplained", "error"):
                bad.append(o)
            if args.verbose:
                print(f"{method} seed {seed}: {o.kind} {o.seconds:.2f} s, max RSS {_max_rss_mib():.0f} MiB"
                      + (f": {o.detail[:300]}" if o.detail else ""), file=sys.stderr, flush=True)
            elif sys.stderr.isatty():
                print(f"\r{method}: {len(outcomes)}/{len(seeds)}", end="", file=sys.stderr, flush=True)
        if sys.stderr.isatty() and not args.verbose:
            print("\r" + " " * 40 + "\r", end="", file=sys.stderr)
        result["methods"][method] = {**summary(outcomes), "warmup_seconds": round(warm, 2)}
    result["problems"] = [asdict(o) for o in bad]
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"{len(seeds)} random {CASES[KIND][1]} scenarios "
              f"(seeds {seeds.start}..{seeds.stop - 1}), arch {info.arch}")
        print(f"{'method':<14}{'solved':>8}{'infeas.':>9}{'violat.':>9}{'unexpl.':>9}{'errors':>8}"
              f"{'median s':>10}{'cpu s':>8}{'warmup s':>10}")
        nan = float("nan")
        for m, r in result["methods"].items():
            print(f"{m:<14}{r['solved_fraction']:>8.1%}{r['infeasible_fraction']:>9.1%}{r['violations']:>9}"
                  f"{r['unexplained']:>9}{r['errors']:>8}{r['median_seconds'] or nan:>10.3f}"
                  f"{r['median_cpu_seconds'] or nan:>8.3f}{r['warmup_seconds']:>10.1f}")
        for o in bad:
            print(f"  {o.kind}: seed {o.seed} {o.method}: {o.detail}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
