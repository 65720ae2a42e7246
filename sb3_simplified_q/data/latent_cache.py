"""A demo replay buffer that stores the latents of a frozen image encoder in place of the images.

With a frozen encoder (``ImageDictExtractor`` in mode ``"frozen"`` or ``"random"``) the latent of an image never changes,
so it is computed once: when the image enters the buffer (``add``) and, for demonstrations, at load time
(``add_demos``). Sampled batches carry ``(B, latent_dim)`` latents under the image keys, which the extractor passes
through, so a gradient step costs only the MLPs.

Insertion is batched: ``add`` queues the step, and the queued steps are encoded in one pass and stored when
``insert_batch_size`` of them are waiting or when anything reads the stores (sampling, sizes, the stores' arrays,
saving), so a reader always sees every step added. One pass over an attempt's frames costs about a third of encoding
them one step at a time (measured: 2.4 against 0.8 ms per frame, 60 frames, one thread, ``scripts/bench_learner.py``).

Augmentation: DrQ's random shift acts on images, which the buffer no longer has at sample time. Instead each stored
image gets ``augmented_copies`` latents of independently shifted versions of it (computed once, when it enters the
buffer) besides the latent of the image itself; a batch that is augmented (``augment_offline`` / ``augment_online``)
takes one of the shifted latents at random for each observation and next observation, the others take the unshifted
one. ``augmented_copies=0`` with augmentation on is an error, never a silent switch-off.
"""

from __future__ import annotations

import threading
from dataclasses import replace
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_obs_shape
from stable_baselines3.common.vec_env import VecNormalize

from sb3_simplified_q.common.augment import random_shift
from sb3_simplified_q.common.extractors import ImageDictExtractor
from sb3_simplified_q.data.buffers import DictDemoReplayBuffer, image_keys
from sb3_simplified_q.data.datasets import DemoDataset, validate_dataset


class _StoredFirst:
    """An attribute of ``LatentCacheReplayBuffer`` whose reads first store the queued steps."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = f"_{name}"

    def __get__(self, buffer: Any, owner: type | None = None) -> Any:
        if buffer is None:
            return self
        if buffer._queue:
            buffer._store_queued()
        return getattr(buffer, self.name)

    def __set__(self, buffer: Any, value: Any) -> None:
        setattr(buffer, self.name, value)


class LatentCacheReplayBuffer(DictDemoReplayBuffer):
    """
    ``DictDemoReplayBuffer`` (demo + online stores, symmetric sampling, self-imitation, n-step returns) whose image keys
    hold the latents of a frozen encoder: ``(1 + augmented_copies, latent_dim)`` float32 per stored frame, in place of
    the image. ``SimplifiedQ`` attaches its policy's encoder (``policy.latent_encoder()``) before it loads the demos;
    until then the buffer refuses data. The other parameters are those of ``DictDemoReplayBuffer``.

    :param buffer_size: Online store size (transitions, split between the envs)
    :param observation_space: The env's Dict observation space (with images)
    :param action_space: Action space (``Box``)
    :param device: PyTorch device of the sampled tensors
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Accepted for SB3 compatibility and ignored (observations are stored once)
    :param handle_timeout_termination: Treat ``info["TimeLimit.truncated"]`` as a truncation, as SB3 does
    :param augmented_copies: Latents of randomly shifted copies stored per image, used by augmented batches; needs to
        be positive when ``augment_offline`` or ``augment_online`` is on (ignored, and none stored, when both are off)
    :param encode_batch_size: Images per encoder forward pass when filling the cache
    :param insert_batch_size: Steps that ``add`` queues before it encodes their images in one pass and stores them
        (earlier when the stores are read); 1 encodes and stores at every ``add``
    :param kwargs: ``n_steps``, ``gamma``, ``demo_ratio``, ``self_imitation``, ``augment_offline``, ``augment_online``,
        ``demo_buffer_size``, ``original_demo_ratio``, ``return_floor`` (see ``DictDemoReplayBuffer``)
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
        augmented_copies: int = 4,
        encode_batch_size: int = 256,
        insert_batch_size: int = 64,
        **kwargs: Any,
    ):
        if insert_batch_size < 1:
            raise ValueError(f"insert_batch_size must be at least 1, got {insert_batch_size}")
        #: Steps added and not stored yet: (obs, next_obs, action, reward, done, infos), reshaped per env
        self._queue: list[tuple[Any, ...]] = []
        #: Held while the queue is stored or a batch sampled: a read from another thread (an asynchronous learner's)
        #: never sees a store half-written
        self._store_lock = threading.RLock()
        self.insert_batch_size = insert_batch_size
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(f"LatentCacheReplayBuffer needs a Dict observation space, got {observation_space}")
        self.image_observation_space = observation_space
        self.image_keys = image_keys(observation_space.spaces)
        if not self.image_keys:
            raise ValueError(f"LatentCacheReplayBuffer needs an image key in the observation space, got {observation_space}")
        self.n_copies = 1
        self.encode_batch_size = encode_batch_size
        self.encoder: ImageDictExtractor | None = None
        # Placeholder latents of size 1 until an encoder is attached
        super().__init__(
            buffer_size,
            self._latent_space(dict.fromkeys(self.image_keys, 1)),
            action_space,
            device,
            n_envs,
            optimize_memory_usage,
            handle_timeout_termination,
            **kwargs,
        )
        augment = self.augment_offline or self.augment_online
        if augmented_copies < 0 or (augment and augmented_copies == 0):
            raise ValueError(
                f"augmented_copies={augmented_copies} with augment_offline/augment_online on: the cache holds latents, not "
                "images, so augmented batches need augmented latents (augmented_copies > 0) or augmentation off"
            )
        self.n_copies = 1 + (augmented_copies if augment else 0)

    def _latent_space(self, latent_dims: dict[str, int]) -> spaces.Dict:
        return spaces.Dict(
            {
                key: spaces.Box(-np.inf, np.inf, (self.n_copies, latent_dims[key]), np.float32)
                if key in latent_dims
                else space
                for key, space in self.image_observation_space.spaces.items()
            }
        )

    def attach_encoder(self, encoder: ImageDictExtractor) -> None:
        """
        Use a frozen encoder for the cache (the buffer must be empty: its stores are rebuilt for the latents).

        :param encoder: The frozen extractor (``policy.latent_encoder()``)
        """
        if not isinstance(encoder, ImageDictExtractor) or not encoder.frozen:
            raise ValueError("LatentCacheReplayBuffer needs a frozen ImageDictExtractor (encoder_mode 'frozen' or 'random')")
        if set(encoder.latent_dims) != set(self.image_keys):
            raise ValueError(
                f"The encoder encodes {sorted(encoder.latent_dims)}, the buffer's image keys are {sorted(self.image_keys)}"
            )
        if self.size() > 0:
            raise ValueError("attach_encoder() needs an empty buffer: the stored latents would come from another encoder")
        self.encoder = encoder
        self.observation_space = self._latent_space(encoder.latent_dims)
        self.obs_shape = get_obs_shape(self.observation_space)  # type: ignore[assignment]
        self._obs_spaces = dict(self.observation_space.spaces)
        self.reset()

    def reset(self) -> None:
        """Empty both stores (and drop the queued steps)."""
        self._queue = []
        super().reset()
        #: The last next observation's images and latents of each lane (an episode's next step starts from them)
        self._pending: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    # The stores and the self-imitation count are read once the queued steps are in them (the parent's methods all go
    # through these three)
    online = _StoredFirst()
    demo = _StoredFirst()
    n_self_imitated = _StoredFirst()

    def __getstate__(self) -> dict[str, Any]:
        if self._queue:  # a pickled buffer (save_replay_buffer) holds latents only
            self._store_queued()
        state = self.__dict__.copy()
        del state["_store_lock"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        # (a buffer pickled before the queue existed holds its stores under their public names)
        for name in ("online", "demo", "n_self_imitated"):
            if name in state:
                state[f"_{name}"] = state.pop(name)
        state.setdefault("_queue", [])
        state.setdefault("insert_batch_size", 1)
        self.__dict__.update(state)
        self._store_lock = threading.RLock()

    def latents(self, key: str, images: np.ndarray) -> np.ndarray:
        """
        The cached form of images: the latent of each image, then those of ``n_copies - 1`` random shifts of it.

        :param key: Image key
        :param images: ``(N, *image_shape)`` uint8
        :return: ``(N, n_copies, latent_dim)`` float32
        """
        if self.encoder is None:
            raise ValueError("No encoder attached: SimplifiedQ attaches its policy's frozen encoder (attach_encoder)")
        channels_first = self.image_keys[key]
        batch = [images] + [random_shift(images, channels_first=channels_first) for _ in range(self.n_copies - 1)]
        flat = self.encoder.encode_images(key, np.concatenate(batch), batch_size=self.encode_batch_size)
        return flat.reshape(self.n_copies, len(images), -1).transpose(1, 0, 2).copy()

    def add(
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """
        Queue one step of each env (checked now, encoded and stored with the queue: see the module docstring), then
        store the queue if it holds ``insert_batch_size`` steps. Stored, each step is as ``DictDemoReplayBuffer.add``
        stores it, with latents in place of the images; the observation of a step that continues an episode reuses
        the latents of the previous step's next observation (same images), so each image is encoded once.
        """
        if self.encoder is None:
            raise ValueError("No encoder attached: SimplifiedQ attaches its policy's frozen encoder (attach_encoder)")

        def frames(observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
            missing = set(self.image_observation_space.spaces) - set(observation)
            if missing:
                raise ValueError(f"Observation without the keys {sorted(missing)} of the buffer's observation space")
            return {
                key: np.array(observation[key]).reshape(self.n_envs, *space.shape)  # (a copy: the caller may reuse it)
                for key, space in self.image_observation_space.spaces.items()
            }

        step = (frames(obs), frames(next_obs), np.array(action), np.array(reward), np.array(done), list(infos))
        with self._store_lock:
            self._queue.append(step)
            if len(self._queue) >= self.insert_batch_size:
                self._store_queued()

    def _store_queued(self) -> None:
        """Encode the images of the queued steps in one pass per key and store the steps in order."""
        with self._store_lock:
            steps, self._queue = self._queue, []
            stored = 0
            try:
                for step_latents in self._encode_steps(steps):
                    current, following, action, reward, done, infos = steps[stored]
                    obs, next_obs = dict(current), dict(following)
                    for key, (current_latents, next_latents) in step_latents.items():
                        obs[key], next_obs[key] = current_latents, next_latents
                    super().add(obs, next_obs, action, reward, done, infos)
                    self._pending.update({key: (following[key], latents[1]) for key, latents in step_latents.items()})
                    stored += 1
            finally:  # (an error leaves the steps not stored in the queue)
                self._queue = steps[stored:] + self._queue

    def _encode_steps(self, steps: list[tuple[Any, ...]]) -> list[dict[str, tuple[np.ndarray, np.ndarray]]]:
        """
        :return: Per queued step, image key -> the latents of its observation and of its next observation (the
            observation of a step that continues the previous one's episode reuses that step's next latents)
        """
        latents: list[dict[str, tuple[np.ndarray, np.ndarray]]] = [{} for _ in steps]
        for key in self.image_keys:
            # the images to encode: each step's next observations, then its observations that no step before gives
            previous = self._pending.get(key, (None, None))[0]
            reused, pieces, lanes = [], [], range(self.n_envs)
            for current, following, *_ in steps:
                reuse = np.array([previous is not None and np.array_equal(previous[i], current[key][i]) for i in lanes])
                reused.append(reuse)
                pieces += [following[key], current[key][~reuse]]
                previous = following[key]
            encoded = self.latents(key, np.concatenate(pieces))
            previous_latents, offset = self._pending.get(key, (None, None))[1], 0
            for index, reuse in enumerate(reused):
                next_latents = encoded[offset : offset + self.n_envs]
                offset += self.n_envs
                current_latents, n_fresh = np.empty_like(next_latents), int((~reuse).sum())
                current_latents[~reuse] = encoded[offset : offset + n_fresh]
                offset += n_fresh
                if reuse.any():
                    current_latents[reuse] = previous_latents[reuse]  # type: ignore[index]
                latents[index][key] = (current_latents, next_latents)
                previous_latents = next_latents
        return latents

    def add_demos(self, dataset: DemoDataset, key_map: dict[str, str | None] | None = None, source: str = "<memory>") -> int:
        """
        Validate a dataset against the env's (image) spaces, encode its images and add it to the demo store (see
        ``DictDemoReplayBuffer.add_demos``).

        :param dataset: The demonstrations (e.g. from ``load_robomimic_hdf5``)
        :param key_map: Renames (dataset key -> env key) or drops (-> ``None``) observation keys
        :param source: Name of the source used in error messages (e.g. the file)
        :return: Number of transitions added
        """
        dataset = validate_dataset(dataset, self.image_observation_space, self.action_space, key_map=key_map, source=source)
        episodes = []
        for episode in dataset.episodes:
            observations, next_observations = dict(episode.observations), dict(episode.next_observations)
            for key in self.image_keys:
                frames = self.latents(key, np.concatenate([observations[key], next_observations[key][-1:]]))
                observations[key], next_observations[key] = frames[:-1], frames[1:]
            episodes.append(replace(episode, observations=observations, next_observations=next_observations))
        return super().add_demos(replace(dataset, episodes=episodes), source=source)

    def _pick(self, latents: np.ndarray, augment: bool) -> np.ndarray:
        """One latent per sample: the unshifted one, or a random shifted copy in an augmented batch."""
        copies = np.random.randint(1, self.n_copies, size=len(latents)) if augment else np.zeros(len(latents), dtype=int)
        return latents[np.arange(len(latents)), copies]

    def _sample_dict(
        self, batch_size: int, env: VecNormalize | None, offline: bool
    ) -> tuple[dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        with self._store_lock:
            obs, actions, next_obs, dones, returns, discounts = super()._sample_dict(batch_size, env, offline)
        augment = self.augment_offline if offline else self.augment_online
        for key in self.image_keys:
            obs[key], next_obs[key] = self._pick(obs[key], augment), self._pick(next_obs[key], augment)
        return obs, actions, next_obs, dones, returns, discounts
