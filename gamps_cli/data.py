"""Trajectory batches: padded ``[N, T]`` tensors with a validity mask, and their Parquet form.

A dataset on disk has one row per transition with the columns
``trajectory, t, state, action, reward, next_state, terminated, truncated,
behaviour_logp``; vector observations or actions are spread over columns
``state_0 .. state_{d-1}`` (likewise ``next_state_k``, ``action_k``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch

from gamps_cli.errors import CorruptArtifactError

COLUMNS = ("trajectory", "t", "reward", "terminated", "truncated", "behaviour_logp")


@dataclass(frozen=True)
class TrajectoryBatch:
    """N trajectories padded to the longest length T (shape suffixes name the dimensions).

    Discrete observations/actions are int64 ``[N, T]``; continuous ones float64
    ``[N, T, D]``. Padding entries hold zeros and must be masked by ``mask_NT``, whose
    rows are prefixes of ones.
    """

    obs_NT: torch.Tensor
    act_NT: torch.Tensor
    rew_NT: torch.Tensor
    next_obs_NT: torch.Tensor
    terminated_NT: torch.Tensor
    truncated_NT: torch.Tensor
    logp_b_NT: torch.Tensor
    mask_NT: torch.Tensor

    @property
    def n_trajectories(self) -> int:
        return int(self.mask_NT.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.mask_NT.shape[1])

    @property
    def lengths_N(self) -> torch.Tensor:
        return self.mask_NT.sum(1)

    @property
    def n_transitions(self) -> int:
        return int(self.mask_NT.sum())

    def valid(self, x_NT: torch.Tensor) -> torch.Tensor:
        """The entries of a ``[N, T, ...]`` tensor at real transitions, in (i, t) order."""
        return x_NT[self.mask_NT]

    def to_frame(self) -> pd.DataFrame:
        """One row per real transition (see the module docstring for the columns)."""
        m = self.mask_NT
        idx_i, idx_t = torch.nonzero(m, as_tuple=True)
        cols: dict[str, np.ndarray] = {
            "trajectory": idx_i.numpy().astype(np.int32),
            "t": idx_t.numpy().astype(np.int32),
        }
        _spread(cols, "state", self.obs_NT[m])
        _spread(cols, "action", self.act_NT[m])
        cols["reward"] = self.rew_NT[m].numpy()
        _spread(cols, "next_state", self.next_obs_NT[m])
        cols["terminated"] = self.terminated_NT[m].numpy()
        cols["truncated"] = self.truncated_NT[m].numpy()
        cols["behaviour_logp"] = self.logp_b_NT[m].numpy()
        return pd.DataFrame(cols)

    @classmethod
    def from_frame(cls, df: pd.DataFrame, source: str = "dataset") -> "TrajectoryBatch":
        """Inverse of :meth:`to_frame`; raises :class:`CorruptArtifactError` on bad tables."""
        missing = [c for c in COLUMNS if c not in df.columns]
        if missing or not _has(df, "state") or not _has(df, "action") or not _has(df, "next_state"):
            raise CorruptArtifactError(f"{source} lacks the columns {missing or 'state/action/next_state'}: "
                                       "delete it and rerun the stage that made it")
        traj = df["trajectory"].to_numpy(np.int64)
        t = df["t"].to_numpy(np.int64)
        if len(df) == 0 or traj.min() < 0 or t.min() < 0:
            raise CorruptArtifactError(f"{source} holds no transitions or negative indices: delete it and rerun the stage that made it")
        n, horizon = int(traj.max()) + 1, int(t.max()) + 1
        mask = torch.zeros(n, horizon, dtype=torch.bool)
        mask[traj, t] = True
        if int(mask.sum()) != len(df) or bool((mask[:, 1:] & ~mask[:, :-1]).any()):
            raise CorruptArtifactError(f"{source} has duplicate or missing time steps: delete it and rerun the stage that made it")

        def pad(values: np.ndarray) -> torch.Tensor:
            v = torch.from_numpy(np.array(values, copy=True))
            out = torch.zeros((n, horizon) + tuple(v.shape[1:]), dtype=v.dtype)
            out[traj, t] = v
            return out

        return cls(
            obs_NT=pad(_gather(df, "state")),
            act_NT=pad(_gather(df, "action")),
            rew_NT=pad(df["reward"].to_numpy(np.float64)),
            next_obs_NT=pad(_gather(df, "next_state")),
            terminated_NT=pad(df["terminated"].to_numpy(bool)),
            truncated_NT=pad(df["truncated"].to_numpy(bool)),
            logp_b_NT=pad(df["behaviour_logp"].to_numpy(np.float64)),
            mask_NT=mask,
        )


def _spread(cols: dict[str, np.ndarray], name: str, values: torch.Tensor) -> None:
    arr = values.numpy()
    if arr.ndim == 1:
        cols[name] = arr
    else:
        for k in range(arr.shape[1]):
            cols[f"{name}_{k}"] = arr[:, k]


def _has(df: pd.DataFrame, name: str) -> bool:
    return name in df.columns or f"{name}_0" in df.columns


def _gather(df: pd.DataFrame, name: str) -> np.ndarray:
    if name in df.columns:
        return df[name].to_numpy()
    k = 0
    parts = []
    while f"{name}_{k}" in df.columns:
        parts.append(df[f"{name}_{k}"].to_numpy())
        k += 1
    return np.stack(parts, axis=1)
