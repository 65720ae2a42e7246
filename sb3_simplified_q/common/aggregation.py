"""
Aggregate results over seeds as the paper does (Agarwal et al., 2021, with ``rliable``): interquartile mean (IQM)
with 95% stratified bootstrap confidence intervals, probability of improvement, and learning curves of success and
P-stop rates averaged per block of episodes.

Scores are arrays of shape ``(n_runs, n_tasks)``: one row per seed, one column per env.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np


def _metrics() -> Any:
    from rliable import metrics

    return metrics


def _interval_estimates(
    score_dict: dict[str, Any], func: Any, reps: int, confidence: float, seed: int
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """``rliable``'s stratified bootstrap (over runs, within each task), seeded."""
    from rliable import library

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # arch's notice about its future default generator
        return library.get_interval_estimates(
            score_dict, func, reps=reps, confidence_interval_size=confidence, random_state=np.random.RandomState(seed)
        )


def iqm(scores: np.ndarray) -> float:
    """
    Interquartile mean of all the scores (the mean of the middle 50%).

    :param scores: Scores of shape ``(n_runs, n_tasks)``
    :return: The IQM
    """
    return float(_metrics().aggregate_iqm(np.asarray(scores, dtype=np.float64)))


def aggregate_scores(
    score_dict: dict[str, np.ndarray], reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> dict[str, dict[str, Any]]:
    """
    IQM, mean and their stratified bootstrap confidence intervals per algorithm.

    :param score_dict: Algorithm -> scores ``(n_runs, n_tasks)``
    :param reps: Number of bootstrap resamples
    :param confidence: Size of the confidence interval
    :param seed: Seed of the bootstrap
    :return: Algorithm -> ``iqm``, ``iqm_ci`` ([low, high]), ``mean``, ``mean_ci``, ``n_runs``, ``n_tasks``
    """
    metrics = _metrics()
    scores = {name: np.asarray(value, dtype=np.float64).reshape(len(value), -1) for name, value in score_dict.items()}

    def iqm_and_mean(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    points, intervals = _interval_estimates(scores, iqm_and_mean, reps, confidence, seed)
    return {
        name: {
            "iqm": float(points[name][0]),
            "iqm_ci": [float(intervals[name][0, 0]), float(intervals[name][1, 0])],
            "mean": float(points[name][1]),
            "mean_ci": [float(intervals[name][0, 1]), float(intervals[name][1, 1])],
            "n_runs": int(scores[name].shape[0]),
            "n_tasks": int(scores[name].shape[1]),
        }
        for name in scores
    }


def probability_of_improvement(
    score_dict: dict[str, np.ndarray],
    pairs: list[tuple[str, str]],
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, dict[str, Any]]:
    """
    Probability that a run of algorithm ``x`` scores higher than a run of algorithm ``y`` on the same task, averaged
    over tasks, with its stratified bootstrap confidence interval.

    :param score_dict: Algorithm -> scores ``(n_runs, n_tasks)``
    :param pairs: ``(x, y)`` pairs of algorithm names
    :param reps: Number of bootstrap resamples
    :param confidence: Size of the confidence interval
    :param seed: Seed of the bootstrap
    :return: ``"x > y"`` -> ``probability``, ``ci`` ([low, high])
    """
    if not pairs:
        return {}
    metrics = _metrics()
    unknown = {name for pair in pairs for name in pair} - set(score_dict)
    if unknown:
        raise ValueError(f"Unknown algorithms {sorted(unknown)} in the pairs, known: {sorted(score_dict)}")
    pair_scores = {
        f"{x} > {y}": (np.asarray(score_dict[x], dtype=np.float64), np.asarray(score_dict[y], dtype=np.float64))
        for x, y in pairs
    }
    points, intervals = _interval_estimates(pair_scores, metrics.probability_of_improvement, reps, confidence, seed)
    return {
        key: {"probability": float(points[key]), "ci": [float(intervals[key][0]), float(intervals[key][1])]}
        for key in pair_scores
    }


def block_rates(flags: np.ndarray, block: int = 10) -> np.ndarray:
    """
    Rate of a per-episode flag (success, P-stop) in consecutive blocks of ``block`` episodes (an incomplete last
    block is dropped), as the paper's learning curves "averaged at every 10 episodes".

    :param flags: Per-episode booleans
    :param block: Episodes per block
    :return: Rates of shape ``(n_blocks,)``
    """
    if block < 1:
        raise ValueError(f"block must be at least 1, got {block}")
    flags = np.asarray(flags, dtype=np.float64)
    n_blocks = len(flags) // block
    return flags[: n_blocks * block].reshape(n_blocks, block).mean(axis=1)


def learning_curve(
    curves: list[np.ndarray], reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    IQM over runs at each point of a learning curve, with stratified bootstrap confidence intervals; curves are
    cut to the shortest.

    :param curves: One curve per run (e.g. ``block_rates`` of its episodes)
    :param reps: Number of bootstrap resamples
    :param confidence: Size of the confidence interval
    :param seed: Seed of the bootstrap
    :return: IQM, lower and upper bounds, each of shape ``(n_points,)``
    """
    metrics = _metrics()
    length = min(len(curve) for curve in curves)
    if length == 0:
        raise ValueError("Every learning curve needs at least one point")
    stacked = np.stack([np.asarray(curve[:length], dtype=np.float64) for curve in curves])  # (runs, points)
    points, intervals = _interval_estimates(
        {"curve": stacked[:, None, :]},  # (runs, 1 task, points)
        lambda x: np.array([metrics.aggregate_iqm(x[..., t]) for t in range(length)]),
        reps,
        confidence,
        seed,
    )
    return points["curve"], intervals["curve"][0], intervals["curve"][1]
