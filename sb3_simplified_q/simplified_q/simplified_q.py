"""Simplified Q: CQL on SAC with the target critic replaced by an NTK-inspired feature regulariser."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, get_parameters_by_name, polyak_update
from stable_baselines3.sac.policies import Actor

from sb3_simplified_q.common.offline import DemoSource, OfflinePhaseMixin, demo_paths
from sb3_simplified_q.common.regularizers import (
    CQL_MODES,
    NTK_MODES,
    cql_penalty,
    dr3_penalty,
    feature_dot_abs_mean,
    ntk_penalty,
    uniform_log_density,
)
from sb3_simplified_q.simplified_q.policies import CnnPolicy, FeatureCritic, MlpPolicy, MultiInputPolicy, SimplifiedQPolicy

SelfSimplifiedQ = TypeVar("SelfSimplifiedQ", bound="SimplifiedQ")


class SimplifiedQ(OfflinePhaseMixin, OffPolicyAlgorithm):
    """
    Simplified Q (Offline-to-online Reinforcement Learning for Image-based Grasping with Scarce
    Demonstrations, ICLR 2025): conservative Q-learning on a soft actor-critic, N-step returns, no
    target network; the bootstrap uses the online critics under ``no_grad`` and an NTK-inspired
    regulariser decorrelates the critic's penultimate features instead.

    The paper's baselines are the same code path with other switches (see ``CQL``, ``DR3``, ``SACLN``
    and ``CrossQCQL``): a polyak-averaged target critic (``use_target_network``), DR3's unsquared
    feature dot product (``dr3_coef``), LayerNorm or batch renormalisation in the critic
    (``policy_kwargs=dict(critic_norm=...)``).

    One gradient step on a batch ``(s, a, R, s_n, d, gamma_n)`` with ``a_n ~ pi(s_n)``, ``a_u ~ U(A)``:

    - ``y = R + gamma_n (1 - d) min_i Q_i(s_n, a_n)`` (no gradient; minus the entropy term unless
      ``deterministic_backup``)
    - critic loss = ``sum_i 1/2 mean (Q_i(s, a) - y)**2 + cql_alpha * CQL_i + ntk_coef * NTK_i + dr3_coef * DR3_i``
    - actor loss = ``mean(ent_coef * log pi(a~|s) - min_i Q_i(s, a~))``

    Paper: https://openreview.net/forum?id=... (ICLR 2025). Defaults follow its appendix: batch 512 (256
    demo + 256 online), 60 gradient steps after every episode, 3-step returns, ``cql_alpha=1``,
    ``ntk_coef=0.2``, uniform CQL proposal with the distance-weighted penalty.

    :param policy: The policy model to use (MlpPolicy, CnnPolicy, MultiInputPolicy)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate for adam optimizer (offline phase, and online unless ``online_learning_rate``),
        it can be a function of the current progress remaining (from 1 to 0)
    :param buffer_size: size of the online replay store
    :param learning_starts: how many steps of the model to collect transitions for before learning starts
        (0 by default: after an offline phase the policy acts from the first step)
    :param batch_size: Minibatch size for each gradient update (split between demo and online store)
    :param tau: the soft update coefficient of the target critic (only with ``use_target_network``)
    :param gamma: the discount factor
    :param train_freq: Update the model every ``train_freq`` steps, or a tuple like ``(1, "episode")``
    :param gradient_steps: How many gradient steps to do after each rollout (``-1``: as many as env steps)
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: Replay buffer class (default: ``DemoReplayBuffer`` / ``DictDemoReplayBuffer``)
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation
        (``n_steps`` and ``gamma`` are filled in for the package's buffers)
    :param optimize_memory_usage: Enable a memory efficient variant of SB3's replay buffer
    :param n_steps: Number of steps of the N-step return
    :param ent_coef: Entropy regularization coefficient, ``"auto"`` (or ``"auto_0.1"``) to learn it as in SAC
    :param target_entropy: target entropy when learning ``ent_coef``
    :param cql_alpha: Coefficient of the CQL penalty (0 disables it)
    :param cql_mode: ``"weighted"`` (the paper's distance-weighted penalty) or ``"logsumexp"`` (CQL(H))
    :param cql_n_actions: Number of uniform actions per state for the CQL penalty
    :param ntk_coef: Coefficient beta of the NTK regulariser (0 disables it)
    :param ntk_mode: ``"gram"`` (the released code: squared Gram matrix of ``[Phi(s_n, a_n); Phi(s, a_u)]``
        without its diagonal; the default, as it is what the paper's results were obtained with) or
        ``"cross"`` (the paper's equation: squared dot products of independently paired states)
    :param dr3_coef: Coefficient of DR3's unsquared consecutive feature dot product (0 disables it)
    :param use_target_network: Bootstrap from a polyak-averaged target critic (the baselines) instead of the online one
    :param target_update_interval: update the target network every ``target_update_interval`` gradient steps
    :param deterministic_backup: Leave the entropy term out of the target (as the released code)
    :param demos: Demonstrations: a robomimic-format HDF5 path, a list of paths or an in-memory ``DemoDataset``
    :param demo_filter_key: Filter key of the HDF5 ``mask`` group to load (e.g. ``"train"``)
    :param demo_key_map: Renames dataset observation keys to the env's keys (``{"dataset_key": "env_key"}``)
    :param offline_gradient_steps: Gradient steps of the offline phase that the first ``learn()`` runs first
    :param online_learning_rate: Learning rate of the online phase (default: ``learning_rate``)
    :param use_sde: Whether to use generalized State Dependent Exploration (gSDE)
    :param sde_sample_freq: Sample a new noise matrix every n steps when using gSDE
    :param use_sde_at_warmup: Whether to use gSDE instead of uniform sampling during the warm up phase
    :param stats_window_size: Window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run; ``"auto"`` uses the GPU if possible
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    #: Defaults that a named baseline changes (a subclass sets it); keyword arguments override them
    preset: ClassVar[dict[str, Any]] = {}
    policy: SimplifiedQPolicy
    actor: Actor
    critic: FeatureCritic
    critic_target: FeatureCritic | None

    def __init__(
        self,
        policy: str | type[SimplifiedQPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 0,
        batch_size: int = 512,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = (1, "episode"),
        gradient_steps: int = 60,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 3,
        ent_coef: str | float = "auto",
        target_entropy: str | float = "auto",
        cql_alpha: float = 1.0,
        cql_mode: str = "weighted",
        cql_n_actions: int = 1,
        ntk_coef: float = 0.2,
        ntk_mode: str = "gram",
        dr3_coef: float = 0.0,
        use_target_network: bool = False,
        target_update_interval: int = 1,
        deterministic_backup: bool = True,
        demos: DemoSource = None,
        demo_filter_key: str | None = None,
        demo_key_map: dict[str, str] | None = None,
        offline_gradient_steps: int = 0,
        online_learning_rate: float | Schedule | None = None,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        _check_coefficients(cql_alpha=cql_alpha, ntk_coef=ntk_coef, dr3_coef=dr3_coef, tau=tau)
        if n_steps < 1:
            raise ValueError(f"n_steps must be at least 1, got {n_steps}")
        if cql_mode not in CQL_MODES:
            raise ValueError(f"Unknown cql_mode {cql_mode!r}, expected one of {CQL_MODES}")
        if ntk_mode not in NTK_MODES:
            raise ValueError(f"Unknown ntk_mode {ntk_mode!r}, expected one of {NTK_MODES}")
        if cql_n_actions < 1:
            raise ValueError(f"cql_n_actions must be at least 1, got {cql_n_actions}")
        if offline_gradient_steps < 0:
            raise ValueError(f"offline_gradient_steps must be non-negative, got {offline_gradient_steps}")
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            gradient_steps,
            action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            supported_action_spaces=(spaces.Box,),
            support_multi_env=True,
        )
        self.target_entropy = target_entropy
        self.log_ent_coef: th.Tensor | None = None
        self.ent_coef = ent_coef
        self.ent_coef_optimizer: th.optim.Adam | None = None
        self.cql_alpha = cql_alpha
        self.cql_mode = cql_mode
        self.cql_n_actions = cql_n_actions
        self.ntk_coef = ntk_coef
        self.ntk_mode = ntk_mode
        self.dr3_coef = dr3_coef
        self.use_target_network = use_target_network
        self.target_update_interval = target_update_interval
        self.deterministic_backup = deterministic_backup
        self.demo_paths = demo_paths(demos)
        self._demo_dataset = None if self.demo_paths is not None else demos
        self.demo_filter_key = demo_filter_key
        self.demo_key_map = demo_key_map
        self.offline_gradient_steps = offline_gradient_steps
        self.online_learning_rate = online_learning_rate
        self._offline_steps_done = 0
        self.policy_kwargs = {**self.policy_kwargs}
        self.policy_kwargs.setdefault("use_target_network", use_target_network)
        if self.policy_kwargs["use_target_network"] != use_target_network:
            raise ValueError("use_target_network is an algorithm argument: do not set it in policy_kwargs")
        if _init_setup_model:
            self._setup_model()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.preset:
            # A named baseline: the same algorithm with other defaults; explicit arguments win
            base_init = cls.__init__

            def __init__(self, policy: Any, env: Any = None, **init_kwargs: Any) -> None:
                kwargs = {**cls.preset, **init_kwargs}
                if "policy_kwargs" in cls.preset:
                    kwargs["policy_kwargs"] = {**cls.preset["policy_kwargs"], **(init_kwargs.get("policy_kwargs") or {})}
                base_init(self, policy, env, **kwargs)

            __init__.__doc__ = base_init.__doc__
            cls.__init__ = __init__  # type: ignore[method-assign]

    def _setup_model(self) -> None:
        from sb3_simplified_q.common.buffers import DemoReplayBuffer, DictDemoReplayBuffer

        if self.replay_buffer_class is None:
            self.replay_buffer_class = (
                DictDemoReplayBuffer if isinstance(self.observation_space, spaces.Dict) else DemoReplayBuffer
            )
        if issubclass(self.replay_buffer_class, (DemoReplayBuffer, DictDemoReplayBuffer)):
            self.replay_buffer_kwargs = {"n_steps": self.n_steps, "gamma": self.gamma, **self.replay_buffer_kwargs}
        n_steps, self.n_steps = self.n_steps, 1  # our buffers take n_steps themselves: silence SB3's warning
        try:
            super()._setup_model()
        finally:
            self.n_steps = n_steps
        self._create_aliases()
        # Running statistics: torch's batch norm (running_*) and the critic's batch renormalisation (ra_*)
        stats_names = ["running_", "ra_mean", "ra_var"]
        self.batch_norm_stats = get_parameters_by_name(self.critic, stats_names)
        self.batch_norm_stats_target = (
            get_parameters_by_name(self.critic_target, stats_names) if self.critic_target is not None else []
        )
        if self.target_entropy == "auto":
            self.target_entropy = float(-np.prod(self.action_space.shape).astype(np.float32))  # type: ignore[union-attr]
        else:
            self.target_entropy = float(self.target_entropy)
        if isinstance(self.ent_coef, str) and self.ent_coef.startswith("auto"):
            init_value = float(self.ent_coef.split("_")[1]) if "_" in self.ent_coef else 1.0
            if init_value <= 0.0:
                raise ValueError(f"The initial value of ent_coef must be greater than 0, got {init_value}")
            self.log_ent_coef = th.log(th.ones(1, device=self.device) * init_value).requires_grad_(True)
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1))
        else:
            self.ent_coef_tensor = th.tensor(float(self.ent_coef), device=self.device)
        if hasattr(self.replay_buffer, "attach_encoder"):  # LatentCacheReplayBuffer: latents of the frozen encoder
            self.replay_buffer.attach_encoder(self.policy.latent_encoder())
        self._add_demos()

    def _setup_lr_schedule(self) -> None:
        super()._setup_lr_schedule()
        self.offline_lr_schedule = self.lr_schedule
        online = self.online_learning_rate if self.online_learning_rate is not None else self.learning_rate
        self.online_lr_schedule = FloatSchedule(online)

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target
        self._critic_head_parameters = [
            param for name, param in self.critic.named_parameters() if not name.startswith("features_extractor")
        ]

    def _entropy_coefficient(self, log_prob: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        """Current entropy coefficient and, when it is learned, its loss (SAC's automatic tuning)."""
        if self.ent_coef_optimizer is None or self.log_ent_coef is None:
            return self.ent_coef_tensor, None
        assert isinstance(self.target_entropy, float)
        ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
        return th.exp(self.log_ent_coef.detach()), ent_coef_loss

    def train(self, gradient_steps: int, batch_size: int = 64, offline: bool = False) -> None:
        """
        Sample the replay buffer and do the updates.

        :param gradient_steps: Number of gradient steps
        :param batch_size: Batch size
        :param offline: Sample the demo store only and use the offline learning rate
        """
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self.lr_schedule = self.offline_lr_schedule if offline else self.online_lr_schedule
        self._update_learning_rate(optimizers)
        joint_forward = not self.use_target_network  # bootstrap from the online critic's own forward pass
        needs_next_features = joint_forward or self.ntk_coef > 0 or self.dr3_coef > 0
        needs_uniform = self.cql_alpha > 0 or self.ntk_coef > 0
        action_dim = self.action_space.shape[0]  # type: ignore[index]
        stats: dict[str, list[th.Tensor]] = {}

        for _ in range(gradient_steps):
            data = self._sample(batch_size, offline)
            n_batch = data.actions.shape[0]
            discounts = data.discounts if data.discounts is not None else self.gamma
            if self.use_sde:
                self.actor.reset_noise()

            # Entropy coefficient (SAC's automatic tuning)
            actions_pi, log_prob = self.actor.action_log_prob(data.observations)
            log_prob = log_prob.reshape(-1, 1)
            ent_coef, ent_coef_loss = self._entropy_coefficient(log_prob)
            if ent_coef_loss is not None and self.ent_coef_optimizer is not None:
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()

            with th.no_grad():
                next_actions, next_log_prob = self.actor.action_log_prob(data.next_observations)
                next_log_prob = next_log_prob.reshape(-1, 1)

            # One critic forward over [(s, a); (s, a_u) x K; (s_n, a_n)], observation features computed once
            uniform_actions = th.rand(self.cql_n_actions, n_batch, action_dim, device=self.device) * 2 - 1
            embedding = self.critic.embed(data.observations)
            pieces = [(embedding, data.actions)]
            if needs_uniform:
                pieces += [(embedding, uniform_actions[k]) for k in range(self.cql_n_actions)]
            if needs_next_features:
                pieces.append((self.critic.embed(data.next_observations), next_actions))
            q_all, phi_all = self.critic.q_and_features(th.cat([p[0] for p in pieces]), th.cat([p[1] for p in pieces]))
            q_chunks, phi_chunks = q_all.split(n_batch, dim=1), phi_all.split(n_batch, dim=1)
            q_data, phi_data = q_chunks[0], phi_chunks[0]
            q_uniform = th.stack(q_chunks[1 : 1 + self.cql_n_actions], dim=1) if needs_uniform else None
            phi_uniform = phi_chunks[1] if needs_uniform else None
            phi_next = phi_chunks[-1] if needs_next_features else None

            # N-step target from the online critic (semi-gradient) or from the target critic
            with th.no_grad():
                if joint_forward:
                    next_q = q_chunks[-1]
                else:
                    assert self.critic_target is not None
                    target_embedding = self.critic_target.embed(data.next_observations)
                    next_q = self.critic_target.q_and_features(target_embedding, next_actions)[0]
                next_q = next_q.min(dim=0).values.unsqueeze(-1).detach()
                if not self.deterministic_backup:
                    next_q = next_q - ent_coef * next_log_prob
                target_q = data.rewards + (1 - data.dones) * discounts * next_q

            td_loss = 0.5 * ((q_data.unsqueeze(-1) - target_q.unsqueeze(0)) ** 2).mean(dim=(1, 2)).sum()
            critic_loss = td_loss
            cql_loss = ntk_loss = dr3_loss = th.zeros((), device=self.device)
            if self.cql_alpha > 0:
                assert q_uniform is not None
                cql_loss = cql_penalty(
                    q_uniform,
                    uniform_actions,
                    q_data,
                    data.actions,
                    mode=self.cql_mode,
                    log_density=uniform_log_density(action_dim),
                )
                critic_loss = critic_loss + self.cql_alpha * cql_loss
            if self.ntk_coef > 0:
                assert phi_next is not None and phi_uniform is not None
                ntk_loss = ntk_penalty(phi_next, phi_uniform, mode=self.ntk_mode)
                critic_loss = critic_loss + self.ntk_coef * ntk_loss
            if self.dr3_coef > 0:
                assert phi_next is not None
                dr3_loss = dr3_penalty(phi_data, phi_next)
                critic_loss = critic_loss + self.dr3_coef * dr3_loss

            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            # Actor: batch-normalised critics are evaluated with their running statistics, as in CrossQ;
            # the critic's weights are frozen so that the backward pass computes no gradient it would throw away
            self.critic.set_training_mode(False)
            with _requires_grad(self._critic_head_parameters, False):
                q_pi = self.critic.q_and_features(embedding.detach(), actions_pi)[0]
                actor_loss = (ent_coef * log_prob - q_pi.min(dim=0).values.unsqueeze(-1)).mean()
                self.actor.optimizer.zero_grad()
                actor_loss.backward()
            self.critic.set_training_mode(True)
            self.actor.optimizer.step()

            if self.critic_target is not None and self._n_updates % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
            self._n_updates += 1

            step_stats = {
                "critic_loss": critic_loss,
                "td_loss": td_loss,
                "cql_loss": cql_loss,
                "ntk_loss": ntk_loss,
                "dr3_loss": dr3_loss,
                "actor_loss": actor_loss,
                "ent_coef": ent_coef,
                "q_mean": q_data.mean(),
            }
            if ent_coef_loss is not None:
                step_stats["ent_coef_loss"] = ent_coef_loss
            for key, value in step_stats.items():
                stats.setdefault(key, []).append(value.detach().reshape(()))

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, values in stats.items():  # one device sync per statistic
            self.logger.record(f"train/{key}", th.stack(values).mean().item())
        if gradient_steps > 0:  # diagnostics of the last batch
            with th.no_grad():
                self.logger.record("train/q_max", q_data.max().item())
                self.logger.record("train/feature_dot_abs_mean", feature_dot_abs_mean(phi_data, phi_data).item())

    def learn(
        self: SelfSimplifiedQ,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "SimplifiedQ",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSimplifiedQ:
        """
        Run the offline phase (once, if ``offline_gradient_steps`` is set and it has not run yet), then
        learn online for ``total_timesteps`` env steps. Parameters as SB3's ``learn``.
        """
        remaining_offline = self.offline_gradient_steps - self._offline_steps_done
        custom_logger = self._custom_logger
        if remaining_offline > 0:
            self._configure_offline_logger(tb_log_name)
            self.learn_offline(remaining_offline, callback=callback, log_interval=1000, progress_bar=progress_bar)
            self._custom_logger = True  # offline and online phases log to the same run
        try:
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
        finally:
            self._custom_logger = custom_logger

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "actor",
            "critic",
            "critic_target",
            "_demo_dataset",
            "_critic_head_parameters",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "critic.optimizer"]
        if self.ent_coef_optimizer is not None:
            saved_pytorch_variables = ["log_ent_coef"]
            state_dicts.append("ent_coef_optimizer")
        else:
            saved_pytorch_variables = ["ent_coef_tensor"]
        return state_dicts, saved_pytorch_variables


@contextmanager
def _requires_grad(parameters: list[th.nn.Parameter], flag: bool) -> Iterator[None]:
    """Temporarily set ``requires_grad`` of parameters that currently require gradients."""
    changed = [param for param in parameters if param.requires_grad != flag]
    for param in changed:
        param.requires_grad_(flag)
    try:
        yield
    finally:
        for param in changed:
            param.requires_grad_(not flag)


def _check_coefficients(**coefficients: float) -> None:
    """Raise a ``ValueError`` naming every negative coefficient."""
    negative = {name: value for name, value in coefficients.items() if value < 0}
    if negative:
        raise ValueError(f"Coefficients must be non-negative, got {negative}")


class CQL(SimplifiedQ):
    """CQL on SAC (the paper's baseline): Simplified Q with a polyak-averaged target critic and no NTK regulariser."""

    preset: ClassVar[dict[str, Any]] = {"use_target_network": True, "ntk_coef": 0.0}


class DR3(SimplifiedQ):
    """
    CQL + DR3 (Kumar et al., 2021): target critic, and the batch mean of the unsquared dot products of
    consecutive features ``Phi(s, a)^T Phi(s_n, a_n)`` as regulariser (``dr3_coef``, 0.001 by default as in
    the DR3 paper's CQL experiments).
    """

    preset: ClassVar[dict[str, Any]] = {"use_target_network": True, "ntk_coef": 0.0, "dr3_coef": 0.001}


class SACLN(SimplifiedQ):
    """CQL-SAC with LayerNorm in the critic's hidden layers (Ball et al., 2023), target critic, no NTK regulariser."""

    preset: ClassVar[dict[str, Any]] = {
        "use_target_network": True,
        "ntk_coef": 0.0,
        "policy_kwargs": {"critic_norm": "layer"},
    }


class CrossQCQL(SimplifiedQ):
    """
    CrossQ (Bhatt et al., 2024) with the CQL penalty: no target network, batch renormalisation in the critic
    and one joint forward pass of ``(s, a)`` and ``(s_n, a_n)``, no NTK regulariser.
    """

    preset: ClassVar[dict[str, Any]] = {
        "use_target_network": False,
        "ntk_coef": 0.0,
        "policy_kwargs": {"critic_norm": "batch"},
    }
