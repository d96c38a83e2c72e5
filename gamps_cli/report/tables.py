"""Table 1: model accuracy, Q error and gradient cosine per method (mean and 95% CI)."""

from __future__ import annotations

import pandas as pd

from gamps_cli.report.stats import mean_ci

TABLE1_METRICS = ("accuracy", "q_mse", "cosine_oracle", "cosine_exact")
METRIC_LABELS = {
    "accuracy": "p_hat accuracy",
    "q_mse": "Q MSE",
    "cosine_oracle": "cosine (oracle)",
    "cosine_exact": "cosine (exact)",
}
# Paper's Table 1 (10 runs, 95% CI); its cosine column is the oracle reference (SPEC §2).
PAPER_TABLE1 = {
    ("ml", "accuracy"): (0.765, 0.001),
    ("ml", "q_mse"): (11.803, 0.158),
    ("ml", "cosine_oracle"): (0.449, 0.041),
    ("gamps", "accuracy"): (0.357, 0.004),
    ("gamps", "q_mse"): (633.835, 12.697),
    ("gamps", "cosine_oracle"): (1.000, 0.000),
}
METHOD_LABELS = {"ml": "ML", "gamps": "GAMPS"}


def table1_frame(evals: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """Long table: one row per (method, N, q, metric) with mean, CI half-width, runs and
    the paper's value. ``evals`` is :meth:`Store.evaluations_frame` (gridworld rows)."""
    rows = []
    if evals.empty:
        return pd.DataFrame(columns=["method", "n_trajectories", "q", "model_fit", "metric", "mean", "ci95", "runs", "paper_mean", "paper_ci95"])
    if "model_fit" not in evals:
        evals = evals.assign(model_fit="exact")
    for (weighting, n, q, fit), grp in evals.groupby(["weighting", "n_trajectories", "q", "model_fit"], sort=False):
        for metric in TABLE1_METRICS:
            if metric not in grp:
                continue
            m, h, k = mean_ci(grp[metric].to_numpy(dtype=float), confidence)
            pm, ph = PAPER_TABLE1.get((weighting, metric), (float("nan"), float("nan")))
            rows.append({"method": METHOD_LABELS.get(weighting, weighting), "n_trajectories": int(n), "q": float(q),
                         "model_fit": fit, "metric": metric, "mean": m, "ci95": h, "runs": k, "paper_mean": pm, "paper_ci95": ph})
    order = {"ML": 0, "GAMPS": 1}
    df = pd.DataFrame(rows)
    return df.sort_values(by=["n_trajectories", "q", "model_fit", "method"], key=lambda c: c.map(order) if c.name == "method" else c,
                          kind="stable").reset_index(drop=True)


def fmt_ci(mean: float, half: float) -> str:
    if pd.isna(mean):
        return "-"
    digits = 3
    if pd.isna(half):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {half:.{digits}f}"


def table1_wide(df: pd.DataFrame) -> pd.DataFrame:
    """One row per (method, N, q), one column per metric (``mean ± ci``) and its paper value."""
    out = []
    for (method, n, q, fit), grp in df.groupby(["method", "n_trajectories", "q", "model_fit"], sort=False):
        row = {"method": method, "N": n, "q": q, "model fit": fit, "runs": int(grp["runs"].max())}
        for _, r in grp.iterrows():
            label = METRIC_LABELS[r["metric"]]
            row[label] = fmt_ci(r["mean"], r["ci95"])
            if not pd.isna(r["paper_mean"]):
                row[f"{label} [paper]"] = fmt_ci(r["paper_mean"], r["paper_ci95"])
        out.append(row)
    return pd.DataFrame(out)
