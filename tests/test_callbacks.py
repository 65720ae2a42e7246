import json
import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from sb3_simplified_q import BC, SimplifiedQ
from sb3_simplified_q.common.callbacks import (
    AtomicCheckpointCallback,
    CriticDiagnosticsCallback,
    EpisodeLogCallback,
    HeldOutEvalCallback,
    ProgressBarCallback,
    latest_checkpoint,
    list_checkpoints,
    read_episode_log,
    resume_from,
    training_progress,
)
from sb3_simplified_q.common.diagnostics import (
    action_histograms,
    critic_diagnostics,
    feature_dot_matrix,
    max_realisable_return,
    sample_state_actions,
)
from sb3_simplified_q.data.datasets import record_episodes

EPISODE_LENGTH = 5
SMALL = dict(batch_size=16, gradient_steps=3, policy_kwargs=dict(net_arch=[16, 16]))


class FlagEnv(gym.Env):
    """Episodes of 5 steps; episode k (counted from the first reset) succeeds when k % 3 == 0 and P-stops when k % 3 == 1."""

    observation_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)

    def __init__(self):
        self.episode = -1

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        p_stop = self.episode % 3 == 1 and self.t == 3
        end = p_stop or self.t >= EPISODE_LENGTH
        success = end and self.episode % 3 == 0
        info = {"is_success": success, "p_stop": p_stop}
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), float(success), p_stop, end and not p_stop, info


class Killer(BaseCallback):
    """Raise once training progress reaches ``at`` (simulates a run killed at that point)."""

    def __init__(self, at: int):
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if training_progress(self.model) >= self.at:
            raise KeyboardInterrupt
        return True


@pytest.fixture(scope="module")
def demos():
    dataset, _ = record_episodes(FlagEnv(), lambda obs: np.array([0.5, -0.5], dtype=np.float32), 4, only_success=False)
    return dataset


def make_model(demos, **kwargs):
    return SimplifiedQ("MlpPolicy", FlagEnv(), demos=demos, offline_gradient_steps=10, seed=0, **{**SMALL, **kwargs})


def test_episode_log_records_success_and_p_stop(tmp_path, demos):
    model = make_model(demos, stats_window_size=3)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    path = str(tmp_path / "episodes.csv")
    log = EpisodeLogCallback(path)
    model.learn(6 * EPISODE_LENGTH, callback=log)
    rows = read_episode_log(path)
    # episodes 0..: success on 0, 3; P-stop (3 steps, terminated) on 1, 4; the first call also ran the offline phase
    assert [row["episode"] for row in rows] == list(range(len(rows)))
    assert [row["success"] for row in rows[:5]] == [True, False, False, True, False]
    assert [row["p_stop"] for row in rows[:5]] == [False, True, False, False, True]
    assert [row["length"] for row in rows[:3]] == [5, 3, 5]
    assert rows[0]["return"] == 1.0 and rows[-1]["timesteps"] == model.num_timesteps
    assert log._successes.maxlen == 3  # the model's stats_window_size
    assert model.logger.name_to_value["rollout/success_rate"] == pytest.approx(np.mean([r["success"] for r in rows[-3:]]))
    assert model.logger.name_to_value["rollout/p_stop_rate"] == pytest.approx(np.mean([r["p_stop"] for r in rows[-3:]]))
    # A second learn() appends to the same file: episode numbers continue, one header
    model.learn(2 * EPISODE_LENGTH, callback=EpisodeLogCallback(path), reset_num_timesteps=False)
    more = read_episode_log(path)
    assert len(more) > len(rows) and [row["episode"] for row in more] == list(range(len(more)))
    with open(path) as file:
        assert file.read().count("episode,") == 1


def test_diagnostics_math():
    phi = th.tensor([[1.0, 0.0], [3.0, 4.0], [200.0, 0.0]])
    dots = feature_dot_matrix(phi, phi, clip=1e4)
    assert dots[0, 1] == 3.0 and dots[1, 1] == 25.0 and dots[2, 2] == 1e4 and dots[0, 2] == 200.0
    assert max_realisable_return(0.99) == pytest.approx(100.0)
    with pytest.raises(ValueError, match="gamma"):
        max_realisable_return(1.0)
    freq, edges = action_histograms(np.array([[-1.0, 0.1], [1.0, 0.1], [5.0, -0.1]]), bins=4)
    assert freq.shape == (2, 4) and len(edges) == 5
    np.testing.assert_allclose(freq.sum(axis=1), 1.0)
    np.testing.assert_allclose(freq[0], [1 / 3, 0, 0, 2 / 3])  # 5.0 is clipped into the last bin


def test_critic_diagnostics_callback(demos):
    model = make_model(demos)
    callback = CriticDiagnosticsCallback(freq=5, n_pairs=8)
    model.learn(2 * EPISODE_LENGTH, callback=callback)
    stats = callback.last
    assert stats["max_return"] == pytest.approx(100.0)
    assert stats["q_min"] <= stats["q_mean"] <= stats["q_max"]
    assert stats["feature_dot_mean"] >= 0 and 0 <= stats["q_over_max_return"] <= 1
    assert all(np.isfinite(value) for value in stats.values())
    observations, actions = sample_state_actions(model.replay_buffer, n=8, seed=1)
    again = sample_state_actions(model.replay_buffer, n=8, seed=1)
    assert th.equal(observations, again[0]) and th.equal(actions, again[1])  # seeded draws
    assert critic_diagnostics(model.critic, observations, actions, model.gamma)["feature_dot_max"] >= 0
    assert model.logger.name_to_value["diagnostics/max_return"] == pytest.approx(100.0)


def _counters(model):
    buffer = model.replay_buffer
    return (
        model.num_timesteps,
        model._episode_num,
        model._n_updates,
        model._offline_steps_done,
        buffer.demo_size(),
        buffer.online_size(),
    )


@pytest.mark.parametrize("kill_at", [6, 10 + 3 * EPISODE_LENGTH])  # in the offline phase, in the online phase
def test_checkpoint_resume_continues_counters_and_buffers(tmp_path, demos, kill_at):
    total = 6 * EPISODE_LENGTH
    reference = make_model(demos)
    reference.learn(total)

    save_path = str(tmp_path / "checkpoints")
    model = make_model(demos)
    with pytest.raises(KeyboardInterrupt):
        model.learn(total, callback=[AtomicCheckpointCallback(4, save_path, keep=None), Killer(kill_at)])
    checkpoint = latest_checkpoint(save_path)
    with open(os.path.join(checkpoint, "state.json")) as file:
        state = json.load(file)
    assert state["steps"] < kill_at and state["replay_buffer"]

    resumed = resume_from(save_path, env=FlagEnv())
    assert isinstance(resumed, SimplifiedQ)
    assert (resumed.num_timesteps, resumed._episode_num, resumed._n_updates, resumed._offline_steps_done) == (
        state["num_timesteps"],
        state["episode_num"],
        state["n_updates"],
        state["offline_steps_done"],
    )
    assert resumed.replay_buffer.demo_size() >= len(demos)
    if kill_at > 10:
        assert resumed.replay_buffer.online_size() == resumed.num_timesteps > 0
    resumed.learn(total - resumed.num_timesteps, reset_num_timesteps=resumed.num_timesteps == 0)
    assert resumed._offline_steps_done == 10
    # The interrupted run ends where the uninterrupted one does (the env is reset at the resume, and a
    # checkpoint is taken between rollouts, so no transition and no gradient step is lost or repeated)
    # (both stores included: the demo store also holds the self-imitated successful episodes)
    assert _counters(resumed) == _counters(reference)
    assert resumed.num_timesteps >= total


def test_checkpoints_are_atomic_and_pruned(tmp_path, demos, monkeypatch):
    save_path = str(tmp_path / "checkpoints")
    model = make_model(demos)
    callback = AtomicCheckpointCallback(4, save_path, keep=2)
    model.learn(4 * EPISODE_LENGTH, callback=callback)
    kept = list_checkpoints(save_path)
    assert len(kept) == 2 and latest_checkpoint(save_path) == kept[-1]
    assert sorted(os.listdir(kept[-1])) == ["model.zip", "replay_buffer.pkl", "state.json"]

    # A save that fails half-way leaves no checkpoint folder behind and the previous one as the latest
    def broken(path):
        raise OSError("disk full")

    monkeypatch.setattr(model, "save_replay_buffer", broken)
    model.num_timesteps += 100
    with pytest.raises(OSError, match="disk full"):
        callback.save()
    assert latest_checkpoint(save_path) == kept[-1] and list_checkpoints(save_path) == kept
    # ...and the next run's callback removes the leftover temporary folder
    assert any(name.startswith(".") for name in os.listdir(save_path))
    AtomicCheckpointCallback(4, save_path).init_callback(model)
    assert not any(name.startswith(".checkpoint") for name in os.listdir(save_path))


def test_resume_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="No checkpoint"):
        resume_from(str(tmp_path))
    with pytest.raises(ValueError, match="save_freq"):
        AtomicCheckpointCallback(0, str(tmp_path))


def test_progress_bar_follows_both_phases(demos, capsys):
    model = make_model(demos)
    bar = ProgressBarCallback()
    model.learn(2 * EPISODE_LENGTH, callback=bar)
    assert bar.pbar is None  # closed
    bc = BC("MlpPolicy", FlagEnv(), demos=demos, batch_size=8, policy_kwargs=dict(net_arch=[8]))
    bc.learn(5, callback=ProgressBarCallback())
    assert bc._offline_steps_done == 5
    err = capsys.readouterr().err
    assert "offline" in err and "online" in err


KILL_AND_RESUME_SCRIPT = '''
import json, os, signal, sys
import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.common.callbacks import AtomicCheckpointCallback, EpisodeLogCallback, latest_checkpoint, resume_from


class Env(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), 0.0, False, self.t >= 5, {}


class KillAfterCheckpoint(BaseCallback):
    """SIGKILL the process once two episodes have finished after the first checkpoint."""

    def _on_step(self):
        if self.locals["dones"].any() and os.path.exists(os.path.join(out, "checkpoints", "latest")):
            with open(os.path.join(latest_checkpoint(os.path.join(out, "checkpoints")), "state.json")) as file:
                at_checkpoint = json.load(file)["episode_num"]
            if self.model._episode_num + 1 - at_checkpoint >= 2:  # this step ends the second one (logged already)
                os.kill(os.getpid(), signal.SIGKILL)
        return True


mode, out, total = sys.argv[1], sys.argv[2], 60
log = EpisodeLogCallback(os.path.join(out, "episodes.csv"))
checkpoints = AtomicCheckpointCallback(20, os.path.join(out, "checkpoints"), keep=None)
if mode == "resume":
    model = resume_from(os.path.join(out, "checkpoints"), env=Env())
    model.learn(total - model.num_timesteps, callback=[log, checkpoints], reset_num_timesteps=False)
else:
    model = SimplifiedQ("MlpPolicy", Env(), batch_size=8, gradient_steps=1, policy_kwargs=dict(net_arch=[8]), seed=0)
    callbacks = [log, checkpoints] + ([KillAfterCheckpoint()] if mode == "kill" else [])
    model.learn(total, callback=callbacks)
'''


def test_kill_and_resume_logs_each_episode_once(tmp_path):
    """A run killed (SIGKILL) two episodes after its checkpoint, then resumed, logs what an uninterrupted run logs."""
    import signal
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(KILL_AND_RESUME_SCRIPT)

    def run(mode, out):
        return subprocess.run([sys.executable, str(script), mode, str(out)], capture_output=True, text=True, timeout=300)

    reference = run("full", tmp_path / "full")
    assert reference.returncode == 0, reference.stderr
    killed = run("kill", tmp_path / "killed")
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    before = read_episode_log(str(tmp_path / "killed" / "episodes.csv"))
    checkpoint = latest_checkpoint(str(tmp_path / "killed" / "checkpoints"))
    with open(os.path.join(checkpoint, "state.json")) as file:
        episodes_at_checkpoint = json.load(file)["episode_num"]
    assert len(before) == episodes_at_checkpoint + 2  # the two episodes logged after the checkpoint
    resumed = run("resume", tmp_path / "killed")
    assert resumed.returncode == 0, resumed.stderr

    expected = read_episode_log(str(tmp_path / "full" / "episodes.csv"))
    rows = read_episode_log(str(tmp_path / "killed" / "episodes.csv"))
    columns = ("episode", "timesteps", "length")
    assert [tuple(row[c] for c in columns) for row in rows] == [tuple(row[c] for c in columns) for row in expected]
    assert [row["episode"] for row in rows] == list(range(12))
    # the rows kept from before the kill are unchanged, and time goes on from them
    assert rows[:episodes_at_checkpoint] == before[:episodes_at_checkpoint]
    times = [row["time"] for row in rows]
    assert times == sorted(times) and times[episodes_at_checkpoint] >= times[episodes_at_checkpoint - 1]


def test_held_out_eval_keeps_the_best_model_and_a_resumed_run_keeps_its_best(tmp_path, monkeypatch):
    """best_model_save_path keeps the model of the best evaluation (success, then fewer P-stops), and nothing worse
    replaces it, also after a restart that reads best.json back."""
    from sb3_simplified_q.common import evaluation

    results = iter([(0.2, 0.1), (0.5, 0.2), (0.4, 0.0), (0.5, 0.1), (0.5, 0.3), (0.3, 0.0), (0.6, 0.0)])

    def scripted(model, env, n_episodes, seed):
        success, p_stop = next(results)
        return {"success_rate": success, "p_stop_rate": p_stop, "mean_return": success}

    monkeypatch.setattr(evaluation, "evaluate_policy_success", scripted)
    model = SimplifiedQ("MlpPolicy", FlagEnv(), seed=0, **SMALL)
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    best_dir = tmp_path / "best"
    kept = []  # (success, p_stop, marked weight) of the kept model after each evaluation

    def evaluate(callback, weight):
        with th.no_grad():  # a mark of which model is saved: the first actor weight
            next(model.policy.actor.parameters()).view(-1)[0] = weight
        callback.evaluate()
        record = json.loads((best_dir / "best.json").read_text())
        saved = SimplifiedQ.load(best_dir / "best_model.zip")
        kept.append((record["success_rate"], record["p_stop_rate"], next(saved.policy.actor.parameters()).view(-1)[0].item()))

    callback = HeldOutEvalCallback(FlagEnv(), eval_every=0, n_eval_episodes=1, best_model_save_path=str(best_dir))
    callback.init_callback(model)
    for weight in (1.0, 2.0, 3.0, 4.0):
        evaluate(callback, weight)
    assert kept == [(0.2, 0.1, 1.0), (0.5, 0.2, 2.0), (0.5, 0.2, 2.0), (0.5, 0.1, 4.0)]
    restarted = HeldOutEvalCallback(FlagEnv(), eval_every=0, n_eval_episodes=1, best_model_save_path=str(best_dir))
    restarted.init_callback(model)
    assert restarted.best_record["success_rate"] == 0.5 and restarted.best_record["p_stop_rate"] == 0.1
    for weight in (5.0, 6.0, 7.0):
        evaluate(restarted, weight)
    assert kept[4:] == [(0.5, 0.1, 4.0), (0.5, 0.1, 4.0), (0.6, 0.0, 7.0)]
    assert sorted(os.listdir(best_dir)) == ["best.json", "best_model.zip"]  # no temporary file left


def test_held_out_eval_in_the_offline_phase_keeps_the_best_offline_checkpoint(tmp_path):
    """offline_eval_every evaluates during learn_offline (records with episodes=0 and their offline step), and with
    best_model_save_path the kept model is one of those evaluations'."""
    demos, _ = record_episodes(FlagEnv(), lambda obs: np.zeros(2, dtype=np.float32), 4, only_success=False)
    model = SimplifiedQ("MlpPolicy", FlagEnv(), demos=demos, seed=0, **SMALL)
    callback = HeldOutEvalCallback(
        FlagEnv(), eval_every=0, n_eval_episodes=3, offline_eval_every=4, best_model_save_path=str(tmp_path), verbose=1
    )
    model.learn_offline(12, callback=callback)
    assert [(r["episodes"], r["offline_steps"]) for r in callback.history] == [(0, 4), (0, 8), (0, 12)]
    best = json.loads((tmp_path / "best.json").read_text())
    assert best in callback.history and best["success_rate"] == max(r["success_rate"] for r in callback.history)
    assert SimplifiedQ.load(tmp_path / "best_model.zip")._offline_steps_done == best["offline_steps"]
    with pytest.raises(ValueError, match="offline_eval_every >= 0"):
        HeldOutEvalCallback(FlagEnv(), offline_eval_every=-1)


def test_write_text_atomic_keeps_the_old_file_whole_on_a_failed_write(tmp_path):
    from sb3_simplified_q.common.results import write_text_atomic

    path = tmp_path / "sub" / "best.json"
    write_text_atomic(str(path), "first\r\n")
    assert path.read_bytes() == b"first\r\n"  # the folder was made; newlines as given
    with pytest.raises(TypeError):
        write_text_atomic(str(path), None)  # fails while writing
    assert path.read_bytes() == b"first\r\n"
    assert sorted(p.name for p in path.parent.iterdir()) == ["best.json"]  # no temporary file left behind
