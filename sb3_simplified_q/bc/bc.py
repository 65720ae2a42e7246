"""Behavioural cloning with Simplified Q's actor, trained from demos or from a replay buffer."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from sb3_simplified_q.bc.policies import BCPolicy, CnnBCPolicy, MultiInputBCPolicy
from sb3_simplified_q.common.offline import DemoSource, OfflinePhaseMixin, demo_paths
from sb3_simplified_q.common.performance import mixed_precision_resolved, warn_if_emulated_bf16
from sb3_simplified_q.common.regularizers import behaviour_cloning_loss, check_target_clip

SelfBC = TypeVar("SelfBC", bound="BC")


class BC(OfflinePhaseMixin, OffPolicyAlgorithm):
    """
    Behavioural cloning, the paper's BC baseline: the same actor, learning rate, optimiser and batch size as
    the RL agents, trained to minimise ``mean ||a - pi(s)||**2`` over dataset actions (``pi(s)`` the
    deterministic, squashed action; actions scaled to ``[-1, 1]``).

    BC never steps the env: ``learn(total_timesteps)`` runs ``total_timesteps`` gradient steps on the demo
    store (``learn_offline``), or on the online store of a replay buffer filled by hand or loaded with
    ``load_replay_buffer`` when there are no demos. The env gives the spaces (and is used for evaluation).

    :param policy: The policy model to use (MlpPolicy, CnnPolicy, MultiInputPolicy)
    :param env: The environment whose spaces the policy uses (if registered in Gym, can be str)
    :param learning_rate: learning rate for adam optimizer, a float or a schedule
    :param buffer_size: size of the online store of the replay buffer
    :param batch_size: Minibatch size for each gradient update
    :param replay_buffer_class: Replay buffer class (default: ``DemoReplayBuffer`` / ``DictDemoReplayBuffer``)
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation
    :param bc_target_clip: Clip the dataset actions to ``[-bc_target_clip, bc_target_clip]`` as targets
        (``behaviour_cloning_loss``): a target at the bound of ``[-1, 1]`` drives the squashed action's pre-tanh
        mean without bound; 1 leaves them as they are
    :param actor_ema_tau: Keep an exponential moving average of the actor's weights, moved by this rate after every
        gradient step (``ema <- ema + tau * (actor - ema)``), and predict with it (``policy.ema_actor``); ``None``
        (default): predict with the trained actor
    :param demos: Demonstrations: a robomimic-format HDF5 path, a list of paths or an in-memory ``DemoDataset``
    :param demo_filter_key: Filter key of the HDF5 ``mask`` group to load (e.g. ``"train"``)
    :param demo_key_map: Renames dataset observation keys to the env's keys
    :param stats_window_size: Window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation; its ``mixed_precision``
        defaults to ``"auto"``: bfloat16 where the device runs it natively (AVX-512, AVX512-BF16 or AMX CPUs, Ampere
        and later GPUs), float32 elsewhere (``common.performance.auto_mixed_precision``), resolved again on ``load``
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": BCPolicy,
        "CnnPolicy": CnnBCPolicy,
        "MultiInputPolicy": MultiInputBCPolicy,
    }
    policy: BCPolicy
    offline_from_online_store: ClassVar[bool] = True
    # (class default: a model saved before the option existed loads without it)
    bc_target_clip: float = 1.0

    def __init__(
        self,
        policy: str | type[BCPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        batch_size: int = 512,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        bc_target_clip: float = 1.0,
        actor_ema_tau: float | None = None,
        demos: DemoSource = None,
        demo_filter_key: str | None = None,
        demo_key_map: dict[str, str] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts=0,
            batch_size=batch_size,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            supported_action_spaces=(spaces.Box,),
            support_multi_env=True,
        )
        check_target_clip(bc_target_clip, "bc_target_clip")
        self.bc_target_clip = bc_target_clip
        self._set_actor_ema(actor_ema_tau)
        self.demo_paths = demo_paths(demos)
        self._demo_dataset = None if self.demo_paths is not None else demos
        self.demo_filter_key = demo_filter_key
        self.demo_key_map = demo_key_map
        self._offline_steps_done = 0
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        from sb3_simplified_q.data.buffers import DemoReplayBuffer, DictDemoReplayBuffer

        if self.replay_buffer_class is None:
            self.replay_buffer_class = (
                DictDemoReplayBuffer if isinstance(self.observation_space, spaces.Dict) else DemoReplayBuffer
            )
        with mixed_precision_resolved(self):
            super()._setup_model()
        warn_if_emulated_bf16(self.policy, self.device)
        self._add_demos()

    def train(self, gradient_steps: int, batch_size: int = 64, offline: bool = True) -> None:
        """
        Gradient steps of the BC loss.

        :param gradient_steps: Number of gradient steps
        :param batch_size: Batch size
        :param offline: Sample the demo store (True) or the whole buffer
        """
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.policy.actor.optimizer])
        if offline and hasattr(self.replay_buffer, "demo_size") and self.replay_buffer.demo_size() == 0:
            offline = False  # no demos: clone the behaviour stored in the online store
        losses = []
        for _ in range(gradient_steps):
            data = self._sample(batch_size, offline)
            predicted = self.policy.actor(data.observations, deterministic=True)
            loss = behaviour_cloning_loss(predicted, data.actions, self.bc_target_clip)
            self.policy.actor.optimizer.zero_grad()
            loss.backward()
            self.policy.actor.optimizer.step()
            self._update_ema_actor()
            losses.append(loss.item())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/bc_loss", float(np.mean(losses)))

    def learn(
        self: SelfBC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "BC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfBC:
        """
        Train for ``total_timesteps`` gradient steps (BC does not interact with the env).

        :param total_timesteps: Number of gradient steps
        :param callback: Callback(s) called after every gradient step
        :param log_interval: Dump the logs every ``log_interval`` gradient steps
        :param tb_log_name: Name of the tensorboard run
        :param reset_num_timesteps: Unused (kept for SB3's signature)
        :param progress_bar: Show a progress bar
        :return: the trained model
        """
        self._configure_offline_logger(tb_log_name)
        return self.learn_offline(total_timesteps, callback=callback, log_interval=log_interval, progress_bar=progress_bar)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.actor.optimizer"], []

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_demo_dataset"]
