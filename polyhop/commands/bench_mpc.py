"""``polyhop bench mpc --out mpc.json``: MPC step and separating-line times, path quality.

Registered from :mod:`polyhop.commands.bench`. See :mod:`polyhop.tools.bench_mpc`.

Exit status: 0 the report was written (a case without a plan is reported in it); 2 ``--ticks``
below 20, a malformed ``--quality-seeds``, a bad ``--robot`` config, an ``--out`` that cannot
be written (each checked before the bench starts, the message printed), or bad arguments.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["register"]


def register(which: argparse._SubParsersAction) -> None:
    """Add ``mpc`` to the ``bench`` subcommands."""
    p = which.add_parser(
        "mpc",
        help="receding-horizon MPC on forest-500 (step time median/p99, "
        "separating lines alone, path-length reduction) and the "
        "boxes-50 quality figures",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("bench-mpc.json"))
    p.add_argument("--ticks", type=int, default=300, help="timed MPC steps (>= 20)")
    p.add_argument(
        "--quality-seeds",
        default="0,1,2,3,4",
        help="comma-separated seeds of the boxes-50 fields (empty: skip)",
    )
    p.add_argument("--robot", type=Path, default=None, help="robot config YAML")
    p.set_defaults(func=run)


def _seeds(text: str) -> list[int]:
    """``--quality-seeds``: comma-separated integers >= 0 (empty: none).

    Raises:
        ValueError: anything else (the message names the option).
    """
    seeds = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        try:
            seed = int(item)
        except ValueError:
            seed = -1
        if seed < 0:
            raise ValueError(
                f"--quality-seeds must be comma-separated integers >= 0, got "
                f"{text!r}" + (f" ({item!r})" if item != text.strip() else "")
            )
        seeds.append(seed)
    return seeds


def run(args: argparse.Namespace) -> int:
    from polyhop.commands.bench import error, write_report
    from polyhop.commands.common import output_problem
    from polyhop.config import ConfigError
    from polyhop.robot import load_robot

    if args.ticks < 20:
        return error(
            "mpc", f"--ticks must be >= 20 (median and p99 need samples), got {args.ticks}"
        )
    try:
        seeds = _seeds(args.quality_seeds)
        robot = load_robot(args.robot)
    except ConfigError as e:
        return error("mpc", f"--robot: {e}")
    except ValueError as e:
        return error("mpc", str(e))
    why = output_problem(args.out, "--out")
    if why:
        return error("mpc", why)
    from polyhop.tools.bench_mpc import bench_mpc

    rep = bench_mpc(ticks=args.ticks, quality_seeds=seeds, robot=robot)
    if write_report("mpc", args.out, json.dumps(rep, indent=1) + "\n"):
        return 2
    f = rep["forest"]
    if "mpc_step" in f:
        s, ln, r = f["mpc_step"], f["separating_lines"], f["refine"]
        print(
            f"forest-500 (N={f['horizon_steps']}, {f['obstacles']} obstacles): MPC step median "
            f"{s['step']['median_ms']:.2f} ms, p99 {s['step']['p99_ms']:.2f} ms over "
            f"{s['ticks']} steps {s['statuses']}; separating lines median "
            f"{ln['median_ms']:.3f} ms, p99 {ln['p99_ms']:.3f} ms; path "
            f"{r['graph_length_m']:.2f} -> {r['refined_length_m']:.2f} m "
            f"(-{r['reduction_pct']:.1f} %)"
        )
    else:
        print(f"forest-500: no plan ({f.get('error', f['plan_status'])})")
    for row in rep["quality"]["seeds"]:
        if "refined_length_m" in row:
            print(
                f"boxes-50 seed {row['seed']}: graph {row['graph_length_m']:.2f} m -> refined "
                f"{row['refined_length_m']:.2f} m, {row['duration_s']:.1f} s "
                f"(time-scaled {row['time_scaled_duration_s']:.1f} s)"
            )
        else:
            print(f"boxes-50 seed {row['seed']}: {row['status']}")
    print(f"wrote {args.out}")
    return 0
