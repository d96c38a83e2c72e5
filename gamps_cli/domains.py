"""Domains: what each environment brings to the pipeline (behaviour policy, batched data
collection, model class, discount), looked up by a short name or a Gymnasium id."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import torch

import envs
from envs import gridworld as gw
from gamps_cli.data import TrajectoryBatch
from gamps_cli.errors import InvalidValueError, UnknownEnvError
from gamps_cli.models import GridworldEffectModel, TransitionModel
from gamps_cli.policies import Policy, TabularSoftmaxPolicy
from gamps_cli.value import evaluate_policy, expected_return

BEHAVIOUR_LOGIT = 20.0
UPPER_INIT_STD = 0.1


class Domain(ABC):
    """One environment of the paper, with everything the stages need from it."""

    name: str
    env_id: str
    gamma: float
    horizon: int
    discrete: bool

    @abstractmethod
    def behaviour_policy(self, policy_seed: int) -> Policy:
        """pi_b (= theta_0) of an experiment with this ``policy_seed``."""

    @abstractmethod
    def collect(self, policy: Policy, n: int, rng: np.random.Generator) -> TrajectoryBatch:
        """``n`` trajectories of ``policy``, all simulated at once (a loop over time only)."""

    @abstractmethod
    def make_model(self) -> TransitionModel:
        """A fresh transition model of the domain's model class."""

    @abstractmethod
    def q_values(self, policy: Policy, model: TransitionModel, batch: TrajectoryBatch,
                 generator: torch.Generator) -> torch.Tensor:
        """``Q^{pi, p_hat}(s[i,t], a[i,t])`` for every transition of ``batch``, ``[N, T]``."""

    @abstractmethod
    def evaluate_return(self, policy: Policy, generator: torch.Generator) -> float:
        """Discounted return of ``policy`` on the real env (exact where possible)."""

    # Optimiser settings of SPEC (Adam): policy learning rate and betas.
    policy_lr: float
    policy_betas: tuple[float, float] = (0.9, 0.999)


class GridworldDomain(Domain):
    name = "gridworld"
    env_id = envs.GRIDWORLD_ID
    gamma = gw.GAMMA
    horizon = gw.HORIZON
    discrete = True

    def behaviour_policy(self, policy_seed: int) -> TabularSoftmaxPolicy:
        """Lower area: logit 20 on "up" (3), or "left" (2) on row 2, columns 1-4; upper
        area: logits i.i.d. N(0, 0.1^2) from ``policy_seed``."""
        logits = np.zeros((gw.N_STATES, gw.N_ACTIONS))
        rng = np.random.default_rng(policy_seed)
        upper = [s for s in range(gw.N_STATES) if gw.is_upper(s)]
        logits[upper] = rng.normal(0.0, UPPER_INIT_STD, size=(len(upper), gw.N_ACTIONS))
        for s in range(gw.N_STATES):
            if gw.is_upper(s):
                continue
            row, col = divmod(s, gw.N_COLS)
            logits[s, 2 if (row == 2 and col > 0) else 3] = BEHAVIOUR_LOGIT
        return TabularSoftmaxPolicy(torch.tensor(logits))

    def collect(self, policy: Policy, n: int, rng: np.random.Generator) -> TrajectoryBatch:
        assert isinstance(policy, TabularSoftmaxPolicy)
        H = self.horizon
        obs = np.zeros((n, H), dtype=np.int64)
        act = np.zeros((n, H), dtype=np.int64)
        nxt = np.zeros((n, H), dtype=np.int64)
        rew = np.zeros((n, H))
        term = np.zeros((n, H), dtype=bool)
        mask = np.zeros((n, H), dtype=bool)
        s = gw.sample_initial(rng, n)
        alive = np.ones(n, dtype=bool)
        for t in range(H):
            a = policy.sample_np(s, rng)
            s2, r, done = gw.step_batch(s, a, rng)
            mask[:, t] = alive
            obs[:, t], act[:, t], nxt[:, t], rew[:, t], term[:, t] = s, a, s2, r, done
            alive = alive & ~done
            s = s2
        trunc = np.zeros_like(term)
        trunc[:, H - 1] = alive  # still running at the time limit
        for x in (obs, act, nxt, rew, term):
            x[~mask] = 0
        obs_t, act_t = torch.as_tensor(obs), torch.as_tensor(act)
        logp = policy.log_prob(obs_t, act_t)
        return TrajectoryBatch(
            obs_NT=obs_t,
            act_NT=act_t,
            rew_NT=torch.as_tensor(rew),
            next_obs_NT=torch.as_tensor(nxt),
            terminated_NT=torch.as_tensor(term),
            truncated_NT=torch.as_tensor(trunc),
            logp_b_NT=torch.where(torch.as_tensor(mask), logp, torch.zeros_like(logp)),
            mask_NT=torch.as_tensor(mask),
        )

    policy_lr = 0.2
    policy_betas = (0.9, 0.999)

    def make_model(self) -> GridworldEffectModel:
        return GridworldEffectModel()

    def q_values(self, policy, model, batch, generator=None) -> torch.Tensor:
        """Exact DP under the model's transition tensor, read at the data's (s, a)."""
        q_SA, _ = evaluate_policy(model.transition_tensor(), self.rewards(), policy.probs(), self.gamma)
        return q_SA[batch.obs_NT, batch.act_NT]

    def evaluate_return(self, policy, generator=None) -> float:
        """Exact J from the initial distribution (DP on the true dynamics)."""
        return float(expected_return(self.true_transitions(), self.rewards(), policy.probs(),
                                     self.initial_distribution(), self.gamma))

    # Exact quantities (tabular only).
    def true_transitions(self) -> torch.Tensor:
        return gw.transition_tensor()

    def rewards(self) -> torch.Tensor:
        return torch.as_tensor(gw.REWARD)

    def initial_distribution(self) -> torch.Tensor:
        return torch.as_tensor(gw.INITIAL_DIST)


_DOMAINS: dict[str, Domain] = {d.name: d for d in (GridworldDomain(),)}
_ALIASES = {d.env_id: d.name for d in _DOMAINS.values()}


def domain_names() -> list[str]:
    return sorted(_DOMAINS)


def get_domain(name: str) -> Domain:
    """The domain called ``name`` (short name or Gymnasium id)."""
    key = _ALIASES.get(name, name)
    if key not in _DOMAINS:
        valid = ", ".join(f"{d.name} ({d.env_id})" for d in _DOMAINS.values())
        raise UnknownEnvError(f"unknown env {name!r}: valid envs are {valid}")
    return _DOMAINS[key]


def check_positive(name: str, value: int) -> int:
    if value is None or value <= 0:
        raise InvalidValueError(f"{name} must be a positive integer, got {value}")
    return value


def data_rng(seed: int, role: str) -> np.random.Generator:
    """The generator of a dataset: training and validation sets of one seed use
    independent streams."""
    stream = {"train": 0, "validation": 1}[role]
    return np.random.default_rng([seed, stream])
