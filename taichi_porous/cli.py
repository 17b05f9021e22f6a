"""Command line: ``taichi-porous COMMAND``. Bad input exits 2 with one line; infeasible exits 3."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import click

from .errors import InfeasibleError, InputError, SolverError

ARCH = click.option("--arch", type=click.Choice(["auto", "cpu", "cuda", "vulkan"]), default=None,
                    help="Taichi backend (default: env TAICHI_POROUS_ARCH or auto = CUDA if present, else CPU).")
PRECISION = click.option("--precision", type=click.Choice(["f32", "f64"]), default=None, help="Float precision.")


def _init(arch=None, precision=None):
    from . import runtime

    return runtime.init(arch, precision)


def _err(msg: str) -> None:
    click.echo(f"error: {msg}", err=True)


class _Group(click.Group):
    """Turns known errors into one line and an exit code; never a traceback for bad input."""

    def invoke(self, ctx):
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


def _planner_options(seeds, update_interval, slack):
    from .planning.field import FieldOptions
    from .planning.single import PlannerOptions

    return PlannerOptions(field=FieldOptions(seeds=seeds), update_interval=update_interval, family_slack=slack)


def run_plan(s, method, options, progress=None):
    """Plan with ``method`` and verify; returns (Plan, verify Report)."""
    from dataclasses import replace

    from . import __version__, runtime, verify
    from .planning import decentralized

    planners = {"decentralized": decentralized.plan}
    try:
        from .planning import centralized, sequential  # noqa: F401

        planners.update(centralized=centralized.plan, sequential=sequential.plan)
    except ImportError:
        pass
    if method not in planners:
        raise InputError("<command line>", "--method", method, f"one of {', '.join(planners)}")
    t0 = time.perf_counter()
    result = planners[method](s, options, progress=progress)
    wall = time.perf_counter() - t0
    plan = result.plan
    report = verify.verify(s, json.loads(json.dumps(plan.to_dict())))
    metrics = dict(plan.metrics)
    metrics["wall_seconds"] = wall
    sep = next((c for c in report.checks if c.name == "separation"), None)
    if sep is not None:
        metrics["min_separation"] = sep.worst
    failures = list(plan.failures)
    status = plan.status
    if status == "solved" and not report.ok:
        bad = [c for c in report.checks if not c.ok]
        status = "infeasible"
        failures.append({"agent": "*", "reason": "plan failed independent verification: " +
                         "; ".join(f"{c.name} worst {c.worst:.4g} vs {c.limit:.4g} ({c.detail})" for c in bad)})
    import taichi

    info = runtime.ensure()
    software = {"taichi_porous": __version__, "taichi": ".".join(map(str, taichi.__version__)), "arch": info.arch}
    return replace(plan, status=status, failures=tuple(failures), metrics=metrics, software=software), report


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
@click.option("--family-slack", type=click.FloatRange(0, 10), default=0.25, show_default=True)
@click.option("--quiet", is_flag=True, help="No progress on stderr.")
@ARCH
@PRECISION
def plan(scenario_path, method, out, csv_path, update_interval, seeds, family_slack, quiet, arch, precision):
    """Plan all agents of a scenario, verify the plan, write it (exit 3 if infeasible)."""
    s = _load(scenario_path)
    _init(arch, precision)
    from .io import plan as plan_io

    progress = None if quiet else _progress()
    p, report = run_plan(s, method, _planner_options(seeds, update_interval, family_slack), progress)
    if progress:
        progress.done()
    plan_io.write(p, out)
    if csv_path:
        plan_io.write_csv(p, csv_path)
    click.echo(_summary(p, report))
    if p.status != "solved":
        sys.exit(3)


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
@click.option("--json", "as_json", is_flag=True)
@ARCH
def bench_solve(n, repeats, as_json, arch):
    """MGPCG on an n^3 kappa-contrast-1e4 problem vs scipy CG and pyamg; smoother bandwidth."""
    _init(arch)
    from .bench import solve

    r = solve.run(n=n, repeats=repeats)
    click.echo(json.dumps(r, indent=None if as_json else 2))


@bench.command(name="trace")
@click.option("--seeds", type=click.IntRange(1, 1 << 20), default=4096, show_default=True)
@click.option("--json", "as_json", is_flag=True)
@ARCH
def bench_trace(seeds, as_json, arch):
    """RK4 streamline tracing throughput vs a scipy solve_ivp loop."""
    _init(arch)
    from .bench import trace

    r = trace.run(seeds=seeds)
    click.echo(json.dumps(r, indent=None if as_json else 2))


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
    for method, interval in (("decentralized", None), ("decentralized", 2.0)):
        label = method if interval is None else f"{method} (updates every {interval:g} s)"
        p, report = run_plan(s, method, _planner_options(64, interval, 0.25), None)
        name = method if interval is None else f"{method}-updates"
        plan_io.write(p, out / f"{name}.json")
        click.echo(_summary(p, report).replace(f"[{method}]", f"[{label}]"))
        rows.append((label, p, report))
        code = code or (0 if p.status == "solved" else 3)
    click.echo(f"wrote {out}/")
    sys.exit(code)


if __name__ == "__main__":
    main()
