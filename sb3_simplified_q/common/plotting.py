"""
The paper's figures as PNG files (matplotlib, headless): learning curves of the success and P-stop rates, heat maps
of feature dot products, Q-values against the maximum realisable return, and action-frequency histograms.
The numbers come from ``aggregation`` and ``diagnostics``; these functions only draw.
"""

from __future__ import annotations

import os
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import LogNorm

from sb3_simplified_q.common.aggregation import block_rates, learning_curve
from sb3_simplified_q.common.diagnostics import action_histograms, max_realisable_return, probe

#: label -> (x, iqm, low, high) of one metric
Curves = dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


def _save(fig: plt.Figure, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_learning_curves(success: Curves, p_stop: Curves, path: str, block: int = 10) -> str:
    """
    Success rate (left) and P-stop rate (right) per block of online episodes: IQM over seeds with its 95% CI.

    :param success: Label -> (episode at the end of each block, IQM, CI low, CI high) of the success rate
    :param p_stop: The same for the P-stop rate
    :param path: PNG file
    :param block: Episodes per block (for the axis label)
    :return: The path
    """
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, curves, title in ((axes[0], success, "Success rate"), (axes[1], p_stop, "P-stop rate")):
        for label, (x, mid, low, high) in curves.items():
            ax.plot(x, mid, label=label)
            ax.fill_between(x, low, high, alpha=0.25)
        ax.set(title=title, xlabel=f"online episode (rate per {block} episodes)", ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("IQM over seeds (95% CI)")
    axes[0].legend(loc="best", fontsize="small")
    return _save(fig, path)


def plot_evaluations(evaluations: list[dict[str, Any]], path: str) -> str:
    """
    Held-out success and P-stop rates against online attempts (attempt 0: after the offline phase), as
    ``HeldOutEvalCallback.history`` records them, with Wilson 95% intervals of each evaluation.

    :param evaluations: Records with ``episodes``, ``success_rate``, ``p_stop_rate`` and ``n_episodes`` (default 50)
    :param path: PNG file
    :return: The path
    """
    if not evaluations:
        raise ValueError("No evaluation to plot")
    x = np.array([record["episodes"] for record in evaluations])
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for key, label in (("success_rate", "success"), ("p_stop_rate", "P-stop")):
        rates = np.array([record[key] for record in evaluations])
        n = np.array([record.get("n_episodes", 50) for record in evaluations])
        low, high = wilson_interval(rates, n)
        ax.plot(x, rates, marker="o", label=label)
        ax.fill_between(x, low, high, alpha=0.2)
    ax.set(xlabel="online attempts (0: after the offline phase)", ylabel="held-out rate (95% CI)", ylim=(-0.02, 1.02))
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return _save(fig, path)


def wilson_interval(rates: np.ndarray, n: np.ndarray, z: float = 1.96) -> tuple[np.ndarray, np.ndarray]:
    """
    Wilson score interval of binomial proportions.

    :param rates: Observed proportions
    :param n: Numbers of trials
    :param z: Normal quantile (1.96: 95%)
    :return: Lower and upper ends
    """
    rates, n = np.asarray(rates, dtype=np.float64), np.asarray(n, dtype=np.float64)
    centre = (rates + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(rates * (1 - rates) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def plot_feature_dots(matrices: dict[str, np.ndarray], path: str, clip: float = 1e4) -> str:
    """
    Heat maps of ``min(Phi(s, a)^T Phi(s', a'), clip)`` over the same state-action pairs, one per model
    (e.g. after the offline phase and after the online phase), on one logarithmic colour scale.

    :param matrices: Label -> dot matrix ``(B, B)``
    :param path: PNG file
    :param clip: Upper end of the colour scale
    :return: The path
    """
    fig, axes = plt.subplots(1, len(matrices), figsize=(4.2 * len(matrices), 3.8), squeeze=False, constrained_layout=True)
    positive = [m[m > 0] for m in matrices.values() if np.any(m > 0)]
    low = max(min((float(p.min()) for p in positive), default=1e-3), 1e-3)
    image = None
    for ax, (label, matrix) in zip(axes[0], matrices.items()):
        image = ax.imshow(np.clip(matrix, low, clip), norm=LogNorm(vmin=low, vmax=clip), cmap="viridis")
        ax.set(title=label, xlabel="state-action pair")
    axes[0, 0].set_ylabel("state-action pair")
    fig.colorbar(image, ax=axes[0].tolist(), label=r"$\min(\Phi(s,a)^\top\Phi(s',a'), 10^4)$")
    return _save(fig, path)


def plot_q_values(q_values: dict[str, np.ndarray], max_return: float, path: str) -> str:
    """
    Q-value estimates of the same state-action pairs per model, sorted, against the maximum realisable return.

    :param q_values: Label -> Q-values ``(B,)``
    :param max_return: ``1 / (1 - gamma)`` for rewards in [0, 1]
    :param path: PNG file
    :return: The path
    """
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for label, values in q_values.items():
        ax.plot(np.sort(values), label=label)
    ax.axhline(max_return, color="k", linestyle="--", label=f"max realisable return {max_return:g}")
    ax.set(xlabel="state-action pair (sorted by Q)", ylabel="Q-value (ensemble min)", title="Q-value estimates")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return _save(fig, path)


def plot_action_histograms(frequencies: dict[str, tuple[np.ndarray, np.ndarray]], path: str) -> str:
    """
    Frequency of actions per action dimension, one bar series per source (e.g. demos, policy after offline/online).

    :param frequencies: Label -> (frequencies ``(action_dim, bins)``, bin edges ``(bins + 1,)``)
    :param path: PNG file
    :return: The path
    """
    action_dim = next(iter(frequencies.values()))[0].shape[0]
    columns = min(action_dim, 4)
    rows = -(-action_dim // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 2.8 * rows), squeeze=False, constrained_layout=True)
    for dim, ax in enumerate(axes.flat):
        if dim >= action_dim:
            ax.set_visible(False)
            continue
        for label, (freq, edges) in frequencies.items():
            ax.stairs(freq[dim], edges, label=label)
        ax.set(title=f"action[{dim}]", xlim=(edges[0], edges[-1]))
    axes[0, 0].set_ylabel("frequency")
    axes[0, 0].legend(fontsize="x-small")
    return _save(fig, path)


def learning_curves_from_logs(
    episode_logs: dict[str, list[list[dict[str, Any]]]], path: str, block: int = 10, reps: int = 2000, seed: int = 0
) -> str:
    """
    The paper's learning curves from episode logs: per run, the success and P-stop rates per block of episodes;
    per label, their IQM over runs with 95% stratified bootstrap CIs (curves cut to the shortest run).

    :param episode_logs: Label (e.g. algorithm) -> one episode log (``read_episode_log``) per run
    :param path: PNG file
    :param block: Episodes per block
    :param reps: Number of bootstrap resamples
    :param seed: Seed of the bootstrap
    :return: The path
    """
    curves: dict[str, Curves] = {"success": {}, "p_stop": {}}
    for label, logs in episode_logs.items():
        for key in curves:
            rates = [block_rates(np.array([row[key] for row in rows]), block) for rows in logs]
            if min(len(r) for r in rates) == 0:
                raise ValueError(f"{label}: a run has fewer than {block} online episodes, too few for a learning curve")
            mid, low, high = learning_curve(rates, reps=reps, seed=seed)
            runs = f"{len(logs)} run" + ("s" if len(logs) > 1 else "")
            curves[key][f"{label} ({runs})"] = (block * np.arange(1, len(mid) + 1), mid, low, high)
    return plot_learning_curves(curves["success"], curves["p_stop"], path, block)


def read_progress(path: str) -> dict[str, np.ndarray]:
    """
    Columns of an SB3 ``progress.csv`` as float arrays (NaN where a row has no value), with ``"progress"`` added:
    offline gradient steps, then the last of them plus the env steps online (the x axis of a two-phase run).

    :param path: The CSV file
    :return: Column name -> values
    """
    import csv

    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    if not rows:
        raise ValueError(f"{path}: no logged row")
    columns = {key: np.array([_to_float(row.get(key)) for row in rows]) for key in rows[0]}
    offline = columns.get("offline/gradient_steps", np.full(len(rows), np.nan))
    online = columns.get("time/total_timesteps", np.full(len(rows), np.nan))
    offline_end = float(np.nanmax(offline)) if np.any(np.isfinite(offline)) else 0.0
    last = 0.0
    progress = np.empty(len(rows))
    for i, (off, on) in enumerate(zip(offline, online)):
        last = on + offline_end if np.isfinite(on) else (off if np.isfinite(off) else last)
        progress[i] = last
    columns["progress"] = progress
    return columns


def _to_float(value: str | None) -> float:
    try:
        return float(value) if value not in (None, "") else np.nan
    except ValueError:
        return np.nan


def plot_training_diagnostics(progress_csv: str, path: str, dim_names: list[str] | None = None) -> str:
    """
    The ``diag/`` entries that ``CriticDiagnosticsCallback`` logs, against training progress (offline gradient steps,
    then env steps): the fraction of demo states where the critic's action gradient at ``pi(s)`` points toward the
    demo action (per action dimension, 0.5 is chance), Q of demo, policy and uniform actions, the per-dimension
    demo-action error of the deterministic policy, and the entropy coefficient.

    :param progress_csv: The run's ``progress.csv``
    :param path: PNG file
    :param dim_names: Names of the action dimensions (default: their indices)
    :return: The path
    """
    columns = read_progress(progress_csv)
    x = columns["progress"]
    dims = sorted(int(key.rsplit("_", 1)[1]) for key in columns if key.startswith("diag/grad_alignment_"))
    if not dims:
        raise ValueError(f"{progress_csv}: no diag/ entries (log them with CriticDiagnosticsCallback)")
    names = dim_names or [str(d) for d in dims]
    offline_end = columns.get("offline/gradient_steps")
    boundary = float(np.nanmax(offline_end)) if offline_end is not None and np.any(np.isfinite(offline_end)) else None
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.6))

    def draw(ax: plt.Axes, key: str, label: str, **kwargs: Any) -> None:
        values = columns.get(key)
        if values is not None:
            ok = np.isfinite(values)
            ax.plot(x[ok], values[ok], label=label, **kwargs)

    for d, name in zip(dims, names):
        draw(axes[0], f"diag/grad_alignment_{d}", name)
        draw(axes[2], f"diag/action_error_{d}", name)
    axes[0].axhline(0.5, color="k", lw=0.8, ls="--")
    axes[0].set(title="dQ/da at pi(s) toward the demo action", ylabel="fraction of demo states", ylim=(-0.02, 1.02))
    for key, label in (("diag/q_data", "Q(demo action)"), ("diag/q_pi", "Q(pi)"), ("diag/q_uniform", "Q(uniform)")):
        draw(axes[1], key, label)
    axes[1].set(title="Q-values on demo states")
    axes[2].set(title="demo-action error of pi (per dim)", ylabel="mean squared error")
    draw(axes[3], "diag/ent_coef", "ent_coef")
    axes[3].set(title="entropy coefficient", yscale="log")
    for ax in axes:
        if boundary is not None:
            ax.axvline(boundary, color="gray", lw=0.8)
        ax.set_xlabel("offline gradient steps, then + env steps")
        ax.grid(alpha=0.3)
    for ax in axes[:3]:
        ax.legend(fontsize="x-small", ncol=2)
    return _save(fig, path)


def diagnostic_figures(models: dict[str, Any], observations: Any, actions: Any, out_dir: str, prefix: str = "") -> list[str]:
    """
    The paper's diagnostics of models on the same state-action pairs (e.g. after the offline and the online phase):
    feature dot heat maps and Q-values against ``1 / (1 - gamma)`` (models with a critic), action histograms of the
    stored actions and of each policy.

    :param models: Label -> model
    :param observations: Observations of the pairs (``sample_state_actions``)
    :param actions: Their actions in [-1, 1]
    :param out_dir: Folder of the PNG files
    :param prefix: Prefix of the file names
    :return: The paths written
    """
    probes = {label: probe(model, observations, actions) for label, model in models.items()}
    with_critic = {label: arrays for label, arrays in probes.items() if "q_values" in arrays}
    paths = []
    if with_critic:
        gamma = next(model.gamma for label, model in models.items() if label in with_critic)
        paths.append(
            plot_feature_dots(
                {label: arrays["feature_dots"] for label, arrays in with_critic.items()},
                os.path.join(out_dir, f"{prefix}feature_dots.png"),
            )
        )
        paths.append(
            plot_q_values(
                {label: arrays["q_values"] for label, arrays in with_critic.items()},
                max_realisable_return(gamma),
                os.path.join(out_dir, f"{prefix}q_values.png"),
            )
        )
    frequencies = {"stored actions": action_histograms(next(iter(probes.values()))["data_actions"])}
    frequencies.update({f"policy {label}": action_histograms(arrays["policy_actions"]) for label, arrays in probes.items()})
    paths.append(plot_action_histograms(frequencies, os.path.join(out_dir, f"{prefix}actions.png")))
    return paths
