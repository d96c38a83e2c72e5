"""`gamps ls`: what the store holds."""

from __future__ import annotations

from enum import Enum
from typing import Annotated

import typer

from gamps_cli.cli.common import Format, emit_rows, globals_of, handle_errors


class What(str, Enum):
    datasets = "datasets"
    models = "models"
    evaluations = "evaluations"
    runs = "runs"


@handle_errors
def ls(
    ctx: typer.Context,
    what: Annotated[What, typer.Argument(help="datasets, models, evaluations or runs.")] = What.datasets,
    fmt: Annotated[Format, typer.Option("--format", help="Output: text table, json or csv.")] = Format.text,
) -> None:
    """List the store's datasets, models, evaluations or runs.

    Reads: the database. Writes: nothing. Prints: one row per item with its id and settings.

    Example: gamps ls models --format json
    """
    store = globals_of(ctx).store()
    if what is What.datasets:
        rows = [{"id": r.id, "env": r.env_id, "role": r.role, "n_trajectories": r.n_trajectories,
                 "n_transitions": r.n_transitions, "seed": r.seed, "policy_seed": r.policy_seed,
                 "train_id": r.train_id, "path": r.path, "created_at": str(r.created_at)} for r in store.datasets(role=None)]
    elif what is What.models:
        rows = [{"id": r.id, "dataset_id": r.dataset_id, "env": r.env_id, "weighting": r.weighting, "q": r.q,
                 "fit_loss": r.fit_loss, "path": r.path, "created_at": str(r.created_at)} for r in store.models()]
    elif what is What.runs:
        rows = [{"id": r.id, "algo": r.algo, "env": r.env_id, "n_trajectories": r.config.get("n_trajectories"),
                 "iterations": r.config.get("iterations"), "seed": r.seed, "status": r.status, "reason": r.reason,
                 "iterations_done": r.iterations_done, "experiment": r.experiment, "code_version": r.code_version,
                 "created_at": str(r.created_at)} for r in store.runs()]
    else:
        df = store.evaluations_frame()
        rows = df.to_dict(orient="records") if not df.empty else []
    emit_rows(rows, fmt, title=what.value)
