"""Experiment configs: frozen dataclasses loaded from ``experiments.toml``.

Lookup order for the file: an explicit path, ``GAMPS_EXPERIMENTS``, ``./experiments.toml``,
then the copy shipped beside the package (the repository's).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from gamps_cli.errors import ConfigError

PACKAGED = Path(__file__).resolve().parents[1] / "experiments.toml"


@dataclass(frozen=True, kw_only=True)
class Experiment:
    """One named experiment of ``experiments.toml``."""

    name: str
    """The table's name in the file."""
    env: str
    """Short env name or Gymnasium id (``gridworld``, ``minigolf``)."""
    description: str = ""
    """What the experiment reproduces."""
    runs: int = 10
    """Number of runs; run r uses data seed r."""
    n_trajectories: int = 1000
    """Training trajectories per dataset."""
    n_validation: int = 0
    """Held-out validation trajectories per run (0: none)."""
    policy_seed: int = 0
    """Seed of the behaviour policy's random part, shared by all runs."""
    q: float = 2.0
    """Order of the score norm in the gradient-aware weights."""
    weightings: tuple[str, ...] = ("ml", "gamps")
    """Model weightings compared by the experiment."""
    algos: tuple[str, ...] = ()
    """Training algorithms (``gamps train``)."""
    sizes: tuple[int, ...] = ()
    """Dataset sizes swept by a training grid (empty: ``n_trajectories`` only)."""
    iterations: int = 30
    """Policy-optimisation iterations."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Further settings a later stage reads (learning rates, rollouts, ...)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_FIELDS = {f.name: f for f in dataclasses.fields(Experiment)}
def _positive_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def _positive_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v > 0


EXTRA_CHECKS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "policy_lr": (_positive_number, "a positive finite number"),
    "model_lr": (_positive_number, "a positive finite number"),
    "baseline": (lambda v: v in ("none", "optimal"), '"none" or "optimal"'),
    "rollouts": (_positive_int, "a positive integer"),
    "rollout_horizon": (_positive_int, "a positive integer"),
    "eval_episodes": (_positive_int, "a positive integer"),
    "min_ess_ratio": (lambda v: _positive_number(v) and v <= 1, "a number in (0, 1]"),
    "model_fit": (lambda v: v in ("adam", "exact"), '"adam" (the paper\'s Adam fit) or "exact" (the argmax)'),
    "model_steps": (_positive_int, "a positive integer"),
    "record_bounds": (lambda v: isinstance(v, bool), "true or false"),
    "model_epochs": (_positive_int, "a positive integer"),
    "model_patience": (_positive_int, "a positive integer"),
    "model_batch": (_positive_int, "a positive integer"),
    "oracle_transitions": (_positive_int, "a positive integer"),
}
"""Settings kept in ``Experiment.extra`` (read by the stages that use them), each with its
check and what a valid value is."""
EXTRA_KEYS = frozenset(EXTRA_CHECKS)
_TYPES = {"runs": int, "n_trajectories": int, "n_validation": int, "policy_seed": int, "iterations": int}


def experiments_path(path: str | os.PathLike | None = None) -> Path:
    explicit = path or os.environ.get("GAMPS_EXPERIMENTS")
    if explicit:
        if not Path(explicit).is_file():
            raise ConfigError(f"experiments file {str(explicit)!r} does not exist: fix --experiments / GAMPS_EXPERIMENTS")
        return Path(explicit)
    for cand in ("experiments.toml", PACKAGED):
        if Path(cand).is_file():
            return Path(cand)
    raise ConfigError(f"no experiments.toml found (looked at {path or '.'} and {PACKAGED}): pass --experiments PATH")


def load_experiments(path: str | os.PathLike | None = None) -> tuple[dict[str, Experiment], str | None]:
    """All experiments of the file and the name of the default one."""
    p = experiments_path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p} is not valid TOML ({e}): fix the file") from None
    default = raw.pop("default", None)
    out: dict[str, Experiment] = {}
    for name, table in raw.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{p}: top-level key {name!r} must be a [table] of settings")
        out[name] = _parse(name, table, p)
    if default is not None and default not in out:
        raise ConfigError(f"{p}: default = {default!r} names no experiment (have: {', '.join(out)})")
    return out, default


def _parse(name: str, table: dict[str, Any], p: Path) -> Experiment:
    kwargs: dict[str, Any] = {"name": name, "extra": {}}
    for key, value in table.items():
        if key in EXTRA_KEYS:
            check, valid = EXTRA_CHECKS[key]
            if not check(value):
                raise ConfigError(f"{p}: [{name}] {key} = {value!r} is invalid: give {valid}")
            kwargs["extra"][key] = value
            continue
        if key not in _FIELDS or key in ("name", "extra"):
            valid = sorted((set(_FIELDS) - {"name", "extra"}) | EXTRA_KEYS)
            raise ConfigError(f"{p}: [{name}] has unknown key {key!r}: valid keys are {', '.join(valid)}")
        if key in _TYPES and (not isinstance(value, int) or isinstance(value, bool)):
            raise ConfigError(f"{p}: [{name}] {key} = {value!r} must be an integer")
        if key in ("weightings", "algos"):
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise ConfigError(f"{p}: [{name}] {key} must be a list of strings, got {value!r}")
            value = tuple(value)
        if key == "sizes":
            if not isinstance(value, list) or not all(isinstance(v, int) and v > 0 for v in value):
                raise ConfigError(f"{p}: [{name}] sizes must be a list of positive integers, got {value!r}")
            value = tuple(value)
        if key == "q":
            try:
                value = float(value)
            except ValueError:
                raise ConfigError(f"{p}: [{name}] q = {value!r} must be a number >= 1 or 'inf'") from None
        kwargs[key] = value
    if "env" not in kwargs:
        raise ConfigError(f"{p}: [{name}] lacks the required key env")
    for key in ("runs", "n_trajectories"):
        if key in kwargs and kwargs[key] <= 0:
            raise ConfigError(f"{p}: [{name}] {key} = {kwargs[key]} must be positive")
    return Experiment(**kwargs)


def get_experiment(name: str | None, path: str | os.PathLike | None = None) -> Experiment:
    """The named experiment (the file's default when ``name`` is None)."""
    exps, default = load_experiments(path)
    key = name or default
    if key is None:
        raise ConfigError("no experiment named and experiments.toml sets no default: pass --experiment NAME")
    if key not in exps:
        raise ConfigError(f"unknown experiment {key!r}: experiments.toml has {', '.join(sorted(exps))}")
    return exps[key]
