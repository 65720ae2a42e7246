"""Success-rate evaluation of a model or policy on any env of the package (``info["is_success"]`` at the last step)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th


def _act_function(model_or_policy: Any, deterministic: bool) -> Any:
    """``obs -> action`` from an SB3 model or policy (``predict``) or a plain callable."""
    if hasattr(model_or_policy, "predict"):
        return lambda obs: model_or_policy.predict(obs, deterministic=deterministic)[0]
    if callable(model_or_policy):
        return model_or_policy
    raise TypeError(f"Expected an SB3 model or policy (with predict) or a callable obs -> action, got {model_or_policy!r}")


def _repeat_batch(obs: Any, n: int) -> Any:
    """A batch of one observation (tensor or dict of tensors) repeated ``n`` times along the batch dimension."""
    if isinstance(obs, dict):
        return {key: _repeat_batch(value, n) for key, value in obs.items()}
    return obs.expand(n, *obs.shape[1:])


class CriticSelectedPolicy:
    """
    Act with the best of ``n_samples`` sampled actions by the critic: at each step, draw ``n_samples`` actions from
    the policy's acting actor (the averaged one when ``actor_ema_tau`` is on), add its deterministic action when
    ``include_mode``, score them with the ensemble minimum of the critics, ``min_i Q_i(s, a)``, and take the highest
    (the selection of EMaQ, Ghasemipour et al. 2021, and IDQL, Hansen-Estruch et al. 2023). A callable ``obs ->
    action`` in the env's units, for ``evaluate_policy_success``. The samples come from torch's global generator.

    :param model: A model of the package with a critic (``SimplifiedQ`` and its baselines; BC has none)
    :param n_samples: Sampled actions per step (at least 1)
    :param include_mode: Score the deterministic action too (it is taken when no sample scores higher)
    """

    def __init__(self, model: Any, n_samples: int = 10, include_mode: bool = True) -> None:
        if getattr(model, "critic", None) is None or not hasattr(model.critic, "q_and_features"):
            raise ValueError(f"CriticSelectedPolicy needs a model with a critic of the package, got {type(model).__name__}")
        if n_samples < 1:
            raise ValueError(f"n_samples must be at least 1, got {n_samples}")
        self.model = model
        self.n_samples = n_samples
        self.include_mode = include_mode

    def scored_candidates(self, obs: Any) -> tuple[th.Tensor, th.Tensor]:
        """
        The candidate actions of one observation and their scores.

        :param obs: One observation as the env gives it
        :return: Actions in ``[-1, 1]`` (the deterministic one first when ``include_mode``), shape ``(K, action_dim)``,
            and their ``min_i Q_i(s, a)``, shape ``(K,)``
        """
        policy = self.model.policy
        policy.set_training_mode(False)
        obs_tensor, _ = policy.obs_to_tensor(obs)
        with th.no_grad():
            actor = policy.acting_actor
            actions = actor(_repeat_batch(obs_tensor, self.n_samples), deterministic=False)
            if self.include_mode:
                actions = th.cat([actor(obs_tensor, deterministic=True), actions])
            critic = self.model.critic
            embedding = critic.embed(obs_tensor)
            q_values = critic.q_and_features(embedding.expand(len(actions), -1), actions)[0]
        return actions.float(), q_values.min(dim=0).values.reshape(-1).float()

    def __call__(self, obs: Any) -> np.ndarray:
        actions, scores = self.scored_candidates(obs)
        action = actions[scores.argmax()].cpu().numpy()
        return self.model.policy.unscale_action(action)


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
