"""``polyhop bench stack``: the running stack measured, every service a real process.

Two runs of ``polyhop up --mode sim --isolated`` (the launcher in this process), each with the
sim nudging one far-away obstacle before every obstacle publication (``sim.jitter_m``), so
that every obstacle message is a *change* that has to travel planner → mpc → control:

* ``forest-small`` (configs/scenarios, 5 obstacles): achieved rate and CPU of each service and
  the obstacle-change → new-reference-at-control latency (p50/p99, split into its stages);
* ``forest-500`` (the forest generator, 500 obstacles on 20 × 20 m, ``configs/planner/
  forest.yaml``): the same, plus the planner's cut + search time per replan with 500
  obstacles while the whole stack runs (replan Hz = 1000 / median ms over every replan,
  obstacle- or state-driven).

Targets (issue #5): latency p99 ≤ 20 ms; replan ≥ 200 Hz (cut + search) with 500 obstacles;
mpc ≥ 100 Hz; control 1 kHz. The report says which were met on this machine.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any, Optional

from polyhop.resources import shipped_config

__all__ = ["bench_stack", "TARGETS"]

log = logging.getLogger(__name__)

TARGETS = {"latency_p99_ms": 20.0, "replan_hz_500": 200.0, "mpc_hz": 100.0, "control_hz": 1000.0}


def _run(
    name: str,
    scenario: Path,
    run_dir: Path,
    duration_s: float,
    overrides: list[str],
    configs: dict[str, str],
) -> dict[str, Any]:
    import dataclasses
    import json

    from polyhop.deploy.graph import load_graph
    from polyhop.deploy.launcher import Launcher, LaunchOptions
    from polyhop.deploy.summary import summarize
    from polyhop.planning.scenario import load_scenario
    from polyhop.robot import load_robot

    graph = load_graph()
    services = dict(graph.services)
    for svc, path in configs.items():
        services[svc] = dataclasses.replace(
            services[svc], configs={**services[svc].configs, "sim": path}
        )
    graph = dataclasses.replace(graph, services=services)
    opts = LaunchOptions(
        mode="sim",
        scenario=scenario,
        run_dir=run_dir,
        duration_s=duration_s,
        overrides=overrides,
        quiet=True,
        isolated=True,
    )
    launcher = Launcher(graph, opts)
    log.info("bench stack: %s for %.0f s (run directory %s)", name, duration_s, run_dir)
    code = launcher.run()
    (run_dir / "launcher.json").write_text(json.dumps(launcher.report(), indent=1) + "\n")
    s = summarize(
        run_dir,
        scenario=load_scenario(scenario),
        robot=load_robot(),
        restarts=launcher.restarts,
        wall_s=launcher.wall_s,
    )
    metrics = {p.stem: json.loads(p.read_text()) for p in (run_dir / "metrics").glob("*.json")}
    planner = metrics.get("planner", {})
    cut_search = planner.get("cut_search_ms", {})
    p50 = cut_search.get("p50")
    return {
        "scenario": s["scenario"],
        "exit_code": code,
        "duration_s": duration_s,
        "obstacles": planner.get("obstacles"),
        "graph": planner.get("graph"),
        "rates_hz": {k: v["achieved_median"] for k, v in s["rates_hz"].items()},
        "rates_hz_p1": {k: v["achieved_p1"] for k, v in s["rates_hz"].items()},
        "target_hz": {k: v["target"] for k, v in s["rates_hz"].items()},
        "cpu_percent": s["cpu_percent"],
        "latency_obstacle_to_reference_ms": s["latency_obstacle_to_reference_ms"],
        "planner": {
            "replans": planner.get("replans"),
            "replan_ms": planner.get("replan_ms"),
            "cut_ms": planner.get("cut_ms"),
            "cut_search_ms": cut_search,
            "replan_hz_cut_search": (1000.0 / p50) if p50 else None,
            "change_stages_ms": planner.get("change_stages_ms"),
            "changes_planned": planner.get("changes_planned"),
            "cut_updates": {
                k.split(".", 1)[1]: v
                for k, v in planner.get("counters", {}).items()
                if k.startswith("cuts.")
            },
        },
        "mpc_solve_ms": metrics.get("mpc", {}).get("solve_ms"),
        "real_time_factor": s["real_time_factor"],
        "contacts": s["contacts"],
        "restarts": s["restarts"],
        "run_dir": str(run_dir),
    }


def bench_stack(
    out_dir: Path,
    *,
    duration_s: float = 30.0,
    runs: Optional[list[str]] = None,
    planner_rate_hz: Optional[float] = None,
) -> dict[str, Any]:
    """Run the stack benchmark; returns the report (see module docstring).

    Args:
        out_dir: where the run directories go (``<out_dir>/<run>``).
        duration_s: length of each run, wall-clock seconds.
        runs: subset of ``forest-small``, ``forest-500`` (default both).
        planner_rate_hz: cap on state-driven replans in the ``forest-500`` run (default: the
            service config's 10 Hz; a high cap keeps the planner busy, which measures its
            throughput but makes every obstacle change wait for the replan in progress).
    """
    from polyhop.planning.generators import forest
    from polyhop.planning.scenario import save_scenario
    from polyhop.tools.bench_planning import machine_info

    runs = runs or ["forest-small", "forest-500"]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {
        "machine": machine_info(),
        "targets": TARGETS,
        "runs": {},
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "load_average_before": list(os.getloadavg()),
    }
    jitter = ["sim.jitter_m=0.02"]
    if "forest-small" in runs:
        report["runs"]["forest-small"] = _run(
            "forest-small",
            shipped_config("scenarios", "forest-small.yaml"),
            out_dir / "forest-small",
            duration_s,
            jitter,
            {"planner": str(shipped_config("services", "planner-small.yaml"))},
        )
    if "forest-500" in runs:
        scenario = save_scenario(forest(500, seed=0), out_dir / "forest-500-s0.yaml")
        extra = [f"planner.rate_hz={planner_rate_hz:g}"] if planner_rate_hz else []
        report["runs"]["forest-500"] = _run(
            "forest-500",
            scenario,
            out_dir / "forest-500",
            duration_s,
            jitter + ["planner.planner_config=configs/planner/forest.yaml"] + extra,
            {},
        )
    report["load_average_after"] = list(os.getloadavg())  # other work on the machine shows here
    report["met"] = _targets_met(report)
    return report


def _targets_met(report: dict) -> dict[str, Optional[bool]]:
    met: dict[str, Optional[bool]] = {}
    lat = [
        r["latency_obstacle_to_reference_ms"]["p99"]
        for r in report["runs"].values()
        if r["latency_obstacle_to_reference_ms"]["p99"] is not None
    ]
    met["latency_p99_ms"] = (max(lat) <= TARGETS["latency_p99_ms"]) if lat else None
    big = report["runs"].get("forest-500")
    hz = big["planner"]["replan_hz_cut_search"] if big else None
    met["replan_hz_500"] = (hz >= TARGETS["replan_hz_500"]) if hz else None
    mpc = [r["rates_hz"].get("mpc") for r in report["runs"].values()]
    met["mpc_hz"] = (
        all(m is not None and m >= 0.95 * TARGETS["mpc_hz"] for m in mpc) if mpc else None
    )
    ctl = [r["rates_hz"].get("control") for r in report["runs"].values()]
    met["control_hz"] = (
        all(c is not None and c >= 0.95 * TARGETS["control_hz"] for c in ctl) if ctl else None
    )
    return met
