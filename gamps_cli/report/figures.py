"""Figures: learning curves (Figures 2 and 3) and the weight heatmaps (Figure 1b/1c).

Each figure is split into a loader that returns a DataFrame and a plotter that returns a
matplotlib ``Figure`` (object-oriented API, no pyplot global state).
"""

from __future__ import annotations

import pandas as pd
import torch
from matplotlib.figure import Figure

from envs import gridworld as gw
from gamps_cli.data import TrajectoryBatch
from gamps_cli.policies import Policy
from gamps_cli.weighting import gradient_aware_weights, ml_weights

ALGO_COLOURS = {"gamps": "tab:red", "ml": "tab:blue", "reinforce": "tab:green", "gpomdp": "tab:purple"}
ALGO_LABELS = {"gamps": "GAMPS", "ml": "ML", "reinforce": "REINFORCE", "gpomdp": "G(PO)MDP"}


def curves(iterations: pd.DataFrame) -> pd.DataFrame:
    """Mean and standard deviation of the return per (N, algo, k) over runs."""
    if iterations.empty:
        return pd.DataFrame(columns=["n_trajectories", "algo", "k", "mean", "std", "runs"])
    g = iterations.groupby(["n_trajectories", "algo", "k"])["return"]
    out = pd.DataFrame({"mean": g.mean(), "std": g.std(ddof=1).fillna(0.0), "runs": g.count()}).reset_index()
    return out


def plot_curves(agg: pd.DataFrame, title: str = "") -> Figure:
    """One panel per dataset size N; a mean ± std band per algorithm."""
    sizes = sorted(agg["n_trajectories"].unique())
    ncols = 2 if len(sizes) == 4 else max(len(sizes), 1)
    nrows = -(-max(len(sizes), 1) // ncols)
    fig = Figure(figsize=(4.6 * ncols, 3.6 * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, sharey=True).reshape(-1)
    for ax, n in zip(axes, sizes):
        sub = agg[agg["n_trajectories"] == n]
        for algo in [a for a in ALGO_COLOURS if a in set(sub["algo"])] + sorted(set(sub["algo"]) - set(ALGO_COLOURS)):
            c = sub[sub["algo"] == algo].sort_values("k")
            colour = ALGO_COLOURS.get(algo)
            runs = int(c["runs"].max())
            ax.plot(c["k"], c["mean"], color=colour, label=f"{ALGO_LABELS.get(algo, algo)} ({runs} runs)")
            ax.fill_between(c["k"], c["mean"] - c["std"], c["mean"] + c["std"], color=colour, alpha=0.2, linewidth=0)
        ax.set_title(f"N = {n}")
        ax.set_xlabel("iteration")
        ax.set_ylabel("average return")
        ax.grid(alpha=0.3)
    for ax in axes[len(sizes):]:
        ax.set_visible(False)
    axes[0].legend(loc="lower right", fontsize="small")
    if title:
        fig.suptitle(title)
    return fig


def weight_mass(policy: Policy, batch: TrajectoryBatch, gamma: float, q: float = 2.0) -> pd.DataFrame:
    """Normalised mass per (s, a): the empirical state-action distribution (ML weighting)
    and the GAMPS weights, one row per (s, a)."""
    obs, act = batch.obs_NT[batch.mask_NT], batch.act_NT[batch.mask_NT]
    idx = obs * gw.N_ACTIONS + act
    out = {}
    for name, w in (("ml", ml_weights(batch)), ("gamps", gradient_aware_weights(policy, batch, gamma, q))):
        mass = torch.zeros(gw.N_STATES * gw.N_ACTIONS, dtype=torch.float64).index_add_(0, idx, w[batch.mask_NT])
        out[name] = (mass / mass.sum()).numpy()
    flat = torch.arange(gw.N_STATES * gw.N_ACTIONS)
    s, a = flat // gw.N_ACTIONS, flat % gw.N_ACTIONS
    return pd.DataFrame({"state": s.numpy(), "row": (s // gw.N_COLS).numpy(), "col": (s % gw.N_COLS).numpy(),
                         "action": a.numpy(), **out})


def top_upper_actions(mass: pd.DataFrame, k: int = 2) -> list[int]:
    """The ``k`` actions most used in the upper area (by empirical frequency)."""
    upper = mass[mass["row"] < 2]
    return upper.groupby("action")["ml"].sum().sort_values(ascending=False).index[:k].tolist()


def plot_weights(mass: pd.DataFrame, actions: list[int]) -> Figure:
    """Figure 1b/1c: 5x5 heatmaps, rows = (empirical, GAMPS), columns = actions; each
    map normalised by its maximum."""
    fig = Figure(figsize=(3.2 * len(actions), 6.0), layout="constrained")
    axes = fig.subplots(2, len(actions), squeeze=False)
    for r, (name, label) in enumerate((("ml", "empirical δ (ML)"), ("gamps", "GAMPS weights η"))):
        for c, a in enumerate(actions):
            sub = mass[mass["action"] == a].sort_values("state")
            grid = sub[name].to_numpy().reshape(gw.N_ROWS, gw.N_COLS)
            top = grid.max()
            im = axes[r][c].imshow(grid / top if top > 0 else grid, cmap="viridis", vmin=0, vmax=1)
            axes[r][c].set_title(f"{label}, action {a}", fontsize="small")
            axes[r][c].set_xticks(range(gw.N_COLS))
            axes[r][c].set_yticks(range(gw.N_ROWS))
            axes[r][c].axhline(1.5, color="white", linewidth=1.5)  # the area boundary
            for (y, x) in [(0, 0)]:
                axes[r][c].text(x, y, "G", ha="center", va="center", color="white", fontweight="bold")
    fig.colorbar(im, ax=axes, shrink=0.6, label="normalised mass")
    return fig
