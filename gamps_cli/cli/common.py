"""Shared CLI plumbing: the global store options, error reporting, output formats."""

from __future__ import annotations

import functools
import json
import math
import sys
from dataclasses import dataclass
from enum import Enum
from typing import Any, Callable, Iterable

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from gamps_cli.errors import GampsError

# Off a terminal (pipes, files, CI logs) rich would cut tables to 80 columns.
out = Console(soft_wrap=True, width=None if sys.stdout.isatty() else 200)
err = Console(stderr=True, soft_wrap=True)


class Format(str, Enum):
    text = "text"
    json = "json"
    csv = "csv"


@dataclass
class Globals:
    db: str | None = None
    home: str | None = None
    experiments: str | None = None
    _store: Any = None

    def store(self):
        if self._store is None:
            from gamps_cli.store import Store

            self._store = Store.open(self.db, self.home)
        return self._store


def globals_of(ctx: typer.Context) -> Globals:
    obj = ctx.find_root().obj
    if not isinstance(obj, Globals):
        obj = Globals()
        ctx.find_root().obj = obj
    return obj


def handle_errors(fn: Callable) -> Callable:
    """Turn library errors into a one-line message on stderr and a non-zero exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except GampsError as e:
            err.print(f"error: {e}", markup=False, highlight=False)
            raise typer.Exit(e.exit_code) from None
        except KeyboardInterrupt:
            err.print("interrupted: what completed is stored; rerun with --resume to continue", markup=False)
            raise typer.Exit(130) from None

    return wrapper


def progress(description: str, total: int) -> Progress:
    """A rich progress bar on stderr (hidden when stderr is not a terminal)."""
    p = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                 console=err, transient=False, disable=not sys.stderr.isatty())
    p.add_task(description, total=total)
    return p


def emit_rows(rows: list[dict[str, Any]], fmt: Format, title: str | None = None, columns: Iterable[str] | None = None) -> None:
    """Print rows as a rich table (text), JSON or CSV on stdout."""
    cols = list(columns) if columns else _columns(rows)
    if fmt is Format.json:
        sys.stdout.write(to_strict_json(rows) + "\n")
    elif fmt is Format.csv:
        import csv

        w = csv.DictWriter(sys.stdout, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    else:
        t = Table(title=title)
        for c in cols:
            t.add_column(c)
        for r in rows:
            t.add_row(*[_cell(r.get(c)) for c in cols])
        out.print(t)


def _columns(rows: list[dict[str, Any]]) -> list[str]:
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    return cols


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return str(v)


def to_strict_json(obj: Any) -> str:
    """Strict JSON: NaN becomes null and an infinity the string "inf" / "-inf" (strict
    parsers reject the NaN/Infinity tokens)."""
    return json.dumps(_finite(obj), indent=2, default=_json_default, allow_nan=False)


def _finite(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    if hasattr(v, "item") and not isinstance(v, (str, bytes)):
        try:
            v = v.item()
        except (ValueError, TypeError):
            return v
    if isinstance(v, float) and math.isnan(v):
        return None
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return v


def _json_default(v: Any):
    if hasattr(v, "item"):
        return v.item()
    return str(v)
