"""`gamps report`: tables and figures from the database."""

from __future__ import annotations

import json
import sys
from enum import Enum
from typing import Annotated, Optional

import typer
from rich.table import Table

from gamps_cli.cli.common import globals_of, handle_errors, out, to_strict_json
from gamps_cli.config import get_experiment
from gamps_cli.domains import get_domain
from gamps_cli.errors import NotFoundError
from gamps_cli.report.tables import METRIC_LABELS, fmt_ci, table1_frame, table1_wide

app = typer.Typer(help="Tables and figures from the results database.", no_args_is_help=True)


class TableFormat(str, Enum):
    text = "text"
    csv = "csv"
    json = "json"
    markdown = "markdown"


@app.command("table1")
@handle_errors
def table1(
    ctx: typer.Context,
    n: Annotated[Optional[int], typer.Option("--n", help="Only datasets of this size.")] = None,
    experiment: Annotated[Optional[str], typer.Option("--experiment", "-e", help="Only the runs of this experiments.toml entry (its n, policy seed and seeds).")] = None,
    fmt: Annotated[TableFormat, typer.Option("--format", help="text (rich table), csv, json or markdown.")] = TableFormat.text,
) -> None:
    """Table 1: accuracy, Q MSE and gradient cosine of ML vs GAMPS models (mean ± 95% CI).

    Reads: the gridworld evaluations in the store (`gamps evaluate-gradient`). Writes:
    nothing. Prints: one row per method (and dataset size / q), with the paper's values
    beside; csv/json give one row per (method, metric) with mean, ci95, runs, paper values.

    Example: gamps report table1 --format markdown
    """
    g = globals_of(ctx)
    exp = get_experiment(experiment, g.experiments) if experiment else None
    store = g.store()
    evals = store.evaluations_frame()
    env_id = get_domain("gridworld").env_id
    if not evals.empty:
        evals = evals[evals["env_id"] == env_id]
        if n is not None:
            evals = evals[evals["n_trajectories"] == n]
        if exp is not None:
            evals = evals[(evals["n_trajectories"] == exp.n_trajectories) & (evals["policy_seed"] == exp.policy_seed)
                          & (evals["seed"] < exp.runs) & (evals["q"] == exp.q)]
    if evals.empty:
        raise NotFoundError("no gridworld evaluations in the store" + (f" with n = {n}" if n else "")
                            + ": run collect, fit-model and evaluate-gradient first")
    long = table1_frame(evals)
    if fmt is TableFormat.csv:
        long.to_csv(sys.stdout, index=False)
    elif fmt is TableFormat.json:
        sys.stdout.write(to_strict_json(long.to_dict(orient="records")) + "\n")
    else:
        wide = table1_wide(long)
        if fmt is TableFormat.markdown:
            sys.stdout.write(wide.to_markdown(index=False) if _has_tabulate() else _markdown(wide))
            sys.stdout.write("\n")
        else:
            t = Table(title="Table 1 — two-areas gridworld (mean ± 95% CI over runs)")
            for c in ("method", "N", "q", "metric", "measured", "paper", "runs"):
                t.add_column(c, justify="right" if c in ("N", "q", "runs") else "left")
            for _, r in long.iterrows():
                t.add_row(r["method"], str(r["n_trajectories"]), f"{r['q']:g}", METRIC_LABELS[r["metric"]],
                          fmt_ci(r["mean"], r["ci95"]), fmt_ci(r["paper_mean"], r["paper_ci95"]), str(r["runs"]))
            out.print(t)


def _has_tabulate() -> bool:
    try:
        import tabulate  # noqa: F401
    except ImportError:
        return False
    return True


def _markdown(df) -> str:
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(str(v) for v in r.tolist()) + " |")
    return "\n".join(lines)


@app.command("curves")
@handle_errors
def curves_cmd(
    ctx: typer.Context,
    experiment: Annotated[Optional[str], typer.Option("--experiment", "-e", help="Experiment whose (config, seed) grid to draw (default: the file's default).")] = None,
    out_dir: Annotated[str, typer.Option("--out", help="Directory for the PNG and CSV files.")] = "figures",
    algo: Annotated[Optional[str], typer.Option("--algo", "-a", help="Only this algorithm (as for `gamps train`).")] = None,
    n_trajectories: Annotated[Optional[int], typer.Option("--n-trajectories", "-n", help="Only this dataset size (as for `gamps train`).")] = None,
    iterations: Annotated[Optional[int], typer.Option("--iterations", "-k", help="Runs of this many iterations (as for `gamps train`).")] = None,
    seeds: Annotated[Optional[int], typer.Option("--seeds", help="Seeds 0..K-1 (as for `gamps train`).")] = None,
    fmt: Annotated[TableFormat, typer.Option("--format", help="Also print the curves: text (a summary), csv or json.")] = TableFormat.text,
) -> None:
    """Learning curves (Figure 2 / 3): mean ± std return per iteration, one panel per N.

    Reads: the runs of the experiment's (config, seed) grid in the store (whatever
    experiment they were run under). Writes: OUT/<experiment>.png and OUT/<experiment>.csv
    (n_trajectories, algo, k, mean, std, runs). Prints: the files written and the final
    mean return per (N, algo).

    Example: gamps report curves --experiment figure2 --out figures
    """
    from pathlib import Path

    from gamps_cli.cli.common import out as console
    from gamps_cli.cli.train import experiment_specs
    from gamps_cli.report.figures import curves, plot_curves

    g = globals_of(ctx)
    exp = get_experiment(experiment, g.experiments)
    store = g.store()
    specs = experiment_specs(exp, algo=algo, n=n_trajectories, iterations=iterations, seeds=seeds)
    ids = [r.id for sp in specs for r in store.find_runs(sp.cfg.hash(), sp.seed)[-1:] if r.status == "finished"]
    if not ids:
        raise NotFoundError(f"no finished runs of experiment {exp.name!r} in the store: run `gamps train --experiment {exp.name}` first")
    agg = curves(store.iterations_frame(ids))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png, csv = out / f"{exp.name}.png", out / f"{exp.name}.csv"
    fig = plot_curves(agg, title=exp.name)
    _save_atomic(lambda p: fig.savefig(p, dpi=120), png)
    _save_atomic(lambda p: agg.to_csv(p, index=False), csv)
    if fmt is TableFormat.csv:
        agg.to_csv(sys.stdout, index=False)
    elif fmt is TableFormat.json:
        sys.stdout.write(to_strict_json(agg.to_dict(orient="records")) + "\n")
    else:
        last = agg.sort_values("k").groupby(["n_trajectories", "algo"]).tail(1)
        t = Table(title=f"{exp.name}: return at the last iteration (mean ± std)")
        for c in ("N", "algo", "k", "return", "runs"):
            t.add_column(c)
        for _, r in last.sort_values(["n_trajectories", "algo"]).iterrows():
            t.add_row(str(r["n_trajectories"]), r["algo"], str(r["k"]), f"{r['mean']:.3f} ± {r['std']:.3f}", str(r["runs"]))
        console.print(t)
        console.print(f"wrote {png} and {csv}", highlight=False)


@app.command("weights")
@handle_errors
def weights_cmd(
    ctx: typer.Context,
    dataset: Annotated[Optional[int], typer.Option("--dataset", help="Gridworld training dataset id (default: the first with N = --n).")] = None,
    n: Annotated[int, typer.Option("--n", help="Dataset size when no id is given.")] = 1000,
    q: Annotated[str, typer.Option("--q", help="Score-norm order of the GAMPS weights.")] = "2",
    out_dir: Annotated[str, typer.Option("--out", help="Directory for the PNG and CSV files.")] = "figures",
) -> None:
    """Figure 1b/1c: empirical state-action distribution vs GAMPS weight mass per (s, a).

    Reads: a gridworld training dataset (weights at its behaviour policy). Writes:
    OUT/weights.png (heatmaps over the 25 states for the two most used upper-area
    actions) and OUT/weights.csv (state, row, col, action, ml, gamps). Prints: the files.

    Example: gamps report weights --n 1000 --out figures
    """
    from pathlib import Path

    from gamps_cli.cli.common import out as console
    from gamps_cli.domains import get_domain
    from gamps_cli.errors import MismatchError
    from gamps_cli.report.figures import plot_weights, top_upper_actions, weight_mass
    from gamps_cli.weighting import parse_q

    store = globals_of(ctx).store()
    domain = get_domain("gridworld")
    if dataset is not None:
        row = store.get_dataset(dataset)
        if row.env_id != domain.env_id:
            raise MismatchError(f"dataset {dataset} is of env {row.env_id}: the weight heatmaps are for {domain.env_id}")
    else:
        rows = [r for r in store.datasets(env_id=domain.env_id) if r.n_trajectories == n]
        if not rows:
            raise NotFoundError(f"no gridworld training dataset with N = {n}: run `gamps collect gridworld --n {n}` first")
        row = rows[0]
    batch = store.load_dataset(row)
    mass = weight_mass(domain.behaviour_policy(row.policy_seed), batch, domain.gamma, parse_q(q))
    fig = plot_weights(mass, top_upper_actions(mass))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png, csv = out / "weights.png", out / "weights.csv"
    _save_atomic(lambda p: fig.savefig(p, dpi=120), png)
    _save_atomic(lambda p: mass.to_csv(p, index=False), csv)
    console.print(f"dataset {row.id}: wrote {png} and {csv}", highlight=False)


def _save_atomic(write, path) -> None:
    """Write through a temporary file in the same directory, then rename."""
    import os
    from pathlib import Path

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
