"""Simplified Q: CQL on SAC with the target critic replaced by an NTK-inspired feature regulariser."""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib.common.torch_layers import BatchRenorm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, get_parameters_by_name, polyak_update
from stable_baselines3.sac.policies import Actor

from sb3_simplified_q.common.async_learning import AsyncLearningMixin
from sb3_simplified_q.common.offline import DemoSource, OfflinePhaseMixin, demo_paths
from sb3_simplified_q.common.performance import mixed_precision_resolved, warn_if_emulated_bf16
from sb3_simplified_q.common.regularizers import (
    CQL_MODES,
    NTK_MODES,
    behaviour_cloning_loss,
    check_target_clip,
    cql_penalty,
    dr3_penalty,
    feature_dot_abs_mean,
    ntk_penalty,
    uniform_log_density,
)
from sb3_simplified_q.simplified_q.policies import (
    MIXED_PRECISION,
    CnnPolicy,
    FeatureCritic,
    MlpPolicy,
    MultiInputPolicy,
    SimplifiedQPolicy,
    cached_weight_casts,
)

SelfSimplifiedQ = TypeVar("SelfSimplifiedQ", bound="SimplifiedQ")
#: SB3's warning when a new run ends the episode that the replay buffer holds last (``optimize_memory_usage``)
TRUNCATION_WARNING = (
    "The last trajectory in the replay buffer will be truncated, see https://github.com/DLR-RM/stable-baselines3/issues/46."
    "You should use `reset_num_timesteps=False` or `optimize_memory_usage=False`to avoid that issue."
)


class SimplifiedQ(AsyncLearningMixin, OfflinePhaseMixin, OffPolicyAlgorithm):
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
    demo + 256 online), one gradient step per env step collected, run after every episode (60 after a
    60-step attempt), uniform CQL proposal with the distance-weighted penalty; with
    demonstrations ``"auto"`` gives its ``cql_alpha=1``, ``ntk_coef=0.2`` and 3-step returns, without them
    SAC's online-RL settings (a target critic, ``cql_alpha=0``, ``ntk_coef=0``, 1-step returns).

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
    :param gradient_steps: How many gradient steps to do after each rollout; ``-1`` (default): as many as env steps
        collected, so one update per env step whatever ``train_freq`` is (the paper's 60 after a 60-step attempt)
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: Replay buffer class (default: ``DemoReplayBuffer`` / ``DictDemoReplayBuffer``)
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation
        (``n_steps`` and ``gamma`` are filled in for the package's buffers)
    :param optimize_memory_usage: Accepted for SB3 compatibility: the package's buffers always store each observation
        once (with SB3's buffers it selects their memory-efficient variant)
    :param n_steps: Number of steps of the N-step return; ``"auto"`` (default): the paper's 3 with demonstrations,
        else 1 (as SAC)
    :param ent_coef: Entropy regularization coefficient, ``"auto_0.1"`` (``"auto_<initial value>"``) to learn it as in
        SAC; ``"auto"`` (default): learned from 1.0 as SAC's ``"auto"`` without demonstrations, fixed at 0.01 with them
    :param target_entropy: target entropy when learning ``ent_coef``
    :param cql_alpha: Coefficient of the CQL penalty (0 disables it); ``"auto"`` (default): the paper's 1.0 when the
        model has demonstrations (``demos`` or a non-empty demo store when ``learn()`` starts), else 0 (online RL)
    :param cql_mode: ``"margin"`` (the distance-weighted penalty held at a margin: bounded), ``"weighted"`` (the
        paper's distance-weighted penalty), ``"logsumexp"`` (CQL(H) on uniform actions) or ``"robomimic"`` (the released
        code's CQL(H): ``cql_n_actions`` uniform, ``pi(s)`` and ``pi(s')`` actions, all evaluated at ``s`` with their
        importance weights, no ``-log K``); ``"auto"`` (default): ``"margin"`` (``docs/robomimic.md`` has the evidence)
    :param cql_margin: The margin of ``cql_mode="margin"``, relative to the critic's scale: a proposal ``a'`` is
        pushed down while ``Q(s, a') > Q(s, a) - cql_margin * mean|Q(s, a)| * (1 - exp(-||a - a'||**2))`` (the
        mean over the batch, per critic, no gradient), so the bound holds whatever the reward scale
    :param cql_n_actions: Number of actions per state and per proposal for the CQL penalty (10 in the released code)
    :param cql_target_gap: Learn a Lagrange multiplier on the CQL term that holds the penalty of each critic, times
        ``cql_alpha``, at this gap (5 in the released code); ``None``: the coefficient is ``cql_alpha`` alone
    :param cql_weight_lr: Learning rate of the CQL Lagrange multiplier (with ``cql_target_gap``)
    :param ntk_coef: Coefficient beta of the NTK regulariser (0 disables it); ``"auto"`` (default): the paper's 0.2
        with demonstrations, else 0 (with SAC's target critic, see ``use_target_network``)
    :param ntk_mode: ``"gram"`` (the released code: squared Gram matrix of ``[Phi(s_n, a_n); Phi(s, a_u)]``
        without its diagonal; the default, as it is what the paper's results were obtained with) or
        ``"cross"`` (the paper's equation: squared dot products of independently paired states)
    :param dr3_coef: Coefficient of DR3's unsquared consecutive feature dot product (0 disables it)
    :param use_target_network: Bootstrap from a polyak-averaged target critic (the baselines) instead of the online one;
        ``"auto"`` (default): the paper's online-critic bootstrap with demonstrations (``demos``, or a demo store that
        holds some when ``learn()`` starts: the target critic is then dropped), SAC's target critic without them
    :param target_update_interval: update the target network every ``target_update_interval`` gradient steps
    :param deterministic_backup: Leave the entropy term out of the target (as the released code)
    :param return_floor: Raise each TD target to at least the transition's discounted Monte Carlo return to go,
        where it is known: episodes in the buffer that ended in a termination (a success of robomimic's tasks),
        demos and online episodes alike (not in the paper; the lower bound of Q-Transformer, Chebotar et al. 2023).
        A sparse reward at the end of a long demo then reaches its first states at once instead of through
        ``T / n_steps`` bootstraps. ``True`` needs a ``DemoReplayBuffer`` / ``DictDemoReplayBuffer`` (it keeps the
        returns); ``"auto"`` (default): on with demonstrations (``docs/robomimic.md`` has the evidence), off without
        them, and off with another buffer class or with rewards normalised by ``VecNormalize`` (the stored returns
        would bound nothing)
    :param actor_bc_coef: Weight of a behaviour-cloning term in the actor loss (not in the paper; 0 disables it;
        ``"auto"``, the default: 1.0 with demonstrations, else 0):
        ``actor_bc_coef * scale * mean ||pi(s) - a||**2`` over the demo-store part of each batch, with ``pi(s)`` the
        deterministic action and ``scale`` (no gradient) set by ``actor_bc_scale``
    :param actor_bc_scale: What the BC term is scaled by: ``"q"`` (``mean|Q(s, a~)|``, TD3+BC's normalisation:
        ``actor_bc_coef = 1 / alpha`` of TD3+BC, 0.4 for its 2.5) or ``"grad"`` (default: ``mean ||dQ/da||`` at ``a~``,
        the size of the critic's pull on the actor's actions): with
        ``"grad"`` the BC term's pull on ``pi(s)``, ``2 * actor_bc_coef * mean||dQ/da|| * (pi(s) - a)``, outweighs the
        critic's wherever ``pi(s)`` is farther than about ``1 / (2 * actor_bc_coef)`` from the demo action, whatever
        the scale of the rewards or of the critic's action slopes
    :param bc_target_clip: Clip the demo actions to ``[-bc_target_clip, bc_target_clip]`` as the BC term's targets
        (``behaviour_cloning_loss``): a target at the bound of ``[-1, 1]`` drives the squashed action's pre-tanh
        mean without bound; 1 leaves them as they are
    :param actor_ema_tau: Keep an exponential moving average of the actor's weights, moved by this rate after every
        actor step (``ema <- ema + tau * (actor - ema)``), and act with it (``predict``: evaluation and, online, the
        exploration; ``policy.ema_actor``) while the losses train the actor; ``None`` (default): act with the actor
    :param demos: Demonstrations: a robomimic-format HDF5 path, a list of paths or an in-memory ``DemoDataset``
    :param demo_filter_key: Filter key of the HDF5 ``mask`` group to load (e.g. ``"train"``)
    :param demo_key_map: Renames dataset observation keys to the env's keys (``{"dataset_key": "env_key"}``)
    :param offline_gradient_steps: Gradient steps of the offline phase that the first ``learn()`` runs first
    :param online_learning_rate: Learning rate of the online phase: a number, a schedule, ``None`` (``learning_rate``)
        or ``"auto"`` (default): 5e-5 with demonstrations (the paper's online rate for its frozen-encoder agent; it keeps
        the held-out success of the offline checkpoint where 3e-4 loses it, ``docs/robomimic.md``, ``docs/results.md``),
        ``learning_rate`` without
    :param async_learning: Act and learn at the same time (the paper's future work): ``learn()`` steps the env in the
        calling thread with the newest published actor weights while a learner thread trains from the replay buffer
        (see ``sb3_simplified_q.common.async_learning``); the offline phase stays serial
    :param async_utd: Most gradient steps per env step collected in asynchronous mode (1.0: as ``gradient_steps=-1``,
        the paper's 60 updates per 60-step attempt); the learner finishes the steps it owes before ``learn()`` returns
    :param async_max_lag: Before each rollout the actor waits until the learner is at most this many updates behind
        ``async_utd`` (``None``: never wait; e.g. 60 keeps the policy at most one attempt behind the serial schedule)
    :param async_publish_interval: Updates between two copies of the learner's actor weights to the acting policy
    :param use_sde: Whether to use generalized State Dependent Exploration (gSDE)
    :param sde_sample_freq: Sample a new noise matrix every n steps when using gSDE
    :param use_sde_at_warmup: Whether to use gSDE instead of uniform sampling during the warm up phase
    :param stats_window_size: Window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation; its ``mixed_precision``
        defaults to ``"auto"``: bfloat16 where the device runs it natively (AVX-512, AVX512-BF16 or AMX CPUs, Ampere
        and later GPUs), float32 elsewhere (``common.performance.auto_mixed_precision``), resolved again on ``load``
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
    # (class default: a model saved before the option existed loads without it)
    return_floor: bool = False
    bc_target_clip: float = 1.0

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
        gradient_steps: int = -1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int | str = "auto",
        ent_coef: str | float = "auto",
        target_entropy: str | float = "auto",
        cql_alpha: float | str = "auto",
        cql_mode: str = "auto",
        cql_margin: float = 0.5,
        cql_n_actions: int = 1,
        cql_target_gap: float | None = None,
        cql_weight_lr: float = 1e-3,
        ntk_coef: float | str = "auto",
        ntk_mode: str = "gram",
        dr3_coef: float = 0.0,
        use_target_network: bool | str = "auto",
        target_update_interval: int = 1,
        deterministic_backup: bool = True,
        return_floor: bool | str = "auto",
        actor_bc_coef: float | str = "auto",
        actor_bc_scale: str = "grad",
        bc_target_clip: float = 1.0,
        actor_ema_tau: float | None = None,
        demos: DemoSource = None,
        demo_filter_key: str | None = None,
        demo_key_map: dict[str, str] | None = None,
        offline_gradient_steps: int = 0,
        online_learning_rate: float | Schedule | str | None = "auto",
        async_learning: bool = False,
        async_utd: float = 1.0,
        async_max_lag: int | None = None,
        async_publish_interval: int = 60,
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
        _check_auto(cql_alpha=cql_alpha, ntk_coef=ntk_coef, actor_bc_coef=actor_bc_coef)
        if isinstance(online_learning_rate, str) and online_learning_rate != "auto":
            raise ValueError(
                f"online_learning_rate must be a number, a schedule, None or 'auto', got {online_learning_rate!r}"
            )
        _check_coefficients(dr3_coef=dr3_coef, tau=tau)
        if n_steps != "auto" and (isinstance(n_steps, str) or n_steps < 1):
            raise ValueError(f"n_steps must be 'auto' or at least 1, got {n_steps!r}")
        has_demos = demos is not None
        if cql_mode != "auto" and cql_mode not in CQL_MODES:
            raise ValueError(f"Unknown cql_mode {cql_mode!r}, expected one of {CQL_MODES} or 'auto'")
        if ntk_mode not in NTK_MODES:
            raise ValueError(f"Unknown ntk_mode {ntk_mode!r}, expected one of {NTK_MODES}")
        if cql_n_actions < 1:
            raise ValueError(f"cql_n_actions must be at least 1, got {cql_n_actions}")
        if cql_target_gap is not None and cql_alpha != "auto" and float(cql_alpha) <= 0:
            raise ValueError("cql_target_gap needs cql_alpha > 0 (the Lagrange multiplier scales the CQL penalty)")
        check_target_clip(bc_target_clip, "bc_target_clip")
        if actor_bc_scale not in BC_SCALES:
            raise ValueError(f"Unknown actor_bc_scale {actor_bc_scale!r}, expected one of {BC_SCALES}")
        if cql_mode == "robomimic" and use_sde:
            raise ValueError("cql_mode='robomimic' samples the squashed Gaussian policy: it does not support use_sde")
        _check_coefficients(cql_weight_lr=cql_weight_lr, cql_margin=cql_margin)
        if offline_gradient_steps < 0:
            raise ValueError(f"offline_gradient_steps must be non-negative, got {offline_gradient_steps}")
        if return_floor != "auto" and not isinstance(return_floor, (bool, np.bool_)):
            raise ValueError(f"return_floor must be a bool or 'auto', got {return_floor!r}")
        if use_target_network != "auto" and not isinstance(use_target_network, (bool, np.bool_)):
            raise ValueError(f"use_target_network must be a bool or 'auto', got {use_target_network!r}")
        if async_learning and use_sde:
            raise ValueError("async_learning does not support use_sde (the actor's noise would be the learner's)")
        if not async_utd > 0:
            raise ValueError(f"async_utd must be positive, got {async_utd}")
        if async_max_lag is not None and async_max_lag < 0:
            raise ValueError(f"async_max_lag must be non-negative or None, got {async_max_lag}")
        if async_publish_interval < 1:
            raise ValueError(f"async_publish_interval must be at least 1, got {async_publish_interval}")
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
        self.ent_coef_optimizer: th.optim.Adam | None = None
        #: The arguments as given (``"auto"`` or a value), as ``<name>_setting``; ``cql_alpha`` etc. hold the values in
        # use (None while ``load`` builds the model: the saved settings are restored next; saves from before the
        # settings existed keep their saved values)
        given = {
            "cql_alpha": cql_alpha,
            "ntk_coef": ntk_coef,
            "n_steps": n_steps,
            "cql_mode": cql_mode,
            "actor_bc_coef": actor_bc_coef,
            "ent_coef": ent_coef,
            "online_learning_rate": online_learning_rate,
            "return_floor": return_floor,
        }
        for name, value in given.items():
            setattr(self, f"{name}_setting", value if _init_setup_model else None)
        for name, value in _resolve_auto(given, has_demos=has_demos).items():
            setattr(self, name, value)
        self.cql_margin = cql_margin
        self.cql_n_actions = cql_n_actions
        self.cql_target_gap = cql_target_gap
        self.cql_weight_lr = cql_weight_lr
        self.log_cql_weight: th.Tensor | None = None
        self.cql_weight_optimizer: th.optim.Adam | None = None
        # (None while ``load`` builds the model: a save from before ``actor_bc_scale`` existed scaled by mean|Q|)
        self.actor_bc_scale: str | None = actor_bc_scale if _init_setup_model else None
        self.bc_target_clip = bc_target_clip
        self.ntk_mode = ntk_mode
        self.dr3_coef = dr3_coef
        #: As given (``"auto"`` or a bool); ``use_target_network`` holds the value in use
        self.use_target_network_setting: bool | str | None = use_target_network if _init_setup_model else None
        self.use_target_network = (not has_demos) if use_target_network == "auto" else bool(use_target_network)
        self.target_update_interval = target_update_interval
        self.deterministic_backup = deterministic_backup
        self.demo_paths = demo_paths(demos)
        self._demo_dataset = None if self.demo_paths is not None else demos
        self.demo_filter_key = demo_filter_key
        self.demo_key_map = demo_key_map
        self.offline_gradient_steps = offline_gradient_steps
        self.async_learning = async_learning
        self.async_utd = float(async_utd)
        self.async_max_lag = async_max_lag
        self.async_publish_interval = async_publish_interval
        self._offline_steps_done = 0
        self.policy_kwargs = {**self.policy_kwargs}
        if "use_target_network" in self.policy_kwargs:
            raise ValueError("use_target_network is an algorithm argument: do not set it in policy_kwargs")
        self.policy_kwargs["use_target_network"] = self.use_target_network
        self._set_actor_ema(actor_ema_tau)
        if _init_setup_model:
            self._setup_model()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.preset:
            # A named baseline: the same algorithm with other defaults; explicit arguments win
            base_init = cls.__init__

            @functools.wraps(base_init)  # (help() and inspect.signature show SimplifiedQ's arguments)
            def __init__(self, policy: Any, env: Any = None, **init_kwargs: Any) -> None:
                kwargs = {**cls.preset, **init_kwargs}
                if "policy_kwargs" in cls.preset:
                    kwargs["policy_kwargs"] = {**cls.preset["policy_kwargs"], **(init_kwargs.get("policy_kwargs") or {})}
                base_init(self, policy, env, **kwargs)

            cls.__init__ = __init__  # type: ignore[method-assign]

    def _setup_model(self) -> None:
        from sb3_simplified_q.data.buffers import DemoReplayBuffer, DictDemoReplayBuffer

        if getattr(self, "_auto_resolved", None) is None:  # built now, or a save from before it was kept: as they are
            self._auto_resolved = self._auto_values()
        for name in AUTO_WITH_DEMOS:  # SB3's ``load(path, **kwargs)`` sets a setting's "auto" directly: resolve it
            if getattr(self, name, None) == "auto":
                setattr(self, f"{name}_setting", "auto")
                setattr(self, name, _resolve_auto({name: "auto"}, has_demos=self.has_demos())[name])
                self._auto_resolved[name] = getattr(self, name)  # (so the value is not taken for an assignment)
        if self.replay_buffer_class is None:
            self.replay_buffer_class = (
                DictDemoReplayBuffer if isinstance(self.observation_space, spaces.Dict) else DemoReplayBuffer
            )
        if not hasattr(self, "_buffer_takes_n_steps"):  # (a loaded model has it, and n_steps in replay_buffer_kwargs)
            #: The model sets its buffer's n_steps (unless replay_buffer_kwargs does)
            self._buffer_takes_n_steps = "n_steps" not in self.replay_buffer_kwargs
        demo_buffer = issubclass(self.replay_buffer_class, (DemoReplayBuffer, DictDemoReplayBuffer))
        if demo_buffer:
            self.replay_buffer_kwargs = {"n_steps": self.n_steps, "gamma": self.gamma, **self.replay_buffer_kwargs}
        if getattr(self, "return_floor_setting", None) == "auto":
            # The buffer keeps the returns to go whenever the floor may be used (demos may come after the model is
            # built); "auto" leaves the floor off where the returns bound nothing: rewards normalised by VecNormalize
            normalised = self._vec_normalize_env is not None and self._vec_normalize_env.norm_reward
            if demo_buffer and not normalised:
                self.replay_buffer_kwargs["return_floor"] = True
        elif self.return_floor:
            if not demo_buffer:
                raise ValueError(
                    f"return_floor=True needs a DemoReplayBuffer or DictDemoReplayBuffer (they keep the returns to go), "
                    f"got {self.replay_buffer_class.__name__}"
                )
            self.replay_buffer_kwargs["return_floor"] = True
        n_steps, self.n_steps = self.n_steps, 1  # our buffers take n_steps themselves: silence SB3's warning
        try:
            with mixed_precision_resolved(self):
                super()._setup_model()
        finally:
            self.n_steps = n_steps
        warn_if_emulated_bf16(self.policy, self.device)
        self._create_aliases()
        # Running statistics: torch's batch norm (running_*) and the critic's batch renormalisation (ra_*)
        stats_names = ["running_", "ra_mean", "ra_var"]
        self.batch_norm_stats = get_parameters_by_name(self.critic, stats_names)
        self.batch_norm_stats_target = (
            get_parameters_by_name(self.critic_target, stats_names) if self.critic_target is not None else []
        )
        #: Whether the critic's output depends on its training mode (batch norm, batch renorm, dropout): only then does
        #: the actor's pass switch it to evaluation mode (a switch walks every submodule, a cost on each update)
        mode_dependent = (th.nn.modules.batchnorm._BatchNorm, BatchRenorm, th.nn.modules.dropout._DropoutNd)
        self._critic_has_modes = any(isinstance(module, mode_dependent) for module in self.critic.modules())
        if self.actor_bc_scale is None:
            self.actor_bc_scale = "q"
        if self.target_entropy == "auto":
            self.target_entropy = -float(np.prod(self.action_space.shape))  # type: ignore[union-attr]
        else:
            self.target_entropy = float(self.target_entropy)
        self._sync_entropy_coefficient()
        if self.cql_target_gap is not None:
            self.log_cql_weight = th.zeros(1, device=self.device, requires_grad=True)
            self.cql_weight_optimizer = th.optim.Adam([self.log_cql_weight], lr=self.cql_weight_lr)
        if self.actor_bc_coef > 0 and not hasattr(self.replay_buffer, "add_demos"):
            raise ValueError("actor_bc_coef > 0 needs a replay buffer with a demo store (a DemoReplayBuffer)")
        if hasattr(self.replay_buffer, "attach_encoder"):  # LatentCacheReplayBuffer: latents of the frozen encoder
            self.replay_buffer.attach_encoder(self.policy.latent_encoder())
        self._add_demos()
        self._resolve_auto_coefficients()

    def has_demos(self) -> bool:
        """
        :return: Whether the model learns from demonstrations: ``demos`` are set, or its demo store held some when it
            was set up or started to learn (and so, once true, also after ``load`` without the replay buffer)
        """
        demo_size = getattr(self.replay_buffer, "demo_size", None)
        if (demo_size is not None and demo_size() > 0) or self.demo_paths is not None or self._demo_dataset is not None:
            self._had_demos = True
        return getattr(self, "_had_demos", False)

    def _resolve_auto_coefficients(self) -> None:
        """
        Set the settings given as ``"auto"`` (``AUTO_WITH_DEMOS``) from whether there are demonstrations. A value
        assigned to one of them since the last call (``model.actor_bc_coef = 2.5``) becomes its setting: assignments
        are never undone here.
        """
        current = self._auto_values()
        settings = {name: getattr(self, f"{name}_setting", None) for name in current}
        last = getattr(self, "_auto_resolved", None)  # the values "auto" gave the last time
        for name in settings:
            if last is not None and name in last and not _same_setting(current[name], last[name]):
                # assigned since (``model.online_learning_rate = 2e-5`` after ``load``), over "auto" or a value given
                # before: the user's value from now on
                settings[name] = current[name]
                setattr(self, f"{name}_setting", current[name])
        resolved = _resolve_auto(
            {name: current[name] if setting is None else setting for name, setting in settings.items()},
            has_demos=self.has_demos(),
        )
        if settings["return_floor"] == "auto" and not getattr(self.replay_buffer, "return_floor", False):
            resolved["return_floor"] = False  # the buffer keeps no returns to go (another class, normalised rewards)
        if resolved != current:
            if self.verbose >= 1:
                print(f"{type(self).__name__}: " + ", ".join(f"{name}={value}" for name, value in resolved.items()))
            for name, value in resolved.items():
                setattr(self, name, value)
        self._sync_entropy_coefficient()  # ("auto" with demos: fixed; or a value assigned since)
        self._auto_resolved = dict(resolved)
        if hasattr(self, "online_lr_schedule") and not _same_setting(
            self.online_learning_rate, getattr(self, "_online_lr_from", current["online_learning_rate"])
        ):  # resolved from "auto" just now, or assigned since the schedule was made
            self._setup_online_lr_schedule()
        if getattr(self, "use_target_network_setting", None) == "auto" and self.has_demos() and self.critic_target is not None:
            self._drop_target_network()  # demos arrived after the model was built: the paper's bootstrap
        if self._buffer_takes_n_steps and hasattr(self.replay_buffer, "add_demos"):
            self.replay_buffer.n_steps = self.n_steps  # returns are computed at sample time

    def _sync_entropy_coefficient(self) -> None:
        """
        Make the entropy coefficient the losses use follow ``ent_coef``: learned for ``"auto"`` / ``"auto_<initial
        value>"`` (a new coefficient and optimiser where it was fixed; a learned one is kept), or fixed at its value
        (the tensor set to it, a learned coefficient and its optimiser dropped), so that a value assigned after
        construction or load (``model.ent_coef = 1e-3``) is the one that trains.
        """
        if isinstance(self.ent_coef, str) and self.ent_coef.startswith("auto"):
            if getattr(self, "log_ent_coef", None) is None:
                init_value = float(self.ent_coef.split("_")[1]) if "_" in self.ent_coef else 1.0
                if init_value <= 0.0:
                    raise ValueError(f"The initial value of ent_coef must be greater than 0, got {init_value}")
                self.log_ent_coef = th.log(th.ones(1, device=self.device) * init_value).requires_grad_(True)
                self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1))
            return
        value = th.tensor(float(self.ent_coef), device=self.device)
        tensor = getattr(self, "ent_coef_tensor", None)
        if getattr(self, "log_ent_coef", None) is not None or tensor is None or not th.equal(tensor, value):
            self.log_ent_coef = self.ent_coef_optimizer = None  # (compared in the tensor's float32: not remade each learn)
            self.ent_coef_tensor = value

    def _drop_target_network(self) -> None:
        """Bootstrap from the online critic from now on (``use_target_network="auto"`` once there are demonstrations)."""
        if self.verbose >= 1:
            print(f"{type(self).__name__}: use_target_network=False (demonstrations)")
        self.policy.critic_target = None
        self.policy.use_target_network = False
        self.policy_kwargs["use_target_network"] = False
        self.use_target_network = False
        self.batch_norm_stats_target = []
        self._create_aliases()

    def _auto_values(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in AUTO_WITH_DEMOS}

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        # With optimize_memory_usage SB3 marks the last stored step as done when a new run resets the env. It looks at
        # the buffer's pos and full, which the package's buffers leave at 0 and False (their stores keep positions of
        # their own): they end the running episodes here instead
        if (
            self.optimize_memory_usage
            and reset_num_timesteps
            and hasattr(self.replay_buffer, "truncate_last_trajectory")
            and self.replay_buffer.online_size() > 0
        ):
            warnings.warn(TRUNCATION_WARNING)
            self.replay_buffer.truncate_last_trajectory()
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    @property
    def lr_schedule(self) -> Schedule:
        """The learning-rate schedule in use (``train`` selects the offline or the online one)."""
        return self._lr_schedule

    @lr_schedule.setter
    def lr_schedule(self, schedule: Schedule) -> None:
        # A schedule other than the two phases' (SB3's setup, or a user's ``model.lr_schedule = ...``) sets both phases
        if schedule is not getattr(self, "offline_lr_schedule", None) and schedule is not getattr(
            self, "online_lr_schedule", None
        ):
            self.offline_lr_schedule = self.online_lr_schedule = schedule
        self._lr_schedule = schedule

    def _setup_lr_schedule(self) -> None:
        super()._setup_lr_schedule()
        self.offline_lr_schedule = self.lr_schedule
        self._setup_online_lr_schedule()

    def _setup_online_lr_schedule(self) -> None:
        online = self.online_learning_rate if self.online_learning_rate is not None else self.learning_rate
        self.online_lr_schedule = FloatSchedule(online)
        self._online_lr_from = self.online_learning_rate  # (a later assignment is picked up by the next learn)

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target
        self._critic_head_parameters = [
            param for name, param in self.critic.named_parameters() if not name.startswith("features_extractor")
        ]

    def _entropy_coefficient(self, log_prob: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        """Current entropy coefficient and, when it is learned, its loss (SAC's automatic tuning)."""
        if self.log_ent_coef is None:  # (set together with its optimiser)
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
        # proposals of the policy: K of pi(s) and K of pi(s_n) for the released CQL form
        n_policy = 2 * self.cql_n_actions if self.cql_alpha > 0 and self.cql_mode == "robomimic" else 0
        n_proposed = self.cql_n_actions + n_policy
        action_dim = self.action_space.shape[0]  # type: ignore[index]
        stats: dict[str, list[th.Tensor]] = {}
        zero = th.zeros((), device=self.device)  # the value of a term that is off

        # the critic's bf16 weights (CPU path) are cast once per optimiser step, not once per forward pass
        with cached_weight_casts(self.critic) as invalidate_casts:
            for _ in range(gradient_steps):
                data = self._sample(batch_size, offline)
                n_batch = data.actions.shape[0]
                discounts = data.discounts if data.discounts is not None else self.gamma
                if self.use_sde:
                    self.actor.reset_noise()

                # Entropy coefficient (SAC's automatic tuning; its loss takes the actor's backward pass, its value is
                # the one before its step, as in SAC)
                actions_pi, log_prob = self.actor.action_log_prob(data.observations)
                log_prob = log_prob.reshape(-1, 1)
                # BC's action: the mode of the distribution of that same forward pass (no second pass of the actor)
                mode_pi = self.actor.action_dist.get_actions(deterministic=True) if self.actor_bc_coef > 0 else None
                ent_coef, ent_coef_loss = self._entropy_coefficient(log_prob)
                ent_coef_optimizer = self.ent_coef_optimizer if ent_coef_loss is not None else None

                with th.no_grad():
                    next_actions, next_log_prob = self.actor.action_log_prob(data.next_observations)
                    next_log_prob = next_log_prob.reshape(-1, 1)

                # One critic forward over [(s, a); (s, a') x K'; (s_n, a_n)], observation features computed once;
                # the proposals a' are the policy's (above), then K uniform actions
                proposed_actions = th.rand(self.cql_n_actions, n_batch, action_dim, device=self.device) * 2 - 1
                log_density: float | th.Tensor = uniform_log_density(action_dim)
                if n_policy > 0:
                    with th.no_grad():
                        policy_actions, policy_log_prob = self._sample_policy(data.observations, data.next_observations)
                    proposed_actions = th.cat([policy_actions, proposed_actions])
                    uniform_density = policy_log_prob.new_full((self.cql_n_actions, n_batch), log_density)
                    log_density = th.cat([policy_log_prob, uniform_density])
                embedding = self.critic.embed(data.observations)
                pieces = [(embedding, data.actions)]
                if needs_uniform:
                    pieces += [(embedding, proposed_actions[k]) for k in range(n_proposed)]
                if needs_next_features:
                    pieces.append((self.critic.embed(data.next_observations), next_actions))
                # the NTK gram penalty of [Phi(s, a_u); Phi(s_n, a_n)], the rows from gram_start on, in the heads'
                # autograd node
                fused_gram = self.ntk_coef > 0 and self.ntk_mode == "gram" and self.cql_n_actions == 1
                gram_start = (1 + n_policy) * n_batch
                q_all, phi_all, gram_sums = self.critic.q_features_and_gram(
                    th.cat([p[0] for p in pieces]), th.cat([p[1] for p in pieces]), gram_start if fused_gram else None
                )
                q_chunks, phi_chunks = q_all.split(n_batch, dim=1), phi_all.split(n_batch, dim=1)
                q_data, phi_data = q_chunks[0], phi_chunks[0]
                q_proposed = th.stack(q_chunks[1 : 1 + n_proposed], dim=1) if needs_uniform else None
                phi_uniform = phi_chunks[1 + n_policy] if needs_uniform else None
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
                    if self.return_floor:  # the Monte Carlo return to go where it is known (-inf elsewhere)
                        floor = th.as_tensor(self.replay_buffer.last_return_floor, device=self.device)  # type: ignore[attr-defined]
                        floor = floor.unsqueeze(-1)
                        floored = (floor > target_q).float().mean()
                        target_q = th.maximum(target_q, floor)

                td_loss = 0.5 * ((q_data.unsqueeze(-1) - target_q.unsqueeze(0)) ** 2).mean(dim=(1, 2)).sum()
                critic_loss = td_loss
                cql_loss = ntk_loss = dr3_loss = zero
                cql_weight = zero + 1.0
                if self.cql_alpha > 0:
                    assert q_proposed is not None
                    # the margin of "margin" in the critic's own scale: mean|Q(s, a)| per member, shape (n_critics, 1, 1)
                    margin: float | th.Tensor = 0.0
                    if self.cql_mode == "margin":
                        margin = self.cql_margin * q_data.detach().abs().mean(dim=-1)[:, None, None]
                    cql_loss = cql_penalty(
                        q_proposed, proposed_actions, q_data, data.actions, self.cql_mode, log_density, margin
                    )
                    if self.cql_weight_optimizer is not None:
                        cql_weight = self._update_cql_weight(cql_loss.detach() / q_data.shape[0])
                    critic_loss = critic_loss + cql_weight * self.cql_alpha * cql_loss
                if self.ntk_coef > 0:
                    assert phi_next is not None
                    assert phi_uniform is not None
                    if fused_gram:  # (the mean over the (2B)^2 entries: ntk_gram_penalty)
                        ntk_loss = (gram_sums / (phi_all.shape[1] - gram_start) ** 2).sum()
                    else:
                        with self._gram_autocast():
                            ntk_loss = ntk_penalty(phi_next.float(), phi_uniform.float(), mode=self.ntk_mode)
                    critic_loss = critic_loss + self.ntk_coef * ntk_loss
                if self.dr3_coef > 0:
                    assert phi_next is not None
                    dr3_loss = dr3_penalty(phi_data.float(), phi_next.float())
                    critic_loss = critic_loss + self.dr3_coef * dr3_loss

                self.critic.optimizer.zero_grad()
                critic_loss.backward()
                self.critic.optimizer.step()
                invalidate_casts()  # (fused Adam leaves the weights' version counter as it was)

                # Actor: batch-normalised critics are evaluated with their running statistics, as in CrossQ;
                # the critic's weights are frozen so that the backward pass computes no gradient it would throw away
                if self._critic_has_modes:
                    self.critic.set_training_mode(False)
                with _requires_grad(self._critic_head_parameters, False):
                    q_pi = self.critic.q_and_features(embedding.detach(), actions_pi)[0].min(dim=0).values.unsqueeze(-1)
                    actor_loss = (ent_coef * log_prob - q_pi).mean()
                    if mode_pi is not None:
                        n_demo = self.replay_buffer.last_demo_count  # type: ignore[attr-defined]
                        bc_loss = behaviour_cloning_loss(mode_pi[:n_demo], data.actions[:n_demo], self.bc_target_clip)
                        if self.actor_bc_scale == "grad":  # the critic's pull on the actions: mean ||dQ/da||
                            (q_slope,) = th.autograd.grad(q_pi.sum(), actions_pi, retain_graph=True)
                            bc_scale = q_slope.norm(dim=-1).mean()
                        else:
                            bc_scale = q_pi.abs().mean()
                        actor_loss = actor_loss + self.actor_bc_coef * bc_scale.detach() * bc_loss
                    self.actor.optimizer.zero_grad()
                    if ent_coef_optimizer is not None:
                        ent_coef_optimizer.zero_grad()
                    # (the two losses share no parameter: one backward pass gives each its own gradient)
                    (actor_loss if ent_coef_loss is None else actor_loss + ent_coef_loss).backward()
                if self._critic_has_modes:
                    self.critic.set_training_mode(True)
                self.actor.optimizer.step()
                self._update_ema_actor()
                if ent_coef_optimizer is not None:
                    ent_coef_optimizer.step()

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
                if self.cql_weight_optimizer is not None:
                    step_stats["cql_weight"] = cql_weight
                if self.return_floor:  # the share of TD targets that the floor raised
                    step_stats["return_floor_raised"] = floored
                if self.actor_bc_coef > 0:
                    step_stats["actor_bc_loss"] = bc_loss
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
                phi_float = phi_data.float()
                self.logger.record("train/feature_dot_abs_mean", feature_dot_abs_mean(phi_float, phi_float).item())

    def _gram_autocast(self) -> Any:
        """Autocast of the NTK Gram products: bfloat16 with ``mixed_precision="bf16"`` (sums stay in float32)."""
        dtype = MIXED_PRECISION.get(self.policy.mixed_precision)
        return th.autocast(self.device.type, dtype=dtype) if dtype is not None else nullcontext()

    def _sample_policy(self, observations: Any, next_observations: Any) -> tuple[th.Tensor, th.Tensor]:
        """
        ``cql_n_actions`` actions of ``pi(s)`` and as many of ``pi(s_n)`` with their log-probabilities (the released
        code's CQL proposals).

        :return: Actions ``(2K, B, action_dim)`` and log-probabilities ``(2K, B)``
        """
        actions, log_probs = [], []
        for obs in (observations, next_observations):
            mean, log_std, _ = self.actor.get_action_dist_params(obs)
            k, (batch, action_dim) = self.cql_n_actions, mean.shape
            # SB3's distributions take (batch, action_dim): the K samples of a state go in as K batches
            action, log_prob = self.actor.action_dist.log_prob_from_params(mean.repeat(k, 1), log_std.repeat(k, 1))
            actions.append(action.reshape(k, batch, action_dim))
            log_probs.append(log_prob.reshape(k, batch))
        return th.cat(actions), th.cat(log_probs)

    def _update_cql_weight(self, penalty_per_critic: th.Tensor) -> th.Tensor:
        """
        One step of the CQL Lagrange multiplier (the released code's ``target_q_gap``): it grows while the penalty
        of a critic, times ``cql_alpha``, exceeds ``cql_target_gap`` and shrinks below it.

        :param penalty_per_critic: The CQL penalty averaged over critics (no gradient)
        :return: The multiplier before the step (no gradient), clipped to ``[0, 1e6]``
        """
        assert self.log_cql_weight is not None
        assert self.cql_weight_optimizer is not None
        assert self.cql_target_gap is not None
        cql_weight = self.log_cql_weight.exp().clamp(max=1e6)
        weight_loss = -(cql_weight * (self.cql_alpha * penalty_per_critic - self.cql_target_gap)).sum()
        self.cql_weight_optimizer.zero_grad()
        weight_loss.backward()
        self.cql_weight_optimizer.step()
        return cql_weight.detach().reshape(())

    def learn_offline(self: SelfSimplifiedQ, gradient_steps: int, *args: Any, **kwargs: Any) -> SelfSimplifiedQ:
        """Train from the demo store only (see ``OfflinePhaseMixin.learn_offline``), with the ``"auto"`` settings of demos."""
        self._resolve_auto_coefficients()  # demos may have been added to the buffer since the model was made
        return super().learn_offline(gradient_steps, *args, **kwargs)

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
        self._resolve_auto_coefficients()  # demos may have been added to the buffer since the model was made
        remaining_offline = self.offline_gradient_steps - self._offline_steps_done
        custom_logger = self._custom_logger
        if remaining_offline > 0:
            self._configure_offline_logger(tb_log_name)
            self.learn_offline(remaining_offline, callback=callback, log_interval=1000, progress_bar=progress_bar)
            self._custom_logger = True  # offline and online phases log to the same run
        learn_online = self._learn_async if self.async_learning else super().learn
        try:
            return learn_online(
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
            "_async_runner",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "critic.optimizer"]
        if self.ent_coef_optimizer is not None:
            saved_pytorch_variables = ["log_ent_coef"]
            state_dicts.append("ent_coef_optimizer")
        else:
            saved_pytorch_variables = ["ent_coef_tensor"]
        if self.cql_weight_optimizer is not None:
            saved_pytorch_variables.append("log_cql_weight")
            state_dicts.append("cql_weight_optimizer")
        return state_dicts, saved_pytorch_variables


#: What the actor's BC term is scaled by (``actor_bc_scale``)
BC_SCALES = ("q", "grad")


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


#: What ``"auto"`` gives with demonstrations: the paper's offline-to-online settings (``cql_alpha``, ``ntk_coef``,
#: ``n_steps``) and this package's (``docs/robomimic.md``): the margin form of the CQL penalty, a BC term in the actor scaled
#: by the critic's action slope, and a fixed entropy coefficient (learned from demos whose commands are exactly +-1, it
#: climbs without bound as the tanh-Gaussian saturates)
AUTO_WITH_DEMOS: dict[str, Any] = {
    "cql_alpha": 1.0,
    "ntk_coef": 0.2,
    "n_steps": 3,
    "cql_mode": "margin",
    "actor_bc_coef": 1.0,
    "ent_coef": 0.01,
    "online_learning_rate": 5e-5,
    "return_floor": True,
}
#: ... and without: online RL from scratch as SAC does it (with its target critic: no CQL penalty, no NTK term, 1-step
#: returns, no BC term, the entropy coefficient learned from 1.0)
AUTO_WITHOUT_DEMOS: dict[str, Any] = {
    "cql_alpha": 0.0,
    "ntk_coef": 0.0,
    "n_steps": 1,
    "cql_mode": "margin",
    "actor_bc_coef": 0.0,
    "ent_coef": "auto",
    "online_learning_rate": None,
    "return_floor": False,
}
#: How each setting's value is read (``ent_coef`` stays a string such as ``"auto_0.1"`` or becomes a number)
_AUTO_TYPES: dict[str, Callable[[Any], Any]] = {
    "cql_alpha": float,
    "ntk_coef": float,
    "n_steps": int,
    "cql_mode": str,
    "actor_bc_coef": float,
    "ent_coef": lambda value: value if isinstance(value, str) else float(value),
    "online_learning_rate": lambda value: value,  # a number, a schedule or None (learning_rate)
    "return_floor": bool,
}


def _resolve_auto(settings: dict[str, Any], has_demos: bool) -> dict[str, Any]:
    """The values in use of the settings (``AUTO_WITH_DEMOS``' keys): as given, or ``"auto"`` from ``has_demos``."""
    auto = AUTO_WITH_DEMOS if has_demos else AUTO_WITHOUT_DEMOS
    return {name: _AUTO_TYPES[name](auto[name] if value == "auto" else value) for name, value in settings.items()}


def _same_setting(a: Any, b: Any) -> bool:
    """Whether two values of a setting are the same (a schedule, a callable, only when it is the same object)."""
    return a is b or (not callable(a) and not callable(b) and type(a) is type(b) and a == b)


def _check_auto(**coefficients: float | str) -> None:
    """Raise a ``ValueError`` naming every coefficient that is neither ``"auto"`` nor a non-negative number."""
    for name, value in coefficients.items():
        if isinstance(value, str) and value != "auto":
            raise ValueError(f"{name} must be a non-negative number or 'auto', got {value!r}")
    _check_coefficients(**{name: float(value) for name, value in coefficients.items() if value != "auto"})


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
