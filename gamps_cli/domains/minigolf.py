"""Minigolf (SPEC §3) as a domain: RBF Gaussian policy, batched collection, Monte Carlo Q
and evaluation, and its model class (the rectified linear-Gaussian model) with the true
dynamics behind the same interface."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

import envs
from gamps_cli.data import TrajectoryBatch
from gamps_cli.domains.base import Domain
from gamps_cli.models import DTYPE, FitResult, TransitionModel
from gamps_cli.policies import GaussianPolicy, Policy, RBFFeatures
from gamps_cli.value import rollout_q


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

    def evaluation_metrics(self, policy, model, train, validation, *, q, generator, settings=None):
        """Without exact DP: the model's NLLs and the cosine of its MVG with the true-dynamics one."""
        from gamps_cli.evaluation import NOT_APPLICABLE_MC, continuous_metrics

        metrics = continuous_metrics(self, policy, model, train, validation, generator)
        return metrics, {"references": ["oracle_mc"], "not_applicable": list(NOT_APPLICABLE_MC),
                         "why": "accuracy, Q MSE and the exact gradient need exact DP (tabular dynamics)"}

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


class RectifiedLinearGaussianModel(TransitionModel):
    """Minigolf's model class (SPEC §3): ``x' = x - max(0, eps)``,
    ``eps ~ N(mu(x, a), sigma(x, a))`` with ``mu`` and ``log sigma`` affine in ``(x, a)``.

    Fitted by the weighted Gaussian log-likelihood of the travelled distance ``x - x'``,
    full batch, warm-started from the previous fit (the first fit starts from weighted
    least squares): Adam with the SPEC's learning rate 0.02 until ``patience`` steps bring
    no improvement above ``tol`` (at most ``max_steps``), then L-BFGS to the argmax.
    """

    kind = "rectified-linear-gaussian"

    def __init__(self, *, lr: float = 0.02, max_steps: int = 25, patience: int = 10, tol: float = 1e-10) -> None:
        self.V_mu = torch.zeros(3, dtype=DTYPE)
        self.V_logsig = torch.zeros(3, dtype=DTYPE)
        self.lr, self.max_steps, self.patience, self.tol = lr, max_steps, patience, tol
        self.fitted = False
        self._adam: dict[str, Any] | None = None

    @staticmethod
    def inputs(obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``[x, a, 1]``, ``[..., 3]``."""
        x, a = obs.to(DTYPE)[..., :1], act.to(DTYPE)[..., :1]
        return torch.cat([x, a, torch.ones_like(x)], dim=-1)

    def params(self, obs: torch.Tensor, act: torch.Tensor, V_mu=None, V_logsig=None) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.inputs(obs, act)
        V_mu = self.V_mu if V_mu is None else V_mu
        V_logsig = self.V_logsig if V_logsig is None else V_logsig
        return (z * V_mu).sum(-1), (z * V_logsig).sum(-1)

    @staticmethod
    def _log_density(d, mu, logsig):
        sig = torch.exp(logsig)
        dens = -0.5 * ((d - mu) / sig) ** 2 - logsig - 0.5 * math.log(2 * math.pi)
        # an exact zero travel is the rectified mass P(eps <= 0)
        mass = torch.special.log_ndtr(-mu / sig)
        return torch.where(d > 0, dens, mass)

    def log_prob(self, obs, act, next_obs) -> torch.Tensor:
        d = (obs.to(DTYPE) - next_obs.to(DTYPE))[..., 0]
        mu, ls = self.params(obs, act)
        return self._log_density(d, mu, ls)

    @staticmethod
    def noise(generator: torch.Generator, shape) -> torch.Tensor:
        """Standard normal draws for :meth:`sample_next`."""
        return torch.randn(shape, generator=generator, dtype=DTYPE)

    def sample_next(self, obs: torch.Tensor, act: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """``x - max(0, mu + sigma * noise)`` for standard-normal ``noise`` (``[...]``)."""
        mu, ls = self.params(obs, act)
        return obs.to(DTYPE)[..., 0] - torch.clamp(mu + torch.exp(ls) * noise, min=0.0)

    def fit(self, batch: TrajectoryBatch, weights_NT: torch.Tensor) -> FitResult:
        m = batch.mask_NT
        obs, act = batch.obs_NT[m], batch.act_NT[m]
        d = (obs - batch.next_obs_NT[m]).to(DTYPE)[..., 0]
        w = weights_NT[m].to(DTYPE)
        if not self.fitted:
            z = self.inputs(obs, act)
            sw = w.sqrt()[:, None]
            sol = torch.linalg.lstsq(z * sw, (d * sw[:, 0])[:, None]).solution[:, 0]
            resid = d - z @ sol
            var = float((w * resid**2).sum() / w.sum().clamp_min(1e-300))
            self.V_mu = sol
            self.V_logsig = torch.tensor([0.0, 0.0, 0.5 * math.log(max(var, 1e-8))], dtype=DTYPE)
        V_mu = self.V_mu.clone().requires_grad_(True)
        V_ls = self.V_logsig.clone().requires_grad_(True)

        def loss_fn():
            mu, ls = self.params(obs, act, V_mu, V_ls)
            return -(w * self._log_density(d, mu, ls)).sum()

        # Phase 1: Adam with the SPEC's learning rate, until `patience` steps bring no gain.
        opt = torch.optim.Adam([V_mu, V_ls], lr=self.lr)
        best, best_params, since, steps = math.inf, (V_mu.detach().clone(), V_ls.detach().clone()), 0, 0
        for steps in range(1, self.max_steps + 1):
            opt.zero_grad()
            loss = loss_fn()
            lv = float(loss.detach())
            if lv < best - self.tol:
                best, best_params, since = lv, (V_mu.detach().clone(), V_ls.detach().clone()), 0
            else:
                since += 1
                if since >= self.patience:
                    break
            loss.backward()
            opt.step()
        # Phase 2: L-BFGS from Adam's best point to the argmax of Eq. 2 (6 parameters: a
        # few ms, where Adam alone oscillates around the optimum for thousands of steps).
        with torch.no_grad():
            V_mu.copy_(best_params[0])
            V_ls.copy_(best_params[1])
        lbfgs = torch.optim.LBFGS([V_mu, V_ls], lr=1.0, max_iter=200, tolerance_grad=1e-10,
                                  tolerance_change=1e-14, history_size=20, line_search_fn="strong_wolfe")

        def closure():
            lbfgs.zero_grad()
            loss = loss_fn()
            loss.backward()
            return loss

        lbfgs.step(closure)
        with torch.no_grad():
            final = float(loss_fn())
        if math.isfinite(final) and final <= best:
            best, best_params = final, (V_mu.detach().clone(), V_ls.detach().clone())
        self.V_mu, self.V_logsig = best_params
        self.fitted = True
        grad_ok = True
        Vm, Vl = best_params[0].clone().requires_grad_(True), best_params[1].clone().requires_grad_(True)
        mu, ls = self.params(obs, act, Vm, Vl)
        gm, gl = torch.autograd.grad(-(w * self._log_density(d, mu, ls)).sum(), (Vm, Vl))
        grad_ok = float(torch.cat([gm, gl]).abs().max()) < 1e-6
        return FitResult(loss=best, iterations=steps, converged=grad_ok)

    def state_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "V_mu": self.V_mu.tolist(), "V_logsig": self.V_logsig.tolist(), "fitted": self.fitted}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.V_mu = torch.tensor(state["V_mu"], dtype=DTYPE)
        self.V_logsig = torch.tensor(state["V_logsig"], dtype=DTYPE)
        self.fitted = bool(state.get("fitted", True))


class MinigolfTrueDynamics:
    """The real minigolf physics behind the model interface of :func:`rollout_q` (for
    oracle Q values and tests): ``noise`` is the truncated putter noise."""

    kind = "minigolf-true"

    @staticmethod
    def noise(generator: torch.Generator, shape) -> torch.Tensor:
        from envs import minigolf

        return minigolf.sample_noise(generator, shape)

    @staticmethod
    def sample_next(obs: torch.Tensor, act: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        from envs import minigolf

        return minigolf.next_state(obs.to(DTYPE)[..., 0], act.to(DTYPE)[..., 0], noise)
