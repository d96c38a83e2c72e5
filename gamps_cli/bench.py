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

TARGETS = {"table1_total_s": 15.0}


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
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    results: dict[str, Any] = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "code_version": code_version(), "packages": package_versions(), "targets": TARGETS,
    }
    results["table1"] = bench_table1()
    if not args.skip_cli:
        results["table1_cli"] = bench_table1_cli()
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
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"saved {out}")
    ok = t1["total_s"] < TARGETS["table1_total_s"]
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
