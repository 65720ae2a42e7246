"""Minari through the real library: round trips on the grasp's demos, Minari's own DataCollector, the import guard."""

import importlib.util
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import minari
import numpy as np
import pytest

import sb3_simplified_q.envs  # noqa: F401 - registers the envs
from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.data.datasets import load_robomimic_hdf5, record_episodes, write_robomimic_hdf5
from sb3_simplified_q.data.sources import load_demos
from sb3_simplified_q.envs.demonstrators import make_demonstrator

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: Tolerance on the wrist images after a Minari round trip: minari's HDF5 backend stores uint8 images of shape
#: (H, W, 3) as JPEG (PIL's default quality 75), which is lossy. Measured on the scripted demos' 64x64 frames: mean
#: absolute pixel error 7.0 (3 full demos) and 8.6 (these short ones), 99th percentile 62, maximum 213 at sharp colour
#: edges (chroma subsampling), so the bound is on the mean and the 99th percentile (docs/datasets.md)
IMAGE_MEAN_ABS = 12.0
IMAGE_P99_ABS = 96


def export_demos(argv):
    spec = importlib.util.spec_from_file_location("script_export_demos", os.path.join(REPO, "scripts", "export_demos.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main(argv)


@pytest.fixture(scope="module", params=["VacuumGraspState-v0", "VacuumGrasp-v0"])
def grasp_demos(request, tmp_path_factory):
    """Two short scripted demos of the grasp (12 steps each), the first flagged successful."""
    env = gym.make(request.param, max_episode_steps=12)
    dataset, _ = record_episodes(env, make_demonstrator(env, seed=0), n_episodes=2, only_success=False)
    env.close()
    dataset.episodes[0].success = True
    path = tmp_path_factory.mktemp("demos") / "demos.hdf5"
    write_robomimic_hdf5(path, dataset)
    return request.param, path


def test_hdf5_to_minari_to_hdf5(grasp_demos, tmp_path, minari_store):
    env_id, path = grasp_demos
    original = load_robomimic_hdf5(path)
    export_demos(["--demos", str(path), "--to", "minari", "--dataset-id", "grasp/round-trip-v0"])
    exported = minari.load_dataset("grasp/round-trip-v0")  # the real library reads what was written
    assert exported.total_episodes == 2 and exported.total_steps == len(original)
    assert exported.spec.env_spec.id == env_id
    for episode, expected in zip(exported.iterate_episodes(), original.episodes):
        np.testing.assert_array_equal(episode.actions, expected.actions)
        np.testing.assert_array_equal(episode.rewards, expected.rewards)
        np.testing.assert_array_equal(episode.terminations, expected.dones)
        assert bool(episode.infos["is_success"][-1]) == expected.success
    back = tmp_path / "back.hdf5"
    export_demos(["--demos", "minari:grasp/round-trip-v0", "--to", "hdf5", "--out", str(back)])
    found = load_robomimic_hdf5(back)
    assert found.num_episodes == original.num_episodes and len(found) == len(original)
    assert found.env_args["env_name"] == env_id
    for a, b in zip(found.episodes, original.episodes):
        for name in ("actions", "rewards", "dones"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.success == b.success
        for group in ("observations", "next_observations"):
            for key, expected in getattr(b, group).items():
                value = getattr(a, group)[key]
                assert value.shape == expected.shape and value.dtype == expected.dtype
                if key == "image":  # JPEG in minari's HDF5 backend
                    error = np.abs(value.astype(np.int16) - expected.astype(np.int16))
                    p99 = np.percentile(error, 99)
                    print(f"{env_id} {group}/{key}: mean abs {error.mean():.2f}, p99 {p99}, max {error.max()}")
                    assert error.mean() <= IMAGE_MEAN_ABS and p99 <= IMAGE_P99_ABS
                else:
                    np.testing.assert_array_equal(value, expected)


class _SameInfoKeys(gym.Wrapper):
    """Gives every info a ``TimeLimit.truncated`` entry (rl_zoo3's patched TimeLimit adds it at truncation only)."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, {"TimeLimit.truncated": False, **info}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {"TimeLimit.truncated": bool(truncated), **info}


def test_data_collector_dataset_loads(minari_store):
    """A dataset recorded by Minari's own DataCollector on the grasp loads as it is, success flags included."""
    # rl_zoo3, once imported (other tests of the session do), patches gymnasium's TimeLimit to add
    # info["TimeLimit.truncated"] on the truncating step only; the DataCollector needs the same keys at every step
    env = minari.DataCollector(_SameInfoKeys(gym.make("VacuumGraspState-v0", max_episode_steps=10)), record_infos=True)
    demonstrator = make_demonstrator(env.env, seed=0)
    lengths = []
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        demonstrator.reset()
        done, steps = False, 0
        while not done:
            obs, _, terminated, truncated, _ = env.step(demonstrator(obs))
            done, steps = terminated or truncated, steps + 1
        lengths.append(steps)
    env.create_dataset(
        "grasp/collector-v0",
        algorithm_name="scripted",
        author="test",
        author_email="test",
        code_permalink="test",
        description="test",
    )
    model_env = gym.make("VacuumGraspState-v0")
    dataset = load_demos("minari:grasp/collector-v0", env=model_env)
    assert [len(episode) for episode in dataset.episodes] == lengths
    assert dataset.env_args["env_name"] == "VacuumGraspState-v0"
    model = SimplifiedQ("MultiInputPolicy", model_env, demos="minari:grasp/collector-v0", buffer_size=1000, seed=0)
    assert model.replay_buffer.demo_size() == sum(lengths)


def test_minari_is_imported_only_when_asked():
    code = "import sys, sb3_simplified_q, sb3_simplified_q.data; print('minari' in sys.modules, 'jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


@pytest.mark.parametrize("name", ["buffers", "datasets", "latent_cache"])
def test_old_import_paths_warn_and_are_the_new_modules(name):
    import importlib

    sys.modules.pop(f"sb3_simplified_q.common.{name}", None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        old = importlib.import_module(f"sb3_simplified_q.common.{name}")
    assert old is importlib.import_module(f"sb3_simplified_q.data.{name}")
    assert any(
        issubclass(w.category, DeprecationWarning) and f"sb3_simplified_q.data.{name}" in str(w.message) for w in caught
    )
