"""Success-rate evaluation of a model or policy on any env of the package (``info["is_success"]`` at the last step)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


def _act_function(model_or_policy: Any, deterministic: bool) -> Any:
    """``obs -> action`` from an SB3 model or policy (``predict``) or a plain callable."""
    if hasattr(model_or_policy, "predict"):
        return lambda obs: model_or_policy.predict(obs, deterministic=deterministic)[0]
    if callable(model_or_policy):
        return model_or_policy
    raise TypeError(f"Expected an SB3 model or policy (with predict) or a callable obs -> action, got {model_or_policy!r}")


def evaluate_policy_success(
    model_or_policy: Any,
    env: gym.Env,
    n_episodes: int = 50,
    deterministic: bool = True,
    seed: int = 0,
) -> dict[str, Any]:
    """
    Roll out a model or policy and report its success rate.

    Episode ``k`` is reset with ``seed + k``, so two policies evaluated with the same seed face the same initial
    states. An episode succeeds when the info of its last step has ``is_success`` true; it counts as a P-stop when
    that info has ``p_stop`` true (envs without ``p_stop`` have none).

    :param model_or_policy: An SB3 model or policy (``predict(obs, deterministic)``), or a callable ``obs -> action``
        in the env's action units (its ``reset()`` is called after each env reset when it exists)
    :param env: A Gymnasium env (not vectorised) whose episodes end by termination or truncation
    :param n_episodes: Number of episodes
    :param deterministic: Use the deterministic action of an SB3 model or policy
    :param seed: Seed of the first episode
    :return: ``success_rate``, ``p_stop_rate``, ``mean_return``, ``std_return``, ``mean_length``, ``n_episodes`` and the
        per-episode lists ``successes``, ``p_stops``, ``returns``, ``lengths``
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be at least 1, got {n_episodes}")
    act = _act_function(model_or_policy, deterministic)
    successes, p_stops, returns, lengths = [], [], [], []
    for episode in range(n_episodes):
        obs, info = env.reset(seed=seed + episode)
        if hasattr(model_or_policy, "reset") and not hasattr(model_or_policy, "predict"):
            model_or_policy.reset()
        episode_return, length, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            episode_return += float(reward)
            length += 1
            done = terminated or truncated
        successes.append(bool(info.get("is_success", False)))
        p_stops.append(bool(info.get("p_stop", False)))
        returns.append(episode_return)
        lengths.append(length)
    return {
        "success_rate": float(np.mean(successes)),
        "p_stop_rate": float(np.mean(p_stops)),
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "mean_length": float(np.mean(lengths)),
        "n_episodes": n_episodes,
        "successes": successes,
        "p_stops": p_stops,
        "returns": returns,
        "lengths": lengths,
    }
