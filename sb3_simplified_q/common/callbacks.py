"""
Callbacks for offline-to-online runs: a progress bar for both phases, the per-episode success and P-stop log
(the paper's two learning curves), critic diagnostics, and atomic checkpoints of the model with both replay stores
that ``resume_from`` continues exactly.

The offline phase (``learn_offline``) calls ``on_step`` once per gradient step without env data; the online phase
calls it once per env step, as SB3 does.
"""

from __future__ import annotations

import csv
import glob
import io
import json
import os
import shutil
import tempfile
import time
from collections import deque
from contextlib import nullcontext
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from tqdm.auto import tqdm

from sb3_simplified_q.common.diagnostics import critic_diagnostics, policy_diagnostics, sample_state_actions
from sb3_simplified_q.common.results import atomic_path, write_text_atomic

#: Columns of the episode log written by ``EpisodeLogCallback``
EPISODE_LOG_FIELDS = ("episode", "timesteps", "success", "p_stop", "return", "length", "time")
CHECKPOINT_STATE = "state.json"
LATEST = "latest"


def _in_offline_phase(callback: BaseCallback) -> bool:
    """Whether a callback is called from ``learn_offline`` (its locals have no env step)."""
    return "dones" not in callback.locals


def training_progress(model: BaseAlgorithm) -> int:
    """Offline gradient steps plus env steps done: a counter that grows through both phases."""
    return int(getattr(model, "_offline_steps_done", 0)) + int(model.num_timesteps)


class ProgressBarCallback(BaseCallback):
    """
    A progress bar per phase: over the gradient steps of the offline phase, then over the env steps online
    (SB3's ``ProgressBarCallback`` expects ``total_timesteps`` and so cannot follow an offline phase).
    """

    pbar: Any = None

    def _on_training_start(self) -> None:
        if "total_timesteps" in self.locals:
            total, self._increment, desc = self.locals["total_timesteps"] - self.model.num_timesteps, None, "online"
        else:
            total, self._increment, desc = self.locals["gradient_steps"], 1, "offline"
        self.pbar = tqdm(total=total, desc=desc, unit="step")

    def _on_step(self) -> bool:
        self.pbar.update(self._increment or self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        if self.pbar is not None:
            self.pbar.close()
            self.pbar = None


class EpisodeLogCallback(BaseCallback):
    """
    Logs every finished online episode: its success (``info["is_success"]`` at its last step), whether it ended
    in a protective stop (``info["p_stop"]``), return and length. Records ``rollout/success_rate`` and
    ``rollout/p_stop_rate`` over the last ``window`` episodes and appends one row per episode to a CSV file
    (columns ``EPISODE_LOG_FIELDS``) that ``scripts/plot.py`` reads.

    A resumed run appends to the same file: rows of episodes the model has not counted (those logged after the
    checkpoint it was loaded from, ``episode >= model._episode_num``) are cut first, so that each episode appears
    once. ``time`` is the wall time in seconds since the callback's first phase started (offline phase included);
    a resumed run continues it from the last row kept. (A run that restarts its episode count on an existing log,
    ``reset_num_timesteps=True``, likewise replaces the rows from its first episode on: give each run its own file.)

    :param log_path: CSV file of the episode log (``None``: logger only)
    :param window: Number of episodes of the rates (default: the model's ``stats_window_size``, so that
        ``rollout/success_rate`` agrees with the one SB3 records)
    :param verbose: Verbosity level
    """

    def __init__(self, log_path: str | None = None, window: int | None = None, verbose: int = 0):
        super().__init__(verbose)
        self.log_path = log_path
        self.window = window
        self._file: Any = None
        self._writer: Any = None
        self._successes: deque = deque()
        self._p_stops: deque = deque()
        self._start: float | None = None

    def _init_callback(self) -> None:
        window = self.window or getattr(self.model, "_stats_window_size", 100)
        n_envs = self.training_env.num_envs
        time_offset = 0.0
        self._returns, self._lengths = np.zeros(n_envs), np.zeros(n_envs, dtype=np.int64)
        self._successes, self._p_stops = deque(self._successes, maxlen=window), deque(self._p_stops, maxlen=window)
        if self.log_path is not None and self._file is None:
            os.makedirs(os.path.dirname(os.path.abspath(self.log_path)), exist_ok=True)
            is_new = not os.path.exists(self.log_path) or os.path.getsize(self.log_path) == 0
            existing = [] if is_new else read_episode_log(self.log_path)
            counted = int(getattr(self.model, "_episode_num", 0))
            if any(row["episode"] >= counted for row in existing):  # logged after the checkpoint the model resumes
                existing = [row for row in existing if row["episode"] < counted]
                _write_episode_log(self.log_path, existing)
            time_offset = existing[-1]["time"] if existing else 0.0
            if not self._successes:  # a resumed run: the rates continue from the logged episodes
                self._successes.extend(row["success"] for row in existing[-window:])
                self._p_stops.extend(row["p_stop"] for row in existing[-window:])
            self._file = open(self.log_path, "a", newline="")  # closed at the end of the phase
            self._writer = csv.DictWriter(self._file, fieldnames=EPISODE_LOG_FIELDS)
            if is_new:
                self._writer.writeheader()
        if self._start is None:  # the first phase: time counts from here, or continues the log of a resumed run
            self._start = time.time() - time_offset

    def _on_step(self) -> bool:
        if _in_offline_phase(self):
            return True
        dones, infos, rewards = self.locals["dones"], self.locals["infos"], self.locals["rewards"]
        self._returns += rewards
        self._lengths += 1
        n_finished = 0
        for env_idx in np.flatnonzero(dones):
            info = infos[env_idx]
            monitor = info.get("episode")  # the unnormalised return when the env has a Monitor
            row = {
                "episode": int(self.model._episode_num) + n_finished,
                "timesteps": int(self.model.num_timesteps),
                "success": bool(info.get("is_success", False)),
                "p_stop": bool(info.get("p_stop", False)),
                "return": float(monitor["r"]) if monitor else float(self._returns[env_idx]),
                "length": int(monitor["l"]) if monitor else int(self._lengths[env_idx]),
                "time": round(time.time() - (self._start or 0.0), 3),
            }
            n_finished += 1
            self._returns[env_idx], self._lengths[env_idx] = 0.0, 0
            self._successes.append(row["success"])
            self._p_stops.append(row["p_stop"])
            if self._writer is not None:
                self._writer.writerow(row)
        if n_finished:
            if self._file is not None:
                self._file.flush()
            self.logger.record("rollout/success_rate", float(np.mean(self._successes)))
            self.logger.record("rollout/p_stop_rate", float(np.mean(self._p_stops)))
        return True

    def _on_training_end(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = self._writer = None


def _write_episode_log(path: str, rows: list[dict[str, Any]]) -> None:
    """Rewrite an episode log atomically with ``rows``."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=EPISODE_LOG_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, text.getvalue())


def read_episode_log(path: str) -> list[dict[str, Any]]:
    """
    Read an episode log written by ``EpisodeLogCallback``.

    :param path: The CSV file
    :return: One dict per episode with typed values
    """
    with open(path, newline="") as file:
        reader = csv.DictReader(file)
        missing = set(EPISODE_LOG_FIELDS) - set(reader.fieldnames or [])
        if missing:
            raise ValueError(f"{path}: not an episode log, missing columns {sorted(missing)}")
        return [
            {
                "episode": int(row["episode"]),
                "timesteps": int(row["timesteps"]),
                "success": row["success"] == "True",
                "p_stop": row["p_stop"] == "True",
                "return": float(row["return"]),
                "length": int(row["length"]),
                "time": float(row["time"]),
            }
            for row in reader
        ]


class CriticDiagnosticsCallback(BaseCallback):
    """
    Every ``freq`` calls (gradient steps offline, env steps online), records Q-value and feature-dot statistics
    of the critic on ``n_pairs`` stored state-action pairs under ``diagnostics/`` (see ``critic_diagnostics``):
    Q-values against the maximum realisable return ``1 / (1 - gamma)``, and dot products of the penultimate
    features, which grow without bound when the critic diverges.

    :param freq: Number of calls between two measurements
    :param n_pairs: Number of state-action pairs drawn from the replay buffer
    :param seed: Seed of the draws (the same pairs while the buffer does not change)
    :param policy_pairs: Demo-store pairs for ``policy_diagnostics`` (per-dimension demo-action error, critic
        action-gradient alignment, Q of data, policy and uniform actions, entropy coefficient), logged under
        ``diag/`` (per-dimension entries as ``diag/<name>_<dim>``); 0 turns them off
    :param verbose: Verbosity level
    """

    def __init__(self, freq: int = 1000, n_pairs: int = 512, seed: int = 0, policy_pairs: int = 512, verbose: int = 0):
        super().__init__(verbose)
        if freq < 1:
            raise ValueError(f"freq must be at least 1, got {freq}")
        self.freq = freq
        self.n_pairs = n_pairs
        self.seed = seed
        self.policy_pairs = policy_pairs
        self.last: dict[str, float] = {}
        self.last_policy: dict[str, Any] = {}

    def _on_step(self) -> bool:
        critic = getattr(self.model, "critic", None)
        if self.n_calls % self.freq == 0 and critic is not None and self.model.replay_buffer.size() > 0:
            with getattr(self.model, "learner_paused", nullcontext)():  # an asynchronous learner waits meanwhile
                self._measure(critic)
        return True

    def _measure(self, critic: Any) -> None:
        observations, actions = sample_state_actions(self.model.replay_buffer, self.n_pairs, seed=self.seed)
        self.last = critic_diagnostics(critic, observations, actions, gamma=self.model.gamma)
        for key, value in self.last.items():
            self.logger.record(f"diagnostics/{key}", value)
        if self.policy_pairs and getattr(self.model.replay_buffer, "demo_size", lambda: 0)() > 0:
            self.last_policy = self._policy_diagnostics()
            for key, value in self.last_policy.items():
                for name, entry in enumerate(value) if np.ndim(value) else [(None, value)]:
                    self.logger.record(f"diag/{key}" if name is None else f"diag/{key}_{name}", float(entry))

    def _policy_diagnostics(self) -> dict[str, Any]:
        observations, actions = sample_state_actions(self.model.replay_buffer, self.policy_pairs, seed=self.seed, offline=True)
        return policy_diagnostics(self.model, observations, actions)


class HeldOutEvalCallback(BaseCallback):
    """
    Online, every ``eval_every`` finished attempts (checked when a rollout starts, i.e. after the gradient steps that
    followed the last attempt), evaluates the policy with ``evaluate_policy_success`` on held-out seeds and records
    ``eval/success_rate`` and ``eval/p_stop_rate``; with ``max_episodes`` it stops training after that many attempts,
    so that a run counts attempts as the paper does (a P-stop shortens an attempt). With ``offline_eval_every`` it
    also evaluates every that many gradient steps of the offline phase (records with ``episodes=0`` and
    ``offline_steps``). With ``best_model_save_path`` the
    model of the best evaluation so far (highest success rate, then lowest P-stop rate) is kept there, as SB3's
    ``EvalCallback`` does: ``best_model.zip`` and ``best.json`` (its record), each written atomically; a resumed run
    reads ``best.json`` back, so only a better evaluation replaces the kept model. This is the paper's protocol (the
    best checkpoint per seed) for a user's run.

    :param eval_env: A Gymnasium env (not vectorised) for the evaluations
    :param eval_every: Attempts between two evaluations (0: never during training)
    :param n_eval_episodes: Attempts per evaluation
    :param seed: Seed of the first evaluation attempt (attempt ``k`` uses ``seed + k``, the same at every evaluation)
    :param max_episodes: Stop training after this many attempts (``None``: at ``total_timesteps`` as usual)
    :param on_eval: Called with the record of each evaluation (``episodes``, ``success_rate``, ``p_stop_rate``,
        ``train_success_rate`` and ``train_p_stop_rate`` over the attempts since the last evaluation)
    :param best_model_save_path: Folder where the model of the best evaluation is kept (``None``: not kept)
    :param offline_eval_every: Offline gradient steps between two evaluations (0: none in the offline phase)
    :param verbose: Verbosity level
    """

    def __init__(
        self,
        eval_env: Any,
        eval_every: int = 50,
        n_eval_episodes: int = 50,
        seed: int = 1_000_000,
        max_episodes: int | None = None,
        on_eval: Any = None,
        best_model_save_path: str | None = None,
        offline_eval_every: int = 0,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        if eval_every < 0 or n_eval_episodes < 1 or offline_eval_every < 0:
            raise ValueError(
                "Need eval_every >= 0, n_eval_episodes >= 1 and offline_eval_every >= 0, got "
                f"{eval_every}, {n_eval_episodes} and {offline_eval_every}"
            )
        self.offline_eval_every = offline_eval_every
        self.eval_env, self.eval_every, self.n_eval_episodes, self.seed = eval_env, eval_every, n_eval_episodes, seed
        self.max_episodes, self.on_eval = max_episodes, on_eval
        self.episodes = 0
        self.successes: list[bool] = []
        self.p_stops: list[bool] = []
        self.history: list[dict[str, Any]] = []
        self.best_model_save_path = best_model_save_path
        self.best_record: dict[str, Any] | None = None
        self._last_eval = 0
        self._stop = False

    def _init_callback(self) -> None:
        # a resumed model continues its attempt count
        self.episodes = max(self.episodes, int(getattr(self.model, "_episode_num", 0)))
        self._last_eval = max(self._last_eval, self.episodes - len(self.successes))
        if self.best_model_save_path is not None:
            os.makedirs(self.best_model_save_path, exist_ok=True)
            best = os.path.join(self.best_model_save_path, "best.json")
            if self.best_record is None and os.path.exists(best):  # a resumed run keeps its best so far
                with open(best) as file:
                    self.best_record = json.load(file)

    def _keep_if_best(self, record: dict[str, Any]) -> None:
        """Keep the model of ``record`` when it beats the best so far (success, then fewer P-stops)."""

        def rank(entry: dict[str, Any]) -> tuple[float, float]:
            return entry["success_rate"], -entry["p_stop_rate"]

        if self.best_model_save_path is None or (self.best_record is not None and rank(record) <= rank(self.best_record)):
            return
        save_model_atomic(self.model, os.path.join(self.best_model_save_path, "best_model.zip"))
        self.best_record = dict(record)
        write_text_atomic(os.path.join(self.best_model_save_path, "best.json"), json.dumps(self.best_record, indent=2))
        if self.verbose > 0:
            when = f"{record['offline_steps']} offline steps and {record['episodes']} attempts"
            print(f"New best model: success {record['success_rate']:.2f} after {when}")

    def evaluate(self) -> dict[str, Any]:
        """Evaluate the policy now and record the result (also called by the user, e.g. after training)."""
        from sb3_simplified_q.common.evaluation import evaluate_policy_success

        result = evaluate_policy_success(self.model, self.eval_env, n_episodes=self.n_eval_episodes, seed=self.seed)
        recent = slice(self._last_eval, None)
        record = {
            "episodes": self.episodes,
            "offline_steps": int(getattr(self.model, "_offline_steps_done", 0)),
            "n_episodes": self.n_eval_episodes,
            "success_rate": result["success_rate"],
            "p_stop_rate": result["p_stop_rate"],
            "mean_return": result["mean_return"],
            "train_success_rate": float(np.mean(self.successes[recent])) if self.successes[recent] else None,
            "train_p_stop_rate": float(np.mean(self.p_stops[recent])) if self.p_stops[recent] else None,
        }
        self._last_eval = self.episodes
        self.history.append(record)
        self._keep_if_best(record)
        self.logger.record("eval/success_rate", record["success_rate"])
        self.logger.record("eval/p_stop_rate", record["p_stop_rate"])
        if self.on_eval is not None:
            self.on_eval(record)
        return record

    def _on_rollout_start(self) -> None:
        if _in_offline_phase(self):
            return
        due = self.eval_every > 0 and self.episodes > 0 and self.episodes % self.eval_every == 0
        self._stop = self.max_episodes is not None and self.episodes >= self.max_episodes
        if due and not self._stop and self._last_eval != self.episodes:
            self.evaluate()

    def _on_step(self) -> bool:
        if self._stop:
            return False
        if _in_offline_phase(self):
            steps = int(getattr(self.model, "_offline_steps_done", 0))
            if self.offline_eval_every > 0 and steps % self.offline_eval_every == 0:
                self.evaluate()
            return True
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done:
                self.episodes += 1
                self.successes.append(bool(info.get("is_success", False)))
                self.p_stops.append(bool(info.get("p_stop", False)))
        return True


class AtomicCheckpointCallback(BaseCallback):
    """
    Saves checkpoints that an interrupted run continues from with nothing lost: the model (counters
    ``num_timesteps``, ``_episode_num``, ``_n_updates``, ``_offline_steps_done`` and the optimisers included) and
    its replay buffer (demo store and online store), every ``save_freq`` training steps (offline gradient steps plus
    env steps) and at the end of each phase.

    A checkpoint is a folder ``<name_prefix>_<steps>/`` holding ``model.zip``, ``replay_buffer.pkl`` and
    ``state.json``, written in a temporary folder and renamed into place, so a checkpoint on disk is always whole;
    ``<save_path>/latest`` names the newest. Online, checkpoints are taken at the start of a rollout, where every
    stored transition has been trained on as the schedule says. Continue with ``resume_from(save_path)`` or with
    the RL Zoo's ``-i <checkpoint>/model.zip`` (which loads the ``replay_buffer.pkl`` beside it).

    :param save_freq: Training steps between two checkpoints
    :param save_path: Folder of the checkpoints
    :param name_prefix: Prefix of the checkpoint folders
    :param save_replay_buffer: Save the replay buffer too
    :param keep: Number of checkpoints kept (the oldest are deleted; ``None`` keeps all)
    :param save_on_training_end: Also save when a phase ends (e.g. the model after the offline phase)
    :param verbose: Verbosity level
    """

    def __init__(
        self,
        save_freq: int,
        save_path: str,
        name_prefix: str = "checkpoint",
        save_replay_buffer: bool = True,
        keep: int | None = 2,
        save_on_training_end: bool = True,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        if save_freq < 1:
            raise ValueError(f"save_freq must be at least 1, got {save_freq}")
        if keep is not None and keep < 1:
            raise ValueError(f"keep must be at least 1 or None, got {keep}")
        self.save_freq = save_freq
        self.save_path = save_path
        self.name_prefix = name_prefix
        self.save_replay_buffer = save_replay_buffer
        self.keep = keep
        self.save_on_training_end = save_on_training_end
        self._last_saved: int | None = None

    def _init_callback(self) -> None:
        os.makedirs(self.save_path, exist_ok=True)
        for leftover in glob.glob(os.path.join(self.save_path, ".*.tmp*")):  # from a run killed while saving
            shutil.rmtree(leftover, ignore_errors=True)
        if self._last_saved is None:
            self._last_saved = training_progress(self.model)

    def _maybe_save(self) -> None:
        assert self._last_saved is not None
        if training_progress(self.model) - self._last_saved >= self.save_freq:
            self.save()

    def _on_step(self) -> bool:
        if _in_offline_phase(self):  # after a whole gradient step
            self._maybe_save()
        return True

    def _on_rollout_start(self) -> None:
        self._maybe_save()

    def _on_training_end(self) -> None:
        if self.save_on_training_end and training_progress(self.model) != self._last_saved:
            self.save()

    def save(self) -> str:
        """
        Write a checkpoint now.

        :return: Its folder
        """
        steps = training_progress(self.model)
        name = f"{self.name_prefix}_{steps}"
        final = os.path.join(self.save_path, name)
        tmp = tempfile.mkdtemp(dir=self.save_path, prefix=f".{name}.tmp")
        self.model.save(os.path.join(tmp, "model.zip"))
        has_buffer = self.save_replay_buffer and getattr(self.model, "replay_buffer", None) is not None
        if has_buffer:
            self.model.save_replay_buffer(os.path.join(tmp, "replay_buffer.pkl"))
        state = {
            "algo": algo_name(self.model),
            "steps": steps,
            "num_timesteps": int(self.model.num_timesteps),
            "episode_num": int(self.model._episode_num),
            "n_updates": int(getattr(self.model, "_n_updates", 0)),
            "offline_steps_done": int(getattr(self.model, "_offline_steps_done", 0)),
            "replay_buffer": has_buffer,
            "saved_at": time.time(),
        }
        with open(os.path.join(tmp, CHECKPOINT_STATE), "w") as file:
            json.dump(state, file, indent=2)
        if os.path.exists(final):  # the same steps saved again: swap the whole folder
            shutil.rmtree(final)
        os.replace(tmp, final)
        write_text_atomic(os.path.join(self.save_path, LATEST), name)
        self._last_saved = steps
        self._prune()
        if self.verbose >= 1:
            print(f"Saved checkpoint {final}")
        return final

    def _prune(self) -> None:
        if self.keep is None:
            return
        for old in list_checkpoints(self.save_path, self.name_prefix)[: -self.keep]:
            shutil.rmtree(old, ignore_errors=True)


def save_model_atomic(model: BaseAlgorithm, path: str) -> None:
    """
    ``model.save(path)`` atomically: to a temporary file in the same folder, then renamed (``atomic_path``).

    :param model: The model
    :param path: The ``.zip`` to write
    """
    with atomic_path(path, prefix=".model.", suffix=".zip") as tmp:  # (SB3 would add ".zip" to a name without it)
        model.save(tmp)


def algo_name(model: BaseAlgorithm) -> str:
    """The package's short name of a model's algorithm (``ALGOS`` key), else its class name."""
    from sb3_simplified_q import ALGOS

    return next((name for name, cls in ALGOS.items() if type(model) is cls), type(model).__name__)


def list_checkpoints(save_path: str, name_prefix: str = "checkpoint") -> list[str]:
    """
    The complete checkpoint folders under ``save_path``, oldest first.

    :param save_path: Folder of the checkpoints
    :param name_prefix: Prefix of the checkpoint folders
    :return: Their paths
    """
    found = []
    for path in glob.glob(os.path.join(save_path, f"{name_prefix}_*")):
        suffix = os.path.basename(path)[len(name_prefix) + 1 :]
        if suffix.isdigit() and os.path.isfile(os.path.join(path, CHECKPOINT_STATE)):
            found.append((int(suffix), path))
    return [path for _, path in sorted(found)]


def latest_checkpoint(path: str) -> str:
    """
    Resolve a checkpoint folder: ``path`` itself when it is one, else the newest checkpoint under it.

    :param path: A checkpoint folder or a folder of checkpoints
    :return: The checkpoint folder
    """
    if os.path.isfile(os.path.join(path, CHECKPOINT_STATE)):
        return path
    pointer = os.path.join(path, LATEST)
    if os.path.isfile(pointer):
        with open(pointer) as file:
            candidate = os.path.join(path, file.read().strip())
        if os.path.isfile(os.path.join(candidate, CHECKPOINT_STATE)):
            return candidate
    found = [os.path.dirname(state) for state in glob.glob(os.path.join(path, "*", CHECKPOINT_STATE))]
    if not found:
        raise FileNotFoundError(f"No checkpoint in {path} (expected a folder with {CHECKPOINT_STATE} or such folders)")
    return max(found, key=lambda checkpoint: _read_state(checkpoint)["steps"])


def _read_state(checkpoint: str) -> dict[str, Any]:
    with open(os.path.join(checkpoint, CHECKPOINT_STATE)) as file:
        return json.load(file)


def resume_from(path: str, env: Any = None, device: str = "auto", **kwargs: Any) -> BaseAlgorithm:
    """
    Load the newest checkpoint of ``AtomicCheckpointCallback`` with its replay buffer, counters included.
    Continue with ``model.learn(total_timesteps - model.num_timesteps, reset_num_timesteps=False)``: a first
    ``learn()`` that was interrupted in its offline phase finishes the remaining offline gradient steps first.

    :param path: A checkpoint folder or the folder of checkpoints
    :param env: The env to continue on
    :param device: PyTorch device
    :param kwargs: Passed to the algorithm's ``load``
    :return: The model
    """
    from sb3_simplified_q import ALGOS

    checkpoint = latest_checkpoint(path)
    state = _read_state(checkpoint)
    if state["algo"] not in ALGOS:
        raise ValueError(f"{checkpoint}: unknown algorithm {state['algo']!r}, expected one of {sorted(ALGOS)}")
    model = ALGOS[state["algo"]].load(os.path.join(checkpoint, "model.zip"), env=env, device=device, **kwargs)
    if state["replay_buffer"]:
        model.load_replay_buffer(os.path.join(checkpoint, "replay_buffer.pkl"))
    return model
