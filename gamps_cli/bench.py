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
           "gamps_iteration_minigolf_n50_ms": 50.0, "figure3_minigolf_grid_s": 180.0,
           "swimmer_iteration_s": 5.0, "swimmer_rollout_min_gflops": 25.0, "swimmer_peak_memory_gib": 4.0}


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


def bench_swimmer_iteration(n: int = 100, iterations: int = 3) -> dict[str, Any]:
    """GAMPS iterations on swimmer at N = ``n`` trajectories of H = 100 steps (SPEC §4:
    M = 20 rollouts of 25 steps): the loop of a run (``train.Loop``, one torch thread) on
    a dataset of the real env, phase by phase; the model fit's epochs and time per Adam
    step; the rollout phase's GFLOP/s (2 FLOP per multiply-add of the MLP) and where its
    time goes (estimated by timing each part on one chunk); the process's peak memory
    (``ru_maxrss``: imports, MuJoCo, the data and every iteration; run it in a fresh
    process for a clean figure, as ``main`` does). Iteration 0 fits from scratch, the next
    ones warm-start; the targets apply to the slowest iteration. ``cpu_s``: the process's
    CPU time per iteration (well below the wall time: other work took this core); ``load``:
    the 1-minute load average after it (above 1: other processes ran on the 2 cores, which
    slows this one down even at 100 % CPU, through the shared caches)."""
    import resource

    from gamps_cli.domains import data_rng
    from gamps_cli.domains import swimmer_model as sm
    from gamps_cli.train import Loop, make_config

    domain = get_domain("swimmer")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        batch, t_collect = _timed(lambda: domain.collect(domain.behaviour_policy(0), n, data_rng(0, "train")))
        loop = Loop(make_config("gamps", "swimmer", n, iterations + 1), batch, 0)
        st = loop.settings
        M, H = int(st["rollouts"]), int(st["rollout_horizon"])
        B = batch.n_transitions
        per_iter = []
        for _ in range(iterations):
            cpu0 = time.process_time()
            rec, _ = loop.step()
            per_iter.append({"phases_s": rec.times, "cpu_s": time.process_time() - cpu0, "load": os.getloadavg()[0],
                             "fit_epochs": rec.metrics.get("fit_iterations"),
                             "fit_stopped_early": rec.metrics.get("fit_converged"), "fit_loss": rec.fit_loss})
        model, policy = loop.model, loop.policy
        h = model.hidden
        macs = sm.IN_DIM * h + h * h + h * 2 * sm.OBS_DIM
        flops = 2.0 * macs * B * M * H
        steps = -(-B // model.batch_size)
        for it in per_iter:
            it["rollout_gflops"] = flops / it["phases_s"]["q"] / 1e9
            it["fit_us_per_step"] = 1e6 * it["phases_s"]["fit"] / (it["fit_epochs"] * steps)
        rollout = _swimmer_rollout_parts(policy, model, batch, M, H, macs)
    finally:
        torch.set_num_threads(threads)
    worst = max(per_iter, key=lambda it: it["phases_s"]["total"])
    return {"n_trajectories": n, "transitions": B, "rollouts": M, "rollout_horizon": H, "collect_s": t_collect,
            "fit_minibatches_per_epoch": steps,
            "iterations": per_iter, "slowest": worst, "rollout_mlp_macs_per_row": macs, "rollout_flop": flops,
            "rollout_parts_s": rollout, "min_rollout_gflops": min(it["rollout_gflops"] for it in per_iter),
            "peak_memory_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}


def _swimmer_rollout_parts(policy, model, batch, M: int, H: int, macs: int) -> dict[str, float]:
    """Where the rollout phase's time goes, each part timed alone at the rollouts' chunk
    size and scaled to the whole phase: the up-front draws, the model's ``sample_next``
    (and its MLP's matrix products alone), the policy's ``sample_with``, the reward."""
    from gamps_cli.domains import swimmer_model as sm

    B = batch.n_transitions
    c = max(1, sm.ROWS_PER_CHUNK // M)
    rows, chunks = c * M, -(-B // c)
    gen = torch.Generator().manual_seed(0)
    _, draws = _timed(lambda: sm.draw_swimmer_noise(model, B, M, H, gen))
    x = batch.obs_NT[batch.mask_NT][:c, None, :].expand(c, M, 10).contiguous()
    a = batch.act_NT[batch.mask_NT][:c, None, :].expand(c, M, 2).contiguous()
    nm, npol = model.noise(gen, (c, M)), torch.randn((c, M, 2), generator=gen, dtype=torch.float32)
    z = torch.randn(rows, model.hidden, dtype=torch.float32)
    W1o, _, b1, W2, b2, W3, b3, _, _ = model._fold()
    x32 = x.reshape(rows, 10).float()

    def per_phase(fn) -> float:
        fn()
        t0 = time.perf_counter()
        for _ in range(H):
            fn()  # results dropped at once, as in the rollouts (kept, they would cost page faults)
        return (time.perf_counter() - t0) * chunks

    parts = {"draws": draws,
             "model_sample_next": per_phase(lambda: model.sample_next(x, a, nm)),
             "model_matrix_products_only": per_phase(lambda: (torch.addmm(b1, x32, W1o), torch.addmm(b2, z, W2),
                                                              torch.addmm(b3, W3, z.t()))),
             "policy_sample_with": per_phase(lambda: policy.sample_with(x, npol)),
             "reward": per_phase(lambda: sm._reward(x, a, x))}
    parts["mlp_gflops_matrix_products_only"] = 2.0 * macs * rows * H * chunks / parts["model_matrix_products_only"] / 1e9
    return parts


def _swimmer_verdict(sw: dict[str, Any]) -> list[str]:
    """One line per missed swimmer target, naming the phase and why."""
    out, worst, parts = [], sw["slowest"], sw["rollout_parts_s"]
    ph = worst["phases_s"]
    share = worst["cpu_s"] / ph["total"]
    busy = (f" (the machine was busy: load average {worst['load']:.1f}, this process had {100 * share:.0f} % of a core)"
            if share < 0.9 or worst["load"] > 1.5 else "")
    if ph["total"] >= TARGETS["swimmer_iteration_s"]:
        top = max((k for k in ph if k != "total"), key=ph.get)
        why = (f"{worst['fit_epochs']} epochs (SPEC: up to 300, the loss still improving) x "
               f"{sw['fit_minibatches_per_epoch']} minibatches at {worst['fit_us_per_step']:.0f} us per Adam step "
               f"(a hand-written float32 step of ~35 small torch ops, about half of it dispatch overhead)"
               if top == "fit" else f"{ph[top]:.2f} s")
        out.append(f"swimmer iteration {ph['total']:.2f} s >= {TARGETS['swimmer_iteration_s']:.0f} s{busy}: "
                   f"the largest phase is {top}: {why}")
    if sw["min_rollout_gflops"] < TARGETS["swimmer_rollout_min_gflops"]:
        out.append(f"swimmer rollout phase (Q) {sw['min_rollout_gflops']:.1f} GFLOP/s < "
                   f"{TARGETS['swimmer_rollout_min_gflops']:.0f}{busy}: its MLP's products alone run at "
                   f"{parts['mlp_gflops_matrix_products_only']:.0f} GFLOP/s, but the phase also spends "
                   f"{parts['draws']:.2f} s on the up-front draws (torch's CPU normal generator, "
                   f"{sw['transitions'] * sw['rollouts'] * sw['rollout_horizon'] * 12 / 1e6:.0f}M normals), "
                   f"{parts['policy_sample_with']:.2f} s in the policy's sample_with (float64 elementwise "
                   f"product and sum of GaussianPolicy.mean) and "
                   f"{parts['model_sample_next'] - parts['model_matrix_products_only']:.2f} s in the model's "
                   f"elementwise work around its products")
    if sw["peak_memory_gib"] >= TARGETS["swimmer_peak_memory_gib"]:
        out.append(f"swimmer peak memory {sw['peak_memory_gib']:.2f} GiB >= {TARGETS['swimmer_peak_memory_gib']:.0f} GiB "
                   f"(the up-front rollout draws take {sw['transitions'] * sw['rollouts'] * sw['rollout_horizon'] * 48 / 2**30:.2f} GiB)")
    return out


def _swimmer_in_fresh_process() -> dict[str, Any]:
    """:func:`bench_swimmer_iteration` in a new interpreter, so that its peak memory is its own."""
    code = "import json, torch; torch.set_num_threads(1); from gamps_cli.bench import bench_swimmer_iteration as b; print(json.dumps(b()))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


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
    ap.add_argument("--swimmer", action=argparse.BooleanOptionalAction, default=None,
                    help="one swimmer GAMPS iteration at N = 100 (~20 s with data collection; default: on, off with --quick)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # as the CLI does (see gamps_cli.cli.common.torch_threads)
    results: dict[str, Any] = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "code_version": code_version(), "packages": package_versions(), "targets": TARGETS,
    }
    results["table1"] = bench_table1()
    if not args.skip_cli:
        results["table1_cli"] = bench_table1_cli()
    results["gamps_iteration"] = bench_gamps_iteration("gridworld", 1000)
    results["gamps_iteration_minigolf"] = bench_gamps_iteration("minigolf", 50)
    if args.swimmer if args.swimmer is not None else not args.quick:
        results["swimmer_iteration"] = _swimmer_in_fresh_process()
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
    if "swimmer_iteration" in results:
        sw = results["swimmer_iteration"]
        print(f"GAMPS iterations, swimmer N = {sw['n_trajectories']} x H = 100 ({sw['transitions']} transitions; "
              f"Q from M = {sw['rollouts']} x {sw['rollout_horizon']} steps), target < "
              f"{TARGETS['swimmer_iteration_s']:.0f} s, rollouts >= {TARGETS['swimmer_rollout_min_gflops']:.0f} GFLOP/s:")
        for k, r in enumerate(sw["iterations"]):
            print(f"  iteration {k}: {r['phases_s']['total']:.2f} s = fit {r['phases_s']['fit']:.2f} s "
                  f"({r['fit_epochs']} epochs, {r['fit_us_per_step']:.0f} us/step) + Q {r['phases_s']['q']:.2f} s "
                  f"({r['rollout_gflops']:.1f} GFLOP/s) + rest "
                  f"{r['phases_s']['total'] - r['phases_s']['fit'] - r['phases_s']['q']:.2f} s "
                  f"(of which real-env evaluation {r['phases_s']['evaluate']:.2f} s); CPU time "
                  f"{r['cpu_s']:.2f} s ({100 * r['cpu_s'] / r['phases_s']['total']:.0f} % of the wall time)")
        p = sw["rollout_parts_s"]
        print(f"  rollout phase, parts timed alone: draws {p['draws']:.2f} s, model {p['model_sample_next']:.2f} s "
              f"(products alone {p['model_matrix_products_only']:.2f} s, {p['mlp_gflops_matrix_products_only']:.0f} GFLOP/s), "
              f"policy {p['policy_sample_with']:.2f} s, reward {p['reward']:.2f} s")
        print(f"  peak memory of the process (target < {TARGETS['swimmer_peak_memory_gib']:.0f} GiB): "
              f"{sw['peak_memory_gib']:.2f} GiB")
        misses = _swimmer_verdict(sw)
        for line in misses:
            print(f"  MISSED: {line}")
        ok = ok and not misses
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
