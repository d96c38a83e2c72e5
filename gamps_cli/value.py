"""Q-functions: exact dynamic programming on tabular MDPs.

All functions take a transition tensor ``P_SAS[s, a, s']``, rewards ``R_SA``, the policy
table ``pi_SA`` and the discount, and are differentiable (autograd flows through the
linear solve), which the tests use as one of the references.
"""

from __future__ import annotations

import torch

DTYPE = torch.float64


def policy_transition(P_SAS: torch.Tensor, pi_SA: torch.Tensor) -> torch.Tensor:
    """``P_pi[s, s'] = sum_a pi(a|s) P[s, a, s']``."""
    return torch.einsum("sa,sat->st", pi_SA, P_SAS)


def evaluate_policy(
    P_SAS: torch.Tensor, R_SA: torch.Tensor, pi_SA: torch.Tensor, gamma: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact ``(Q^{pi,P}, V^{pi,P})`` of the infinite-horizon discounted MDP.

    Solves ``(I - gamma P_pi) V = r_pi`` and sets ``Q = R + gamma P V``.
    """
    n = P_SAS.shape[0]
    r_pi = (pi_SA * R_SA).sum(-1)
    A = torch.eye(n, dtype=P_SAS.dtype) - gamma * policy_transition(P_SAS, pi_SA)
    V = torch.linalg.solve(A, r_pi)
    Q = R_SA + gamma * torch.einsum("sat,t->sa", P_SAS, V)
    return Q, V


def discounted_visitation(
    P_SAS: torch.Tensor, pi_SA: torch.Tensor, mu_S: torch.Tensor, gamma: float
) -> torch.Tensor:
    """``d(s) = sum_t gamma^t Pr(s_t = s)`` from ``s_0 ~ mu`` (unnormalised: sums to 1/(1-gamma))."""
    n = P_SAS.shape[0]
    A = torch.eye(n, dtype=P_SAS.dtype) - gamma * policy_transition(P_SAS, pi_SA)
    return torch.linalg.solve(A.T, mu_S)


def expected_return(
    P_SAS: torch.Tensor, R_SA: torch.Tensor, pi_SA: torch.Tensor, mu_S: torch.Tensor, gamma: float
) -> torch.Tensor:
    """``J = E_{s_0 ~ mu}[V(s_0)]``."""
    _, V = evaluate_policy(P_SAS, R_SA, pi_SA, gamma)
    return mu_S @ V


def softmax_policy_gradient(
    P_SAS: torch.Tensor, R_SA: torch.Tensor, logits_SA: torch.Tensor, mu_S: torch.Tensor, gamma: float
) -> torch.Tensor:
    """Closed-form ``grad_theta J`` of a tabular softmax policy, ``[S, A]``.

    Policy gradient theorem with the discounted visitation:
    ``dJ/dtheta[s, b] = d(s) pi(b|s) (Q(s, b) - V(s))``.
    """
    pi = torch.softmax(logits_SA, dim=-1)
    Q, V = evaluate_policy(P_SAS, R_SA, pi, gamma)
    d = discounted_visitation(P_SAS, pi, mu_S, gamma)
    return d[:, None] * pi * (Q - V[:, None])
