import csv

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure

from sb3_simplified_q import BC, SimplifiedQ
from sb3_simplified_q.data.datasets import DemoDataError, record_episodes, write_robomimic_hdf5
from tests.conftest import DictImageEnv

SMALL = dict(batch_size=16, gradient_steps=5, policy_kwargs=dict(net_arch=[16, 16]))


class ZeroPolicy:
    """A 'demonstrator' that always outputs the same action (easy to clone)."""

    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float32)

    def __call__(self, obs):
        return self.action


@pytest.fixture(scope="module")
def pendulum_demos():
    import gymnasium as gym

    env = gym.make("Pendulum-v1", max_episode_steps=30)
    dataset, stats = record_episodes(env, ZeroPolicy([1.0]), n_episodes=3, only_success=False)
    assert stats["kept"] == 3 and len(dataset) == 90
    return dataset


@pytest.fixture(scope="module")
def image_demos():
    dataset, _ = record_episodes(
        DictImageEnv(episode_length=10), ZeroPolicy([0.5, -0.5, 0.0]), n_episodes=3, only_success=False
    )
    return dataset


def test_demos_from_hdf5_path(pendulum_demos, tmp_path):
    path = tmp_path / "demos.hdf5"
    write_robomimic_hdf5(path, pendulum_demos)
    model = SimplifiedQ("MlpPolicy", "Pendulum-v1", demos=str(path), **SMALL)
    assert model.replay_buffer.demo_size() == len(pendulum_demos)
    assert model.replay_buffer.online_size() == 0
    # Pendulum's action space is [-2, 2]: the demo action 1.0 is stored scaled to 0.5
    batch = model.replay_buffer.sample(8, offline=True)
    assert th.allclose(batch.actions, th.full_like(batch.actions, 0.5))
    # a list of paths concatenates
    model2 = SimplifiedQ("MlpPolicy", "Pendulum-v1", demos=[path, path], **SMALL)
    assert model2.replay_buffer.demo_size() == 2 * len(pendulum_demos)


def test_bad_demo_file_names_the_file(tmp_path):
    missing = tmp_path / "nope.hdf5"
    with pytest.raises(DemoDataError, match=r"nope\.hdf5"):
        SimplifiedQ("MlpPolicy", "Pendulum-v1", demos=str(missing))
    not_hdf5 = tmp_path / "text.hdf5"
    not_hdf5.write_text("hello")
    with pytest.raises(DemoDataError, match=r"text\.hdf5"):
        SimplifiedQ("MlpPolicy", "Pendulum-v1", demos=str(not_hdf5))


def test_learn_offline_trains_from_demos_and_logs(pendulum_demos, tmp_path):
    model = SimplifiedQ("MlpPolicy", "Pendulum-v1", demos=pendulum_demos, seed=0, **SMALL)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn_offline(20, log_interval=10)
    assert model._offline_steps_done == 20 and model._n_updates == 20
    assert model.num_timesteps == 0  # the env was not touched
    assert model.replay_buffer.online_size() == 0
    rows = list(csv.DictReader(open(tmp_path / "progress.csv")))
    assert [int(row["offline/gradient_steps"]) for row in rows] == [10, 20]
    for key in ("critic_loss", "td_loss", "cql_loss", "ntk_loss", "actor_loss", "ent_coef", "q_mean", "q_max"):
        assert np.isfinite(float(rows[-1][f"train/{key}"])), key


def test_offline_phase_runs_once_then_online(pendulum_demos, tmp_path):
    write_robomimic_hdf5(tmp_path / "demos.hdf5", pendulum_demos)
    model = SimplifiedQ(
        "MlpPolicy",
        "Pendulum-v1",
        demos=tmp_path / "demos.hdf5",
        offline_gradient_steps=25,
        learning_rate=1e-3,
        online_learning_rate=5e-5,
        seed=0,
        **SMALL,
    )
    model.learn(400)  # two Pendulum episodes: 2 x 5 online gradient steps after the offline phase
    assert model._offline_steps_done == 25
    assert model._n_updates == 25 + 2 * 5
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(5e-5)
    assert model.replay_buffer.online_size() == 400
    model.save(tmp_path / "o2o")
    loaded = SimplifiedQ.load(tmp_path / "o2o", env=model.get_env())
    assert loaded._offline_steps_done == 25
    loaded.learn(200)  # no second offline phase after load
    assert loaded._offline_steps_done == 25
    assert loaded._n_updates == model._n_updates + 5
    assert loaded.actor.optimizer.param_groups[0]["lr"] == pytest.approx(5e-5)
    # the demo file came back with the model's configuration (in-memory datasets are not saved)
    assert loaded.replay_buffer.demo_size() == len(pendulum_demos)


def test_offline_phase_with_dict_images_and_augmentation(image_demos):
    model = SimplifiedQ("MultiInputPolicy", DictImageEnv(episode_length=10), demos=image_demos, seed=0, **SMALL)
    assert model.replay_buffer.augment_offline
    model.learn_offline(5)
    model.learn(20)
    assert model._n_updates == 5 + 2 * 5


def test_bc_learns_the_demo_action(pendulum_demos, tmp_path):
    model = BC("MlpPolicy", "Pendulum-v1", demos=pendulum_demos, batch_size=32, learning_rate=1e-3, seed=0)
    obs = np.stack([e.observations["obs"][0] for e in pendulum_demos.episodes])
    model.learn(300)
    actions, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(actions, 1.0, atol=0.1)  # the demonstrator's action, in env units
    assert model.logger.name_to_value["train/bc_loss"] < 0.01
    model.save(tmp_path / "bc")
    loaded = BC.load(tmp_path / "bc")
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], actions, atol=1e-6)
