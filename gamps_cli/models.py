"""Transition-model classes: weighted-likelihood fit, log-probabilities, batched sampling.

The fit maximises ``sum_{i,t} w[i,t] log p(s[i,t+1] | s[i,t], a[i,t])`` (Eq. 2) with
normalised weights ``w``; ML is the special case ``w = 1 / #transitions``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from envs import gridworld as gw
from gamps_cli.data import TrajectoryBatch

DTYPE = torch.float64


@dataclass(frozen=True)
class FitResult:
    """Outcome of a weighted fit."""

    loss: float
    """Weighted negative log-likelihood at the optimum (weights sum to one)."""
    iterations: int
    """Optimiser iterations (EM steps, epochs)."""
    converged: bool


class TransitionModel(ABC):
    """A parametric model p_hat(s' | s, a).

    Contract: ``fit`` maximises the weighted log-likelihood of the batch's real transitions
    in place (a model may warm-start from its current parameters) and returns the
    weighted NLL; ``log_prob`` is batched over any leading shape; ``state_dict`` /
    ``load_state_dict`` round-trip every parameter as plain lists (JSON-safe).
    """

    kind: str

    @abstractmethod
    def fit(self, batch: TrajectoryBatch, weights_NT: torch.Tensor) -> FitResult: ...

    @abstractmethod
    def log_prob(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor: ...

    @abstractmethod
    def state_dict(self) -> dict[str, Any]: ...

    @abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def weighted_nll(self, batch: TrajectoryBatch, weights_NT: torch.Tensor) -> float:
        """``-sum w log p_hat`` over the batch's real transitions."""
        lp = self.log_prob(batch.obs_NT, batch.act_NT, batch.next_obs_NT)
        return float(-(torch.where(batch.mask_NT, lp, torch.zeros_like(lp)) * weights_NT).sum())


class GridworldEffectModel(TransitionModel):
    """``p_hat(m | s, a) = softmax(W[a])`` over the 5 movement effects (SPEC §2).

    The next state is ``MOVE[s, m]`` with the layout's known geometry, so
    ``p_hat(s' | s, a) = sum_m p_hat(m | a) 1[s' = MOVE[s, m]]``; one effect table for all
    states means the class can represent only one of the two areas.

    Two fits of the weighted log-likelihood (weights normalised to sum to one), both on
    transitions first pooled into (action, set of consistent effects) groups, so each step
    costs O(#groups) whatever the dataset size:

    - ``fit="exact"``: the argmax. The objective is concave in the effect probabilities and
      separates over actions, so per action a concave programme on the 5-simplex: a few
      expectation-maximisation steps from the uniform table, then SLSQP (scipy) to the
      optimum (EM's multiplicative updates cannot revive an effect a previous fit drove to
      zero, so every fit starts from the uniform table; the optimum does not depend on it).
    - ``fit="adam"``: the paper's protocol (App. B.1, SPEC §2 v1): ``steps`` full-batch Adam
      steps (lr ``lr``, betas (0.9, 0.999), eps 1e-8) on ``-sum w log p_hat`` from ``W = 0``,
      every fit. It stops short of the argmax where the weights are spread thin -- which
      is what the paper's Table 1 reflects.
    """

    kind = "gridworld-effects"
    FITS = ("exact", "adam")

    def __init__(self, W: torch.Tensor | None = None, *, layout: gw.Layout = gw.V0, fit: str = "exact",
                 steps: int = 500, lr: float = 0.01, em_steps: int = 50, tol: float = 1e-13) -> None:
        if fit not in self.FITS:
            raise ValueError(f"unknown model fit {fit!r}: use one of {', '.join(self.FITS)}")
        self.W = torch.zeros(gw.N_ACTIONS, gw.N_EFFECTS, dtype=DTYPE) if W is None else torch.as_tensor(W, dtype=DTYPE)
        self.layout, self.fit_method, self.steps, self.lr = layout, fit, int(steps), float(lr)
        self.em_steps = em_steps
        self.tol = tol

    def effect_probs(self) -> torch.Tensor:
        """``p_hat(m | a)``, ``[A, M]``."""
        return torch.softmax(self.W, dim=-1)

    def transition_tensor(self) -> torch.Tensor:
        """``P_hat[s, a, s']`` for DP (goal absorbing, as in the geometry)."""
        return self.layout.effects_to_transitions(self.effect_probs())

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return torch.log(self.transition_tensor()[obs.long(), act.long(), next_obs.long()])

    def most_likely_next(self) -> torch.Tensor:
        """``argmax_{s'} p_hat(s' | s, a)``, ``[S, A]`` (ties: the lowest state index)."""
        return self.transition_tensor().argmax(-1)

    def consistent_effects(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """``C[..., m] = 1[MOVE[s, m] == s']``: the effects that explain each transition."""
        move = torch.as_tensor(self.layout.MOVE)
        return move[obs.long()] == next_obs.long()[..., None]

    def pooled(self, batch: TrajectoryBatch, weights_NT: torch.Tensor):
        """``(w_G, a_G, C_GM)``: the transitions' weights summed per (action, consistent-effect
        pattern) group (4 x 2^5 groups at most), each group's action and pattern."""
        m = batch.mask_NT
        act = batch.act_NT[m].long()
        cons = self.consistent_effects(batch.obs_NT[m], batch.next_obs_NT[m])
        if not bool(cons.any(-1).all()):
            raise ValueError(f"a transition is not explained by any movement effect: not {self.layout.env_id} data")
        w = weights_NT[m].to(DTYPE)
        code = (cons.long() * (2 ** torch.arange(gw.N_EFFECTS))).sum(-1)
        key = act * 32 + code
        pooled = torch.zeros(gw.N_ACTIONS * 32, dtype=DTYPE).index_add_(0, key, w)
        keys = torch.nonzero(pooled > 0).squeeze(1)
        gc = ((keys % 32)[:, None] // (2 ** torch.arange(gw.N_EFFECTS))) % 2 == 1  # [G, M]
        return pooled[keys], keys // 32, gc

    def fit(self, batch: TrajectoryBatch, weights_NT: torch.Tensor) -> FitResult:
        gw_, ga, gc = self.pooled(batch, weights_NT)

        def nll(p: torch.Tensor) -> float:
            return -float((gw_ * torch.log((p[ga] * gc).sum(-1))).sum())

        if self.fit_method == "adam":
            W, grad_max = adam_effect_fit(gw_.numpy(), ga.numpy(), gc.numpy().astype(float), steps=self.steps, lr=self.lr)
            self.W = torch.from_numpy(W)
            return FitResult(loss=nll(self.effect_probs()), iterations=self.steps, converged=grad_max < 1e-6)
        p = torch.full((gw.N_ACTIONS, gw.N_EFFECTS), 1.0 / gw.N_EFFECTS, dtype=DTYPE)
        # A few EM steps from the uniform table bring p near the optimum ...
        for _ in range(self.em_steps):
            resp = p[ga] * gc
            resp = resp / resp.sum(-1, keepdim=True)
            counts = torch.zeros_like(p).index_add_(0, ga, resp * gw_[:, None])
            tot = counts.sum(-1, keepdim=True)
            p = torch.where(tot > 0, counts / tot.clamp_min(1e-300), p)
        # ... and a sequential quadratic programme per action finishes the job: EM alone
        # can take 1e5+ steps where effects share ambiguous transitions.
        converged, iters = True, self.em_steps
        for a in range(gw.N_ACTIONS):
            sel = ga == a
            if not bool(sel.any()):
                continue
            if _stationarity(gw_[sel].numpy(), gc[sel].numpy().astype(float), p[a].numpy()) < 1e-12:
                continue  # EM already reached the optimum of this action
            row, stat, nit = _solve_simplex_row(gw_[sel].numpy(), gc[sel].numpy().astype(float), p[a].numpy(), self.tol)
            p[a] = torch.from_numpy(row)
            converged &= stat < 1e-8
            iters += nit
        self.W = torch.log(p.clamp_min(1e-300))
        return FitResult(loss=nll(self.effect_probs()), iterations=iters, converged=bool(converged))

    def state_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "W": self.W.tolist(), "layout": self.layout.version}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.W = torch.tensor(np.asarray(state["W"], dtype=np.float64))
        if "layout" in state and state["layout"] != self.layout.version:
            raise ValueError(f"model of gridworld {state['layout']} loaded into a {self.layout.version} model")


def effect_nll_grad(W: np.ndarray, w: np.ndarray, onehot_GA: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Gradient in ``W`` ``[A, M]`` of ``-sum_g w_g log(C_g . softmax(W[a_g]))``:
    ``d/dW[a, m] = p_am (sum_{g: a_g = a} w_g) - p_am sum_{g: a_g = a} w_g C_gm / (C_g . p_a)``
    (``onehot_GA[g, a] = 1[a_g = a]``: the per-group sums are small matrix products)."""
    p = np.exp(W - W.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    lik = np.maximum(((onehot_GA @ p) * C).sum(-1), 1e-300)  # [G]
    acc = onehot_GA.T @ ((w / lik)[:, None] * C)  # [A, M]
    return p * ((onehot_GA.T @ w)[:, None] - acc)


def adam_effect_fit(w: np.ndarray, a: np.ndarray, C: np.ndarray, *, steps: int, lr: float,
                    betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> tuple[np.ndarray, float]:
    """``steps`` Adam steps (torch.optim.Adam's update, step for step) from ``W = 0`` on the
    pooled weighted NLL; returns ``(W, max |gradient| at the end)``."""
    b1, b2 = betas
    onehot = np.eye(gw.N_ACTIONS)[a]
    W = np.zeros((gw.N_ACTIONS, gw.N_EFFECTS))
    m = np.zeros_like(W)
    v = np.zeros_like(W)
    for t in range(1, steps + 1):
        g = effect_nll_grad(W, w, onehot, C)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        W = W - (lr / (1 - b1**t)) * m / (np.sqrt(v) / math.sqrt(1 - b2**t) + eps)
    return W, float(np.abs(effect_nll_grad(W, w, onehot, C)).max())


def _solve_simplex_row(w: np.ndarray, C: np.ndarray, p0: np.ndarray, tol: float):
    """``max_p sum_g w_g log(C_g . p)`` over the simplex (weights rescaled to sum to one)."""
    from scipy.optimize import minimize

    w = w / w.sum()

    def f(p):
        z = np.maximum(C @ p, 1e-300)
        return -float(w @ np.log(z)), -(C.T @ (w / z))

    res = minimize(f, np.clip(p0, 1e-12, 1.0), jac=True, method="SLSQP", bounds=[(0.0, 1.0)] * C.shape[1],
                   constraints=[{"type": "eq", "fun": lambda p: p.sum() - 1.0, "jac": lambda p: np.ones_like(p)}],
                   options={"ftol": tol, "maxiter": 500})
    p = np.clip(res.x, 0.0, None)
    p = p / p.sum()
    return p, _stationarity(w, C, p), int(res.nit)


def _stationarity(w: np.ndarray, C: np.ndarray, p: np.ndarray) -> float:
    """Largest gradient of the weight-normalised objective in the softmax logits:
    ``d f / d W_m = p_m (grad_m - 1)`` (``grad . p = 1``); 0 at the optimum."""
    w = w / w.sum()
    grad = C.T @ (w / np.maximum(C @ p, 1e-300))
    return float(np.abs(p * (grad - 1.0)).max())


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
