"""Demo files generated on first use: a config names a file, the scripted demonstrator fills it once."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from typing import Any

import gymnasium as gym

#: Keyword arguments that do not change what the demos contain
IGNORED_ENV_KWARGS = ("render_mode",)


def _effective_env(env_id: str, env_kwargs: dict[str, Any] | None) -> tuple[str, dict[str, Any]]:
    """The entry point of a registered env and the keyword arguments it is built with (registration + ``env_kwargs``)."""
    spec = gym.spec(env_id)
    kwargs = {**spec.kwargs, **(env_kwargs or {})}
    return str(spec.entry_point), {key: value for key, value in kwargs.items() if key not in IGNORED_ENV_KWARGS}


def _stored_env_args(path: str) -> dict[str, Any]:
    import h5py

    with h5py.File(path, "r") as file:
        if "data" not in file:
            raise ValueError(f"{path}: not a robomimic-format demo file (no 'data' group)")
        attrs = file["data"].attrs
        return json.loads(attrs["env_args"]) if "env_args" in attrs else {}


def _check_cached(path: str, env_id: str, env_kwargs: dict[str, Any] | None) -> None:
    """Raise if an existing demo file was recorded on another env or with other env keyword arguments."""
    env_args = _stored_env_args(path)
    stored_id = env_args.get("env_name")
    if stored_id not in gym.envs.registry:
        return  # recorded elsewhere (e.g. robomimic's own datasets): the replay buffer validates it against the spaces
    stored = _effective_env(stored_id, env_args.get("env_kwargs"))
    wanted = _effective_env(env_id, env_kwargs)
    if _normalised(stored) != _normalised(wanted):
        raise ValueError(
            f"{path} holds demos of {stored_id} with {env_args.get('env_kwargs') or {}}, but this run uses {env_id} "
            f"with {env_kwargs or {}}: name another demo file for this env (the `demos` key) or delete this one"
        )


def _normalised(env: tuple[str, dict[str, Any]]) -> str:
    """A comparable form of (entry point, kwargs): JSON turns tuples into lists as the HDF5 attribute does."""
    return json.dumps(env, sort_keys=True, default=str)


@contextlib.contextmanager
def _directory_lock(directory: str) -> Iterator[None]:
    """An exclusive lock on a directory, so that parallel runs generate a missing file once (POSIX only)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows: no lock, the atomic write still keeps the file whole
        yield
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def ensure_demos(
    path: str | os.PathLike,
    env_id: str,
    env_kwargs: dict[str, Any] | None = None,
    n: int = 50,
    seed: int = 0,
    quality: str = "ph",
    verbose: int = 1,
) -> str:
    """
    Make sure a demo file exists: record ``n`` successful episodes of the scripted demonstrator of ``env_id`` into
    ``path`` (robomimic HDF5, written atomically) when it is missing, else reuse it.

    An existing file recorded on a registered env must match ``env_id`` and ``env_kwargs`` (registration keyword
    arguments included, ``render_mode`` ignored), so image demos are never used for the state mode by mistake.
    Parallel runs (e.g. a sweep) that need the same missing file generate it once. A source in another format
    (``"minari:..."``, a dataset folder: see ``sb3_simplified_q.data.sources``) is returned as it is, never recorded;
    it is checked against the env when it is loaded.

    :param path: The demo file
    :param env_id: Registered env id with a scripted demonstrator
    :param env_kwargs: Keyword arguments of ``gym.make``
    :param n: Number of successful episodes to record
    :param seed: Seed of the first attempt
    :param quality: Demonstrator quality, ``"ph"`` or ``"mh"``
    :param verbose: Print what was done
    :return: The path, as a string
    """
    from sb3_simplified_q.data.sources import source_format
    from sb3_simplified_q.envs.demonstrators import collect_demos

    path = os.fspath(path)
    if source_format(path)[0] != "hdf5":
        return path
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    with _directory_lock(directory):
        if not os.path.exists(path):
            _, stats = collect_demos(env_id, n, out=path, env_kwargs=env_kwargs, quality=quality, seed=seed)
            if verbose:
                print(f"Recorded {stats['kept']} demos of {env_id} in {stats['attempts']} attempts into {path}")
            return path
    _check_cached(path, env_id, env_kwargs)
    if verbose:
        print(f"Using the demos in {path}")
    return path
