"""Policy of behavioural cloning: the same tanh-Gaussian actor as Simplified Q, without critics."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, NatureCNN
from stable_baselines3.common.type_aliases import Schedule

from sb3_simplified_q.simplified_q.policies import SimplifiedQPolicy


class BCPolicy(SimplifiedQPolicy):
    """
    The actor of ``SimplifiedQPolicy`` alone (``critic`` is ``None``), so that BC and the RL agents share
    one actor architecture. Parameters as ``SimplifiedQPolicy``; the critic ones are ignored.
    """

    def _build(self, lr_schedule: Schedule) -> None:
        self.actor = self.make_actor()
        self.actor.optimizer = self.optimizer_class(self.actor.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)
        self.critic = None  # type: ignore[assignment]
        self.critic_target = None
        self._build_ema_actor()


class CnnBCPolicy(BCPolicy):
    """BC policy with SB3's NatureCNN features extractor."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs: Any):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class MultiInputBCPolicy(BCPolicy):
    """BC policy for Dict observations with SB3's CombinedExtractor."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor, **kwargs: Any):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)
