"""Plan files (JSON, ``taichi-porous/plan@1``; DESIGN section 3) and the CSV of trajectories.

A plan holds a common time base ``time`` (T,) in seconds and, per agent, ``positions`` (T, 3) in
metres with ``None`` rows where the agent is not in the airspace (before its start, or after
arrival when ``after_arrival = "remove"``).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import write_text

SCHEMA = "taichi-porous/plan@1"


@dataclass(frozen=True)
class AgentPlan:
    id: str
    positions: np.ndarray  # (T, 3) float64, NaN rows where absent
    arrived_at: float | None
    length: float


@dataclass(frozen=True)
class Plan:
    scenario: str
    method: str
    status: str  # "solved" | "infeasible"
    time: np.ndarray  # (T,)
    agents: tuple[AgentPlan, ...]
    failures: tuple[dict, ...] = ()
    metrics: dict = field(default_factory=dict)
    software: dict = field(default_factory=dict)

    def agent(self, agent_id: str) -> AgentPlan:
        return next(a for a in self.agents if a.id == agent_id)

    def to_dict(self) -> dict:
        def rows(p):  # one pass over the array for the finite test (a call per row took 8 s for 1000 agents)
            finite = np.isfinite(p).all(axis=1).tolist()
            return [[round(v, 9) for v in r] if f else None for r, f in zip(np.asarray(p, float).tolist(), finite)]

        return {
            "schema": SCHEMA,
            "scenario": self.scenario,
            "method": self.method,
            "status": self.status,
            "time": [round(float(t), 9) for t in self.time],
            "agents": [
                {"id": a.id, "positions": rows(a.positions),
                 "arrived_at": None if a.arrived_at is None else float(a.arrived_at),
                 "length": float(a.length)}
                for a in self.agents
            ],
            "failures": list(self.failures),
            "metrics": _jsonable(self.metrics),
            "software": self.software,
        }


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def write(plan: Plan, path) -> None:
    write_text(path, json.dumps(plan.to_dict(), separators=(",", ":")) + "\n")


def read(path) -> Plan:
    """Parse a plan file; malformed content raises InputError naming the key."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "<file>", str(path), "an existing plan file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, "<file>", type(e).__name__, "a JSON plan file") from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise InputError(path, "schema", doc.get("schema") if isinstance(doc, dict) else doc, repr(SCHEMA))
    try:
        time = np.asarray(doc["time"], float)
        agents = []
        for i, a in enumerate(doc["agents"]):
            rows = a["positions"]
            if len(rows) != len(time):
                raise InputError(path, f"agents[{i}].positions", f"{len(rows)} rows", f"{len(time)} rows (one per time)")
            pos = np.array([[np.nan] * 3 if r is None else r for r in rows], float).reshape(len(time), 3)
            agents.append(AgentPlan(str(a["id"]), pos, a.get("arrived_at"), float(a.get("length", 0.0))))
    except InputError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, "agents", str(e)[:60], "a list of agents with id and positions") from None
    return Plan(doc.get("scenario", ""), doc.get("method", ""), doc.get("status", ""), time, tuple(agents),
                tuple(doc.get("failures", ())), doc.get("metrics", {}), doc.get("software", {}))
