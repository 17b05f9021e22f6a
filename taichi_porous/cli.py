"""Command line: ``taichi-porous COMMAND``. Bad input exits 2 with one line; infeasible exits 3."""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import click

from .errors import InfeasibleError, InputError, SolverError

ARCH = click.option("--arch", type=click.Choice(["auto", "cpu", "cuda", "vulkan"]), default=None,
                    help="Taichi backend (default: env TAICHI_POROUS_ARCH or auto = CUDA if present, else CPU).")
PRECISION = click.option("--precision", type=click.Choice(["f32", "f64"]), default=None, help="Float precision.")
SLAB_SECONDS = click.option("--slab-seconds", type=click.FloatRange(min=0, min_open=True), default=None,
                            help="Length of the prediction sets' time slabs (default: 64 slabs over the horizon; "
                                 "one per time step for centralized and sequential; with updates, decentralized, "
                                 "at most 3 separations at v_max). Shorter slabs make the sets tighter (a slab's "
                                 "sweep is v_max x its length) at a cost in time and memory.")
ROUND_UPDATE = click.option("--round-update", type=click.Choice(["priority", "sequential", "batched", "simultaneous"]),
                            default=None,
                            help="Decentralized family rounds: each steered field sees the sets of the agents above "
                                 "it (priority: the default with --update-interval and --yield-to priority, else "
                                 "sequential), or every other set as replaced before it (sequential), or "
                                 "consecutive agents whose sets "
                                 "are apart are steered together (batched), or every field sees the previous "
                                 "round's (simultaneous); the last two run a round's fields in parallel on "
                                 "--engine processes or ray.")
ROUNDS = click.option("--rounds", type=click.IntRange(1, 20), default=3, show_default=True,
                      help="Decentralized family rounds per planning epoch: the first from the map alone, each "
                           "later one steers the fields by the others' prediction sets.")
STEER_WHEN = click.option("--steer-when", type=click.Choice(["blocked", "overlap"]), default="blocked",
                          show_default=True,
                          help="Decentralized priority rounds: steer an agent's field when no speed profile on its "
                               "family keeps out of the sets above it (blocked), or when its family meets them "
                               "where it can be (overlap).")
FIELD_COARSEN = click.option("--field-coarsen", type=click.IntRange(1, 8), default=1, show_default=True,
                             help="Solve each Darcy field on blocks of N cells per axis (the axes N divides): "
                                  "~N^3 x fewer unknowns; streamlines and paths still avoid the scenario grid's solid.")


def _init(arch=None, precision=None):
    from . import runtime

    return runtime.init(arch, precision)


def _err(msg: str) -> None:
    click.echo(f"error: {msg}", err=True)


def _json(obj, indent=None) -> str:
    """A command's ``--json`` output: numpy scalars and arrays as their Python values (a numpy
    integer in a bench row once crashed ``--json`` at the end of an hour-long run)."""
    def plain(o):
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(f"{type(o).__name__} is not JSON serializable")

    return json.dumps(obj, indent=indent, default=plain)


# click >= 8.2 raises it for a group called without a command (a UsageError that shows the help)
_NO_ARGS_IS_HELP = getattr(click.exceptions, "NoArgsIsHelpError", ())


class _Group(click.Group):
    """Turns known errors into one line and an exit code; never a traceback for bad input."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        """click's ``main``, except that a bad option or argument is one line (click prints its usage
        and a hint first), exit 2."""
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _NO_ARGS_IS_HELP as e:  # a bare group: its help, as click shows it
            e.show()
            sys.exit(e.exit_code)
        except click.UsageError as e:
            where = f" (see '{e.ctx.command_path} --help')" if e.ctx is not None else ""
            _err(f"<command line>: {e.format_message()}{where}")
            sys.exit(2)
        except click.ClickException as e:
            e.show()
            sys.exit(e.exit_code)
        except click.Abort:
            _err("aborted")
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)

    def invoke(self, ctx):
        from . import interrupt

        interrupt.install()
        try:
            return super().invoke(ctx)
        except InputError as e:
            _err(str(e))
            sys.exit(2)
        except InfeasibleError as e:
            _err(f"infeasible: {e}")
            sys.exit(3)
        except SolverError as e:
            _err(f"solver: {e}")
            sys.exit(4)
        except KeyboardInterrupt:
            _err("interrupted; no partial output was written")
            sys.exit(130)


@click.group(cls=_Group)
@click.version_option(package_name="taichi-porous")
def main():
    """Collision-free multi-UAV trajectories by Darcy flow through a porous medium."""


def _load(path, data_dir=None):
    from . import scenario

    return scenario.load(path, data_dir)


@main.command()
@click.argument("scenario_path", metavar="SCENARIO")
def check(scenario_path):
    """Validate a scenario file (no Taichi, nothing planned)."""
    s = _load(scenario_path)
    g = s.grid
    click.echo(f"{s.name}: {len(s.agents)} agents, {len(s.obstacles)} obstacles, grid {g.shape[0]}x{g.shape[1]}x{g.shape[2]} "
               f"({'planar' if s.planar else '3D'}), horizon {s.horizon:g} s")


def _counts(text: str, key: str = "--agents") -> list[int]:
    """'3,5,10' -> [3, 5, 10]; anything else is an InputError naming ``key``."""
    try:
        counts = [int(a) for a in text.split(",")]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        raise InputError("<command line>", key, text, "comma-separated integers >= 1")
    return counts


def _agent_or_fail(s, agent_id, path):
    try:
        return s.agent(agent_id)
    except KeyError:
        raise InputError(path, "--agent", agent_id, f"one of {', '.join(a.id for a in s.agents)}") from None


@main.command()
@click.argument("scenario_path", metavar="SCENARIO")
@click.option("--agent", "agent_id", required=True, help="Agent id.")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Output .npz.")
@click.option("--solver", type=click.Choice(["mgpcg", "mg", "sor", "jacobi"]), default="mgpcg")
@click.option("--tol", type=float, default=1e-6, show_default=True)
@click.option("--seeds", type=click.IntRange(1, 100000), default=64, show_default=True)
@ARCH
@PRECISION
def field(scenario_path, agent_id, out, solver, tol, seeds, arch, precision):
    """Solve one agent's Darcy field and trace its streamlines into an .npz."""
    import numpy as np

    s = _load(scenario_path)
    a = _agent_or_fail(s, agent_id, scenario_path)
    info = _init(arch, precision)
    from . import obstacles
    from .io.atomic import atomic_path
    from .planning.field import FieldOptions, solve_field

    grid = s.grid
    solid = obstacles.solid_mask(s, grid)
    t0 = time.perf_counter()
    f = solve_field(grid, solid, a.start, a.goal, max_length=a.v_max * (a.arrival_time - a.start_time),
                    options=FieldOptions(solver=solver, tol=tol, seeds=seeds))
    with atomic_path(out) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, u=f.u, kappa=f.kappa, solid=solid, dirichlet=f.dirichlet,
                                spacing=np.asarray(grid.spacing), origin=np.asarray(grid.lo),
                                streamlines=f.lines.points, streamline_status=f.lines.status,
                                residual_history=np.asarray(f.solve.residual_history))
    reached = int((f.lines.status == 1).sum())
    click.echo(f"{a.id}: {f.solve.method} {f.solve.iterations} iterations, relres {f.solve.relres:.2e}, "
               f"{f.solve.seconds:.3f} s; {reached}/{len(f.lines.status)} streamlines reached the goal; "
               f"arch {info.arch}; total {time.perf_counter() - t0:.2f} s -> {out}")


def _planner_options(seeds, update_interval, slack, inspect=False, yield_to="priority", surrogate=None,
                     field_coarsen=1, slab_count=None, round_update=None, rounds=3, steer_when="blocked"):
    from .planning.field import FieldOptions
    from .planning.single import PlannerOptions

    if round_update == "priority" and yield_to != "priority":
        raise InputError("<command line>", "--round-update", round_update,
                         "sequential, batched or simultaneous with --yield-to all (priority rounds steer by "
                         "the higher-priority agents' sets)")
    return PlannerOptions(field=FieldOptions(seeds=seeds, surrogate=surrogate, coarsen=field_coarsen),
                          update_interval=update_interval, slab_count=slab_count,
                          family_slack=slack, inspect=inspect, yield_to=yield_to, round_update=round_update,
                          rounds=rounds, priority_steer_when=steer_when)


def _slab_count(s, slab_seconds):
    """Slabs over ``s``'s horizon for ``--slab-seconds`` (None: the planner's default count)."""
    return int(math.ceil(s.horizon / slab_seconds - 1e-9)) if slab_seconds else None


def _check_basis(basis, path, s):
    """Exit 2 unless the surrogate ``basis`` (read from ``path``) lies on scenario ``s``'s grid."""
    if not basis.fits(s.grid):
        raise InputError(path, "shape", list(basis.shape),
                         f"a basis on the scenario's grid {list(s.grid.shape)} (same spacing and origin)")


def run_plan(s, method, options, progress=None, priority_order=None, engine=None):
    """Plan with ``method`` and verify; returns (Plan, verify Report, Inspection | None).
    ``engine`` (``engine.Local`` by default) computes the agents' families."""
    from dataclasses import replace
    from functools import partial

    from importlib import import_module

    from . import __version__, interrupt, runtime, verify

    planner = import_module(f"taichi_porous.planning.{method}").plan
    if method in ("sequential", "decentralized"):
        planner = partial(planner, order=priority_order)
    if engine is not None:
        planner = partial(planner, engine=engine)

    def say(msg):  # also where a swallowed Ctrl-C surfaces (interrupt.py)
        interrupt.check()
        if progress:
            progress(msg)

    t0 = time.perf_counter()
    result = planner(s, options, progress=say)
    wall = time.perf_counter() - t0
    interrupt.check()
    plan = result.plan
    report = verify.verify(s, json.loads(json.dumps(plan.to_dict())))
    metrics = dict(plan.metrics)
    metrics["wall_seconds"] = wall
    if engine is not None:
        metrics["engine"] = engine.describe()
    sep = next((c for c in report.checks if c.name == "separation"), None)
    if sep is not None:
        metrics["min_separation"] = sep.worst
    failures = list(plan.failures)
    status = plan.status
    # the MILP baseline has no turn-rate or v_min model: those checks are reported, not enforced
    unmodelled = set(metrics.get("milp", {}).get("unmodelled_checks", ())) if method == "milp" else set()
    bad = [c for c in report.checks if not c.ok and c.name not in unmodelled]
    if unmodelled:
        metrics["unmodelled_failed_checks"] = [c.name for c in report.checks if not c.ok and c.name in unmodelled]
    if status == "solved" and bad:
        status = "infeasible"
        failures.append({"agent": "*", "reason": "plan failed independent verification: " +
                         "; ".join(f"{c.name} worst {c.worst:.4g} vs {c.limit:.4g} ({c.detail})" for c in bad)})
    import taichi

    info = runtime.ensure()
    software = {"taichi_porous": __version__, "taichi": ".".join(map(str, taichi.__version__)), "arch": info.arch}
    return replace(plan, status=status, failures=tuple(failures), metrics=metrics, software=software), report, \
        result.inspection


def _summary(plan, report) -> str:
    m = plan.metrics
    solved = sum(a.arrived_at is not None for a in plan.agents)
    lines = [f"{plan.scenario} [{plan.method}]: {plan.status}; {solved}/{len(plan.agents)} agents arrived",
             f"  min separation {m.get('min_separation', float('nan')):.4f} m, total length {m['total_length']:.3f} m, "
             f"compute {m.get('wall_seconds', 0):.2f} s"]
    phases = m.get("phases", {})
    if phases:
        lines.append("  phases: " + ", ".join(f"{k} {v:.2f}s" for k, v in phases.items()))
    for f in plan.failures:
        lines.append(f"  failure: {f.get('agent')}: {f.get('reason')}")
    skipped = m.get("unmodelled_failed_checks")
    if skipped and not any(not c.ok and c.name not in skipped for c in report.checks):
        lines.append(f"  verify: ok except what this model does not have: {', '.join(skipped)}")
    else:
        lines.append(f"  verify: {'ok' if report.ok else 'FAILED'}")
    return "\n".join(lines)


@main.command()
@click.argument("scenario_path", metavar="SCENARIO")
@click.option("--method", default="decentralized", show_default=True,
              type=click.Choice(["decentralized", "centralized", "sequential", "milp"]))
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Plan JSON.")
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False), default=None, help="Also write trajectories CSV.")
@click.option("--update-interval", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Seconds between information updates (decentralized).")
@click.option("--seeds", type=click.IntRange(4, 100000), default=64, show_default=True)
@click.option("--family-slack", type=click.FloatRange(0, 10), default=0.1, show_default=True)
@click.option("--priority-order", default=None,
              help="Sequential, and decentralized with --yield-to priority: comma-separated agent ids, highest first.")
@click.option("--yield-to", type=click.Choice(["priority", "all"]), default="priority", show_default=True,
              help="Decentralized: avoid the prediction sets of higher-priority agents only, or of all (paper).")
@click.option("--rerun", "rrd_path", type=click.Path(dir_okay=False), default=None, help="Write a rerun recording.")
@click.option("--png", "png_path", type=click.Path(dir_okay=False), default=None, help="Write a PNG summary.")
@click.option("--data-dir", type=click.Path(file_okay=False, exists=True), default=None,
              help="Folder that mesh and map paths resolve in (default: the scenario's).")
@click.option("--max-memory", default=None, help="Memory budget, e.g. 8G (default: half of physical memory).")
@click.option("--surrogate", "basis_path", type=click.Path(dir_okay=False), default=None,
              help="POD basis (`surrogate build`): every Darcy solve starts from its reduced solution.")
@click.option("--engine", "engine_name", type=click.Choice(["local", "processes", "ray"]), default="local",
              show_default=True, help="Where the agents' fields run: this process, worker processes of this machine, "
              "or Ray workers (pip install taichi-porous[ray]).")
@click.option("--address", default=None, help="Ray cluster to join (auto, ray://HOST:10001); default: a local instance.")
@click.option("--workers", type=click.IntRange(1, 100000), default=None,
              help="Worker processes or Ray workers (default: one per CPU of the machine or cluster, one Taichi "
              "thread each).")
@FIELD_COARSEN
@SLAB_SECONDS
@ROUND_UPDATE
@ROUNDS
@STEER_WHEN
@click.option("--quiet", is_flag=True, help="No progress on stderr.")
@ARCH
@PRECISION
def plan(scenario_path, method, out, csv_path, update_interval, seeds, family_slack, priority_order, yield_to,
         rrd_path, png_path, data_dir, max_memory, basis_path, engine_name, address, workers, field_coarsen,
         slab_seconds, round_update, rounds, steer_when, quiet, arch, precision):
    """Plan all agents of a scenario, verify the plan, write it (exit 3 if infeasible)."""
    from . import resources

    s = _load(scenario_path, data_dir)
    budget = resources.parse_size(max_memory) if max_memory else None
    slab_count = _slab_count(s, slab_seconds)
    resources.check(s, _planner_options(seeds, update_interval, family_slack, slab_count=slab_count, rounds=rounds),
                    budget, method=method)
    _init(arch, precision)
    from .io import export
    from .io import plan as plan_io

    basis = None
    if basis_path:
        from . import surrogate

        basis = surrogate.load(basis_path)
        _check_basis(basis, basis_path, s)
        if field_coarsen > 1:
            raise InputError("<command line>", "--field-coarsen", field_coarsen,
                             "1 with --surrogate (a basis lives on the scenario grid)")
    progress = None if quiet else _progress()
    order = priority_order.split(",") if priority_order else None
    options = _planner_options(seeds, update_interval, family_slack, inspect=bool(rrd_path or png_path),
                               yield_to=yield_to, surrogate=basis, field_coarsen=field_coarsen,
                               slab_count=slab_count, round_update=round_update, rounds=rounds,
                               steer_when=steer_when)
    engine = _engine(engine_name, address, workers, method)
    try:
        p, report, inspection = run_plan(s, method, options, progress, order, engine)
    finally:
        if engine is not None:
            engine.close()
    if progress:
        progress.done()
    plan_io.write(p, out)
    if csv_path:
        export.write_csv(p, csv_path)
    _pictures(s, p, inspection, rrd_path, png_path)
    click.echo(_summary(p, report))
    if p.status != "solved":
        sys.exit(3)


def _engine(name, address, workers, method):
    """The engine of ``plan --engine``: None for local (each planner's in-process default; the MILP
    has none); exit 2 for Ray without Ray installed or with ``milp``."""
    from . import engine

    if name == "local":
        if address or workers:
            raise InputError("<command line>", "--address" if address else "--workers", address or workers,
                             "--engine ray" if address else "--engine processes or ray")
        return None
    if name == "processes" and address:
        raise InputError("<command line>", "--address", address, "--engine ray")
    if method == "milp":
        raise InputError("<command line>", "--engine", name, "local with --method milp (one MILP, no per-agent work)")
    try:
        return engine.engine_for(name, address, workers)
    except ImportError as exc:
        raise InputError("<command line>", "--engine", name, f"Ray installed ({exc})") from None


class _progress:
    """One overwritten status line on stderr (only when it is a terminal, else one line per phase)."""

    def __init__(self):
        self.tty = sys.stderr.isatty()
        self.last = ""

    def __call__(self, msg):
        if self.tty:
            click.echo("\r" + msg[:100].ljust(100), err=True, nl=False)
        elif msg.split(":")[0] != self.last:
            self.last = msg.split(":")[0]
            click.echo(msg.split(":")[0], err=True)

    def done(self):
        if self.tty:
            click.echo("\r" + " " * 100 + "\r", err=True, nl=False)


def _pictures(s, p, inspection, rrd_path=None, png_path=None):
    if rrd_path:
        from .viz import recording

        recording.record(s, p, inspection, path=rrd_path)
    if png_path:
        from .viz import picture

        picture.picture(s, p, png_path, inspection)


@main.command()
@click.argument("plan_path", metavar="PLAN")
@click.option("--scenario", "scenario_path", required=True, help="The plan's scenario file.")
@click.option("--rrd", type=click.Path(dir_okay=False), default=None, help="Recording to write (default PLAN.rrd).")
@click.option("--spawn", is_flag=True, help="Open the rerun viewer.")
def view(plan_path, scenario_path, rrd, spawn):
    """Write a rerun recording of a plan (or stream it to a spawned viewer)."""
    from .viz import recording

    out = recording.view(plan_path, scenario_path, rrd=rrd, spawn=spawn)
    if out:
        click.echo(f"wrote {out}")


@main.command(name="export")
@click.argument("plan_path", metavar="PLAN")
@click.option("--format", "fmt", type=click.Choice(["csv", "qgc-plan", "wpl"]), required=True)
@click.option("--out", required=True, type=click.Path(), help="File (with --agent) or folder.")
@click.option("--agent", default=None, help="One agent's mission only.")
@click.option("--scenario", "scenario_path", default=None, help="Scenario (for its geo_origin and geofence).")
@click.option("--geo-origin", default=None, help="lat,lon,alt of the local origin (deg, deg, m).")
@click.option("--tolerance", type=click.FloatRange(0, min_open=True), default=0.5, show_default=True,
              help="Waypoint thinning tolerance (m).")
def export_cmd(plan_path, fmt, out, agent, scenario_path, geo_origin, tolerance):
    """Export trajectories: CSV, QGroundControl .plan, or QGC WPL 110 waypoints."""
    from .io import export
    from .io import plan as plan_io

    p = plan_io.read(plan_path)
    s = _load(scenario_path) if scenario_path else None
    origin = None
    if geo_origin:
        try:
            origin = tuple(float(v) for v in geo_origin.split(","))
            assert len(origin) == 3
        except (ValueError, AssertionError):
            raise InputError("<command line>", "--geo-origin", geo_origin, "lat,lon,alt (three numbers)") from None
    for path in export.export(p, fmt, out, agent=agent, geo_origin=origin, tolerance=tolerance, scenario=s):
        click.echo(f"wrote {path}")


@main.command(name="verify")
@click.argument("scenario_path", metavar="SCENARIO")
@click.argument("plan_path", metavar="PLAN")
@click.option("--json", "as_json", is_flag=True)
def verify_cmd(scenario_path, plan_path, as_json):
    """Independently check a plan against its scenario (exit 0 only if every check holds)."""
    from . import verify

    sys.exit(verify.run_cli(scenario_path, plan_path, as_json))


@main.group()
def bench():
    """Benchmarks that print our figure next to a baseline measured in the same run."""


@bench.command(name="solve")
@click.option("--n", type=click.IntRange(8, 512), default=128, show_default=True)
@click.option("--repeats", type=click.IntRange(1, 50), default=5, show_default=True)
@click.option("--fused-n", type=click.IntRange(0, 128), default=40, show_default=True,
              help="Cells per axis of the fused-iteration MGPCG against the stepped one (0: skip).")
@click.option("--rows-problems", type=click.IntRange(0, 100), default=12, show_default=True,
              help="Agents of bench plan's city whose fields are solved with line relaxation and with the point smoother (0: skip).")
@click.option("--json", "as_json", is_flag=True)
@ARCH
def bench_solve(n, repeats, fused_n, rows_problems, as_json, arch):
    """MGPCG on an n^3 kappa-contrast-1e4 problem vs scipy CG and pyamg; smoother bandwidth; on a
    planning field's size, whole MGPCG iterations per launch vs a launch per step; on bench plan's
    city fields (flat cells), line relaxation vs the point smoother."""
    _init(arch)
    from .bench import solve

    r = solve.run(n=n, repeats=repeats, fused_n=fused_n or None, rows_problems=rows_problems)
    click.echo(_json(r, indent=None if as_json else 2))


@bench.command(name="trace")
@click.option("--seeds", type=click.IntRange(1, 1 << 20), default=4096, show_default=True)
@click.option("--json", "as_json", is_flag=True)
@ARCH
def bench_trace(seeds, as_json, arch):
    """RK4 streamline tracing throughput vs a scipy solve_ivp loop."""
    _init(arch)
    from .bench import trace

    r = trace.run(seeds=seeds)
    click.echo(_json(r, indent=None if as_json else 2))


@bench.command(name="smooth")
@click.option("--agents", type=click.IntRange(1, 1000), default=24, show_default=True,
              help="Record the smoothing calls of bench plan's city with this many UAVs.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--repeats", type=click.IntRange(1, 50), default=3, show_default=True)
@click.option("--json", "as_json", is_flag=True)
@ARCH
def bench_smooth(agents, seed, repeats, as_json, arch):
    """Candidate smoothing (Taichi) vs its numpy/scipy reference, on a plan's recorded calls."""
    _init(arch)
    from .bench import smooth

    r = smooth.run(agents=agents, seed=seed, repeats=repeats)
    click.echo(_json(r, indent=None if as_json else 2))


@bench.command(name="plan")
@click.option("--agents", default="10,100", show_default=True, help="Comma-separated agent counts.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--update-interval", type=click.FloatRange(min=0, min_open=True), default=None)
@click.option("--engines", default="local", show_default=True,
              help="Comma-separated: local, processes, ray. With two or more, each N runs with each, and the wall-time "
              "ratio to the first is printed.")
@click.option("--repeats", type=click.IntRange(1, 10), default=1, show_default=True,
              help="Plans per process; the last is reported, the first's wall time apart (first calls of Taichi).")
@FIELD_COARSEN
@ROUND_UPDATE
@ROUNDS
@click.option("--json", "as_json", is_flag=True)
@ARCH
def bench_plan(agents, seed, update_interval, engines, repeats, field_coarsen, round_update, rounds, as_json, arch):
    """Decentralized planning on a random 128x128x32 city: time per phase and peak memory per N."""
    from .bench import plan as bench_plan_mod

    _print_plan_rows(bench_plan_mod.run(_counts(agents), seed, update_interval, arch, engines=_engines(engines),
                                        repeats=repeats, field_coarsen=field_coarsen, round_update=round_update,
                                        rounds=rounds),
                     as_json)


@bench.command(name="scale")
@click.option("--agents", default="100,300,1000", show_default=True, help="Comma-separated agent counts.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--update-interval", type=click.FloatRange(min=0, min_open=True), default=30.0, show_default=True)
@click.option("--engines", default="local", show_default=True, help="Comma-separated: local, processes, ray (as bench plan).")
@FIELD_COARSEN
@SLAB_SECONDS
@ROUND_UPDATE
@ROUNDS
@click.option("--json", "as_json", is_flag=True)
@ARCH
def bench_scale(agents, seed, update_interval, engines, field_coarsen, slab_seconds, round_update, rounds, as_json,
                arch):
    """Decentralized planning with updates on a random 128x128x16 city of 2 km: time, memory, growth."""
    from .bench import plan as bench_plan_mod

    city = dict(bench_plan_mod.SCALE_CITY, slab_seconds=slab_seconds)
    _print_plan_rows(bench_plan_mod.run(_counts(agents), seed, update_interval, arch, city,
                                        _engines(engines), field_coarsen=field_coarsen, round_update=round_update,
                                        rounds=rounds),
                     as_json)


def _engines(text: str) -> tuple:
    from .engine import ENGINES, engine_for

    names = tuple(t.strip() for t in text.split(",") if t.strip())
    if not names or any(n not in ENGINES for n in names) or len(set(names)) != len(names):
        raise InputError("<command line>", "--engines", text, f"distinct names among {', '.join(ENGINES)}")
    for n in names:
        try:
            engine_for(n)
        except ImportError as exc:
            raise InputError("<command line>", "--engines", text, f"Ray installed ({exc})") from None
    return names


def _print_plan_rows(r: dict, as_json: bool) -> None:
    if as_json:
        click.echo(_json(r))
        return
    # peak MB: the driver's; workers MB: its workers' peaks added up
    click.echo(f"{'agents':>7} {'engine':>9} {'status':>10} {'arrived':>8} {'grounded':>8} {'wall s':>8} "
               f"{'first s':>8} {'peak MB':>8} {'workers MB':>10} {'solves':>7}  phases (s)")
    for row in r["rows"]:
        ph = ", ".join(f"{k} {v:.2f}" for k, v in row["phases"].items())
        first = f"{row['first_wall_seconds']:>8.2f}" if "first_wall_seconds" in row else f"{'-':>8}"
        click.echo(f"{row['agents']:>7} {row['engine']:>9} {row['status']:>10} {row['arrived']:>8} "
                   f"{row.get('grounded', '-'):>8} {row['wall_seconds']:>8.2f} {first} {row['peak_rss_mb']:>8.0f} "
                   f"{row.get('workers_peak_rss_mb', 0):>10.0f} {row.get('solves', '-'):>7}  {ph}")
    if "growth_exponent" in r:
        click.echo(f"growth exponent of wall time in N: {r['growth_exponent']:.2f}")
    for name, by_n in r.get("wall_ratio", {}).items():
        click.echo(f"wall time {name}: " + ", ".join(f"N={n} {v:.2f}" for n, v in by_n.items()))


@main.group(name="surrogate")
def surrogate_group():
    """Reduced-order (POD) warm start of the Darcy solves (paper section 5.3)."""


@surrogate_group.command(name="build")
@click.argument("scenario_paths", metavar="SCENARIOS...", nargs=-1, required=True)
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Basis (.npz).")
@click.option("--modes", type=click.IntRange(1, 512), default=32, show_default=True, help="At most this many modes.")
@ARCH
def surrogate_build(scenario_paths, out, modes, arch):
    """POD basis from every agent's field (from the map alone) of scenarios on one grid."""
    import numpy as np

    from . import surrogate
    from .io.atomic import write_bytes

    scenarios = [_load(p) for p in scenario_paths]
    first = scenarios[0].grid
    for p, s in zip(scenario_paths, scenarios):
        if not s.grid.same_cells(first):
            raise InputError(p, "domain", list(s.grid.shape), f"the grid of {scenario_paths[0]} ({list(first.shape)})")
    _init(arch)
    t0 = time.perf_counter()
    snaps, labels = [], []
    for s in scenarios:
        grid, u, lab = surrogate.snapshots(s)
        snaps.append(u)
        labels += lab
    u = np.concatenate(snaps)
    if len(u) < 2:
        raise InputError(scenario_paths[0], "agents", len(u), "at least 2 agents over all scenarios")
    basis = surrogate.build(u, grid, labels, max_modes=modes)
    write_bytes(out, basis.to_bytes())
    click.echo(f"{len(u)} snapshots -> {len(basis.modes)} modes carrying {basis.energy:.6f} of the variance; "
               f"{time.perf_counter() - t0:.1f} s -> {out}")


@surrogate_group.command(name="check")
@click.argument("basis_path", metavar="BASIS")
@click.argument("scenario_paths", metavar="SCENARIOS...", nargs=-1, required=True)
@click.option("--json", "as_json", is_flag=True)
@ARCH
def surrogate_check(basis_path, scenario_paths, as_json, arch):
    """MGPCG from zero vs from the reduced solution on scenarios (ideally not in the basis)."""
    import numpy as np

    from . import surrogate

    scenarios = [(p, _load(p)) for p in scenario_paths]
    basis = surrogate.load(basis_path)
    for p, s in scenarios:
        _check_basis(basis, basis_path, s)
    _init(arch)
    rows = []
    for p, s in scenarios:
        for row in surrogate.check(basis, s):
            row["scenario"] = p
            row["in_basis"] = f"{s.name}:{row['agent']}" in basis.sources
            rows.append(row)
    cold = np.array([r["cold_iterations"] for r in rows], float)
    warm = np.array([r["warm_iterations"] for r in rows], float)
    summary = {"modes": len(basis.modes), "problems": len(rows),
               "iterations_saved_fraction": float(1.0 - warm.sum() / max(cold.sum(), 1.0)),
               "median_cold_seconds": float(np.median([r["cold_seconds"] for r in rows])),
               "median_warm_seconds": float(np.median([r["warm_seconds"] for r in rows])),
               "median_guess_error": float(np.median([r["guess_error"] for r in rows])),
               "rows": rows}
    if as_json:
        click.echo(_json(summary))
        return
    for r in rows:
        click.echo(f"{r['scenario']}:{r['agent']}: iterations {r['cold_iterations']} -> {r['warm_iterations']}, "
                   f"{r['cold_seconds']:.3f} s -> {r['warm_seconds']:.3f} s (guess {r['guess_seconds']:.3f} s), "
                   f"guess error {r['guess_error']:.2e}{' (in the basis)' if r['in_basis'] else ''}")
    click.echo(f"{summary['problems']} solves, {summary['modes']} modes: {100 * summary['iterations_saved_fraction']:.0f} % "
               f"of the iterations saved; median {summary['median_cold_seconds']:.3f} s -> "
               f"{summary['median_warm_seconds']:.3f} s; median guess error {summary['median_guess_error']:.2e}")


@main.command(name="profile")
@click.argument("scenario_path", metavar="SCENARIO")
@click.option("--method", default="decentralized", show_default=True,
              type=click.Choice(["decentralized", "centralized", "sequential"]))
@click.option("--update-interval", type=click.FloatRange(min=0, min_open=True), default=None)
@click.option("--onboard", "onboard_agent", default=None, help="Replan this agent alone on one thread.")
@FIELD_COARSEN
@click.option("--json", "as_json", is_flag=True)
@ARCH
def profile_cmd(scenario_path, method, update_interval, onboard_agent, field_coarsen, as_json, arch):
    """A plan run with Taichi's kernel profiler and phase timers (compile time apart)."""
    from . import profiling

    s = _load(scenario_path)
    if onboard_agent:
        _agent_or_fail(s, onboard_agent, scenario_path)
    r = profiling.profile(s, method, _planner_options(64, update_interval, 0.1, field_coarsen=field_coarsen),
                          onboard_agent, arch=arch)
    click.echo(_json(r) if as_json else profiling.format_profile(r))


@main.group()
def reproduce():
    """The paper's experiments, our figures next to the paper's."""


@reproduce.command(name="table1")
@click.option("--agents", default="3,5,10", show_default=True)
@click.option("--trials", type=click.IntRange(1, 1000), default=25, show_default=True)
@click.option("--seed", type=int, default=0)
@click.option("--milp-time-limit", type=click.FloatRange(min=0, min_open=True), default=60.0, show_default=True,
              help="Seconds per MILP solve (HiGHS); a capped solve reports its gap.")
@click.option("--json", "as_json", is_flag=True)
@ARCH
def reproduce_table1(agents, trials, seed, milp_time_limit, as_json, arch):
    """Centralized PDE planner vs the MILP optimum (normalized cost, solve times)."""
    counts = _counts(agents)
    _init(arch)
    from . import reproduce as rep

    r = rep.table1(counts, trials, seed, milp_time_limit, progress=lambda m: click.echo(m, err=True))
    click.echo(_json(r) if as_json else rep.format_rows(
        r["rows"], ["agents", "trials", "both_solved", "normalized_cost", "milp_seconds", "pde_seconds", "paper"])
        + f"\nPDE faster than the MILP from N = {r['crossover_agents']} on (of the N run)")


@reproduce.command(name="table3")
@click.option("--json", "as_json", is_flag=True)
@ARCH
def reproduce_table3(as_json, arch):
    """Eight agents, decentralized with information updates every 1-4 s."""
    _init(arch)
    from . import reproduce as rep

    r = rep.table3()
    click.echo(_json(r) if as_json else rep.format_rows(
        r["rows"], ["update_interval", "status", "mission_time", "compute_seconds", "normalized_cost", "paper", "failure"]))


@reproduce.command(name="fig6")
@click.option("--json", "as_json", is_flag=True)
@ARCH
def reproduce_fig6(as_json, arch):
    """The three strategies on the three-agent case."""
    _init(arch)
    from . import reproduce as rep

    r = rep.fig6()
    click.echo(_json(r) if as_json else rep.format_rows(
        r["rows"], ["method", "update_interval", "status", "total_length", "min_separation", "densest_time",
                    "compute_seconds"]))


@main.command()
@click.option("--out-dir", type=click.Path(file_okay=False), default="taichi-porous-demo", show_default=True)
@ARCH
def demo(out_dir, arch):
    """Plan and verify the built-in three-agent scenario of the paper (section 6)."""
    from importlib import resources

    _init(arch)
    from .io import plan as plan_io

    path = Path(str(resources.files("taichi_porous") / "scenarios" / "paper-fig6.toml"))
    s = _load(path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    code = 0
    for method, interval in (("decentralized", 1.0), ("sequential", None), ("centralized", None)):
        label = method if interval is None else f"{method} (updates every {interval:g} s)"
        p, report, inspection = run_plan(s, method, _planner_options(64, interval, 0.1, inspect=True), None)
        name = method if interval is None else f"{method}-updates"
        plan_io.write(p, out / f"{name}.json")
        _pictures(s, p, inspection, out / f"{name}.rrd", out / f"{name}.png")
        click.echo(_summary(p, report).replace(f"[{method}]", f"[{label}]"))
        rows.append((label, p, report))
        code = code or (0 if p.status == "solved" else 3)
    click.echo(f"wrote {out}/")
    sys.exit(code)


if __name__ == "__main__":
    main()
