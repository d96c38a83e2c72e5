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
