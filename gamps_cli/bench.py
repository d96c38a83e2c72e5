"""Benchmarks (``make bench``): wall times of the paper's protocols on this machine.

Prints a table and saves the figures as JSON. Speed targets live here, never in unit
tests. Run: ``python -m gamps_cli.bench --out gamps-results/bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import torch

from gamps_cli import pipeline
from gamps_cli.config import get_experiment
from gamps_cli.domains import get_domain
from gamps_cli.report.tables import table1_frame
from gamps_cli.store import Store, code_version, package_versions

TARGETS = {"table1_total_s": 15.0, "gamps_iteration_gridworld_n1000_ms": 20.0, "figure2_grid_s": 300.0,
           "gamps_iteration_minigolf_n50_ms": 50.0, "figure3_minigolf_grid_s": 180.0}


def _timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def bench_table1() -> dict[str, Any]:
    """The full Table 1 protocol (experiment ``table1``) in process, on a fresh store."""
    exp = get_experiment("table1")
    domain = get_domain(exp.env)
    with tempfile.TemporaryDirectory() as home:
        store = Store.open(f"sqlite:///{home}/gamps.db", home)
        stages: dict[str, float] = {}
        t_all = time.perf_counter()
        _, stages["collect"] = _timed(lambda: pipeline.collect(
            store, domain, n=exp.n_trajectories, seeds=range(exp.runs), n_validation=exp.n_validation,
            policy_seed=exp.policy_seed))
        rows = store.datasets(role="train")
        for w in exp.weightings:
            _, stages[f"fit_{w}"] = _timed(lambda: pipeline.fit_models(store, rows, weighting=w, q=exp.q))
        _, stages["evaluate"] = _timed(lambda: pipeline.evaluate_models(store, store.models()))
        df, stages["report"] = _timed(lambda: table1_frame(store.evaluations_frame()))
        total = time.perf_counter() - t_all
    cos = df[df.metric == "cosine_oracle"].set_index("method")["mean"].to_dict()
    return {"runs": exp.runs, "n_trajectories": exp.n_trajectories, "n_validation": exp.n_validation,
            "stages_s": stages, "total_s": total, "cosine_oracle": cos}


def bench_gamps_iteration(env: str = "gridworld", n: int = 1000, iterations: int = 30) -> dict[str, Any]:
    """Wall time of one GAMPS iteration (one torch thread, as in runs)."""
    import statistics

    from gamps_cli.domains import data_rng
    from gamps_cli.train import Loop, make_config

    domain = get_domain(env)
    batch = domain.collect(domain.behaviour_policy(0), n, data_rng(0, "train"))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        loop = Loop(make_config("gamps", env, n, iterations), batch, 0)
        loop.step()  # warm-up (imports, allocator)
        times, phases = [], {}
        for _ in range(iterations - 1):
            rec, _ = loop.step()
            times.append(rec.times["total"])
            for k, v in rec.times.items():
                phases.setdefault(k, []).append(v)
    finally:
        torch.set_num_threads(threads)
    return {"env": env, "n_trajectories": n, "median_ms": 1e3 * statistics.median(times), "max_ms": 1e3 * max(times),
            "phases_median_ms": {k: 1e3 * statistics.median(v) for k, v in phases.items()}}


def bench_grid(name: str = "figure2", workers: int = 2) -> dict[str, Any]:
    """A whole experiment grid (e.g. figure2: 4 algorithms x 4 sizes x 20 seeds x 30
    iterations) on a fresh store, data collection included."""
    from gamps_cli.cli.train import experiment_specs
    from gamps_cli.runner import execute, plan

    exp = get_experiment(name)
    specs = experiment_specs(exp)
    with tempfile.TemporaryDirectory() as home:
        store = Store.open(f"sqlite:///{home}/gamps.db", home)
        t0 = time.perf_counter()
        jobs, _ = plan(store, specs)
        t_plan = time.perf_counter() - t0
        execute(store, jobs, workers=workers)
        total = time.perf_counter() - t0
        per_algo = store.iterations_frame().groupby(["algo", "n_trajectories"])["time_total"].sum().to_dict()
    return {"runs": len(specs), "workers": workers, "total_s": total, "plan_and_collect_s": t_plan,
            "compute_s_by_algo_and_n": {f"{a}/N={n}": v for (a, n), v in per_algo.items()}}


def bench_table1_cli() -> dict[str, Any]:
    """The same protocol through the `gamps` command line (process start-up included)."""
    exe = [sys.executable, "-m", "gamps_cli"]
    cmds = {
        "collect": ["collect", "--experiment", "table1"],
        "fit-model ml": ["fit-model", "--experiment", "table1", "--weighting", "ml"],
        "fit-model gamps": ["fit-model", "--experiment", "table1", "--weighting", "gamps"],
        "evaluate-gradient": ["evaluate-gradient", "--experiment", "table1"],
        "report table1": ["report", "table1", "--experiment", "table1", "--format", "csv"],
    }
    times = {}
    with tempfile.TemporaryDirectory() as home:
        env = {**os.environ, "GAMPS_HOME": home}
        env.pop("GAMPS_DB", None)
        t_all = time.perf_counter()
        for name, c in cmds.items():
            t0 = time.perf_counter()
            subprocess.run(exe + c, env=env, check=True, capture_output=True)
            times[name] = time.perf_counter() - t0
        total = time.perf_counter() - t_all
    return {"commands_s": times, "total_s": total}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="gamps-results/bench.json", help="where to save the JSON figures")
    ap.add_argument("--skip-cli", action="store_true", help="skip the command-line timing")
    ap.add_argument("--quick", action="store_true", help="skip the long grids (figure2)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # as the CLI does (see gamps_cli.cli._set_threads)
    results: dict[str, Any] = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "code_version": code_version(), "packages": package_versions(), "targets": TARGETS,
    }
    results["table1"] = bench_table1()
    if not args.skip_cli:
        results["table1_cli"] = bench_table1_cli()
    results["gamps_iteration"] = bench_gamps_iteration("gridworld", 1000)
    results["gamps_iteration_minigolf"] = bench_gamps_iteration("minigolf", 50)
    if not args.quick:
        results["figure2"] = bench_grid("figure2")
        results["figure3_minigolf"] = bench_grid("figure3-minigolf")
    t1 = results["table1"]
    print(f"Table 1 protocol ({t1['runs']} runs x {t1['n_trajectories']}+{t1['n_validation']} trajectories, in process): "
          f"{t1['total_s']:.2f} s (target < {TARGETS['table1_total_s']:.0f} s)")
    for k, v in t1["stages_s"].items():
        print(f"  {k:<12} {v:7.3f} s")
    if "table1_cli" in results:
        c = results["table1_cli"]
        print(f"Table 1 through the CLI (5 commands, process start-up included): {c['total_s']:.2f} s")
        for k, v in c["commands_s"].items():
            print(f"  {k:<20} {v:7.3f} s")
    it = results["gamps_iteration"]
    print(f"One GAMPS iteration, gridworld N = {it['n_trajectories']}: median {it['median_ms']:.1f} ms "
          f"(target < {TARGETS['gamps_iteration_gridworld_n1000_ms']:.0f} ms); phases "
          + ", ".join(f"{k} {v:.1f}" for k, v in it["phases_median_ms"].items() if k != "total"))
    mg = results["gamps_iteration_minigolf"]
    print(f"One GAMPS iteration, minigolf N = {mg['n_trajectories']} (M = 10, H = 20): median {mg['median_ms']:.1f} ms "
          f"(target < {TARGETS['gamps_iteration_minigolf_n50_ms']:.0f} ms); phases "
          + ", ".join(f"{k} {v:.1f}" for k, v in mg["phases_median_ms"].items() if k != "total"))
    ok = (t1["total_s"] < TARGETS["table1_total_s"] and it["median_ms"] < TARGETS["gamps_iteration_gridworld_n1000_ms"]
          and mg["median_ms"] < TARGETS["gamps_iteration_minigolf_n50_ms"])
    if "figure2" in results:
        f2 = results["figure2"]
        print(f"figure2 grid ({f2['runs']} runs x 30 iterations, {f2['workers']} workers): {f2['total_s']:.1f} s "
              f"(target < {TARGETS['figure2_grid_s']:.0f} s)")
        f3 = results["figure3_minigolf"]
        print(f"figure3-minigolf grid ({f3['runs']} runs x 30 iterations, {f3['workers']} workers): {f3['total_s']:.1f} s "
              f"(target < {TARGETS['figure3_minigolf_grid_s']:.0f} s)")
        ok = ok and f2["total_s"] < TARGETS["figure2_grid_s"] and f3["total_s"] < TARGETS["figure3_minigolf_grid_s"]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"saved {out}")
    if not ok:
        print("a target was missed")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
