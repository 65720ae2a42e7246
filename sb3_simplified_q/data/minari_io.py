"""Minari datasets in and out, through Farama's ``minari`` (HDF5 backend): ``pip install "sb3-simplified-q[minari]"``.

Mapping between a Minari episode and an ``Episode`` (checked both ways):

============================  ====================================================================================
Minari                        ``Episode``
============================  ====================================================================================
``observations`` (T + 1)      ``observations`` = the first T, ``next_observations`` = the last T; a ``Dict``
                              space keeps its keys, a ``Box`` space is the key ``"obs"``
``actions`` (T)               ``actions`` (the env's units; ``load_demos(action_range=...)`` rescales)
``rewards`` (T)               ``rewards``
``terminations`` (T)          ``dones`` (true terminations; ``truncations`` mark the other ends)
``infos["is_success"][-1]``   ``success`` (``False`` when the dataset did not record infos)
other numeric ``infos``       ``info``: their value at the last step
``env_spec``                  ``env_args``: ``env_name`` and ``env_kwargs``
============================  ====================================================================================

A dataset recorded by Minari's own ``DataCollector`` (``record_infos=True`` to keep the success flags) loads as it is.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_simplified_q.data.datasets import BOX_KEY, GYM_ENV_TYPE, DemoDataError, DemoDataset, Episode, validate_dataset

#: Info key of the success flag (Gymnasium's and SB3's convention)
SUCCESS_KEY = "is_success"


def import_minari() -> Any:
    """Import ``minari``, or say how to install it."""
    try:
        import minari
    except ImportError as error:
        raise ImportError('Minari datasets need the minari extra: pip install "sb3-simplified-q[minari]"') from error
    return minari


def minari_store_path(dataset_id: str) -> Path:
    """The folder of ``dataset_id`` in Minari's local store (``MINARI_DATASETS_PATH``, else ``~/.minari/datasets``)."""
    import_minari()
    from minari.storage.datasets_root_dir import get_dataset_path

    return Path(get_dataset_path(dataset_id))


def _data_path(where: str) -> tuple[Path, str]:
    """The ``data`` folder of a Minari dataset given by its id or its folder, and the name errors give it."""
    folder = Path(where)
    if folder.is_dir():
        for candidate in (folder / "data", folder):
            if (candidate / "metadata.json").is_file():
                return candidate, str(folder)
        raise DemoDataError(
            f"{folder}: not a Minari dataset folder (expected data/metadata.json in it) nor a robomimic HDF5 file"
        )
    name = f"minari:{where}"
    data_path = minari_store_path(where) / "data"
    if not (data_path / "metadata.json").is_file():
        minari = import_minari()
        local = sorted(minari.list_local_datasets())
        raise DemoDataError(
            f"{name}: no dataset {where!r} in Minari's local store {minari_store_path('')} (MINARI_DATASETS_PATH); "
            f"local datasets: {local}"
        )
    return data_path, name


def _as_arrays(observations: Any, n: int, where: str) -> dict[str, np.ndarray]:
    values = observations if isinstance(observations, dict) else {BOX_KEY: observations}
    arrays = {}
    for key, value in values.items():
        if isinstance(value, dict | tuple | list):
            raise DemoDataError(f"{where}: observations/{key} is nested; expected a Box or a Dict of Box observations")
        array = np.asarray(value)
        if len(array) != n:
            raise DemoDataError(
                f"{where}: observations/{key} has {len(array)} entries, expected {n} (T + 1: Minari keeps the final one)"
            )
        arrays[key] = array
    return arrays


def _episode_from_minari(episode: Any, where: str) -> Episode:
    length = len(episode.rewards)
    observations = _as_arrays(episode.observations, length + 1, where)
    infos = episode.infos or {}
    success_flags = np.asarray(infos.get(SUCCESS_KEY, [False]), dtype=bool).reshape(-1)
    info = {}
    for key, value in infos.items():
        array = np.asarray(value)
        if key != SUCCESS_KEY and array.ndim == 1 and len(array) == length + 1 and array.dtype.kind in "biuf":
            info[key] = array[-1].item()
    actions = np.asarray(episode.actions)
    return Episode(
        observations={key: value[:-1] for key, value in observations.items()},
        next_observations={key: value[1:] for key, value in observations.items()},
        actions=actions.reshape(len(actions), -1) if actions.ndim != 2 else actions,
        rewards=np.asarray(episode.rewards, dtype=np.float64),
        dones=np.asarray(episode.terminations, dtype=bool),
        success=bool(success_flags[-1]) if len(success_flags) else False,
        info=info,
    )


def load_minari(where: str) -> DemoDataset:
    """
    Read a Minari dataset with ``minari``: a dataset id of the local store or a dataset folder.

    :param where: Dataset id (e.g. ``"vacuum_grasp/scripted-v0"``) or folder
    :return: The dataset (check it with ``validate_dataset`` or through ``load_demos(..., env=env)``)
    """
    minari = import_minari()
    data_path, name = _data_path(where)
    try:
        dataset = minari.MinariDataset(data_path)
        raw_episodes = list(dataset.iterate_episodes())
    except DemoDataError:
        raise
    except KeyError as error:
        raise DemoDataError(
            f"{name}: cannot read the Minari dataset: an episode lacks the key {error} of the dataset's declared "
            f"observation space"
        ) from error
    except Exception as error:  # the library's own errors (corrupt file, unknown space...)
        raise DemoDataError(f"{name}: cannot read the Minari dataset: {error}") from error
    if not raw_episodes:
        raise DemoDataError(f"{name}: the Minari dataset has no episodes, expected at least one")
    episodes = [_episode_from_minari(episode, f"{name}: episode {k}") for k, episode in enumerate(raw_episodes)]
    env_args: dict[str, Any] = {}
    env_spec = dataset.spec.env_spec
    if env_spec is not None:
        env_args = {"env_name": env_spec.id, "type": GYM_ENV_TYPE, "env_kwargs": dict(env_spec.kwargs or {})}
    action_space = dataset.action_space
    bounds = (action_space.low, action_space.high) if isinstance(action_space, spaces.Box) else None
    return DemoDataset(episodes=episodes, env_args=env_args, action_bounds=bounds)


def _env_spec(env_args: dict[str, Any]) -> gym.envs.registration.EnvSpec | None:
    env_name = env_args.get("env_name")
    if env_name is None or env_name not in gym.registry:
        return None
    spec = gym.spec(env_name)
    return dataclasses.replace(spec, kwargs={**spec.kwargs, **env_args.get("env_kwargs", {})})


def write_minari(
    dataset: DemoDataset,
    dataset_id: str,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
    overwrite: bool = False,
    description: str | None = None,
) -> Path:
    """
    Write a dataset to Minari's local store with ``minari.create_dataset_from_buffers`` (HDF5 backend).

    The env comes from ``dataset.env_args`` (``env_name`` and ``env_kwargs``, stored as the dataset's env spec so that
    ``recover_environment()`` works); its spaces are the dataset's spaces unless given. Episodes are checked against
    the spaces first; a failed write leaves no dataset behind.

    :param dataset: The episodes
    :param dataset_id: Minari dataset id, ``(namespace/)name-v<version>``
    :param observation_space: Observation space (default: the env's)
    :param action_space: Action space (default: the env's)
    :param overwrite: Replace a dataset of that id (else it is an error)
    :param description: The dataset's description
    :return: The dataset's folder
    """
    minari = import_minari()
    from minari.data_collector import EpisodeBuffer

    env_spec = _env_spec(dataset.env_args)
    if observation_space is None or action_space is None:
        if env_spec is None:
            raise DemoDataError(
                f"{dataset_id}: the dataset's env {dataset.env_args.get('env_name')!r} is not registered; "
                "pass observation_space and action_space"
            )
        env = gym.make(env_spec)
        observation_space = observation_space or env.observation_space
        action_space = action_space or env.action_space
        env.close()
    dataset = validate_dataset(dataset, observation_space, action_space, source=dataset_id)
    folder = minari_store_path(dataset_id)
    if folder.exists():
        if not overwrite:
            raise DemoDataError(f"{dataset_id}: Minari's local store already has it at {folder}; pass overwrite=True")
        shutil.rmtree(folder)
    is_dict = isinstance(observation_space, spaces.Dict)
    buffers = []
    for k, episode in enumerate(dataset.episodes):
        frames = {
            key: np.concatenate([episode.observations[key], episode.next_observations[key][-1:]])
            for key in episode.observations
        }
        truncations = np.zeros(len(episode), dtype=bool)
        truncations[-1] = not episode.dones[-1]
        flags = np.zeros(len(episode) + 1, dtype=bool)
        flags[-1] = episode.success
        infos: dict[str, Any] = {SUCCESS_KEY: flags}
        for key, value in episode.info.items():
            if isinstance(value, bool | int | float) and key != SUCCESS_KEY:
                column = np.zeros(len(episode) + 1, dtype=np.asarray(value).dtype)
                column[-1] = value
                infos[key] = column
        buffers.append(
            EpisodeBuffer(
                id=k,
                observations=frames if is_dict else frames[BOX_KEY],
                actions=episode.actions,
                rewards=np.asarray(episode.rewards, dtype=np.float64),
                terminations=episode.dones.copy(),
                truncations=truncations,
                infos=infos,
            )
        )
    try:
        minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            env=env_spec,
            eval_env=env_spec,
            observation_space=observation_space,
            action_space=action_space,
            algorithm_name="sb3-simplified-q export",
            author="sb3-simplified-q",
            author_email="n/a",
            code_permalink="n/a",
            description=description or f"Exported by sb3-simplified-q from {dataset.env_args.get('env_name', 'an env')}",
            data_format="hdf5",
        )
    except BaseException:
        if folder.exists():
            shutil.rmtree(folder)
        raise
    return folder
