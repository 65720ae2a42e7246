"""
RL Zoo integration: ``register()`` makes the package's algorithms, envs, replay buffers and Optuna samplers known
to ``rl_zoo3``, so that its own entry points (``scripts/train.py`` and ``scripts/enjoy.py`` wrap them) and every
option of theirs work with ``--algo simplified_q`` (or ``cql``, ``dr3``, ``sac_ln``, ``crossq_cql``, ``bc``).

What the package's ``ExperimentManager`` adds to the zoo's:

- YAML strings of ``policy_kwargs``, ``replay_buffer_class`` and ``replay_buffer_kwargs`` may name the package's
  classes (``DictDemoReplayBuffer``, the feature extractors, or any ``sb3_simplified_q.`` dotted path);
- ``-params cpu_scale:True`` applies the CPU-scale variant of the env from the config's ``cpu_scale`` section;
- a ``demos:`` file that does not exist yet is recorded by the env's scripted demonstrator (``n_demos:``
  successful episodes, 50 by default) for the env id and ``env_kwargs`` of the run, and reused afterwards;
- every run writes ``episodes.csv`` (per-episode success and P-stop, see ``EpisodeLogCallback``) in its log folder;
- ``--save-freq`` writes ``AtomicCheckpointCallback`` checkpoints (with the replay buffer under
  ``--save-replay-buffer``) and ``-P`` shows a progress bar that also follows the offline phase.

BC never steps the env: its ``n_timesteps`` is a number of gradient steps.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
from typing import Any

import optuna
import rl_zoo3.exp_manager
import yaml
from stable_baselines3.common.callbacks import BaseCallback

from sb3_simplified_q import ALGOS
from sb3_simplified_q.common.callbacks import AtomicCheckpointCallback, EpisodeLogCallback, ProgressBarCallback

#: Hyperparameters whose YAML strings are evaluated as Python (as the zoo does)
EVALUATED_KEYS = ("policy_kwargs", "replay_buffer_class", "replay_buffer_kwargs")
#: Number of demos recorded for a missing ``demos:`` file unless the config sets ``n_demos``
DEFAULT_N_DEMOS = 50
#: ``-params cpu_scale:True`` applies the config's ``cpu_scale: {env_id: overrides}`` section
CPU_SCALE_KEY = "cpu_scale"
#: Algorithms with a target critic (``tau`` is tuned for them)
TARGET_NETWORK_ALGOS = ("cql", "dr3", "sac_ln")


def yaml_namespace() -> dict[str, Any]:
    """
    The names YAML strings are evaluated with: the zoo's own (``nn``, ``th``, SB3 classes...) plus the package,
    its replay buffers and its feature extractors.
    """
    import sb3_simplified_q
    from sb3_simplified_q.data import buffers

    namespace = dict(vars(rl_zoo3.exp_manager))
    namespace.update(
        sb3_simplified_q=sb3_simplified_q,
        DemoReplayBuffer=buffers.DemoReplayBuffer,
        DictDemoReplayBuffer=buffers.DictDemoReplayBuffer,
    )
    if importlib.util.find_spec("sb3_simplified_q.common.extractors") is not None:
        extractors = importlib.import_module("sb3_simplified_q.common.extractors")
        namespace.update({name: getattr(extractors, name) for name in getattr(extractors, "__all__", [])})
    return namespace


class ExperimentManager(rl_zoo3.exp_manager.ExperimentManager):
    """
    The RL Zoo's ``ExperimentManager`` with the package's YAML names, demo generation, episode log, atomic
    checkpoints and two-phase progress bar (see the module docstring). Arguments as the zoo's.
    """

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        custom = dict(self.custom_hyperparams or {})
        if custom.pop(CPU_SCALE_KEY, False):
            custom = {**cpu_scale_overrides(self.config, self.env_name.gym_id), **custom}
        self.custom_hyperparams = custom
        return super().read_hyperparameters()

    def _preprocess_hyperparams(  # type: ignore[override]
        self, hyperparams: dict[str, Any]
    ) -> tuple[dict[str, Any], Any, list[BaseCallback], Any]:
        hyperparams = dict(hyperparams)
        n_demos = int(hyperparams.pop("n_demos", DEFAULT_N_DEMOS))
        namespace = yaml_namespace()
        for key in EVALUATED_KEYS:
            if isinstance(hyperparams.get(key), str):
                hyperparams[key] = eval(hyperparams[key], namespace)
        hyperparams, env_wrapper, callbacks, vec_env_wrapper = super()._preprocess_hyperparams(hyperparams)
        if isinstance(hyperparams.get("demos"), (str, list)):
            from sb3_simplified_q.envs import ensure_demos

            paths = [hyperparams["demos"]] if isinstance(hyperparams["demos"], str) else hyperparams["demos"]
            for path in paths:
                ensure_demos(path, self.env_name.gym_id, self.env_kwargs, n=n_demos, verbose=self.verbose)
        return hyperparams, env_wrapper, callbacks, vec_env_wrapper

    def create_callbacks(self) -> None:
        show_progress, save_freq = self.show_progress, self.save_freq
        self.show_progress, self.save_freq = False, -1  # the zoo adds only its evaluation callback
        try:
            super().create_callbacks()
        finally:
            self.show_progress, self.save_freq = show_progress, save_freq
        ours: list[BaseCallback] = []
        if show_progress:
            ours.append(ProgressBarCallback())
        ours.append(EpisodeLogCallback(os.path.join(self.save_path, "episodes.csv")))
        if save_freq > 0:
            ours.append(
                AtomicCheckpointCallback(
                    save_freq=max(save_freq // self.n_envs, 1),
                    save_path=os.path.join(self.save_path, "checkpoints"),
                    save_replay_buffer=self.save_replay_buffer,
                    verbose=self.verbose,
                )
            )
        self.callbacks[:0] = ours


def cpu_scale_overrides(config: str, env_id: str) -> dict[str, Any]:
    """
    The CPU-scale overrides of an env in a YAML config (its ``cpu_scale`` section).

    :param config: The YAML file
    :param env_id: The env id
    :return: Hyperparameters that replace the paper-scale ones
    """
    with open(config) as file:
        section = (yaml.safe_load(file) or {}).get(CPU_SCALE_KEY) or {}
    if env_id not in section:
        raise ValueError(f"{config} has no {CPU_SCALE_KEY} entry for {env_id} (it has {sorted(section)})")
    return dict(section[env_id])


def sample_params(
    trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any], algo: str = "simplified_q"
) -> dict[str, Any]:
    """
    Optuna sampler of the package's algorithms (the zoo's ``HYPERPARAMS_SAMPLER`` signature): learning rate and
    batch size for all; online/offline learning-rate ratio, gradient steps per episode, n-step, CQL alpha for
    the RL agents; ``ntk_coef`` for Simplified Q, ``dr3_coef`` for DR3, ``tau`` for the target-network baselines.
    The network architecture is left to the config (image configs set their encoder there).

    :param trial: The Optuna trial
    :param n_actions: Action dimension (unused)
    :param n_envs: Number of envs (unused)
    :param additional_args: The zoo's extra arguments (unused)
    :param algo: The package's algorithm name
    :return: Hyperparameters for the algorithm's constructor
    """
    sampled: dict[str, Any] = {
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 1e-3, log=True),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 6, 9),
    }
    if algo != "bc":
        sampled.update(
            online_lr_ratio=trial.suggest_categorical("online_lr_ratio", [1.0, 0.5, 1 / 6]),
            gradient_steps=trial.suggest_categorical("gradient_steps", [15, 30, 60]),
            n_steps=trial.suggest_categorical("n_steps", [1, 3, 5]),
            cql_alpha=trial.suggest_float("cql_alpha", 0.1, 10.0, log=True),
        )
    if algo == "simplified_q":
        sampled["ntk_coef"] = trial.suggest_float("ntk_coef", 0.01, 1.0, log=True)
    if algo == "dr3":
        sampled["dr3_coef"] = trial.suggest_float("dr3_coef", 1e-4, 0.03, log=True)
    if algo in TARGET_NETWORK_ALGOS:
        sampled["tau"] = trial.suggest_float("tau", 0.001, 0.05, log=True)
    return convert_params(sampled)


def convert_params(sampled: dict[str, Any]) -> dict[str, Any]:
    """
    Turn sampled values into constructor arguments (the zoo's ``HYPERPARAMS_CONVERTER`` signature, used by
    ``--trial-id``): ``batch_size_pow`` -> ``batch_size``, ``online_lr_ratio`` -> ``online_learning_rate``.

    :param sampled: The trial's parameters
    :return: Hyperparameters
    """
    hyperparams = dict(sampled)
    if "batch_size_pow" in hyperparams:
        hyperparams["batch_size"] = 2 ** hyperparams.pop("batch_size_pow")
    if "online_lr_ratio" in hyperparams:
        hyperparams["online_learning_rate"] = hyperparams["learning_rate"] * hyperparams.pop("online_lr_ratio")
    return hyperparams


def register() -> None:
    """
    Register the package with the RL Zoo (idempotent): its algorithms in ``rl_zoo3.ALGOS``, their samplers and
    converters, its envs in Gymnasium, and this module's ``ExperimentManager`` as the one ``rl_zoo3.train`` uses.
    """
    import rl_zoo3.hyperparams_opt
    import rl_zoo3.train
    import rl_zoo3.utils

    import sb3_simplified_q.envs  # noqa: F401 - registers the envs

    rl_zoo3.utils.ALGOS.update(ALGOS)
    for name in ALGOS:
        rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER[name] = functools.partial(sample_params, algo=name)
        rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER[name] = convert_params
    rl_zoo3.train.ExperimentManager = ExperimentManager  # type: ignore[misc]
