"""
Learning test on the state mode of the grasping env: a short offline + online run of Simplified Q with the main job's
settings must grasp on held-out attempts.
"""

from __future__ import annotations

import os

import gymnasium as gym
import pytest
import torch as th

import sb3_simplified_q.envs  # noqa: F401 - registers the envs
from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.common.callbacks import HeldOutEvalCallback
from sb3_simplified_q.envs import ensure_demos

ENV_ID = "VacuumGraspState-v0"
OFFLINE_STEPS = 2500
ONLINE_ATTEMPTS = 20
EVAL_ATTEMPTS = 20


def short_run(demos: str, seed: int, **overrides) -> tuple[float, float]:
    """Offline phase, held-out evaluation, 20 online attempts, held-out evaluation: the two success rates."""
    from torch import nn

    kwargs = dict(
        learning_rate=3e-4,
        batch_size=256,
        buffer_size=20_000,
        train_freq=(1, "episode"),
        gradient_steps=60,
        n_steps=3,
        gamma=0.99,
        ent_coef=0.01,
        cql_alpha=1.0,
        cql_mode="weighted",
        ntk_coef=0.2,
        ntk_mode="gram",
        actor_bc_coef=0.4,
        actor_bc_scale="q",
        use_target_network=False,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], qf=[256, 256]), activation_fn=nn.Tanh, critic_activation_fn=nn.ReLU),
    )
    env = gym.make(ENV_ID)
    env.reset(seed=seed)
    model = SimplifiedQ("MultiInputPolicy", env, demos=demos, seed=seed, **{**kwargs, **overrides})
    held_out = HeldOutEvalCallback(gym.make(ENV_ID), eval_every=0, n_eval_episodes=EVAL_ATTEMPTS, max_episodes=ONLINE_ATTEMPTS)
    model.learn_offline(OFFLINE_STEPS)
    held_out.init_callback(model)
    offline = held_out.evaluate()["success_rate"]
    model.learn(ONLINE_ATTEMPTS * 60, callback=held_out)
    online = held_out.evaluate()["success_rate"]
    assert held_out.episodes == ONLINE_ATTEMPTS
    return offline, online


@pytest.fixture(scope="module")
def state_demos(tmp_path_factory) -> str:
    return ensure_demos(str(tmp_path_factory.mktemp("demos") / "state_50.hdf5"), ENV_ID, n=50, verbose=0)


@pytest.mark.slow
def test_simplified_q_learns_to_grasp_in_state_mode(state_demos):
    """
    Measured success over 20 held-out attempts (seeds 0, 1, 2) after 2500 offline gradient steps and after 20 more
    online attempts: 10% then 70%, 55% then 65%, 45% then 30%. The paper's settings without the actor's BC term
    reach 0% after 2500 offline steps (docs/results.md). Threshold: at least 15% after the online attempts (seed 0).
    """
    th.set_num_threads(1)
    offline, online = short_run(state_demos, seed=0)
    assert online >= 0.15, (offline, online)


if __name__ == "__main__":  # measure the thresholds: python tests/test_learning_grasp.py
    path = ensure_demos("demos/VacuumGraspState-v0_50.hdf5", ENV_ID, n=50, verbose=0)
    for seed in (0, 1, 2):
        print(seed, short_run(os.path.abspath(path), seed), flush=True)
