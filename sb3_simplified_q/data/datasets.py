"""Demonstration datasets in robomimic's HDF5 layout: episodes in memory, reader, atomic writer, recorders, validation.

The file layout is robomimic's (https://robomimic.github.io/docs/datasets/overview.html)::

    data/                       attrs: env_args (JSON string), total (number of transitions)
        demo_0/                 attrs: num_samples, model_file (optional), success, info (JSON, optional)
            obs/<key>           (T, *shape)
            next_obs/<key>      (T, *shape)
            actions             (T, act_dim), in the env's own action units
            rewards             (T,)
            dones               (T,), true terminations only
            states              (T, n), optional simulator states
    mask/<filter_key>           names of the demos of a split, e.g. "train" / "valid"

A ``Box`` observation space is stored under the single key ``"obs"``.
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import h5py
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space

#: observation key of a ``Box`` observation space
BOX_KEY = "obs"
#: robomimic's ``EnvType.GYM_TYPE``
GYM_ENV_TYPE = 2


class DemoDataError(ValueError):
    """A demonstration file or dataset that cannot be used (the message names the source and the problem)."""


@dataclass
class Episode:
    """
    One recorded episode.

    :param observations: Observation key -> array of shape (T, *shape)
    :param next_observations: Observation key -> array of shape (T, *shape)
    :param actions: Actions (T, act_dim) in the env's own action units
    :param rewards: Rewards (T,)
    :param dones: True terminations (T,); an episode whose last step is not done was truncated
    :param states: Optional simulator states (T, n), ``states[t]`` taken when ``observations[t]`` was observed
    :param success: Whether the episode ended with ``info["is_success"]``
    :param info: Extra per-episode scalars (e.g. ``p_stop``)
    """

    observations: dict[str, np.ndarray]
    next_observations: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    states: np.ndarray | None = None
    success: bool = False
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)


@dataclass
class DemoDataset:
    """
    A list of episodes and the env they come from.

    :param episodes: The episodes
    :param env_args: robomimic's env metadata: ``env_name``, ``type`` and ``env_kwargs``
    :param model_files: Optional MJCF model of each episode (robomimic's ``model_file`` attribute)
    :param action_bounds: The ``(low, high)`` bounds the source declares for its actions (e.g. a Minari dataset's
        action space), quoted by the errors of ``validate_dataset``
    """

    episodes: list[Episode]
    env_args: dict[str, Any] = field(default_factory=dict)
    model_files: list[str] | None = None
    action_bounds: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return sum(len(episode) for episode in self.episodes)

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)


def _env_args(env: gym.Env, env_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    if hasattr(env.unwrapped, "env_args"):  # an env that knows its robomimic env metadata (the robosuite tasks)
        return dict(env.unwrapped.env_args)
    spec = env.unwrapped.spec if env.unwrapped.spec is not None else env.spec
    env_name = spec.id if spec is not None else type(env.unwrapped).__name__
    return {"env_name": env_name, "type": GYM_ENV_TYPE, "env_kwargs": dict(env_kwargs or {})}


def _as_dict(obs: Any) -> dict[str, np.ndarray]:
    return {key: np.array(value) for key, value in obs.items()} if isinstance(obs, dict) else {BOX_KEY: np.array(obs)}


def _scalar_items(info: dict[str, Any]) -> dict[str, Any]:
    return {key: np.asarray(value).item() for key, value in info.items() if np.ndim(value) == 0 and np.isscalar(value)}


class RecordEpisodes(gym.Wrapper):
    """
    Record every episode of a Gymnasium env (``Box`` or ``Dict`` observations) into ``self.dataset``.

    An episode is stored when it terminates or is truncated, or when the env is reset before its end (then it counts
    as truncated). ``success`` is ``info["is_success"]`` of the last step and ``info`` keeps the scalar entries of
    that last info. Simulator states are recorded when the unwrapped env has a ``get_state()`` method.

    :param env: The env to record
    :param env_kwargs: Keyword arguments the env was made with (stored in ``env_args``)
    """

    def __init__(self, env: gym.Env, env_kwargs: dict[str, Any] | None = None):
        super().__init__(env)
        self.dataset = DemoDataset(episodes=[], env_args=_env_args(env, env_kwargs))
        self._get_state: Callable[[], Any] | None = getattr(env.unwrapped, "get_state", None)
        self._steps: list[tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray, float, bool, Any]] = []
        self._last_obs: dict[str, np.ndarray] | None = None

    def _state(self) -> np.ndarray | None:
        return None if self._get_state is None else np.asarray(self._get_state(), dtype=np.float64).ravel()

    def reset(self, **kwargs) -> tuple[Any, dict[str, Any]]:
        if self._steps:
            self._store_episode({})
        obs, info = self.env.reset(**kwargs)
        self._last_obs = _as_dict(obs)
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        assert self._last_obs is not None, "Call reset() before step()"
        state = self._state()
        obs, reward, terminated, truncated, info = self.env.step(action)
        next_obs = _as_dict(obs)
        self._steps.append((self._last_obs, next_obs, np.array(action), float(reward), bool(terminated), state))
        self._last_obs = next_obs
        if terminated or truncated:
            self._store_episode(info)
        return obs, reward, terminated, truncated, info

    def _store_episode(self, final_info: dict[str, Any]) -> None:
        obs, next_obs, actions, rewards, dones, states = zip(*self._steps)
        self._steps = []
        self.dataset.episodes.append(
            Episode(
                observations={key: np.stack([o[key] for o in obs]) for key in obs[0]},
                next_observations={key: np.stack([o[key] for o in next_obs]) for key in next_obs[0]},
                actions=np.stack(actions).reshape(len(actions), -1).astype(np.float32),
                rewards=np.asarray(rewards, dtype=np.float32),
                dones=np.asarray(dones, dtype=bool),
                states=None if states[0] is None else np.stack(states),
                success=bool(final_info.get("is_success", False)),
                info=_scalar_items(final_info),
            )
        )


def record_episodes(
    env: gym.Env,
    policy: Callable[[Any], Any],
    n_episodes: int,
    seed: int = 0,
    only_success: bool = True,
    max_attempts: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> tuple[DemoDataset, dict[str, Any]]:
    """
    Roll out ``policy`` in ``env`` and keep ``n_episodes`` (successful) episodes.

    :param env: The env (its time limit ends the attempts)
    :param policy: ``policy(obs) -> action`` in the env's action units; ``policy.reset()`` is called after each
        ``env.reset`` when it exists
    :param n_episodes: Number of episodes to keep
    :param seed: Attempt ``k`` is reset with ``seed + k``
    :param only_success: Keep only the episodes that end with ``info["is_success"]``
    :param max_attempts: Give up after this many attempts (default ``20 * n_episodes`` with ``only_success``,
        else ``n_episodes``)
    :param env_kwargs: Keyword arguments the env was made with (stored in ``env_args``)
    :return: The dataset and statistics: ``attempts``, ``kept``, ``success_rate``, ``mean_length`` (of the kept
        episodes), ``p_stop_rate`` (fraction of attempts whose last info has ``p_stop`` true)
    """
    if max_attempts is None:
        max_attempts = 20 * n_episodes if only_success else n_episodes
    recorder = RecordEpisodes(env, env_kwargs=env_kwargs)
    kept: list[Episode] = []
    attempts = successes = p_stops = 0
    while len(kept) < n_episodes and attempts < max_attempts:
        obs, _ = recorder.reset(seed=seed + attempts)
        if hasattr(policy, "reset"):
            policy.reset()
        attempts += 1
        done = False
        while not done:
            obs, _, terminated, truncated, _ = recorder.step(policy(obs))
            done = terminated or truncated
        episode = recorder.dataset.episodes.pop()
        successes += episode.success
        p_stops += bool(episode.info.get("p_stop", False))
        if episode.success or not only_success:
            kept.append(episode)
    if len(kept) < n_episodes:
        warnings.warn(f"record_episodes kept {len(kept)} of {n_episodes} episodes in {attempts} attempts")
    stats = {
        "attempts": attempts,
        "kept": len(kept),
        "success_rate": successes / max(attempts, 1),
        "mean_length": float(np.mean([len(episode) for episode in kept])) if kept else 0.0,
        "p_stop_rate": p_stops / max(attempts, 1),
    }
    get_model_xml = getattr(env.unwrapped, "get_model_xml", None)
    model_files = [get_model_xml()] * len(kept) if get_model_xml is not None and kept else None
    return DemoDataset(episodes=kept, env_args=recorder.dataset.env_args, model_files=model_files), stats


def write_robomimic_hdf5(
    path: str | os.PathLike,
    dataset: DemoDataset,
    filter_keys: dict[str, list[str]] | None = None,
) -> None:
    """
    Write a dataset in robomimic's HDF5 layout, atomically (a temporary file in the same folder, then ``os.replace``).

    :param path: Output file; its folder is created if needed
    :param dataset: The episodes, written as ``demo_0``, ``demo_1``, ...
    :param filter_keys: Optional splits, e.g. ``{"train": ["demo_0", ...], "valid": [...]}``, written to ``mask/``
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = [f"demo_{k}" for k in range(dataset.num_episodes)]
    for filter_key, demos in (filter_keys or {}).items():
        unknown = sorted(set(demos) - set(names))
        if unknown:
            raise DemoDataError(f"{path}: filter key {filter_key!r} names demos that are not written: {unknown}")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            data.attrs["env_args"] = json.dumps(dataset.env_args)
            data.attrs["total"] = len(dataset)
            for k, (name, episode) in enumerate(zip(names, dataset.episodes)):
                demo = data.create_group(name)
                demo.attrs["num_samples"] = len(episode)
                demo.attrs["success"] = bool(episode.success)
                if episode.info:
                    demo.attrs["info"] = json.dumps(episode.info)
                if dataset.model_files is not None:
                    demo.attrs["model_file"] = dataset.model_files[k]
                for group, observations in (("obs", episode.observations), ("next_obs", episode.next_observations)):
                    for key, value in observations.items():
                        compression = "gzip" if value.ndim >= 4 else None
                        demo.create_dataset(f"{group}/{key}", data=value, compression=compression)
                demo.create_dataset("actions", data=episode.actions)
                demo.create_dataset("rewards", data=episode.rewards)
                demo.create_dataset("dones", data=episode.dones.astype(np.int64))
                if episode.states is not None:
                    demo.create_dataset("states", data=episode.states)
            for filter_key, demos in (filter_keys or {}).items():
                f.create_dataset(f"mask/{filter_key}", data=np.array(demos, dtype="S"))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _demo_order(name: str) -> tuple[int, str]:
    suffix = name.rsplit("_", 1)[-1]
    return (int(suffix), name) if suffix.isdigit() else (-1, name)


def _read_episode(demo: h5py.Group, where: str) -> Episode:
    for required in ("obs", "next_obs", "actions", "rewards", "dones"):
        if required not in demo:
            raise DemoDataError(f"{where}: missing {required!r}")
    info = json.loads(demo.attrs["info"]) if "info" in demo.attrs else {}
    dones = np.asarray(demo["dones"][()], dtype=bool)
    return Episode(
        observations={key: demo["obs"][key][()] for key in demo["obs"]},
        next_observations={key: demo["next_obs"][key][()] for key in demo["next_obs"]},
        actions=np.asarray(demo["actions"][()]),
        rewards=np.asarray(demo["rewards"][()]),
        dones=dones,
        states=demo["states"][()] if "states" in demo else None,
        success=bool(demo.attrs["success"]) if "success" in demo.attrs else bool(dones.any()),
        info=info,
    )


def _load_one(path: Path, filter_key: str | None) -> tuple[DemoDataset, bool]:
    if not path.exists():
        raise DemoDataError(f"{path}: file not found")
    if not path.is_file() or not h5py.is_hdf5(path):
        raise DemoDataError(f"{path}: not an HDF5 file")
    try:
        with h5py.File(path, "r") as f:
            if "data" not in f:
                raise DemoDataError(f"{path}: no 'data' group (not a robomimic-format file); top-level keys: {sorted(f)}")
            data = f["data"]
            names = sorted(data.keys(), key=_demo_order)
            if filter_key is not None:
                available = sorted(f["mask"]) if "mask" in f else []
                if filter_key not in available:
                    raise DemoDataError(f"{path}: unknown filter key {filter_key!r}; available filter keys: {available}")
                names = sorted((name.decode() for name in f["mask"][filter_key][()]), key=_demo_order)
                missing = [name for name in names if name not in data]
                if missing:
                    raise DemoDataError(f"{path}: filter key {filter_key!r} names missing demos {missing}")
            env_args = json.loads(data.attrs["env_args"]) if "env_args" in data.attrs else {}
            episodes = [_read_episode(data[name], f"{path}: data/{name}") for name in names]
            model_files = [str(data[name].attrs.get("model_file", "")) for name in names]
            has_models = any("model_file" in data[name].attrs for name in names)
    except DemoDataError:
        raise
    except (OSError, KeyError, ValueError, RuntimeError) as error:
        raise DemoDataError(f"{path}: cannot read the HDF5 file (truncated or corrupt?): {error}") from error
    return DemoDataset(episodes=episodes, env_args=env_args, model_files=model_files), has_models


def load_robomimic_hdf5(
    path_or_paths: str | os.PathLike | Sequence[str | os.PathLike], filter_key: str | None = None
) -> DemoDataset:
    """
    Read one or several robomimic-format HDF5 files into one dataset.

    :param path_or_paths: A file or a list of files (their episodes are concatenated; ``env_args`` of the first)
    :param filter_key: Read only the demos listed in ``mask/<filter_key>`` (e.g. ``"train"``)
    :return: The dataset (not yet checked against an env: see ``validate_dataset``)
    """
    paths = [path_or_paths] if isinstance(path_or_paths, str | os.PathLike) else list(path_or_paths)
    if not paths:
        raise DemoDataError("no demonstration file given")
    loaded = [_load_one(Path(path), filter_key) for path in paths]
    any_models = any(has_models for _, has_models in loaded)
    return DemoDataset(
        episodes=[episode for dataset, _ in loaded for episode in dataset.episodes],
        env_args=loaded[0][0].env_args,
        model_files=[name for dataset, _ in loaded for name in dataset.model_files] if any_models else None,
    )


def _check_finite(value: np.ndarray, what: str) -> None:
    if np.issubdtype(value.dtype, np.floating) and not np.all(np.isfinite(value)):
        bad = np.argwhere(~np.isfinite(value))[0]
        raise DemoDataError(f"{what}: NaN or inf at index {tuple(int(i) for i in bad)}, expected finite values")


def rescale_actions(
    dataset: DemoDataset, action_range: tuple[Any, Any], low: Any = -1.0, high: Any = 1.0, source: str = "<memory>"
) -> DemoDataset:
    """
    Map a dataset's actions linearly from ``action_range`` onto ``[low, high]`` (nothing is clipped: an action
    outside ``action_range`` stays outside, and ``validate_dataset`` reports it).

    :param dataset: The dataset
    :param action_range: ``(low, high)`` of the dataset's actions, scalars or one value per action dimension
    :param low: Lower bound of the target range (the env's action space; -1 by default)
    :param high: Upper bound of the target range (1 by default)
    :param source: Name of the source used in the error messages
    :return: A new dataset with the rescaled actions (and ``action_bounds`` the target range)
    """
    src_low, src_high = (np.asarray(bound, dtype=np.float64) for bound in action_range)
    if np.any(src_high <= src_low):
        raise DemoDataError(f"{source}: action_range {action_range} must have high > low in every dimension")
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    episodes = []
    for episode in dataset.episodes:
        unit = (np.asarray(episode.actions, dtype=np.float64) - src_low) / (src_high - src_low)
        episodes.append(replace(episode, actions=(low + unit * (high - low)).astype(np.float32)))
    shape = np.broadcast_shapes(src_low.shape, low.shape, high.shape)
    bounds = (np.broadcast_to(low, shape).copy(), np.broadcast_to(high, shape).copy())
    return replace(dataset, episodes=episodes, action_bounds=bounds)


def _fit_observation(value: np.ndarray, space: spaces.Box, what: str) -> np.ndarray:
    expected = space.shape
    found = value.shape[1:]
    if found != expected:
        transposed = (found[2], found[0], found[1]) if len(found) == 3 else None
        if is_image_space(space) and transposed == expected:
            value = np.transpose(value, (0, 3, 1, 2))
        else:
            raise DemoDataError(f"{what}: shape mismatch, expected {expected} (the env's space), found {found}")
    if np.issubdtype(space.dtype, np.integer) and not np.issubdtype(value.dtype, np.integer):
        raise DemoDataError(f"{what}: dtype {value.dtype} cannot be stored as the env's {space.dtype}")
    _check_finite(value, what)
    return np.ascontiguousarray(value, dtype=space.dtype)


def _rename(
    observations: dict[str, np.ndarray], env_keys: list[str], key_map: dict[str, str | None], where: str
) -> dict[str, np.ndarray]:
    renamed = {}
    for key, value in observations.items():
        env_key = key_map.get(key, key)
        if env_key is None:
            continue
        if env_key not in env_keys:
            raise DemoDataError(
                f"{where}: observation key {key!r} is not in the env's observation space (available: {env_keys}); "
                f"rename it with key_map={{{key!r}: '<env key>'}} or drop it with key_map={{{key!r}: None}}"
            )
        renamed[env_key] = value
    missing = [key for key in env_keys if key not in renamed]
    if missing:
        raise DemoDataError(
            f"{where}: the env's observation keys {missing} are missing (dataset keys: {sorted(observations)})"
        )
    return renamed


def validate_dataset(
    dataset: DemoDataset,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    key_map: dict[str, str | None] | None = None,
    source: str = "<memory>",
) -> DemoDataset:
    """
    Check a dataset against an env's spaces and return it in the env's format.

    Observation keys are renamed with ``key_map`` (dataset key -> env key, ``None`` drops the key); channel-last
    images are transposed when the space is the channel-first version (as SB3's ``VecTransposeImage`` does);
    observations are cast to the space's dtype. Within an episode ``next_observations[t]`` must equal
    ``observations[t + 1]`` (the buffers store next observations by index).

    :param dataset: The dataset
    :param observation_space: The env's ``Box`` or ``Dict`` observation space
    :param action_space: The env's ``Box`` action space (actions must be inside it)
    :param key_map: Renames (or drops) observation keys of the dataset
    :param source: Name of the source (file) used in the error messages
    :return: A new dataset whose observations match ``observation_space``
    :raises DemoDataError: On any problem, naming the source, the episode and the problem
    """
    if not isinstance(action_space, spaces.Box):
        raise DemoDataError(f"{source}: demonstrations need a Box action space, the env has {action_space}")
    if dataset.num_episodes == 0 or len(dataset) == 0:
        raise DemoDataError(f"{source}: empty dataset (no transitions)")
    obs_spaces = dict(observation_space.spaces) if isinstance(observation_space, spaces.Dict) else {BOX_KEY: observation_space}
    env_keys = list(obs_spaces)
    act_dim = int(np.prod(action_space.shape))
    episodes = []
    for k, episode in enumerate(dataset.episodes):
        where = f"{source}: episode {k}"
        length = len(episode)
        if length == 0:
            raise DemoDataError(f"{where}: empty episode, expected at least one step")
        for name, value in (("rewards", episode.rewards), ("dones", episode.dones)):
            if np.shape(value) != (length,):
                raise DemoDataError(f"{where}: {name} has shape {np.shape(value)}, expected ({length},)")
        if episode.actions.ndim != 2 or episode.actions.shape[1] != act_dim:
            raise DemoDataError(
                f"{where}: action dimension mismatch, expected {act_dim} (the env's), found {episode.actions.shape[1:]}"
            )
        _check_finite(episode.actions, f"{where}: actions")
        _check_finite(np.asarray(episode.rewards, dtype=np.float64), f"{where}: rewards")
        outside = (episode.actions < action_space.low - 1e-6) | (episode.actions > action_space.high + 1e-6)
        if outside.any():
            t, i = np.argwhere(outside)[0]
            span = (
                float(min(np.min(e.actions) for e in dataset.episodes if len(e))),
                float(max(np.max(e.actions) for e in dataset.episodes if len(e))),
            )
            declared = ""
            if dataset.action_bounds is not None:
                declared = f"; the dataset declares its actions in [{dataset.action_bounds[0]}, {dataset.action_bounds[1]}]"
            raise DemoDataError(
                f"{where}: actions outside the action space of the env, actions[{t}][{i}] = {episode.actions[t, i]} not in "
                f"[{action_space.low[i]}, {action_space.high[i]}] (the dataset's actions span [{span[0]:.4g}, "
                f"{span[1]:.4g}]{declared}). Nothing is clipped: if the actions are in other units, rescale them "
                f"linearly with load_demos(source, action_range=(low, high)) (or rescale_actions)"
            )
        fitted = []
        for group, observations in (("obs", episode.observations), ("next_obs", episode.next_observations)):
            renamed = _rename(observations, env_keys, key_map or {}, f"{where}: {group}")
            fitted.append(
                {key: _fit_observation(renamed[key], obs_spaces[key], f"{where}: {group}/{key}") for key in env_keys}
            )
        observations, next_observations = fitted
        for key in env_keys:
            if len(observations[key]) != length or len(next_observations[key]) != length:
                raise DemoDataError(f"{where}: obs/{key} or next_obs/{key} does not have {length} steps")
            if not np.allclose(next_observations[key][:-1], observations[key][1:], rtol=1e-5, atol=1e-6):
                raise DemoDataError(f"{where}: next_obs/{key}[t] differs from obs/{key}[t + 1] inside the episode")
        episodes.append(
            replace(
                episode,
                observations=observations,
                next_observations=next_observations,
                actions=episode.actions.astype(np.float32),
                rewards=np.asarray(episode.rewards, dtype=np.float32),
                dones=np.asarray(episode.dones, dtype=bool),
            )
        )
    return replace(dataset, episodes=episodes)
