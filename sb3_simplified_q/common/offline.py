"""The offline phase shared by Simplified Q, its baselines and BC: demo loading and ``learn_offline``."""

from __future__ import annotations

import warnings
from typing import Any, ClassVar, TypeVar

from stable_baselines3.common import utils
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import MaybeCallback
from tqdm.auto import tqdm

from sb3_simplified_q.data.sources import DemoSource, demo_paths

SelfOffline = TypeVar("SelfOffline", bound="OfflinePhaseMixin")

__all__ = ["DemoSource", "OfflinePhaseMixin", "demo_paths"]


class OfflinePhaseMixin:
    """
    Demo loading and the offline phase of an SB3 off-policy algorithm whose replay buffer has a
    demo store (``DemoReplayBuffer`` / ``DictDemoReplayBuffer``).

    The host class sets ``demo_paths``, ``demo_filter_key``, ``demo_key_map`` and ``_demo_dataset``
    before ``_setup_model`` and calls ``_add_demos()`` once the replay buffer exists; it implements
    ``train(gradient_steps, batch_size, offline=...)``.
    """

    #: Whether the offline phase may fall back on the online store when there are no demos (BC)
    offline_from_online_store: ClassVar[bool] = False
    demo_paths: list[str] | None
    demo_filter_key: str | None
    demo_key_map: dict[str, str] | None
    _demo_dataset: Any
    _offline_steps_done: int
    # (class default: a model saved before the option existed loads without it)
    actor_ema_tau: float | None = None

    def _set_actor_ema(self, actor_ema_tau: float | None) -> None:
        """
        Check and keep ``actor_ema_tau`` and ask the policy for its averaged actor (``policy_kwargs["actor_ema"]``).
        The host class calls it in ``__init__`` after SB3's, before ``_setup_model``.

        :param actor_ema_tau: The rate of the actor's exponential moving average, in (0, 1], or ``None`` (off)
        """
        if "actor_ema" in (self.policy_kwargs or {}):
            raise ValueError("actor_ema is set by the algorithm's actor_ema_tau: do not set it in policy_kwargs")
        self._keep_actor_ema_tau(actor_ema_tau)

    def _keep_actor_ema_tau(self, actor_ema_tau: float | None) -> None:
        """Check ``actor_ema_tau`` and keep it, with the matching ``policy_kwargs["actor_ema"]``."""
        if actor_ema_tau is not None and not 0.0 < actor_ema_tau <= 1.0:
            raise ValueError(f"actor_ema_tau must be in (0, 1] or None, got {actor_ema_tau}")
        self.actor_ema_tau = actor_ema_tau
        self.policy_kwargs = {**(self.policy_kwargs or {}), "actor_ema": actor_ema_tau is not None}

    def set_actor_ema(self, actor_ema_tau: float | None) -> None:
        """
        Turn the averaged actor on or off, or change its rate, on a built model: a loaded offline checkpoint, say,
        before its online phase. Turned on, the average starts from the actor's weights as they are now; a new rate
        keeps the average it has; off, the policy acts with the actor again. Saved with the model as if it had been
        given to the constructor.

        :param actor_ema_tau: The rate of the actor's exponential moving average, in (0, 1], or ``None`` (off)
        """
        self._keep_actor_ema_tau(actor_ema_tau)
        if self.policy.actor_ema != (actor_ema_tau is not None):
            self.policy.actor_ema = actor_ema_tau is not None
            self.policy._build_ema_actor()

    def _update_ema_actor(self) -> None:
        """After an actor step: move the policy's averaged actor towards it (``actor_ema_tau``; nothing when off)."""
        if self.actor_ema_tau is not None:
            self.policy.update_ema_actor(self.actor_ema_tau)

    def _add_demos(self) -> None:
        """Load the configured demos into the demo store of the replay buffer (validated first: all or nothing)."""
        from sb3_simplified_q.data.sources import load_demos, source_exists

        if self._demo_dataset is not None:
            self.replay_buffer.add_demos(self._demo_dataset, key_map=self.demo_key_map, source="<memory>")
            return
        if not self.demo_paths:
            return
        missing = [path for path in self.demo_paths if not source_exists(path)]
        if missing and (self._offline_steps_done > 0 or self.num_timesteps > 0):
            # A trained model loaded where its demo files are not: it can still predict and learn online
            warnings.warn(f"Demo source(s) {missing} not found: the loaded model starts with an empty demo store")
            return
        dataset = load_demos(self.demo_paths, filter_key=self.demo_filter_key)
        self.replay_buffer.add_demos(dataset, key_map=self.demo_key_map, source=", ".join(self.demo_paths))

    def _sample(self, batch_size: int, offline: bool) -> Any:
        """Sample a batch: from the demo store only when ``offline`` (plain SB3 buffers have one store)."""
        if hasattr(self.replay_buffer, "add_demos"):
            return self.replay_buffer.sample(batch_size, env=self._vec_normalize_env, offline=offline)
        return self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)

    def _configure_offline_logger(self, tb_log_name: str) -> None:
        if not self._custom_logger:
            self._logger = utils.configure_logger(self.verbose, self.tensorboard_log, tb_log_name, True)

    def learn_offline(
        self: SelfOffline,
        gradient_steps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        progress_bar: bool = False,
        tb_log_name: str | None = None,
    ) -> SelfOffline:
        """
        Train from the demo store only, without touching the env.

        Callbacks see one ``on_step`` call per gradient step (so ``EvalCallback(eval_freq=k)`` evaluates
        every ``k`` gradient steps); ``self.num_timesteps`` does not move.

        :param gradient_steps: Number of gradient steps
        :param callback: Callback(s) called after every gradient step (return False to stop)
        :param log_interval: Dump the logs every ``log_interval`` gradient steps
        :param progress_bar: Show a progress bar over the gradient steps
        :param tb_log_name: Name of the tensorboard run (default: the class name)
        :return: the trained model
        """
        if gradient_steps < 0:
            raise ValueError(f"gradient_steps must be non-negative, got {gradient_steps}")
        buffer = self.replay_buffer
        available = buffer.demo_size() if hasattr(buffer, "demo_size") else 0
        if self.offline_from_online_store:
            available += buffer.online_size() if hasattr(buffer, "online_size") else buffer.size()
        if available == 0:
            raise ValueError("learn_offline() needs demonstrations: pass demos=... or call replay_buffer.add_demos(...)")
        if getattr(self, "_logger", None) is None:
            self._configure_offline_logger(tb_log_name or self.__class__.__name__)
        callback_obj: BaseCallback = self._init_callback(callback, progress_bar=False)
        callback_obj.on_training_start(locals(), globals())
        self._current_progress_remaining = 1.0
        with tqdm(total=gradient_steps, desc="offline", disable=not progress_bar) as pbar:
            for _ in range(gradient_steps):
                self.train(gradient_steps=1, batch_size=self.batch_size, offline=True)
                self._offline_steps_done += 1
                pbar.update(1)
                if log_interval > 0 and self._offline_steps_done % log_interval == 0:
                    self.logger.record("offline/gradient_steps", self._offline_steps_done)
                    self.logger.dump(step=self._offline_steps_done)
                if not callback_obj.on_step():
                    break
        callback_obj.on_training_end()
        return self
