"""
Asynchronous acting and learning for the package's off-policy algorithms (the paper's future work).

The env is stepped in the calling thread (the actor) with a copy of the policy that the learner thread refreshes
every ``publish_interval`` updates; the learner trains from the replay buffer at the same time. The learner never
runs ahead of ``utd`` updates per env step collected, and with ``max_lag`` the actor waits, before each rollout, until
the learner is at most ``max_lag`` updates behind that target. Everything that needs the networks or the buffer
whole (saving, checkpoints, log dumps) pauses the learner between two updates.
"""

from __future__ import annotations

import copy
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from typing import Any, TypeVar

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.type_aliases import MaybeCallback

SelfAsync = TypeVar("SelfAsync", bound="AsyncLearningMixin")


class AsyncRunner:
    """
    The learner thread of an asynchronous ``learn()`` and what the actor shares with it.

    :param model: The algorithm (an ``AsyncLearningMixin``)
    :param utd: Most updates per env step collected (counted from the start of this ``learn()``, past
        ``learning_starts``, plus the updates a checkpoint still owed)
    :param max_lag: Before each rollout the actor waits until the learner is at most this many updates behind its
        target (``None``: the actor never waits)
    :param publish_interval: Updates between two copies of the learner's actor weights to the acting policy
    """

    def __init__(self, model: Any, utd: float, max_lag: int | None, publish_interval: int) -> None:
        self.model = model
        self.utd = utd
        self.max_lag = max_lag
        self.publish_interval = publish_interval
        #: Held while a batch is sampled (learner) or a transition is stored (actor)
        self.buffer_lock = threading.Lock()
        self._weights_lock = threading.Lock()
        self._cond = threading.Condition()
        self._pause_requests = 0
        self._in_update = False
        self._stopping = False
        self._finishing = False
        self._done = False
        #: The learner's exception, raised again in the actor's thread
        self.error: BaseException | None = None
        self.steps0 = int(model.num_timesteps)
        self.updates0 = int(model._n_updates)
        self.debt0 = float(getattr(model, "_async_update_debt", 0.0))
        self.n_published = 0
        #: Once set (``finish(until_timesteps)``), the env steps past which no update is owed
        self._last_owed_step: int | None = None
        self._since_publish = 0
        self.acting_policy = copy.deepcopy(model.policy)
        self.acting_policy.set_training_mode(False)
        self.thread = threading.Thread(target=self._run, name="sb3-learner", daemon=True)

    # ----------------------------------------------------------------------------------------------- counters
    def _owed(self) -> float:
        """Updates the UTD bound allows since this ``learn()`` started (fractional)."""
        start = max(self.steps0, int(self.model.learning_starts))
        steps = int(self.model.num_timesteps)
        if self._last_owed_step is not None:
            steps = min(steps, self._last_owed_step)
        return self.debt0 + self.utd * max(0, steps - start)

    def target_updates(self) -> int:
        """:return: The number of updates (``model._n_updates``) the learner may reach now"""
        return self.updates0 + int(self._owed() + 1e-9)

    def debt(self) -> float:
        """:return: Updates the UTD bound allows and not done yet (saved with the model: a resumed run does them)"""
        return max(0.0, self._owed() - (int(self.model._n_updates) - self.updates0))

    # ------------------------------------------------------------------------------------------------ learner
    def start(self) -> None:
        self.thread.start()

    def _run(self) -> None:
        model = self.model
        try:
            while True:
                with self._cond:
                    while True:
                        if self._stopping:
                            return
                        if self._pause_requests == 0:
                            if model._n_updates < self.target_updates():
                                self._in_update = True
                                break
                            if self._finishing:
                                return
                        self._cond.wait(timeout=0.01)
                try:
                    model.train(gradient_steps=1, batch_size=model.batch_size)
                    self._since_publish += 1
                    if self._since_publish >= self.publish_interval:
                        self.publish()
                finally:
                    with self._cond:
                        self._in_update = False
                        self._cond.notify_all()
        except BaseException as error:  # raised again in the actor's thread by check()
            self.error = error
        finally:
            with self._cond:
                self._done = True
                self._cond.notify_all()

    def publish(self) -> None:
        """Copy the learner's acting actor weights (its averaged actor when ``actor_ema_tau`` is set) to the acting policy."""
        source = getattr(self.model.policy, "acting_actor", getattr(self.model.policy, "actor", self.model.policy))
        target = getattr(self.acting_policy, "acting_actor", getattr(self.acting_policy, "actor", self.acting_policy))
        with self._weights_lock:  # (called between two updates, or once the learner has stopped: the source is still)
            target.load_state_dict(source.state_dict())
        self._since_publish = 0
        self.n_published += 1

    # -------------------------------------------------------------------------------------------------- actor
    def predict(self, *args: Any, **kwargs: Any) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """``policy.predict`` with the published weights."""
        with self._weights_lock:
            return self.acting_policy.predict(*args, **kwargs)

    def notify(self) -> None:
        """Tell a waiting learner that env steps were collected."""
        with self._cond:
            self._cond.notify_all()

    def check(self) -> None:
        """Raise the learner's exception, if it failed, in the calling thread."""
        if self.error is not None:
            raise RuntimeError("The learner thread failed (the actor stopped)") from self.error

    def wait_for_learner(self) -> None:
        """Wait until the learner is at most ``max_lag`` updates behind its target (no wait without ``max_lag``)."""
        if self.max_lag is None:
            return
        with self._cond:
            while not self._done and self.model._n_updates < self.target_updates() - self.max_lag:
                self._cond.wait(timeout=0.05)
        self.check()

    @contextmanager
    def paused(self) -> Iterator[None]:
        """Hold the learner between two updates while the block runs (re-entrant; a no-op in the learner's thread)."""
        if threading.current_thread() is self.thread:
            yield
            return
        with self._cond:
            self._pause_requests += 1
            while self._in_update:
                self._cond.wait()
        try:
            yield
        finally:
            with self._cond:
                self._pause_requests -= 1
                self._cond.notify_all()

    def finish(self, until_timesteps: int | None = None) -> None:
        """
        Let the learner reach its target (the same number of updates as the serial schedule), then stop it.

        :param until_timesteps: Owe no update for the env steps past this count (those of a rollout a callback
            stopped: the serial schedule does none for them)
        """
        with self._cond:
            self._last_owed_step = until_timesteps
            self._finishing = True
            self._cond.notify_all()
        self.thread.join()
        self.check()
        self.publish()

    def stop(self) -> None:
        """Stop the learner after its current update."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self.thread.is_alive():
            self.thread.join()


class AsyncLearningMixin:
    """
    Asynchronous ``learn()`` for a package algorithm built on SB3's ``OffPolicyAlgorithm`` (see ``AsyncRunner``).

    The host sets ``async_learning``, ``async_utd``, ``async_max_lag`` and ``async_publish_interval`` and calls
    ``_learn_async`` from ``learn`` when ``async_learning`` is on. Callbacks run in the actor's thread; ``predict``
    there uses the published weights. Code that reads the learner's networks while it runs (diagnostics) should do so
    inside ``with model.learner_paused():``.
    """

    # (class defaults: models saved before these settings existed load as serial)
    async_learning: bool = False
    async_utd: float = 1.0
    async_max_lag: int | None = None
    async_publish_interval: int = 60
    _async_runner: AsyncRunner | None = None
    #: Updates owed by the UTD bound when the model was saved during an asynchronous ``learn()``
    _async_update_debt: float = 0.0

    def learner_paused(self) -> Any:
        """:return: A context manager that holds the asynchronous learner between two updates (a no-op otherwise)"""
        runner = self._async_runner
        return runner.paused() if runner is not None else nullcontext()

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False) -> Any:
        runner = self._async_runner
        if runner is None or threading.current_thread() is runner.thread:
            return super().predict(observation, state, episode_start, deterministic)  # type: ignore[misc]
        return runner.predict(observation, state, episode_start, deterministic)

    def _sample(self, batch_size: int, offline: bool) -> Any:
        runner = self._async_runner
        with runner.buffer_lock if runner is not None else nullcontext():
            return super()._sample(batch_size, offline)  # type: ignore[misc]

    def _store_transition(self, *args: Any, **kwargs: Any) -> None:
        runner = self._async_runner
        with runner.buffer_lock if runner is not None else nullcontext():
            super()._store_transition(*args, **kwargs)  # type: ignore[misc]
        if runner is not None:
            runner.notify()

    def _on_step(self) -> None:
        super()._on_step()  # type: ignore[misc]
        if self._async_runner is not None:
            self._async_runner.check()

    def dump_logs(self) -> None:
        with self.learner_paused():
            super().dump_logs()  # type: ignore[misc]

    def save(self, *args: Any, **kwargs: Any) -> None:
        with self.learner_paused():
            if self._async_runner is not None:
                self._async_update_debt = self._async_runner.debt()
            super().save(*args, **kwargs)  # type: ignore[misc]

    def save_replay_buffer(self, path: Any) -> None:
        runner = self._async_runner
        with self.learner_paused(), runner.buffer_lock if runner is not None else nullcontext():
            super().save_replay_buffer(path)  # type: ignore[misc]

    def _learn_async(
        self: SelfAsync,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "run",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfAsync:
        """
        SB3's ``OffPolicyAlgorithm.learn`` with the updates in a learner thread. On an exception (a Ctrl-C included)
        the learner is stopped after its current update, every ``AtomicCheckpointCallback`` among the callbacks
        writes a checkpoint (model, buffers and the updates still owed), and the exception propagates.
        """
        model: Any = self
        total_timesteps, callback_obj = model._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback_obj.on_training_start(locals(), globals())
        assert model.env is not None, "You must set the environment before calling learn()"
        runner = AsyncRunner(model, self.async_utd, self.async_max_lag, self.async_publish_interval)
        self._async_runner = runner
        completed = False
        try:
            runner.start()
            while model.num_timesteps < total_timesteps:
                runner.wait_for_learner()
                rollout_start = int(model.num_timesteps)
                rollout = model.collect_rollouts(
                    model.env,
                    train_freq=model.train_freq,
                    action_noise=model.action_noise,
                    callback=callback_obj,
                    learning_starts=model.learning_starts,
                    replay_buffer=model.replay_buffer,
                    log_interval=log_interval,
                )
                runner.check()
                if not rollout.continue_training:
                    # a callback stopped the run: the updates of the rollouts it completed, as serially (the learner
                    # would else stop up to max_lag updates short, as many as it lagged)
                    runner.finish(until_timesteps=rollout_start)
                    break
            else:
                runner.finish()
            completed = True
        finally:
            runner.stop()
            self._async_update_debt = runner.debt()
            self._async_runner = None
            if not completed:
                _checkpoint_after_interruption(callback_obj)
        model.logger.record("async/n_published", runner.n_published)
        callback_obj.on_training_end()
        return self


def _checkpoint_after_interruption(callback: BaseCallback) -> None:
    """Write a checkpoint with every ``AtomicCheckpointCallback`` of ``callback`` (a failure is reported, not raised)."""
    from sb3_simplified_q.common.callbacks import AtomicCheckpointCallback

    pending = [callback]
    while pending:
        current = pending.pop()
        if isinstance(current, CallbackList):
            pending.extend(current.callbacks)
        elif isinstance(current, AtomicCheckpointCallback):
            try:
                path = current.save()
                warnings.warn(f"learn() was interrupted: checkpoint written to {path}")
            except Exception as error:  # the original exception matters more
                warnings.warn(f"learn() was interrupted and the checkpoint could not be written: {error!r}")
