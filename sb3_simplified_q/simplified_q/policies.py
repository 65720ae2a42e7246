"""Policies of Simplified Q: SAC's tanh-Gaussian actor and critics that expose their penultimate features."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from sb3_contrib.common.torch_layers import BatchRenorm1d
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    NatureCNN,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

CRITIC_NORMS = (None, "layer", "batch")


def make_feature_trunk(
    input_dim: int,
    net_arch: list[int],
    activation_fn: type[nn.Module],
    norm: str | None = None,
    batch_norm_kwargs: dict[str, Any] | None = None,
) -> nn.Sequential:
    """
    Hidden layers of one critic: ``Linear -> [LayerNorm | BatchRenorm] -> activation`` per width.
    Its output is the penultimate feature ``Phi(s, a)`` that the regularisers act on.

    :param input_dim: Size of the (features, action) input
    :param net_arch: Hidden widths (at least one)
    :param activation_fn: Activation after each hidden layer
    :param norm: ``None``, ``"layer"`` (SAC+LN) or ``"batch"`` (CrossQ's batch renormalisation)
    :param batch_norm_kwargs: Keyword arguments of ``BatchRenorm1d``
    :return: The trunk
    """
    if norm not in CRITIC_NORMS:
        raise ValueError(f"Unknown critic norm {norm!r}, expected one of {CRITIC_NORMS}")
    if len(net_arch) == 0:
        raise ValueError("The critic needs at least one hidden layer: its output is the feature the regulariser uses")
    layers: list[nn.Module] = []
    last_dim = input_dim
    for width in net_arch:
        layers.append(nn.Linear(last_dim, width))
        if norm == "layer":
            layers.append(nn.LayerNorm(width))
        elif norm == "batch":
            layers.append(BatchRenorm1d(width, **(batch_norm_kwargs or {})))
        layers.append(activation_fn())
        last_dim = width
    return nn.Sequential(*layers)


class FeatureCritic(BaseModel):
    """
    Ensemble of ``n_critics`` Q-networks ``Q_i(s, a) = w_i^T Phi_i(s, a) + b_i`` that expose their
    penultimate features ``Phi_i``.

    :param observation_space: Observation space
    :param action_space: Action space
    :param net_arch: Hidden widths of each Q-network
    :param features_extractor: Network to extract features (a CNN for images, a Flatten otherwise)
    :param features_dim: Number of features
    :param activation_fn: Activation function
    :param normalize_images: Whether to divide images by 255
    :param n_critics: Number of Q-networks
    :param share_features_extractor: Whether the features extractor is shared with the actor
        (then it is not trained by the critic loss, as in SB3's SAC)
    :param norm: Normalisation in the hidden layers: ``None``, ``"layer"`` or ``"batch"``
    :param batch_norm_kwargs: Keyword arguments of ``BatchRenorm1d`` (``norm="batch"``)
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = True,
        norm: str | None = None,
        batch_norm_kwargs: dict[str, Any] | None = None,
    ):
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        if n_critics < 1:
            raise ValueError(f"n_critics must be at least 1, got {n_critics}")
        action_dim = get_action_dim(self.action_space)
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        self.norm = norm
        self.trunks = nn.ModuleList(
            make_feature_trunk(features_dim + action_dim, net_arch, activation_fn, norm, batch_norm_kwargs)
            for _ in range(n_critics)
        )
        self.heads = nn.ModuleList(nn.Linear(net_arch[-1], 1) for _ in range(n_critics))
        self.latent_dim = net_arch[-1]

    def embed(self, obs: PyTorchObs) -> th.Tensor:
        """
        Observation features, computed once per batch and reused for several actions.

        :param obs: Observations
        :return: Features of shape ``(B, features_dim)``
        """
        with th.set_grad_enabled(not self.share_features_extractor and th.is_grad_enabled()):
            return self.extract_features(obs, self.features_extractor)

    def q_and_features(self, embedding: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Q-values and penultimate features of every critic.

        :param embedding: Observation features from ``embed``, shape ``(B, features_dim)``
        :param actions: Actions in ``[-1, 1]``, shape ``(B, action_dim)``
        :return: Q-values ``(n_critics, B)`` and features ``(n_critics, B, latent_dim)``
        """
        qf_input = th.cat([embedding, actions], dim=1)
        phis = th.stack([trunk(qf_input) for trunk in self.trunks])
        q_values = th.stack([head(phi).squeeze(-1) for head, phi in zip(self.heads, phis)])
        return q_values, phis

    def features(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """
        Penultimate features ``Phi_i(s, a)`` of every critic (for regularisers and diagnostics).

        :param obs: Observations
        :param actions: Actions in ``[-1, 1]``
        :return: Features of shape ``(n_critics, B, latent_dim)``
        """
        return self.q_and_features(self.embed(obs), actions)[1]

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        q_values = self.q_and_features(self.embed(obs), actions)[0]
        return tuple(q.unsqueeze(-1) for q in q_values)


class SimplifiedQPolicy(SACPolicy):
    """
    Policy of Simplified Q and of its baselines: SAC's tanh-Gaussian actor and a ``FeatureCritic``.

    Simplified Q holds no target critic (``use_target_network=False``): half of SAC's critic
    parameters. The baselines switch the target critic on (CQL, DR3, SAC+LN) or use batch
    renormalisation in the critic (CrossQ).

    :param observation_space: Observation space
    :param action_space: Action space
    :param lr_schedule: Learning rate schedule (could be constant)
    :param net_arch: The specification of the policy and value networks (list or dict with ``pi`` and ``qf``)
    :param activation_fn: Activation function of the actor (and of the critic unless ``critic_activation_fn``)
    :param use_sde: Whether to use State Dependent Exploration or not
    :param log_std_init: Initial value for the log standard deviation
    :param use_expln: Use ``expln()`` instead of ``exp()`` for gSDE's standard deviation
    :param clip_mean: Clip the mean output when using gSDE to avoid numerical instability.
    :param features_extractor_class: Features extractor to use.
    :param features_extractor_kwargs: Keyword arguments to pass to the features extractor.
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` by default
    :param optimizer_kwargs: Additional keyword arguments, excluding the learning rate, to pass to the optimizer
    :param n_critics: Number of critic networks to create.
    :param share_features_extractor: Whether to share or not the features extractor between the actor and the critic
    :param use_target_network: Whether to keep a (polyak-averaged) target critic
    :param critic_norm: Normalisation in the critic's hidden layers: ``None``, ``"layer"`` or ``"batch"``
    :param critic_activation_fn: Activation of the critic's hidden layers (default: ``activation_fn``)
    :param batch_norm_kwargs: Keyword arguments of ``BatchRenorm1d`` (``critic_norm="batch"``)
    """

    critic: FeatureCritic
    critic_target: FeatureCritic | None

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        use_target_network: bool = False,
        critic_norm: str | None = None,
        critic_activation_fn: type[nn.Module] | None = None,
        batch_norm_kwargs: dict[str, Any] | None = None,
    ):
        if critic_norm not in CRITIC_NORMS:
            raise ValueError(f"Unknown critic_norm {critic_norm!r}, expected one of {CRITIC_NORMS}")
        # Read by ``_build``, which ``SACPolicy.__init__`` calls
        self.use_target_network = use_target_network
        self.critic_norm = critic_norm
        self.critic_activation_fn = critic_activation_fn
        self.batch_norm_kwargs = batch_norm_kwargs
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            use_sde=use_sde,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        self.critic_kwargs.update(
            norm=self.critic_norm,
            batch_norm_kwargs=self.batch_norm_kwargs,
            activation_fn=self.critic_activation_fn or self.activation_fn,
        )
        super()._build(lr_schedule)
        if not self.use_target_network:
            self.critic_target = None

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> FeatureCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return FeatureCritic(**critic_kwargs).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            share_features_extractor=self.share_features_extractor,
            use_target_network=self.use_target_network,
            critic_norm=self.critic_norm,
            critic_activation_fn=self.critic_activation_fn,
            batch_norm_kwargs=self.batch_norm_kwargs,
        )
        return data


MlpPolicy = SimplifiedQPolicy


class CnnPolicy(SimplifiedQPolicy):
    """Simplified Q policy with SB3's NatureCNN features extractor (see ``SimplifiedQPolicy`` for the parameters)."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs: Any):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class MultiInputPolicy(SimplifiedQPolicy):
    """Simplified Q policy for Dict observations with SB3's CombinedExtractor (see ``SimplifiedQPolicy``)."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor, **kwargs: Any):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)
