"""Replay buffers with a demonstration store and an online store: symmetric sampling, self-imitation, n-step returns.

Both stores are an ``EpisodeStore``: a ring of transitions in one lane per env, where each observation is stored once
and the next observation of a transition is the frame at the next slot. The last transition of an episode is
followed by one frame-only slot holding the final observation, so an episode of T steps takes T + 1 frames.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_simplified_q.common.augment import random_shift
from sb3_simplified_q.data.datasets import BOX_KEY, DemoDataError, DemoDataset, validate_dataset


class EpisodeStore:
    """
    Ring buffer of transitions in ``n_lanes`` independent lanes (one per env), observations stored once.

    Slot ``i`` of a lane holds the transition (frame ``i``, action, reward, termination) whose next observation is
    frame ``i + 1``. The slot after the last transition of an episode holds only the episode's final observation.
    While an episode is running, the frame after its newest transition holds the pending next observation, so a
    transition can be sampled before its episode ends. Arrays grow on demand up to ``capacity``.

    :param capacity: Slots per lane
    :param n_lanes: Number of lanes
    :param obs_shapes: Observation key -> shape
    :param obs_dtypes: Observation key -> dtype
    :param action_dim: Action dimension
    :param preallocate: Allocate ``capacity`` slots now (else grow geometrically as data arrives)
    :param return_gamma: When set, the store also keeps each transition's discounted Monte Carlo return to go
        (``returns_to_go``, to the first termination that follows it in its episode) with this discount; -inf where it
        is not known (an episode still running, a transition followed by a truncation only, an episode not whole in
        the store)
    """

    # (class defaults: a store pickled before these existed keeps no returns to go)
    return_gamma: float | None = None
    returns_to_go: np.ndarray | None = None

    def __init__(
        self,
        capacity: int,
        n_lanes: int,
        obs_shapes: dict[str, tuple[int, ...]],
        obs_dtypes: dict[str, np.dtype],
        action_dim: int,
        preallocate: bool,
        return_gamma: float | None = None,
    ):
        if capacity < 2:
            raise ValueError(f"An episode store needs at least 2 slots per lane, got {capacity}")
        self.capacity = capacity
        self.n_lanes = n_lanes
        self.allocated = 0
        self.frames = {key: np.zeros((0, n_lanes, *shape), dtype=obs_dtypes[key]) for key, shape in obs_shapes.items()}
        self.actions = np.zeros((0, n_lanes, action_dim), dtype=np.float32)
        self.rewards = np.zeros((0, n_lanes), dtype=np.float32)
        self.terminals = np.zeros((0, n_lanes), dtype=bool)  # true termination (no bootstrap)
        self.stops = np.zeros((0, n_lanes), dtype=bool)  # termination or last transition of an episode
        self.valid = np.zeros((0, n_lanes), dtype=bool)  # slot holds a sampleable transition
        self.return_gamma = return_gamma
        self.returns_to_go = None if return_gamma is None else np.zeros((0, n_lanes), dtype=np.float32)
        self.pos = np.zeros(n_lanes, dtype=np.int64)  # next slot to write
        self.wrapped = False
        self.running = np.zeros(n_lanes, dtype=bool)  # an episode is in progress (pending frame at pos)
        self.episode_length = np.zeros(n_lanes, dtype=np.int64)  # steps of the episode in progress or just ended
        self.n_transitions = 0
        if preallocate:
            self._grow(capacity)

    def _arrays(self) -> dict[str, np.ndarray]:
        arrays = {
            "actions": self.actions,
            "rewards": self.rewards,
            "terminals": self.terminals,
            "stops": self.stops,
            "valid": self.valid,
        }
        if self.returns_to_go is not None:
            arrays["returns_to_go"] = self.returns_to_go
        return arrays

    def _grow(self, size: int) -> None:
        def grown(array: np.ndarray, fill: float = 0) -> np.ndarray:
            new = np.full((size, *array.shape[1:]), fill, dtype=array.dtype)
            new[: self.allocated] = array
            return new

        self.frames = {key: grown(array) for key, array in self.frames.items()}
        for name, array in self._arrays().items():
            setattr(self, name, grown(array, -np.inf if name == "returns_to_go" else 0))
        self.allocated = size

    @property
    def nbytes(self) -> int:
        return sum(array.nbytes for array in self.frames.values()) + sum(array.nbytes for array in self._arrays().values())

    def write(
        self,
        lane: int,
        frames: dict[str, np.ndarray],
        actions: np.ndarray,
        rewards: np.ndarray,
        terminals: np.ndarray,
        end: bool,
    ) -> None:
        """
        Append k transitions to a lane: ``frames`` has k + 1 observations (the last one is the next observation of
        the last transition). If ``end``, the episode is over; otherwise the next write continues it.

        :param lane: The lane
        :param frames: Observation key -> (k + 1, *shape)
        :param actions: (k, action_dim), in [-1, 1]
        :param rewards: (k,)
        :param terminals: (k,) true terminations
        :param end: Whether the last transition ends the episode (termination or truncation)
        """
        k = len(actions)
        if k + 1 > self.capacity:
            raise ValueError(f"{k} transitions do not fit in a store of {self.capacity} slots per lane")
        start = int(self.pos[lane])
        needed = min(start + k + 1, self.capacity)
        if needed > self.allocated:
            self._grow(min(self.capacity, max(needed, 2 * self.allocated)))
        slots = (start + np.arange(k + 1)) % self.capacity
        self.n_transitions += k - int(self.valid[slots, lane].sum())
        for key, value in frames.items():
            self.frames[key][slots, lane] = value
        self.actions[slots[:-1], lane] = actions
        self.rewards[slots[:-1], lane] = rewards
        self.terminals[slots[:-1], lane] = terminals
        self.stops[slots[:-1], lane] = terminals
        self.stops[slots[-2], lane] |= end
        self.valid[slots[:-1], lane] = True
        self.valid[slots[-1], lane] = False
        self.episode_length[lane] = (self.episode_length[lane] if self.running[lane] else 0) + k
        self.running[lane] = not end
        if self.returns_to_go is not None:
            self.returns_to_go[slots, lane] = -np.inf
            if end:
                self._write_returns_to_go(lane, int(slots[-1]))
        self.wrapped |= start + k + end >= self.capacity
        self.pos[lane] = (start + k + end) % self.capacity

    def _write_returns_to_go(self, lane: int, final_slot: int) -> None:
        """The discounted returns to go of the episode of a lane that just ended (its final frame at ``final_slot``)."""
        assert self.returns_to_go is not None and self.return_gamma is not None
        length = int(self.episode_length[lane])
        if length + 1 > self.capacity:  # its first transitions were overwritten
            return
        slots = (final_slot - length + np.arange(length)) % self.capacity
        rewards, terminals = self.rewards[slots, lane], self.terminals[slots, lane]
        returns = discounted_returns_to_go(rewards, terminals, self.return_gamma)
        self.returns_to_go[slots, lane] = np.where(np.isnan(returns), -np.inf, returns)  # -inf: no bound

    def pending_frame(self, lane: int) -> dict[str, np.ndarray] | None:
        """:return: The pending next observation of the running episode of a lane (``None`` if none is running)"""
        if not self.running[lane]:
            return None
        return {key: frames[self.pos[lane], lane] for key, frames in self.frames.items()}

    def truncate(self, lane: int) -> None:
        """End the running episode of a lane at its newest transition (its pending frame becomes its final one)."""
        if self.running[lane]:
            self.stops[(self.pos[lane] - 1) % self.capacity, lane] = True
            self.running[lane] = False
            self.wrapped |= self.pos[lane] + 1 >= self.capacity
            self.pos[lane] = (self.pos[lane] + 1) % self.capacity

    def last_episode(self, lane: int) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray] | None:
        """
        :return: Frames (T + 1), actions, rewards and terminations of the episode that just ended in a lane,
            ``None`` if part of it was already overwritten
        """
        length = int(self.episode_length[lane])
        if length + 1 > self.capacity:
            return None
        slots = (self.pos[lane] - length - 1 + np.arange(length + 1)) % self.capacity
        frames = {key: array[slots, lane] for key, array in self.frames.items()}
        return frames, self.actions[slots[:-1], lane], self.rewards[slots[:-1], lane], self.terminals[slots[:-1], lane]

    def sample_indices(self, batch_size: int, low: int = 0, high: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """
        Draw transitions uniformly (rejection of the slots without a transition), with numpy's global RNG.

        :param batch_size: Number of transitions
        :param low: First slot to draw from
        :param high: Slot after the last one to draw from (default: every written slot)
        :return: Slots and lanes, each (batch_size,)
        """
        if high is None:
            high = self.allocated if self.wrapped else int(self.pos.max())
        slots = np.random.randint(low, high, size=batch_size)
        lanes = np.random.randint(0, self.n_lanes, size=batch_size)
        rejected = np.flatnonzero(~self.valid[slots, lanes])
        while len(rejected) > 0:
            slots[rejected] = np.random.randint(low, high, size=len(rejected))
            lanes[rejected] = np.random.randint(0, self.n_lanes, size=len(rejected))
            rejected = rejected[~self.valid[slots[rejected], lanes[rejected]]]
        return slots, lanes

    def n_step(
        self, slots: np.ndarray, lanes: np.ndarray, n_steps: int, gamma: float, env: VecNormalize | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """
        N-step returns of sampled transitions, cut after a termination, at the end of an episode and at the newest
        transition of a running episode.

        :return: Returns R = sum_{i<k} gamma^i r_i, dones (termination at step k - 1), discounts gamma^k and the slots
            of the next observations (frame at slot + k), each (batch_size,)
        """
        window = ((slots[:, None] + np.arange(n_steps)) % self.allocated) * self.n_lanes + lanes[:, None]
        stops = self.stops.ravel()[window]
        first_stop = np.where(stops.any(axis=1), stops.argmax(axis=1) + 1, n_steps)
        available = (self.pos[lanes] - 1 - slots) % self.capacity + 1
        k = np.minimum(first_stop, available)
        rewards = BaseBuffer._normalize_reward(self.rewards.ravel()[window], env)
        weights = (gamma ** np.arange(n_steps, dtype=np.float32)) * (np.arange(n_steps) < k[:, None])
        returns = (rewards * weights).sum(axis=1)
        dones = self.terminals[(slots + k - 1) % self.allocated, lanes]
        return returns, dones, (gamma**k).astype(np.float32), (slots + k) % self.allocated

    def gather(self, key: str, slots: np.ndarray, lanes: np.ndarray, out: np.ndarray) -> None:
        """Copy the frames ``(slots, lanes)`` of an observation key into ``out``."""
        flat = self.frames[key].reshape(-1, *self.frames[key].shape[2:])
        np.take(flat, slots * self.n_lanes + lanes, axis=0, out=out, mode="clip")


def discounted_returns_to_go(rewards: np.ndarray, terminals: np.ndarray, gamma: float) -> np.ndarray:
    """
    Discounted Monte Carlo returns to go of one episode, cut at its terminations: ``G_t = sum_{t <= i <= j} gamma^(i - t)
    r_i`` with ``j`` the first termination at or after ``t``; NaN where no termination follows (a truncated end).

    :param rewards: The episode's rewards, (T,)
    :param terminals: Its true terminations, (T,)
    :param gamma: Discount factor
    :return: ``G_0 .. G_{T-1}``, float32, (T,)
    """
    returns = np.full(len(rewards), np.nan, dtype=np.float64)
    running, known = 0.0, False
    for t in range(len(rewards) - 1, -1, -1):
        if terminals[t]:
            running, known = 0.0, True
        running = float(rewards[t]) + gamma * running
        if known:
            returns[t] = running
    return returns.astype(np.float32)


def _stochastic_round(expected: float) -> int:
    """Floor or ceil of ``expected`` at random, exact in expectation (numpy's global RNG)."""
    return int(expected) + int(np.random.random() < expected - int(expected))


def image_keys(obs_spaces: dict[str, spaces.Space]) -> dict[str, bool]:
    """Image key -> whether the image is channel-first (SB3's ``is_image_space`` conventions)."""
    return {key: is_image_space_channels_first(space) for key, space in obs_spaces.items() if is_image_space(space)}


class _DemoBufferMixin:
    """The shared mechanism of ``DemoReplayBuffer`` and ``DictDemoReplayBuffer`` (observations as a dict inside)."""

    observation_space: spaces.Space
    action_space: spaces.Box
    device: th.device
    n_envs: int
    buffer_size: int
    # (class defaults: a buffer pickled before these existed samples its demo store uniformly, as it did)
    original_demo_ratio: float | None = None
    #: Slots 0 .. original_demo_slots - 1 of the demo store hold the demos given to ``add_demos``
    original_demo_slots: int = 0
    return_floor: bool = False
    #: The Monte Carlo returns to go of the last batch sampled (-inf where unknown), with ``return_floor``; else None
    last_return_floor: np.ndarray | None = None

    def _setup(
        self,
        buffer_size: int,
        obs_spaces: dict[str, spaces.Box],
        optimize_memory_usage: bool,
        handle_timeout_termination: bool,
        n_steps: int,
        gamma: float,
        demo_ratio: float | str,
        self_imitation: bool,
        augment_offline: bool,
        augment_online: bool,
        demo_buffer_size: int | None,
        original_demo_ratio: float | None = None,
        return_floor: bool = False,
    ) -> None:
        # optimize_memory_usage is accepted for SB3 compatibility: these buffers always store each observation once
        if not isinstance(self.action_space, spaces.Box):
            raise ValueError(f"Demo replay buffers need a Box action space, got {self.action_space}")
        if isinstance(demo_ratio, str):
            if demo_ratio != "proportional":
                raise ValueError(f"demo_ratio must be a float in [0, 1] or 'proportional', got {demo_ratio!r}")
        elif not 0.0 <= demo_ratio <= 1.0:
            raise ValueError(f"demo_ratio must be in [0, 1], got {demo_ratio}")
        if n_steps < 1:
            raise ValueError(f"n_steps must be at least 1, got {n_steps}")
        if original_demo_ratio is not None and not 0.0 <= original_demo_ratio <= 1.0:
            raise ValueError(f"original_demo_ratio must be None or in [0, 1], got {original_demo_ratio}")
        self.original_demo_ratio = original_demo_ratio
        self.return_floor = bool(return_floor)
        self.last_return_floor = None
        self._warned_demo_store_full = False
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        self.n_steps = n_steps
        self.gamma = gamma
        self.demo_ratio = demo_ratio
        self.last_demo_count = 0
        self.self_imitation = self_imitation
        self.augment_offline = augment_offline
        self.augment_online = augment_online
        # An episode of T steps takes T + 1 frames: a store has at least 2 slots per lane (one transition), as the
        # smallest SB3 buffer holds one
        self.demo_buffer_size = max(demo_buffer_size if demo_buffer_size is not None else buffer_size, 2)
        self.buffer_size = max(buffer_size // self.n_envs, 2)
        self._obs_spaces = obs_spaces
        self._image_keys = image_keys(obs_spaces)
        self.n_self_imitated = 0
        self.reset()

    def _new_store(self, capacity: int, n_lanes: int, preallocate: bool) -> EpisodeStore:
        return EpisodeStore(
            capacity,
            n_lanes,
            obs_shapes={key: space.shape for key, space in self._obs_spaces.items()},
            obs_dtypes={key: space.dtype for key, space in self._obs_spaces.items()},
            action_dim=int(np.prod(self.action_space.shape)),
            preallocate=preallocate,
            return_gamma=self.gamma if self.return_floor else None,
        )

    def reset(self) -> None:
        """Empty both stores."""
        self.demo = self._new_store(self.demo_buffer_size, 1, preallocate=False)
        self.online = self._new_store(self.buffer_size, self.n_envs, preallocate=False)
        self.n_self_imitated = 0
        self.original_demo_slots = 0

    def truncate_last_trajectory(self) -> None:
        """End the running episode of every env at its newest transition (SB3's ``HerReplayBuffer`` API)."""
        for lane in range(self.n_envs):
            self.online.truncate(lane)

    def _frames_view(self, frames: np.ndarray, shift: int) -> np.ndarray:
        return np.roll(frames, -shift, axis=0) if shift else frames

    def _online_observations(self, shift: int) -> dict[str, np.ndarray]:
        return {key: self._frames_view(frames, shift) for key, frames in self.online.frames.items()}

    @property
    def actions(self) -> np.ndarray:  # type: ignore[override]
        """Actions of the online store, ``(slots, n_envs, action_dim)`` in [-1, 1] as SB3 stores them."""
        return self.online.actions

    @property
    def rewards(self) -> np.ndarray:  # type: ignore[override]
        """One-step rewards of the online store, ``(slots, n_envs)``."""
        return self.online.rewards

    @property
    def dones(self) -> np.ndarray:  # type: ignore[override]
        """Episode ends (terminations and truncations) of the online store, ``(slots, n_envs)``, as SB3's ``dones``."""
        return (self.online.stops & self.online.valid).astype(np.float32)

    @property
    def timeouts(self) -> np.ndarray:  # type: ignore[override]
        """Truncations (episode ends that bootstrap) of the online store, ``(slots, n_envs)``, as SB3's ``timeouts``."""
        return (self.online.stops & self.online.valid & ~self.online.terminals).astype(np.float32)

    @property
    def valid(self) -> np.ndarray:
        """Whether a slot of the online store holds a transition, ``(slots, n_envs)`` (else it holds at most a frame)."""
        return self.online.valid

    def demo_size(self) -> int:
        """:return: Number of transitions in the demo store"""
        return self.demo.n_transitions

    def online_size(self) -> int:
        """:return: Number of transitions in the online store"""
        return self.online.n_transitions

    def size(self) -> int:
        """:return: Number of transitions in both stores"""
        return self.demo_size() + self.online_size()

    @property
    def nbytes(self) -> int:
        """Bytes of all the arrays of both stores."""
        return self.demo.nbytes + self.online.nbytes

    def _as_dict(self, obs: Any) -> dict[str, np.ndarray]:
        return obs if isinstance(obs, dict) else {BOX_KEY: obs}

    def add(
        self,
        obs: Any,
        next_obs: Any,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """
        Add one step of each env to the online store, as SB3's ``ReplayBuffer.add``.

        ``next_obs`` is the true next observation (``infos[i]["terminal_observation"]`` at the end of an episode, as
        SB3's off-policy algorithms pass it). A step whose ``obs`` differs from the previous step's ``next_obs``
        starts a new episode (the previous one counts as truncated). An episode ending with ``info["is_success"]``
        is also appended to the demo store when ``self_imitation`` is on.
        """
        obs, next_obs = self._as_dict(obs), self._as_dict(next_obs)
        action = np.asarray(action).reshape(self.n_envs, -1)
        for lane in range(self.n_envs):
            info = infos[lane] if infos else {}
            current = {
                key: np.asarray(obs[key]).reshape(self.n_envs, *space.shape)[lane] for key, space in self._obs_spaces.items()
            }
            following = {
                key: np.asarray(next_obs[key]).reshape(self.n_envs, *space.shape)[lane]
                for key, space in self._obs_spaces.items()
            }
            pending = self.online.pending_frame(lane)
            if pending is not None and not all(np.array_equal(pending[key], current[key]) for key in current):
                self.online.truncate(lane)
            ended = bool(np.asarray(done).reshape(-1)[lane])
            timeout = self.handle_timeout_termination and bool(info.get("TimeLimit.truncated", False))
            self.online.write(
                lane,
                frames={key: np.stack([current[key], following[key]]) for key in current},
                actions=action[lane : lane + 1],
                rewards=np.asarray(reward, dtype=np.float32).reshape(-1)[lane : lane + 1],
                terminals=np.array([ended and not timeout]),
                end=ended,
            )
            if ended and self.self_imitation and info.get("is_success", False):
                self._imitate(lane)

    def _imitate(self, lane: int) -> None:
        episode = self.online.last_episode(lane)
        if episode is not None and len(episode[1]) + 1 <= self.demo.capacity:
            frames, actions, rewards, terminals = episode
            if self.original_demo_ratio is not None and (
                self.demo.wrapped or int(self.demo.pos[0]) + len(actions) + 1 > self.demo.capacity
            ):  # the store is full: writing on would overwrite the original demos that the ratio keeps a share for
                if not self._warned_demo_store_full:
                    warnings.warn(
                        f"The demo store is full ({self.demo.capacity} slots): with original_demo_ratio set, successful "
                        "episodes are no longer added, so the original demos are kept; raise demo_buffer_size to add more"
                    )
                    self._warned_demo_store_full = True
                return
            self.demo.write(0, frames, actions, rewards, terminals, end=True)
            self.n_self_imitated += 1

    def add_demos(self, dataset: DemoDataset, key_map: dict[str, str | None] | None = None, source: str = "<memory>") -> int:
        """
        Validate a dataset against the buffer's spaces, then add all its episodes to the demo store (nothing is added
        if any check fails). Actions are scaled from the env's units to [-1, 1].

        :param dataset: The demonstrations (e.g. from ``load_robomimic_hdf5``)
        :param key_map: Renames (dataset key -> env key) or drops (-> ``None``) observation keys
        :param source: Name of the source used in error messages (e.g. the file)
        :return: Number of transitions added
        """
        dataset = validate_dataset(dataset, self.observation_space, self.action_space, key_map=key_map, source=source)
        if self.original_demo_ratio is not None and self.n_self_imitated > 0:
            raise ValueError(
                f"{source}: demos added after {self.n_self_imitated} self-imitated episodes; with original_demo_ratio "
                "set, the original demos must come first (add them before the online phase)"
            )
        longest = max(len(episode) for episode in dataset.episodes)
        if longest + 1 > self.demo.capacity:
            raise DemoDataError(
                f"{source}: an episode of {longest} steps does not fit in a demo store of {self.demo.capacity}"
            )
        low, high = self.action_space.low, self.action_space.high
        for episode in dataset.episodes:
            frames = {
                key: np.concatenate([episode.observations[key], episode.next_observations[key][-1:]])
                for key in self._obs_spaces
            }
            actions = 2.0 * (episode.actions - low) / (high - low) - 1.0
            self.demo.write(0, frames, actions, episode.rewards, episode.dones, end=True)
        if self.n_self_imitated == 0:
            self.original_demo_slots = self.demo.capacity if self.demo.wrapped else int(self.demo.pos[0])
        return len(dataset)

    def _demo_indices(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """
        Slots and lanes of ``n`` demo-store transitions: uniform over the store, or, with ``original_demo_ratio`` and
        self-imitated episodes in the store, that share (rounded at random) from the original demos and the rest
        from the self-imitated episodes.
        """
        # (with the ratio set the store wraps only when the original demos alone fill it: then split is its capacity)
        split, end = self.original_demo_slots, int(self.demo.pos[0])
        if self.original_demo_ratio is None or split == 0 or end <= split:
            return self.demo.sample_indices(n)
        n_original = _stochastic_round(n * self.original_demo_ratio)
        original = self.demo.sample_indices(n_original, high=split)
        imitated = self.demo.sample_indices(n - n_original, low=split, high=end)
        return np.concatenate([original[0], imitated[0]]), np.concatenate([original[1], imitated[1]])

    def _demo_count(self, batch_size: int, offline: bool) -> int:
        if offline or self.online_size() == 0:
            if self.demo_size() == 0:
                raise ValueError("Cannot sample: the demo store is empty" if offline else "Cannot sample: the buffer is empty")
            return batch_size
        if self.demo_size() == 0:
            return 0
        if self.demo_ratio == "proportional":  # uniform over the union of both stores (no symmetric sampling)
            expected = batch_size * self.demo_size() / (self.demo_size() + self.online_size())
        else:
            expected = batch_size * self.demo_ratio
        return _stochastic_round(expected)

    def _sample_dict(
        self, batch_size: int, env: VecNormalize | None, offline: bool
    ) -> tuple[dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        n_demo = self._demo_count(batch_size, offline)
        self.last_demo_count = n_demo  # the first n_demo rows of the batch come from the demo store
        obs = {key: np.empty((batch_size, *space.shape), dtype=space.dtype) for key, space in self._obs_spaces.items()}
        next_obs = {key: np.empty_like(value) for key, value in obs.items()}
        actions = np.empty((batch_size, self.online.actions.shape[-1]), dtype=np.float32)
        returns, dones, discounts = (np.empty(batch_size, dtype=dtype) for dtype in (np.float32, np.float32, np.float32))
        floor = np.full(batch_size, -np.inf, dtype=np.float32) if self.return_floor else None
        if floor is not None and env is not None and env.norm_reward:
            raise ValueError(
                "return_floor with a VecNormalize env that normalises rewards: the returns to go are stored unnormalised "
                "(and its rewards are clipped), so they bound nothing; use norm_reward=False or return_floor=False"
            )
        for store, part in ((self.demo, slice(0, n_demo)), (self.online, slice(n_demo, batch_size))):
            n = part.stop - part.start
            if n == 0:
                continue
            slots, lanes = self._demo_indices(n) if store is self.demo else store.sample_indices(n)
            returns[part], dones[part], discounts[part], next_slots = store.n_step(slots, lanes, self.n_steps, self.gamma, env)
            if floor is not None:
                assert store.returns_to_go is not None
                floor[part] = store.returns_to_go[slots, lanes]
            actions[part] = store.actions[slots, lanes]
            for key in obs:
                store.gather(key, slots, lanes, out=obs[key][part])
                store.gather(key, next_slots, lanes, out=next_obs[key][part])
        self.last_return_floor = floor
        obs, next_obs = self._normalize_dict(obs, env), self._normalize_dict(next_obs, env)
        if self.augment_offline if offline else self.augment_online:
            for key, channels_first in self._image_keys.items():
                obs[key] = random_shift(obs[key], channels_first=channels_first)
                next_obs[key] = random_shift(next_obs[key], channels_first=channels_first)
        return obs, actions, next_obs, dones, returns, discounts

    def _normalize_dict(self, obs: dict[str, np.ndarray], env: VecNormalize | None) -> dict[str, np.ndarray]:
        """Normalize observations with a ``VecNormalize`` env, which takes an array for a Box observation space."""
        if env is None:
            return obs
        if set(obs) == {BOX_KEY} and not isinstance(self.observation_space, spaces.Dict):
            return {BOX_KEY: np.asarray(BaseBuffer._normalize_obs(obs[BOX_KEY], env))}
        return dict(BaseBuffer._normalize_obs(obs, env))  # type: ignore[arg-type]

    def _tensor(self, array: np.ndarray) -> th.Tensor:
        return th.as_tensor(array, device=self.device)


class DemoReplayBuffer(_DemoBufferMixin, ReplayBuffer):
    """
    Replay buffer for ``Box`` observations with a demonstration store and an online store (Simplified Q, Section 4 and
    appendix of the paper; symmetric sampling from RLPD, Ball et al. 2023).

    A batch takes ``demo_ratio`` of its transitions from the demo store and the rest from the online store (all from
    the demo store while the online store is empty, and vice versa). Successful online episodes are also appended
    to the demo store (self-imitation). Rewards are n-step returns computed at sample time, cut at terminations,
    truncations and episode ends, with ``discounts`` = gamma^k for the k steps used. Each observation is stored once
    (images as uint8); the next observation of a transition is found by index.

    :param buffer_size: Online store size (transitions, split between the envs)
    :param observation_space: Observation space
    :param action_space: Action space (``Box``)
    :param device: PyTorch device of the sampled tensors
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Accepted for SB3 compatibility and ignored: observations are always stored once
    :param handle_timeout_termination: Treat ``info["TimeLimit.truncated"]`` as a truncation (bootstrap), not a
        termination, as SB3 does
    :param n_steps: Number of steps of the returns
    :param gamma: Discount factor of the returns
    :param demo_ratio: Fraction of each batch sampled from the demo store; ``"proportional"`` samples uniformly from
        the union of both stores instead (the paper's "w/o symmetric sampling" ablation)
    :param self_imitation: Append successful online episodes (``info["is_success"]``) to the demo store
    :param augment_offline: Random-shift image observations in batches sampled with ``offline=True``
    :param augment_online: Random-shift image observations in the other batches
    :param demo_buffer_size: Demo store size (default ``buffer_size``); it wraps when full, dropping the oldest demos
    :param original_demo_ratio: Share of the demo store's samples drawn from the original demos (those given to
        ``add_demos``), the rest from the self-imitated episodes; ``None`` (default, the paper): uniform over the demo
        store, so the original demos' share falls as successful episodes join it. When set, the original demos are
        never overwritten: self-imitation stops (with a warning) once the demo store is full
    :param return_floor: Keep each transition's discounted Monte Carlo return to go (episodes that end in a
        termination; the discount is ``gamma``) and give it with every batch as ``last_return_floor`` (-inf where it
        is not known), the lower bound of the TD target of ``SimplifiedQ(return_floor=True)``
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        *,
        n_steps: int = 3,
        gamma: float = 0.99,
        demo_ratio: float | str = 0.5,
        self_imitation: bool = True,
        augment_offline: bool = True,
        augment_online: bool = False,
        demo_buffer_size: int | None = None,
        original_demo_ratio: float | None = None,
        return_floor: bool = False,
    ):
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        if not isinstance(observation_space, spaces.Box):
            raise ValueError(
                f"DemoReplayBuffer needs a Box observation space (use DictDemoReplayBuffer), got {observation_space}"
            )
        self._setup(
            buffer_size,
            {BOX_KEY: observation_space},
            optimize_memory_usage,
            handle_timeout_termination,
            n_steps,
            gamma,
            demo_ratio,
            self_imitation,
            augment_offline,
            augment_online,
            demo_buffer_size,
            original_demo_ratio,
            return_floor,
        )

    @property
    def observations(self) -> np.ndarray:  # type: ignore[override]
        """
        Observations of the online store, ``(slots, n_envs, *obs_shape)`` as SB3's ``ReplayBuffer.observations``
        (a read-only view for tools; slot ``i`` holds the observation of transition ``i``, or the final observation
        of an episode where ``valid`` is False). The demo store is ``self.demo``.
        """
        return self._online_observations(0)[BOX_KEY]

    @property
    def next_observations(self) -> np.ndarray:  # type: ignore[override]
        """Next observations of the online store's transitions, ``(slots, n_envs, *obs_shape)`` (where ``valid``)."""
        return self._online_observations(1)[BOX_KEY]

    def sample(self, batch_size: int, env: VecNormalize | None = None, offline: bool = False) -> ReplayBufferSamples:  # type: ignore[override]
        """
        :param batch_size: Number of transitions
        :param env: VecNormalize env to normalize observations and rewards with
        :param offline: Sample only the demo store (offline phase)
        :return: A batch with n-step ``rewards``, ``dones``, ``next_observations`` and ``discounts``
        """
        obs, actions, next_obs, dones, returns, discounts = self._sample_dict(batch_size, env, offline)
        return ReplayBufferSamples(
            observations=self._tensor(obs[BOX_KEY]),
            actions=self._tensor(actions),
            next_observations=self._tensor(next_obs[BOX_KEY]),
            dones=self._tensor(dones).reshape(-1, 1),
            rewards=self._tensor(returns).reshape(-1, 1),
            discounts=self._tensor(discounts).reshape(-1, 1),
        )


class DictDemoReplayBuffer(_DemoBufferMixin, DictReplayBuffer):
    """
    ``DemoReplayBuffer`` for ``Dict`` observations (see its docstring for the parameters).
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        *,
        n_steps: int = 3,
        gamma: float = 0.99,
        demo_ratio: float | str = 0.5,
        self_imitation: bool = True,
        augment_offline: bool = True,
        augment_online: bool = False,
        demo_buffer_size: int | None = None,
        original_demo_ratio: float | None = None,
        return_floor: bool = False,
    ):
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(f"DictDemoReplayBuffer needs a Dict observation space, got {observation_space}")
        self._setup(
            buffer_size,
            dict(observation_space.spaces),
            optimize_memory_usage,
            handle_timeout_termination,
            n_steps,
            gamma,
            demo_ratio,
            self_imitation,
            augment_offline,
            augment_online,
            demo_buffer_size,
            original_demo_ratio,
            return_floor,
        )

    @property
    def observations(self) -> dict[str, np.ndarray]:  # type: ignore[override]
        """Observations of the online store, key -> ``(slots, n_envs, *shape)`` (see ``DemoReplayBuffer.observations``)."""
        return self._online_observations(0)

    @property
    def next_observations(self) -> dict[str, np.ndarray]:  # type: ignore[override]
        """Next observations of the online store's transitions, key -> ``(slots, n_envs, *shape)`` (where ``valid``)."""
        return self._online_observations(1)

    def sample(self, batch_size: int, env: VecNormalize | None = None, offline: bool = False) -> DictReplayBufferSamples:  # type: ignore[override]
        """
        :param batch_size: Number of transitions
        :param env: VecNormalize env to normalize observations and rewards with
        :param offline: Sample only the demo store (offline phase)
        :return: A batch with n-step ``rewards``, ``dones``, ``next_observations`` and ``discounts``
        """
        obs, actions, next_obs, dones, returns, discounts = self._sample_dict(batch_size, env, offline)
        return DictReplayBufferSamples(
            observations={key: self._tensor(value) for key, value in obs.items()},
            actions=self._tensor(actions),
            next_observations={key: self._tensor(value) for key, value in next_obs.items()},
            dones=self._tensor(dones).reshape(-1, 1),
            rewards=self._tensor(returns).reshape(-1, 1),
            discounts=self._tensor(discounts).reshape(-1, 1),
        )
