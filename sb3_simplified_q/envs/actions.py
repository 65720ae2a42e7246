"""Checks on the commands sent to the package's envs: a real-robot wrapper must never forward a malformed one."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces


def validate_action(action: Any, action_space: spaces.Box, env_name: str) -> np.ndarray:
    """
    Check an action before it reaches the simulation: numeric, of the action space's shape and finite.

    :param action: The action passed to ``step``
    :param action_space: The env's action space
    :param env_name: Name of the env in the error messages
    :return: The action as a float64 array (not clipped)
    :raises ValueError: naming the problem (wrong shape, not numeric, NaN or infinite entries)
    """
    try:
        array = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{env_name}.step: the action is not an array of numbers ({error}): {action!r}") from None
    if array.shape != action_space.shape:
        raise ValueError(f"{env_name}.step: the action has shape {array.shape}, the action space expects {action_space.shape}")
    bad = ~np.isfinite(array)
    if bad.any():
        raise ValueError(
            f"{env_name}.step: the action has non-finite entries (NaN or inf) at indices {np.flatnonzero(bad).tolist()}: "
            f"{array.tolist()}; the command was not applied"
        )
    return array
