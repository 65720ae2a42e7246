"""Demo sources: what ``demos=``, the scripts' ``--demos`` and ``load_demos`` accept, resolved to a ``DemoDataset``.

A source is one of:

- a robomimic-format HDF5 file (``data/demo_<k>`` groups, see ``sb3_simplified_q.data.datasets``);
- ``"minari:<dataset_id>"``: a dataset of Minari's local store (``MINARI_DATASETS_PATH``, else ``~/.minari/datasets``),
  or ``"minari:<folder>"`` / a bare ``<folder>``: a Minari dataset folder (the one holding ``data/metadata.json``);
- a list of sources (their episodes are concatenated) or an in-memory ``DemoDataset``.

Minari is an optional extra (``pip install "sb3-simplified-q[minari]"``), imported only when a Minari source is read
or written.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_simplified_q.data.datasets import DemoDataError, DemoDataset, load_robomimic_hdf5, rescale_actions, validate_dataset

DemoSource = Any  # a path or a "minari:..." source, a list of them, or a ``DemoDataset``

#: Prefix of a Minari source (a dataset id of the local store, or a dataset folder)
MINARI_PREFIX = "minari:"


def demo_paths(demos: DemoSource) -> list[str] | None:
    """The sources of a demo source as strings (``None`` for an in-memory dataset or no demos)."""
    if demos is None or hasattr(demos, "episodes"):
        return None
    if isinstance(demos, str | os.PathLike):
        return [os.fspath(demos)]
    return [os.fspath(path) for path in demos]


def source_format(source: str | os.PathLike) -> tuple[str, str]:
    """
    The format of one source and what the format's reader takes.

    :param source: A file, ``"minari:<dataset_id or folder>"`` or a Minari dataset folder
    :return: ``("hdf5", path)`` or ``("minari", dataset id or folder)``
    """
    source = os.fspath(source)
    if source.startswith(MINARI_PREFIX):
        return "minari", source[len(MINARI_PREFIX) :]
    if os.path.isdir(source):
        return "minari", source
    return "hdf5", source


def source_exists(source: str | os.PathLike) -> bool:
    """Whether a source is there to read (a file, a folder, or a dataset id of Minari's local store)."""
    kind, where = source_format(source)
    if kind == "minari" and not os.path.isdir(where):
        from sb3_simplified_q.data.minari_io import minari_store_path

        return os.path.isdir(minari_store_path(where))
    return os.path.exists(where)


def _load_one(source: str, filter_key: str | None) -> DemoDataset:
    kind, where = source_format(source)
    if kind == "minari":
        if filter_key is not None:
            raise DemoDataError(f"{source}: filter keys are a robomimic HDF5 feature; a Minari dataset has none")
        from sb3_simplified_q.data.minari_io import load_minari

        return load_minari(where)
    return load_robomimic_hdf5(where, filter_key=filter_key)


def load_demos(
    source: DemoSource,
    env: gym.Env | None = None,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
    key_map: dict[str, str | None] | None = None,
    action_range: tuple[Any, Any] | None = None,
    filter_key: str | None = None,
) -> DemoDataset:
    """
    Read demonstrations from any supported source (see the module docstring), all or nothing.

    With an env (or its spaces) the dataset is checked against it and returned in its format (``validate_dataset``:
    observation keys, image shapes, the action dimension and range, finite values, non-empty episodes); without,
    it is returned as read and checked when it reaches a replay buffer (``add_demos``).

    :param source: The source, a list of sources or a ``DemoDataset``
    :param env: Check against this env's spaces
    :param observation_space: Check against this observation space (default: the env's)
    :param action_space: Check against this action space (default: the env's); the target of ``action_range``
    :param key_map: Renames (dataset key -> env key) or drops (-> ``None``) observation keys
    :param action_range: ``(low, high)`` of the dataset's actions when they are not in the env's units: they are
        mapped linearly onto the action space (``[-1, 1]`` without one); nothing is ever clipped
    :param filter_key: Read only the demos of this robomimic filter key (HDF5 files only)
    :return: The dataset
    :raises DemoDataError: On any problem, naming the source, the episode, the field and the expected form
    """
    if env is not None:
        observation_space = observation_space or env.observation_space
        action_space = action_space or env.action_space
    if hasattr(source, "episodes"):
        dataset, name = source, "<memory>"
    else:
        sources = demo_paths(source) or []
        if not sources:
            raise DemoDataError("no demonstration source given")
        if len(sources) == 1 and source_format(sources[0])[0] == "hdf5":
            dataset = load_robomimic_hdf5(sources[0], filter_key=filter_key)
        else:
            loaded = [_load_one(one, filter_key) for one in sources]
            dataset = _concatenate(loaded) if len(loaded) > 1 else loaded[0]
        name = ", ".join(sources)
    if action_range is not None:
        low, high = (action_space.low, action_space.high) if isinstance(action_space, spaces.Box) else (-1.0, 1.0)
        dataset = rescale_actions(dataset, action_range, low, high, source=name)
    if observation_space is not None and action_space is not None:
        dataset = validate_dataset(dataset, observation_space, action_space, key_map=key_map, source=name)
    return dataset


def _concatenate(datasets: Sequence[DemoDataset]) -> DemoDataset:
    has_models = any(dataset.model_files is not None for dataset in datasets)
    model_files = None
    if has_models:
        model_files = [
            name
            for dataset in datasets
            for name in (dataset.model_files if dataset.model_files is not None else [""] * dataset.num_episodes)
        ]
    bounds = [dataset.action_bounds for dataset in datasets if dataset.action_bounds is not None]
    action_bounds = None
    if bounds:
        action_bounds = (np.min([low for low, _ in bounds], axis=0), np.max([high for _, high in bounds], axis=0))
    return DemoDataset(
        episodes=[episode for dataset in datasets for episode in dataset.episodes],
        env_args=datasets[0].env_args,
        model_files=model_files,
        action_bounds=action_bounds,
    )
