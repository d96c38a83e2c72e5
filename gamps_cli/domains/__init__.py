"""Domains: what each environment brings to the pipeline (behaviour policy, batched data
collection, model class, Q, evaluation), one module per env with its model classes beside
it, looked up by a short name or a Gymnasium id."""

from __future__ import annotations

from envs import gridworld as gw
from gamps_cli.domains.base import Domain, check_positive, data_rng
from gamps_cli.domains.gridworld import GridworldDomain, GridworldEffectModel, adam_effect_fit
from gamps_cli.domains.minigolf import MinigolfDomain, MinigolfTrueDynamics, RectifiedLinearGaussianModel
from gamps_cli.domains.swimmer import SwimmerDomain
from gamps_cli.errors import UnknownEnvError

__all__ = ["Domain", "GridworldDomain", "MinigolfDomain", "SwimmerDomain", "GridworldEffectModel", "RectifiedLinearGaussianModel",
           "MinigolfTrueDynamics", "adam_effect_fit", "check_positive", "data_rng", "domain_names", "get_domain"]

_DOMAINS: dict[str, Domain] = {d.name: d for d in (
    GridworldDomain(gw.V1, "gridworld"), GridworldDomain(gw.V0, "gridworld-v0"), MinigolfDomain(), SwimmerDomain())}
_ALIASES = {d.env_id: d.name for d in _DOMAINS.values()} | {"gridworld-v1": "gridworld"}


def domain_names() -> list[str]:
    return sorted(_DOMAINS)


def get_domain(name: str) -> Domain:
    """The domain called ``name`` (short name or Gymnasium id)."""
    key = _ALIASES.get(name, name)
    if key not in _DOMAINS:
        valid = ", ".join(f"{d.name} ({d.env_id})" for d in _DOMAINS.values())
        raise UnknownEnvError(f"unknown env {name!r}: valid envs are {valid}")
    return _DOMAINS[key]


