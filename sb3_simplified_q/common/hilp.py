"""Hilbert representation (HILP) pretraining of the image encoder on demonstration images.

Park, Kreiman and Levine, "Foundation Policies with Hilbert Representations", ICML 2024 (https://arxiv.org/abs/2402.15567),
built on the first-occupancy view of goal reaching (Moskovitz et al., 2022): a representation ``phi`` such that
``V(s, g) = -||phi(s) - phi(g)||`` is the goal-conditioned value of reaching ``g`` from ``s`` (reward -1 per step until
``s == g``), so that distances in latent space track temporal distances. ``V`` is fitted with IQL's expectile loss on an
ensemble of representations, with a polyak-averaged target copy for the bootstrap, on goals drawn from the future of
the same trajectory (geometric offset) or from the whole dataset, as in the reference implementation.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.utils import polyak_update

from sb3_simplified_q.common.extractors import ImageEncoder
from sb3_simplified_q.data.datasets import DemoDataset


def hilbert_value(phi_s: th.Tensor, phi_g: th.Tensor) -> th.Tensor:
    """
    ``V(s, g) = -||phi(s) - phi(g)||`` (the square root is taken of at least 1e-6, as HILP does, for finite gradients).

    :param phi_s: ``(..., d)``
    :param phi_g: ``(..., d)``
    :return: ``(...)``
    """
    return -th.sqrt(th.clamp(((phi_s - phi_g) ** 2).sum(dim=-1), min=1e-6))


def hilp_value_loss(
    phi_s: th.Tensor,
    phi_g: th.Tensor,
    target_phi_s: th.Tensor,
    target_phi_next: th.Tensor,
    target_phi_g: th.Tensor,
    successes: th.Tensor,
    gamma: float = 0.99,
    expectile: float = 0.95,
) -> th.Tensor:
    """
    HILP's expectile goal-conditioned value loss for an ensemble of ``E`` representations.

    With ``r = successes - 1`` and ``m = 1 - successes`` (an episode of goal reaching ends at the goal):
    ``q_i = r + gamma * m * V_target_i(s', g)``, ``adv = r + gamma * m * min_i V_target_i(s', g) - mean_i V_target_i(s, g)``
    and the loss is ``sum_i mean(|expectile - 1[adv < 0]| * (q_i - V_i(s, g))**2)``.

    :param phi_s: Online representations of the states ``(E, B, d)``
    :param phi_g: Online representations of the goals ``(E, B, d)``
    :param target_phi_s: Target representations of the states ``(E, B, d)``
    :param target_phi_next: Target representations of the next states ``(E, B, d)``
    :param target_phi_g: Target representations of the goals ``(E, B, d)``
    :param successes: 1.0 where the state is the goal, else 0.0, ``(B,)``
    :param gamma: Discount of the goal-reaching problem
    :param expectile: Expectile of the value regression (0.5: mean squared error)
    :return: The loss (scalar)
    """
    rewards, masks = successes - 1.0, 1.0 - successes
    with th.no_grad():
        next_v = hilbert_value(target_phi_next, target_phi_g)
        q_targets = rewards + gamma * masks * next_v
        advantage = rewards + gamma * masks * next_v.min(dim=0).values - hilbert_value(target_phi_s, target_phi_g).mean(dim=0)
        weight = th.where(advantage >= 0, expectile, 1.0 - expectile)
    return (weight * (q_targets - hilbert_value(phi_s, phi_g)) ** 2).mean(dim=-1).sum()


@dataclass
class FrameIndex:
    """
    The demo images of a dataset as one array of frames (each episode's observations, then its final observation) and,
    for every transition, its frame, its next frame and the last frame of its episode.

    :param frames: ``(N, C, H, W)`` uint8, channel-first
    :param starts: Frame of each transition ``(M,)``
    :param episode_ends: Last frame of the episode of each transition ``(M,)``
    """

    frames: np.ndarray
    starts: np.ndarray
    episode_ends: np.ndarray

    @classmethod
    def from_dataset(cls, dataset: DemoDataset, image_key: str) -> FrameIndex:
        """
        :param dataset: Demonstrations with images under ``image_key``
        :param image_key: Observation key of the images
        :raises ValueError: If the key is missing or not an image
        """
        frames, starts, ends, offset = [], [], [], 0
        for k, episode in enumerate(dataset.episodes):
            if image_key not in episode.observations:
                raise ValueError(f"Episode {k} has no observation {image_key!r} (keys: {sorted(episode.observations)})")
            images = np.concatenate([episode.observations[image_key], episode.next_observations[image_key][-1:]])
            if images.ndim != 4 or images.dtype != np.uint8:
                raise ValueError(f"Observation {image_key!r} is not a uint8 image: shape {images.shape[1:]}, {images.dtype}")
            if images.shape[-1] in (1, 3, 4) and images.shape[1] not in (1, 3, 4):
                images = images.transpose(0, 3, 1, 2)  # channel-last, as robomimic stores images
            frames.append(np.ascontiguousarray(images))
            starts.append(offset + np.arange(len(episode)))
            ends.append(np.full(len(episode), offset + len(episode)))
            offset += len(images)
        return cls(np.concatenate(frames), np.concatenate(starts), np.concatenate(ends))

    def sample(
        self, batch_size: int, rng: np.random.Generator, gamma: float, p_trajectory_goal: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """
        Transitions and goals as HILP samples them: with probability ``p_trajectory_goal`` a future frame of the same
        episode at a geometric offset (``ceil(log(1 - u) / log(gamma))``, capped at the episode's last frame), else any
        frame of the dataset.

        :return: Frames of the states, next states and goals, and the successes (state == goal), each ``(batch_size,)``
        """
        index = rng.integers(0, len(self.starts), size=batch_size)
        states, ends = self.starts[index], self.episode_ends[index]
        offsets = np.ceil(np.log1p(-rng.random(batch_size)) / np.log(gamma)).astype(np.int64)
        trajectory_goals = np.minimum(states + offsets, ends)
        random_goals = rng.integers(0, len(self.frames), size=batch_size)
        goals = np.where(rng.random(batch_size) < p_trajectory_goal, trajectory_goals, random_goals)
        return states, states + 1, goals, (states == goals).astype(np.float32)


class HilpTrainer:
    """
    HILP pretraining of an ``ImageEncoder`` on the images of demonstrations, resumable: ``state_dict`` holds the
    representations, their targets, the optimizer, the sampling generator, the step and the losses, so a run stopped
    after ``k`` steps and continued from its state gives the run of ``k + m`` steps (HILP's defaults: expectile 0.95,
    discount 0.99, polyak 0.005, two representations, 62.5% trajectory goals).

    :param dataset: Demonstrations (e.g. ``load_robomimic_hdf5``)
    :param image_key: Observation key of the images
    :param batch_size: Transitions per step
    :param learning_rate: Adam learning rate
    :param gamma: Discount of the goal-reaching problem
    :param expectile: Expectile of the value regression
    :param tau: Polyak coefficient of the target representations
    :param n_ensemble: Number of representations (the first one is the encoder)
    :param p_trajectory_goal: Probability of a goal from the same trajectory (else a random frame)
    :param encoder_kwargs: ``channels``, ``hidden_dim``, ``latent_dim`` of the ``ImageEncoder``
    :param seed: Seed of the initialisation and of the sampling
    :param device: Torch device
    """

    def __init__(
        self,
        dataset: DemoDataset,
        image_key: str,
        batch_size: int = 256,
        learning_rate: float = 3e-4,
        gamma: float = 0.99,
        expectile: float = 0.95,
        tau: float = 0.005,
        n_ensemble: int = 2,
        p_trajectory_goal: float = 0.625,
        encoder_kwargs: dict | None = None,
        seed: int = 0,
        device: th.device | str = "cpu",
    ):
        self.index = FrameIndex.from_dataset(dataset, image_key)
        self.batch_size, self.gamma, self.expectile, self.tau = batch_size, gamma, expectile, tau
        self.p_trajectory_goal, self.device = p_trajectory_goal, th.device(device)
        self.rng = np.random.default_rng(seed)
        th.manual_seed(seed)
        self.encoders = th.nn.ModuleList(
            ImageEncoder(self.index.frames.shape[1:], **(encoder_kwargs or {}))  # type: ignore[arg-type]
            for _ in range(n_ensemble)
        ).to(self.device)
        self.targets = copy.deepcopy(self.encoders).requires_grad_(False)
        self.optimizer = th.optim.Adam(self.encoders.parameters(), lr=learning_rate)
        self.frames = th.as_tensor(self.index.frames, device=self.device)
        self.step = 0
        self.losses: list[float] = []

    def _represent(self, networks: th.nn.ModuleList, frame_ids: np.ndarray) -> th.Tensor:
        images = self.frames[th.as_tensor(frame_ids, device=self.device)].float() / 255.0
        return th.stack([network(images) for network in networks])

    def train(self, steps: int) -> list[float]:
        """
        :param steps: Gradient steps to take
        :return: The loss of each of them
        """
        batch_size, device = self.batch_size, self.device
        losses = []
        for _ in range(steps):
            states, next_states, goals, successes = self.index.sample(batch_size, self.rng, self.gamma, self.p_trajectory_goal)
            phi_s, phi_g = self._represent(self.encoders, np.concatenate([states, goals])).split(batch_size, dim=1)
            with th.no_grad():
                target_s, target_next, target_g = self._represent(
                    self.targets, np.concatenate([states, next_states, goals])
                ).split(batch_size, dim=1)
            successes = th.as_tensor(successes, device=device)
            loss = hilp_value_loss(phi_s, phi_g, target_s, target_next, target_g, successes, self.gamma, self.expectile)
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
            polyak_update(self.encoders.parameters(), self.targets.parameters(), self.tau)
            losses.append(loss.item())
        self.step += steps
        self.losses += losses
        return losses

    def encoder(self) -> ImageEncoder:
        """:return: A copy of the first representation, on the CPU"""
        return copy.deepcopy(self.encoders[0]).cpu()

    def state_dict(self) -> dict[str, Any]:
        """:return: Everything a resumed run needs (tensors, the generator's state, the step and the losses)"""
        return {
            "encoders": self.encoders.state_dict(),
            "targets": self.targets.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": th.get_rng_state(),
            "step": self.step,
            "losses": list(self.losses),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """:param state: A ``state_dict`` of a trainer with the same settings"""
        self.encoders.load_state_dict(state["encoders"])
        self.targets.load_state_dict(state["targets"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.rng.bit_generator.state = state["rng"]
        th.set_rng_state(state["torch_rng"])
        self.step, self.losses = int(state["step"]), list(state["losses"])


def pretrain_hilp(dataset: DemoDataset, image_key: str, steps: int, **kwargs: Any) -> tuple[ImageEncoder, list[float]]:
    """
    Pretrain an ``ImageEncoder`` with the HILP objective on the images of demonstrations, in one go (``HilpTrainer``
    for a resumable run).

    :param dataset: Demonstrations (e.g. ``load_robomimic_hdf5``)
    :param image_key: Observation key of the images
    :param steps: Gradient steps
    :param kwargs: The other arguments of ``HilpTrainer``
    :return: The first representation and the loss of every step
    """
    trainer = HilpTrainer(dataset, image_key, **kwargs)
    trainer.train(steps)
    return trainer.encoder(), trainer.losses
