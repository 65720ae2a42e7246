"""Asynchronous acting and learning (``async_learning=True``): counts, weights, callbacks, errors, interruption, resume."""

import os
import shutil
import threading
import time

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_simplified_q import CQL, SimplifiedQ
from sb3_simplified_q.common.async_learning import AsyncRunner
from sb3_simplified_q.common.callbacks import AtomicCheckpointCallback, resume_from
from tests.conftest import ChainEnv, chain_demos

KWARGS = dict(batch_size=32, buffer_size=5000, learning_starts=0, seed=0, policy_kwargs=dict(net_arch=[32, 32]))


class SlowChain(ChainEnv):
    """The chain env with a wall-time cost per step, so that acting and learning overlap."""

    def __init__(self, step_s: float = 0.002, **kwargs):
        super().__init__(**kwargs)
        self.step_s = step_s

    def step(self, action):
        time.sleep(self.step_s)
        return super().step(action)


def make(env=None, algo=SimplifiedQ, **kwargs):
    env = env or SlowChain(n_states=4, horizon=8)
    return algo("MlpPolicy", env, demos=chain_demos(env, 4), async_learning=True, **{**KWARGS, **kwargs})


class Recorder(BaseCallback):
    """Records, at each rollout start, the updates done and the learner's target; raises after ``stop_after`` steps."""

    def __init__(self, stop_after=None):
        super().__init__()
        self.stop_after = stop_after
        self.rollouts = []
        self.threads = set()

    def _on_rollout_start(self) -> None:
        runner = self.model._async_runner
        self.rollouts.append((self.model.num_timesteps, self.model._n_updates, runner.target_updates()))

    def _on_step(self) -> bool:
        self.threads.add(threading.current_thread().name)
        if self.stop_after is not None and self.num_timesteps >= self.stop_after:
            raise KeyboardInterrupt
        return True


@pytest.mark.parametrize("utd", [1.0, 0.5, 2.0])
def test_async_does_as_many_updates_as_the_utd_bound_allows(utd):
    model = make(async_utd=utd)
    callback = Recorder()
    model.learn(200, callback=callback)
    assert model._n_updates == int(utd * model.num_timesteps)
    assert model._async_runner is None and model._async_update_debt < 1.0
    # callbacks run in the calling thread (the actor), never in the learner's
    assert callback.threads == {threading.current_thread().name}
    # the learner never ran ahead of the bound
    assert all(updates <= target for _, updates, target in callback.rollouts)


def test_a_callback_that_stops_the_run_leaves_the_completed_rollouts_their_updates():
    """A callback that stops the run (``on_step`` returns False) while the learner lags: the learner still does the
    updates owed for the rollouts completed before (what the serial schedule did), and none is left owed."""

    class StopInThirdRollout(BaseCallback):
        def __init__(self):
            super().__init__()
            self.rollouts, self.boundary = 0, None

        def _on_rollout_start(self) -> None:
            self.rollouts += 1
            if self.rollouts == 3:
                self.boundary = self.model.num_timesteps

        def _on_step(self) -> bool:
            return self.rollouts < 3

    # (the actor never waits: the learner falls behind); the goal, 11 steps away, is out of an 8-step episode's reach, so
    # that every rollout is a whole episode of 8 steps whatever the policy does
    model = make(env=SlowChain(n_states=12, horizon=8), async_max_lag=None)
    train = model.train

    def slow_train(*args, **kwargs):
        time.sleep(0.01)
        return train(*args, **kwargs)

    model.train = slow_train
    callback = StopInThirdRollout()
    model.learn(10_000, callback=callback)
    assert callback.boundary == 16 and model.num_timesteps > callback.boundary  # two rollouts of 8 steps, then one step
    # (the learner may also have done the stopped rollout's update, if it took that step's target before the stop)
    assert callback.boundary <= model._n_updates <= model.num_timesteps and model._async_update_debt == 0


def test_async_learner_and_actor_overlap_and_the_lag_bound_holds():
    model = make(async_max_lag=0)
    callback = Recorder()
    model.learn(120, callback=callback)
    # with max_lag=0 every rollout starts once the learner has done every update owed so far
    assert all(updates == target for _, updates, target in callback.rollouts)
    model = make(async_max_lag=None)
    callback = Recorder()
    model.learn(120, callback=callback)
    # without it the actor ran ahead of the learner at some rollout start
    assert any(updates < target for _, updates, target in callback.rollouts)


def test_published_weights_reach_the_actor():
    model = make(async_publish_interval=5)
    seen = []

    class Snapshot(BaseCallback):
        def _on_rollout_start(self) -> None:
            runner = self.model._async_runner
            seen.append((runner.n_published, runner.acting_policy.actor.latent_pi[0].weight.detach().clone()))

        def _on_step(self) -> bool:
            return True

    initial = model.policy.actor.latent_pi[0].weight.detach().clone()
    model.learn(150, callback=Snapshot())
    published = [weights for count, weights in seen if count > 0]
    assert published and not th.equal(published[-1], initial)
    # predict() during the run used the acting copy, which holds what was published last
    assert model._n_updates >= 5 * max(count for count, _ in seen)


def test_async_predict_uses_the_acting_policy_while_learning():
    model = make()
    model.learn(50)
    runner = AsyncRunner(model, 1.0, None, 60)
    with th.no_grad():
        for param in runner.acting_policy.actor.parameters():
            param.zero_()
    model._async_runner = runner
    try:
        obs = np.eye(4, dtype=np.float32)[0]
        # a zeroed actor outputs tanh(0) = 0 in every dimension, the model's own actor does not
        assert np.allclose(model.predict(obs, deterministic=True)[0], 0.0)
    finally:
        model._async_runner = None
    assert not np.allclose(model.predict(obs, deterministic=True)[0], 0.0)


def test_self_imitation_and_logging_through_async_learn():
    env = SlowChain(n_states=3, horizon=6)
    model = make(env)
    demo_before = model.replay_buffer.demo_size()
    model.learn(150, log_interval=1)
    # every successful online episode is added to the demo store
    assert model.replay_buffer.n_self_imitated > 0
    assert model.replay_buffer.demo_size() > demo_before
    assert model.replay_buffer.online_size() == model.num_timesteps


def test_learner_error_stops_the_actor_with_the_cause():
    model = make()

    def broken_train(*args, **kwargs):
        raise FloatingPointError("NaN in the critic loss")

    model.train = broken_train
    with pytest.raises(RuntimeError, match="learner thread failed") as info:
        model.learn(500)
    assert isinstance(info.value.__cause__, FloatingPointError)
    assert model._async_runner is None
    assert model.num_timesteps < 500
    assert not any(thread.name == "sb3-learner" for thread in threading.enumerate())


def test_ctrl_c_writes_a_checkpoint_and_the_run_resumes(tmp_path):
    env = SlowChain(n_states=4, horizon=8)
    model = make(env, async_max_lag=None)
    checkpoints = AtomicCheckpointCallback(save_freq=10_000, save_path=str(tmp_path), save_on_training_end=False)
    with pytest.warns(UserWarning, match="checkpoint written"):
        with pytest.raises(KeyboardInterrupt):
            model.learn(400, callback=[checkpoints, Recorder(stop_after=100)])
    assert not any(thread.name == "sb3-learner" for thread in threading.enumerate())
    stopped_steps, stopped_updates = model.num_timesteps, model._n_updates
    resumed = resume_from(str(tmp_path), env=SlowChain(n_states=4, horizon=8))
    # the checkpoint holds the model and both stores as they were at the interruption
    assert resumed.num_timesteps == stopped_steps and resumed._n_updates == stopped_updates
    assert resumed.replay_buffer.online_size() == model.replay_buffer.online_size()
    # (the interrupt came from on_step, which SB3 calls after counting the step and before storing it)
    assert stopped_steps - 1 <= model.replay_buffer.online_size() <= stopped_steps
    assert resumed.replay_buffer.demo_size() == model.replay_buffer.demo_size()
    assert resumed.async_learning and resumed._async_update_debt == pytest.approx(stopped_steps - stopped_updates)
    # the resumed run does the updates still owed, then one per new step
    resumed.learn(400 - stopped_steps, reset_num_timesteps=False)
    assert resumed._n_updates == resumed.num_timesteps


def test_async_save_load_and_sb3_checkpoints_during_the_run(tmp_path):
    from stable_baselines3.common.callbacks import CheckpointCallback

    model = make(algo=CQL)
    model.learn(120, callback=CheckpointCallback(save_freq=40, save_path=str(tmp_path), save_replay_buffer=True))
    saved = sorted(p for p in os.listdir(tmp_path) if p.endswith(".zip"))
    assert len(saved) == 3
    loaded = CQL.load(tmp_path / "rl_model_120_steps.zip", env=SlowChain(n_states=4, horizon=8))
    assert loaded.async_learning and loaded.critic_target is not None and loaded.num_timesteps == 120
    loaded.load_replay_buffer(tmp_path / "rl_model_replay_buffer_120_steps.pkl")
    # SB3's CheckpointCallback saves in on_step, before that step's transition is stored (as in serial learning)
    assert loaded.replay_buffer.online_size() == 119
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps >= 180


def test_async_arguments_are_checked():
    env = ChainEnv()
    for kwargs, match in [
        ({"async_utd": 0.0}, "async_utd"),
        ({"async_max_lag": -1}, "async_max_lag"),
        ({"async_publish_interval": 0}, "async_publish_interval"),
        ({"use_sde": True}, "use_sde"),
    ]:
        with pytest.raises(ValueError, match=match):
            SimplifiedQ("MlpPolicy", env, async_learning=True, **kwargs)


def test_realtime_grasp_env_steps_at_10_hz():
    import sb3_simplified_q.envs  # noqa: F401

    env = gym.make("VacuumGraspState-v0", realtime=True)
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(5):
        env.step(np.zeros(7, dtype=np.float32))
    elapsed = time.perf_counter() - start
    assert 0.5 <= elapsed < 0.9
    fast = gym.make("VacuumGraspState-v0")
    fast.reset(seed=0)
    start = time.perf_counter()
    for _ in range(5):
        fast.step(np.zeros(7, dtype=np.float32))
    assert time.perf_counter() - start < 0.4


def test_async_learner_steps_the_bf16_critic_with_bf16_copy_adam(monkeypatch):
    """Under mixed_precision="bf16" the learner thread steps the critic with Bf16CopyAdam; the critic reads its copies;
    the heads' compiled kernels run in the learner thread (where a C++ compiler is there to compile them)."""
    from sb3_simplified_q.common.optimizers import Bf16CopyAdam
    from sb3_simplified_q.simplified_q import policies
    from sb3_simplified_q.simplified_q.policies import EnsembleLinear

    monkeypatch.setattr(policies, "COMPILED_HEADS_MIN_NUMEL", 1)  # (the test's features are small)
    threads = set()
    decide = policies.compiled_heads

    def recorded(*args):
        taken = decide(*args)
        if taken:
            threads.add(threading.current_thread().name)
        return taken

    monkeypatch.setattr(policies, "compiled_heads", recorded)
    model = make(policy_kwargs=dict(net_arch=[32, 32], mixed_precision="bf16"))
    assert isinstance(model.critic.optimizer, Bf16CopyAdam)
    model.learn(60)
    assert model._n_updates == model.num_timesteps >= 60
    assert threads and threading.main_thread().name not in threads  # the heads' kernels ran in the learner thread
    if any(map(shutil.which, ("g++", "c++"))):
        assert policies.HEADS_Q.available and policies.HEADS_FEATURES_GRAD.available
    for layer in (m for m in model.critic.modules() if isinstance(m, EnsembleLinear)):
        assert layer._bf16_weight() is layer.weight.bf16_copy[1]
        assert th.equal(layer.weight.bf16_copy[1], layer.weight.detach().bfloat16())
