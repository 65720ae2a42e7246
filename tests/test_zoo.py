import os
import subprocess
import sys

import optuna
import pytest
import rl_zoo3
import rl_zoo3.hyperparams_opt
from rl_zoo3 import train as zoo_train

from sb3_simplified_q import ALGOS, SimplifiedQ
from sb3_simplified_q.common.callbacks import latest_checkpoint, read_episode_log
from sb3_simplified_q.data.buffers import DictDemoReplayBuffer
from sb3_simplified_q.envs import demo_cache, ensure_demos
from sb3_simplified_q.zoo import (
    ExperimentManager,
    convert_params,
    cpu_scale_overrides,
    register,
    sample_params,
    yaml_namespace,
)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV_ID = "VacuumGraspState-v0"
EPISODE = 60
#: Tiny CPU runs: 2 online attempts, 10 offline gradient steps, small nets and batches
TINY = [
    "cpu_scale:True",
    "n_timesteps:120",
    "offline_gradient_steps:10",
    "batch_size:16",
    "gradient_steps:3",
    "policy_kwargs:'dict(net_arch=[32, 32])'",
]


@pytest.fixture(scope="module")
def state_demos(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("demos") / "state_3.hdf5")
    ensure_demos(path, ENV_ID, n=3, verbose=0)
    return path


def train(tmp_path, algo, *extra, params=(), demos=None):
    """Run scripts/train.py like the zoo's own tests; return the run folder."""
    hyperparams = [*TINY, *params]
    if algo == "bc":
        hyperparams = ["cpu_scale:True", "n_timesteps:30", "batch_size:16", "policy_kwargs:'dict(net_arch=[32])'", *params]
    if demos is not None:
        hyperparams.append(f"demos:'{demos}'")
    command = [sys.executable, os.path.join(REPO, "scripts", "train.py"), "--algo", algo, "--env", ENV_ID]
    command += ["-conf", os.path.join(REPO, "zoo_configs", f"{algo}.yml"), "--seed", "0", "-f", str(tmp_path / "logs")]
    command += ["--eval-freq", "-1", "--num-threads", "1", "--verbose", "0", *extra, "-params", *hyperparams]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    runs = [name for name in os.listdir(tmp_path / "logs" / algo) if name.startswith(f"{ENV_ID}_")]
    return str(tmp_path / "logs" / algo / max(runs, key=lambda name: int(name.rsplit("_", 1)[1]))) if runs else ""


def test_register_makes_the_package_known_to_the_zoo():
    register()
    register()  # idempotent
    for name, cls in ALGOS.items():
        assert rl_zoo3.ALGOS[name] is cls
        assert name in rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER
    assert zoo_train.ExperimentManager is ExperimentManager
    namespace = yaml_namespace()
    assert eval("DictDemoReplayBuffer", namespace) is DictDemoReplayBuffer
    assert eval("sb3_simplified_q.data.buffers.DictDemoReplayBuffer", namespace) is DictDemoReplayBuffer
    assert eval("dict(activation_fn=nn.Tanh)", namespace)["activation_fn"].__name__ == "Tanh"


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_samplers_and_configs(algo):
    trial = optuna.trial.FixedTrial(
        {
            "learning_rate": 1e-4,
            "batch_size_pow": 7,
            "online_lr_ratio": 0.5,
            "gradient_steps": 30,
            "n_steps": 3,
            "cql_alpha": 1.0,
            "ntk_coef": 0.2,
            "dr3_coef": 0.001,
            "tau": 0.005,
        }
    )
    params = sample_params(trial, 7, 1, {}, algo=algo)
    assert params["batch_size"] == 128 and params["learning_rate"] == 1e-4
    if algo == "bc":
        assert set(params) == {"learning_rate", "batch_size"}
    else:
        assert params["online_learning_rate"] == pytest.approx(5e-5)
        assert ("ntk_coef" in params) == (algo == "simplified_q") and ("tau" in params) == (algo in ("cql", "dr3", "sac_ln"))
    assert convert_params({"batch_size_pow": 6}) == {"batch_size": 64}
    # Every config has the five envs at paper scale and their CPU-scale variants
    config = os.path.join(REPO, "zoo_configs", f"{algo}.yml")
    for env_id in ("VacuumGrasp-v0", ENV_ID, "RobomimicLift-v0", "RobomimicCan-v0", "RobomimicSquare-v0"):
        assert "n_timesteps" in cpu_scale_overrides(config, env_id)
    with pytest.raises(ValueError, match="no cpu_scale entry"):
        cpu_scale_overrides(config, "Pendulum-v1")


def test_ensure_demos_records_once_and_checks_the_env(tmp_path, monkeypatch):
    path = str(tmp_path / "demos" / "d.hdf5")
    assert ensure_demos(path, ENV_ID, n=2, verbose=0) == path
    modified = os.path.getmtime(path)

    def fail(*args, **kwargs):
        raise AssertionError("the demos were recorded again")

    monkeypatch.setattr("sb3_simplified_q.envs.demonstrators.collect_demos", fail)
    # Cached: the same env given as the alias or as the base id with the same kwargs
    ensure_demos(path, ENV_ID, verbose=0)
    ensure_demos(path, "VacuumGrasp-v0", {"obs_mode": "state"}, verbose=0)
    assert os.path.getmtime(path) == modified
    with pytest.raises(ValueError, match="holds demos of VacuumGraspState-v0"):
        ensure_demos(path, "VacuumGrasp-v0", verbose=0)  # image mode
    assert demo_cache.IGNORED_ENV_KWARGS == ("render_mode",)
    ensure_demos(path, ENV_ID, {"render_mode": "rgb_array"}, verbose=0)


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_train_each_algorithm_through_the_zoo(tmp_path, algo, state_demos):
    run = train(tmp_path, algo, demos=state_demos)
    model = ALGOS[algo].load(os.path.join(run, f"{ENV_ID}.zip"))
    assert isinstance(model.replay_buffer, DictDemoReplayBuffer)  # named in the YAML, resolved by the manager
    assert os.path.isfile(os.path.join(run, ENV_ID, "config.yml"))
    if algo == "bc":
        assert model._n_updates == model._offline_steps_done == 30  # n_timesteps = gradient steps
        return
    rows = read_episode_log(os.path.join(run, "episodes.csv"))
    # whole attempts (train_freq is one episode) until 120 steps; a P-stop ends an attempt early
    assert model._offline_steps_done == 10 and model.num_timesteps == sum(row["length"] for row in rows) >= 2 * EPISODE
    assert model._episode_num == len(rows) and model._n_updates == 10 + 3 * len(rows)


def test_missing_demos_are_recorded_for_the_run_and_enjoy(tmp_path):
    demos = str(tmp_path / "new" / "state_2.hdf5")
    train(tmp_path, "bc", demos=demos, params=("n_demos:2",))
    from sb3_simplified_q.data.datasets import load_robomimic_hdf5

    dataset = load_robomimic_hdf5(demos)
    assert dataset.num_episodes == 2 and dataset.env_args["env_name"] == ENV_ID
    assert set(dataset.episodes[0].observations) == {"state", "proprio", "vacuum"}

    command = [sys.executable, os.path.join(REPO, "scripts", "enjoy.py"), "--algo", "bc", "--env", ENV_ID]
    command += ["-f", str(tmp_path / "logs"), "--no-render", "-n", "70", "--deterministic", "--num-threads", "1"]
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Episode Reward" in result.stdout


def test_continue_training_from_a_checkpoint_with_its_replay_buffer(tmp_path, state_demos):
    run = train(tmp_path, "simplified_q", "--save-replay-buffer", "--save-freq", "60", demos=state_demos)
    assert os.path.isfile(os.path.join(run, "replay_buffer.pkl"))
    checkpoint = latest_checkpoint(os.path.join(run, "checkpoints"))
    assert sorted(os.listdir(checkpoint)) == ["model.zip", "replay_buffer.pkl", "state.json"]
    saved = SimplifiedQ.load(os.path.join(checkpoint, "model.zip"))
    saved.load_replay_buffer(os.path.join(checkpoint, "replay_buffer.pkl"))
    assert saved.replay_buffer.online_size() == saved.num_timesteps > 0

    # -i: the zoo's continuation (n_timesteps more env steps), loading the replay buffer beside the model
    again = train(tmp_path, "simplified_q", "-i", os.path.join(checkpoint, "model.zip"), "--save-replay-buffer")
    model = SimplifiedQ.load(os.path.join(again, f"{ENV_ID}.zip"))
    model.load_replay_buffer(os.path.join(again, "replay_buffer.pkl"))
    episodes = len(read_episode_log(os.path.join(again, "episodes.csv")))
    assert model._offline_steps_done == 10  # the offline phase is not run again
    assert model._n_updates == saved._n_updates + 3 * episodes
    assert model.replay_buffer.online_size() == saved.replay_buffer.online_size() + model.num_timesteps
    assert model.replay_buffer.demo_size() >= saved.replay_buffer.demo_size()


def test_optimize_with_shared_storage(tmp_path, state_demos):
    storage = str(tmp_path / "optuna.log")
    options = ["-optimize", "--n-trials", "1", "--n-evaluations", "1", "--eval-episodes", "1", "--no-optim-plots"]
    train(tmp_path, "simplified_q", *options, "--storage", storage, "--study-name", "test", demos=state_demos)
    study = optuna.load_study(
        study_name="test", storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
    )
    assert len(study.trials) == 1 and "ntk_coef" in study.trials[0].params
