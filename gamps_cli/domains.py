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
from gamps_cli.models import GridworldEffectModel, RectifiedLinearGaussianModel, TransitionModel
from gamps_cli.policies import GaussianPolicy, Policy, RBFFeatures, TabularSoftmaxPolicy
from gamps_cli.value import evaluate_policy, expected_return, rollout_q

BEHAVIOUR_LOGIT = 20.0
UPPER_INIT_STD = 0.1


class Domain(ABC):
    """One environment of the paper, with everything the stages need from it."""

    name: str
    env_id: str
    gamma: float
    horizon: int
    discrete: bool
    default_n: int
    """Dataset size of the paper's experiment on this env."""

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
    def v_values(self, policy: Policy, model: TransitionModel, batch: TrajectoryBatch,
                 generator: torch.Generator) -> torch.Tensor:
        """``V^{pi, p_hat}(s[i,t])`` for every transition of ``batch``, ``[N, T]`` (the MVG's
        state-value baseline, SPEC §1)."""

    @abstractmethod
    def evaluate_return(self, policy: Policy, generator: torch.Generator) -> float:
        """Discounted return of ``policy`` on the real env (exact where possible)."""

    def model_settings(self, settings: dict | None = None) -> dict:
        """The model-fit settings a fitted model records (and is found by)."""
        return {}

    # Optimiser settings of SPEC (Adam): policy learning rate and betas.
    policy_lr: float
    policy_betas: tuple[float, float] = (0.9, 0.999)

    def train_defaults(self) -> dict:
        """Domain settings of a training run (SPEC), recorded in its config."""
        return {}


class GridworldDomain(Domain):
    """The two-areas gridworld, in one of its layouts (SPEC §2): ``gridworld`` is v1 (the
    paper's experiments), ``gridworld-v0`` the first reconstruction."""

    default_n = 1000
    gamma = gw.GAMMA
    discrete = True
    policy_lr = 0.2
    policy_betas = (0.9, 0.999)

    def __init__(self, layout: gw.Layout, name: str) -> None:
        self.layout, self.name = layout, name
        self.env_id = layout.env_id
        self.horizon = layout.horizon

    def train_defaults(self) -> dict:
        """v1 fits its model as the paper did (Adam, lr 0.01, 500 steps from W = 0); v0
        keeps the exact argmax it was first reproduced with."""
        if self.layout is gw.V1:
            return {"model_fit": "adam", "model_steps": 500, "model_lr": 0.01}
        return {}  # v0 (exact fit): as first recorded, so its earlier runs keep their config hashes

    def behaviour_policy(self, policy_seed: int) -> TabularSoftmaxPolicy:
        """Upper area: logits i.i.d. N(0, 0.1^2) from ``policy_seed``. Lower area, v0: logit
        20 on "up" (3), or "left" (2) on row 2, columns 1-4. v1: deterministic and exactly
        fixed (zero score): action 0 (lower-area effect right) while it moves the agent,
        i.e. left of column 4, else action 3 (effect up)."""
        logits = np.zeros((gw.N_STATES, gw.N_ACTIONS))
        rng = np.random.default_rng(policy_seed)
        upper = [s for s in range(gw.N_STATES) if gw.is_upper(s)]
        logits[upper] = rng.normal(0.0, UPPER_INIT_STD, size=(len(upper), gw.N_ACTIONS))
        lower = [s for s in range(gw.N_STATES) if not gw.is_upper(s)]
        if self.layout is gw.V0:
            for s in lower:
                row, col = divmod(s, gw.N_COLS)
                logits[s, 2 if (row == 2 and col > 0) else 3] = BEHAVIOUR_LOGIT
            return TabularSoftmaxPolicy(torch.tensor(logits))
        fixed = np.full(gw.N_STATES, -1, dtype=np.int64)
        for s in lower:
            fixed[s] = 0 if s % gw.N_COLS < gw.N_COLS - 1 else 3
        return TabularSoftmaxPolicy(torch.tensor(logits), torch.as_tensor(fixed))

    def collect(self, policy: Policy, n: int, rng: np.random.Generator) -> TrajectoryBatch:
        assert isinstance(policy, TabularSoftmaxPolicy)
        H = self.horizon
        obs = np.zeros((n, H), dtype=np.int64)
        act = np.zeros((n, H), dtype=np.int64)
        nxt = np.zeros((n, H), dtype=np.int64)
        rew = np.zeros((n, H))
        term = np.zeros((n, H), dtype=bool)
        mask = np.zeros((n, H), dtype=bool)
        s = self.layout.sample_initial(rng, n)
        alive = np.ones(n, dtype=bool)
        for t in range(H):
            a = policy.sample_np(s, rng)
            s2, r, done = self.layout.step_batch(s, a, rng)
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

    def make_model(self, settings: dict | None = None) -> GridworldEffectModel:
        st = {**self.train_defaults(), **(settings or {})}
        return GridworldEffectModel(layout=self.layout, fit=st.get("model_fit", "exact"),
                                    steps=int(st.get("model_steps", 500)), lr=float(st.get("model_lr", 0.01)))

    def model_settings(self, settings: dict | None = None) -> dict:
        """The model-fit settings a model row records (and is found by)."""
        st = {**self.train_defaults(), **(settings or {})}
        if st.get("model_fit", "exact") == "exact":
            return {"model_fit": "exact"}
        return {"model_fit": "adam", "model_steps": int(st.get("model_steps", 500)), "model_lr": float(st.get("model_lr", 0.01))}

    def q_values(self, policy, model, batch, generator=None, settings: dict | None = None) -> torch.Tensor:
        """Exact DP under the model's transition tensor, read at the data's (s, a)."""
        q_SA, _ = evaluate_policy(model.transition_tensor(), self.rewards(), policy.probs(), self.gamma)
        return q_SA[batch.obs_NT, batch.act_NT]

    def v_values(self, policy, model, batch, generator=None, settings: dict | None = None) -> torch.Tensor:
        """``V_hat(s) = sum_a pi(a|s) Q_hat(s, a)`` under the model (exact), at the data's states."""
        _, v_S = evaluate_policy(model.transition_tensor(), self.rewards(), policy.probs(), self.gamma)
        return v_S[batch.obs_NT]

    def evaluate_return(self, policy, generator=None, settings: dict | None = None) -> float:
        """Exact J from the initial distribution (DP on the true dynamics)."""
        return float(expected_return(self.true_transitions(), self.rewards(), policy.probs(),
                                     self.initial_distribution(), self.gamma))

    # Exact quantities (tabular only).
    def true_transitions(self) -> torch.Tensor:
        return self.layout.transition_tensor()

    def rewards(self) -> torch.Tensor:
        return torch.as_tensor(gw.REWARD)

    def initial_distribution(self) -> torch.Tensor:
        return torch.as_tensor(gw.INITIAL_DIST)


class MinigolfDomain(Domain):
    """One-dimensional putting with two friction areas (SPEC §3)."""

    name = "minigolf"
    env_id = envs.MINIGOLF_ID
    default_n = 50
    gamma = 0.99
    horizon = 20
    discrete = False
    policy_lr = 0.08
    policy_betas = (0.0, 0.999)
    RBF_CENTRES = (0.0, 4.0, 8.0, 12.0, 16.0, 20.0)
    RBF_WIDTH = 4.0

    def train_defaults(self) -> dict:
        return {"model_lr": 0.02, "rollouts": 10, "rollout_horizon": 20, "eval_episodes": 500}

    def behaviour_policy(self, policy_seed: int) -> GaussianPolicy:
        """theta_mu = 1 on the six RBF features, log std = 0 (no random part)."""
        feats = RBFFeatures(self.RBF_CENTRES, self.RBF_WIDTH)
        theta = torch.cat([torch.ones(len(self.RBF_CENTRES), dtype=torch.float64), torch.zeros(1, dtype=torch.float64)])
        return GaussianPolicy(theta, feats, len(self.RBF_CENTRES), 1)

    def collect(self, policy: Policy, n: int, rng: np.random.Generator) -> TrajectoryBatch:
        from envs import minigolf as mg

        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        H = self.horizon
        x = mg.sample_initial(gen, (n,))
        obs, act, nxt = (torch.zeros(n, H, 1, dtype=torch.float64) for _ in range(3))
        rew = torch.zeros(n, H, dtype=torch.float64)
        term = torch.zeros(n, H, dtype=torch.bool)
        mask = torch.zeros(n, H, dtype=torch.bool)
        alive = torch.ones(n, dtype=torch.bool)
        for t in range(H):
            a = policy.sample(x[:, None], gen)  # [n, 1], the sampled (unclipped) action
            x2, r, done = mg.step_batch(x, a[:, 0], gen)
            mask[:, t] = alive
            obs[:, t, 0], act[:, t], nxt[:, t, 0], rew[:, t], term[:, t] = x, a, x2, r, done
            alive = alive & ~done
            x = torch.where(done, x, x2)
        trunc = torch.zeros_like(term)
        trunc[:, H - 1] = alive
        for v in (obs, act, nxt):
            v[~mask] = 0.0
        rew[~mask], term[~mask] = 0.0, False
        logp = policy.log_prob(obs, act)
        return TrajectoryBatch(obs_NT=obs, act_NT=act, rew_NT=rew, next_obs_NT=nxt, terminated_NT=term,
                               truncated_NT=trunc, logp_b_NT=torch.where(mask, logp, torch.zeros_like(logp)), mask_NT=mask)

    def make_model(self, settings: dict | None = None) -> RectifiedLinearGaussianModel:
        lr = (settings or {}).get("model_lr", self.train_defaults()["model_lr"])
        return RectifiedLinearGaussianModel(lr=lr)

    def q_values(self, policy, model, batch, generator, settings: dict | None = None) -> torch.Tensor:
        """Monte Carlo Q from M imagined rollouts of H steps per (s, a) of the batch."""
        from envs import minigolf as mg

        st = {**self.train_defaults(), **(settings or {})}
        m = batch.mask_NT
        q = rollout_q(policy, model, batch.obs_NT[m], batch.act_NT[m], rollouts=int(st["rollouts"]),
                      horizon=int(st["rollout_horizon"]), gamma=self.gamma, reward_fn=mg.reward_and_termination,
                      generator=generator)
        out = torch.zeros(m.shape, dtype=torch.float64)
        out[m] = q
        return out

    def v_values(self, policy, model, batch, generator, settings: dict | None = None) -> torch.Tensor:
        """Monte Carlo ``V(s)``: the mean of M imagined rollouts of H steps from each data
        state, each starting with a fresh action ``a ~ pi(.|s)`` (SPEC §1)."""
        from envs import minigolf as mg

        st = {**self.train_defaults(), **(settings or {})}
        M, m = int(st["rollouts"]), batch.mask_NT
        obs = batch.obs_NT[m]  # [B, 1]
        obs_BM = obs.repeat_interleave(M, dim=0)  # [B*M, 1]: one rollout per fresh action
        act_BM = policy.sample(obs_BM, generator)
        v = rollout_q(policy, model, obs_BM, act_BM, rollouts=1, horizon=int(st["rollout_horizon"]), gamma=self.gamma,
                      reward_fn=mg.reward_and_termination, generator=generator)
        out = torch.zeros(m.shape, dtype=torch.float64)
        out[m] = v.reshape(-1, M).mean(-1)
        return out

    def evaluate_return(self, policy, generator, settings: dict | None = None) -> float:
        """Monte Carlo return on the real env over ``eval_episodes`` episodes; every draw is
        made up front from ``generator``, so policies evaluated with the same generator
        seed meet the same initial states and noise (common random numbers)."""
        from envs import minigolf as mg

        st = {**self.train_defaults(), **(settings or {})}
        n, H = int(st["eval_episodes"]), self.horizon
        x = mg.sample_initial(generator, (n,))
        eps = mg.sample_noise(generator, (H, n))
        z = torch.randn((H, n, 1), generator=generator, dtype=torch.float64)
        ret = torch.zeros(n, dtype=torch.float64)
        alive = torch.ones(n, dtype=torch.bool)
        disc = 1.0
        for t in range(H):
            a = policy.sample_with(x[:, None], z[t])[:, 0]
            x2 = mg.next_state(x, a, eps[t])
            r, done = mg.reward_and_termination(x, x2)
            ret = ret + torch.where(alive, disc * r, torch.zeros_like(r))
            alive = alive & ~done
            x = torch.where(done, x, x2)
            disc *= self.gamma
        return float(ret.mean())


_DOMAINS: dict[str, Domain] = {d.name: d for d in (
    GridworldDomain(gw.V1, "gridworld"), GridworldDomain(gw.V0, "gridworld-v0"), MinigolfDomain())}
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


def check_positive(name: str, value: int) -> int:
    if value is None or value <= 0:
        raise InvalidValueError(f"{name} must be a positive integer, got {value}")
    return value


def data_rng(seed: int, role: str) -> np.random.Generator:
    """The generator of a dataset: training and validation sets of one seed use
    independent streams."""
    stream = {"train": 0, "validation": 1}[role]
    return np.random.default_rng([seed, stream])
