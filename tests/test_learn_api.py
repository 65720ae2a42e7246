"""
The plumbing around the update: ``learn()`` runs the offline phase once and passes its arguments on, the logger is
shared by both phases, BC samples the right store, and ``save`` stores what it should. Small and fast.
"""

import json
import math
import zipfile

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from sb3_simplified_q import BC, SimplifiedQ
from sb3_simplified_q.data.datasets import DemoDataset, Episode
from tests.conftest import ChainEnv, chain_demos

ARGS = dict(
    learning_rate=1e-3,
    batch_size=8,
    gamma=0.9,
    n_steps=2,
    ent_coef=0.1,
    cql_alpha=1.0,
    cql_mode="weighted",
    ntk_coef=0.1,
    ntk_mode="gram",
    use_target_network=False,
    deterministic_backup=True,
    learning_starts=0,
    train_freq=(1, "episode"),
    gradient_steps=2,
    policy_kwargs=dict(net_arch=[8]),
    seed=0,
    device="cpu",
)


class Recorder(BaseCallback):
    """Counts its calls and remembers the logger of each call."""

    def __init__(self):
        super().__init__()
        self.loggers = []

    def _on_step(self) -> bool:
        self.loggers.append(self.model.logger)
        return True


def chain_model(offline_gradient_steps: int, **kwargs) -> SimplifiedQ:
    env = ChainEnv(n_states=3, horizon=5)
    return SimplifiedQ(
        "MlpPolicy", env, demos=chain_demos(env), offline_gradient_steps=offline_gradient_steps, **{**ARGS, **kwargs}
    )


@pytest.mark.parametrize("offline_gradient_steps", [1, 3])
def test_learn_runs_the_offline_phase_once_with_the_callback_and_one_logger(offline_gradient_steps):
    model = chain_model(offline_gradient_steps)
    callback = Recorder()
    model.learn(10, callback=callback, log_interval=1)
    assert model._offline_steps_done == offline_gradient_steps
    # one call per offline gradient step, then one per env step (the last episode runs to its end)
    assert model.num_timesteps >= 10
    assert callback.n_calls == offline_gradient_steps + model.num_timesteps
    # both phases log to the same logger
    assert len({id(logger) for logger in callback.loggers}) == 1
    assert model._n_updates == offline_gradient_steps + 2 * model._episode_num
    first = model.num_timesteps
    model.learn(5, callback=callback, reset_num_timesteps=False)
    assert model._offline_steps_done == offline_gradient_steps and model.num_timesteps >= first + 5


def test_learn_keeps_a_custom_logger():
    model = chain_model(2)
    logger = configure(None, [""])
    model.set_logger(logger)
    model.learn(5, log_interval=1)
    assert model.logger is logger and model._custom_logger is True
    model.learn(5, log_interval=1)
    assert model.logger is logger


def test_learn_passes_log_interval_on(tmp_path):
    model = chain_model(0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(10, log_interval=1)  # an episode is at most 5 steps: at least 2 episodes, one dump each
    rows = (tmp_path / "progress.csv").read_text().strip().splitlines()
    assert len(rows) - 1 == model._episode_num >= 2


def test_learn_offline_progress_bar(capsys):
    model = chain_model(3)
    model.learn(5, progress_bar=True)
    assert "offline" in capsys.readouterr().err


def test_n_updates_is_logged_but_not_to_tensorboard():
    model = chain_model(0)
    model.learn(10)
    logger = model.logger
    assert logger.name_to_value["train/n_updates"] == model._n_updates > 0
    assert logger.name_to_excluded["train/n_updates"] == ("tensorboard",)


@pytest.mark.parametrize("ent_coef", [0.1, "auto_0.5"])
def test_save_stores_no_network_twice(ent_coef, tmp_path):
    """The zip's data holds no module or demo set (they are in the state dicts or reloaded), and loading works."""
    model = chain_model(1, ent_coef=ent_coef)
    model.learn(5)
    model.save(tmp_path / "model")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        data = json.loads(archive.read("data"))
        names = set(archive.namelist())
    for key in ("actor", "critic", "critic_target", "_demo_dataset", "_critic_head_parameters"):
        assert key not in data, key
    assert "pytorch_variables.pth" in names
    loaded = SimplifiedQ.load(tmp_path / "model", env=model.get_env())
    if ent_coef == 0.1:
        assert loaded.ent_coef_tensor.item() == pytest.approx(0.1)
    else:
        assert th.equal(loaded.log_ent_coef, model.log_ent_coef)


def _bc_demos(env: ChainEnv) -> DemoDataset:
    obs = np.stack([env.obs(i) for i in range(env.n_states)])
    marker = np.full((env.n_states - 1, 1), 0.9, np.float32)  # demo action 0.9; online actions are 0.1
    episode = Episode(
        observations={"obs": obs[:-1]},
        next_observations={"obs": obs[1:]},
        actions=marker,
        rewards=np.zeros(env.n_states - 1, np.float32),
        dones=np.eye(env.n_states - 1, dtype=bool)[-1],
    )
    return DemoDataset(episodes=[episode])


def _fill_online(model, env: ChainEnv, n: int = 12) -> None:
    for t in range(n):
        obs, next_obs = env.obs(t % env.n_states)[None], env.obs((t + 1) % env.n_states)[None]
        model.replay_buffer.add(obs, next_obs, np.full((1, 1), 0.1), np.zeros(1), np.array([t % 4 == 3]), [{}])


@pytest.mark.parametrize("with_demos", [True, False])
def test_bc_samples_the_demo_store_or_falls_back_on_the_online_store(with_demos):
    env = ChainEnv(n_states=4)
    model = BC("MlpPolicy", env, demos=_bc_demos(env) if with_demos else None, batch_size=16, seed=0, device="cpu")
    model.set_logger(configure(None, [""]))
    _fill_online(model, env)
    batches = []
    original = model._sample
    model._sample = lambda batch_size, offline: batches.append(original(batch_size, offline)) or batches[-1]
    model.train(gradient_steps=2, batch_size=16)  # offline by default
    model.learn(3)
    expected = 0.9 if with_demos else 0.1
    assert len(batches) == 5
    assert all(th.allclose(batch.actions, th.full_like(batch.actions, expected)) for batch in batches)
    assert model._n_updates == 5
    assert model.logger.name_to_value["train/n_updates"] == 5
    assert model.logger.name_to_excluded["train/n_updates"] == ("tensorboard",)


def test_bc_learn_passes_callback_log_interval_and_progress_bar(tmp_path, capsys):
    env = ChainEnv(n_states=4)
    model = BC("MlpPolicy", env, demos=_bc_demos(env), batch_size=8, seed=0, device="cpu")
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = Recorder()
    model.learn(6, callback=callback, log_interval=3, progress_bar=True)
    assert callback.n_calls == 6
    rows = (tmp_path / "progress.csv").read_text().strip().splitlines()
    assert len(rows) - 1 == 2  # dumps after steps 3 and 6
    assert "offline" in capsys.readouterr().err


def test_bc_defaults_and_arguments_reach_the_model(tmp_path):
    """BC's documented defaults, and each constructor argument arrives where SB3 keeps it."""
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_simplified_q.data.buffers import DemoReplayBuffer

    env = ChainEnv()
    model = BC("MlpPolicy", env)
    assert (model.learning_rate, model.buffer_size, model.batch_size) == (3e-4, 1_000_000, 512)
    assert model._stats_window_size == 100 and model.verbose == 0 and model.learning_starts == 0
    assert model.replay_buffer_class is DemoReplayBuffer and model._offline_steps_done == 0
    assert model.demo_paths is None and model.demo_filter_key is None and model.demo_key_map is None
    model = BC(
        "MlpPolicy",
        make_vec_env(ChainEnv, n_envs=2),
        buffer_size=77,
        batch_size=9,
        replay_buffer_kwargs=dict(demo_ratio=0.25),
        demo_filter_key="train",
        demo_key_map={"a": "b"},
        stats_window_size=7,
        tensorboard_log=str(tmp_path),
        policy_kwargs=dict(net_arch=[5]),
        verbose=1,
        seed=3,
        device="cpu",
    )
    assert (model.buffer_size, model.batch_size, model._stats_window_size, model.verbose, model.seed) == (77, 9, 7, 1, 3)
    assert model.replay_buffer.demo_ratio == 0.25 and model.replay_buffer.n_envs == 2
    assert model.policy_kwargs["net_arch"] == [5] and model.tensorboard_log == str(tmp_path)
    assert model.demo_filter_key == "train" and model.demo_key_map == {"a": "b"}
    with_demos = BC("MlpPolicy", env, demos=_bc_demos(env), batch_size=8, device="cpu")
    assert with_demos.replay_buffer.demo_size() > 0
    with pytest.raises(AssertionError, match="action space"):
        BC("MlpPolicy", "CartPole-v1")


@pytest.mark.parametrize("target_clip", [1.0, 0.9])
def test_bc_target_clip_bounds_the_pre_tanh_mean_at_a_bound_target(target_clip):
    """Demo actions at the bound +1: unclipped, the pre-tanh mean keeps growing; clipped, it settles at atanh(clip)."""
    env = ChainEnv(n_states=4)
    obs = np.stack([env.obs(i) for i in range(env.n_states)])
    episode = Episode(
        observations={"obs": obs[:-1]},
        next_observations={"obs": obs[1:]},
        actions=np.ones((env.n_states - 1, 1), np.float32),
        rewards=np.zeros(env.n_states - 1, np.float32),
        dones=np.eye(env.n_states - 1, dtype=bool)[-1],
    )
    model = BC(
        "MlpPolicy",
        env,
        demos=DemoDataset(episodes=[episode]),
        bc_target_clip=target_clip,
        learning_rate=1e-2,
        batch_size=8,
        seed=0,
        device="cpu",
        policy_kwargs=dict(net_arch=[16]),
    )
    states = th.as_tensor(obs[:-1])
    means = []
    for _ in range(2):
        model.learn(500)
        with th.no_grad():
            means.append(model.policy.actor.get_action_dist_params(states)[0].squeeze(-1))
    if target_clip < 1.0:  # measured: 1.4713-1.4723 after 500 and 1000 steps
        assert th.allclose(means[-1], th.full_like(means[-1], math.atanh(target_clip)), atol=0.01)
        assert th.allclose(means[0], means[1], atol=0.01)
    else:  # measured: 2.51-2.61 after 250 steps, 2.80-3.45 after 750, still rising
        assert (means[0] > 2.5).all() and (means[1] > means[0] + 0.05).all()
    with pytest.raises(ValueError, match="bc_target_clip"):
        BC("MlpPolicy", env, bc_target_clip=0.0)
    with pytest.raises(ValueError, match="bc_target_clip"):
        SimplifiedQ("MlpPolicy", env, bc_target_clip=1.5)
