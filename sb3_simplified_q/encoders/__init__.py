"""
Pretrained image encoders that ship with the package, each a checkpoint of ``save_encoder`` (``<name>.pt``) and its
manifest (``<name>.json``: the command that made it, the demos' seed and checksum, the encoder's configuration and the
checkpoint's SHA-256). A policy names one as ``encoder_checkpoint="shipped:<name>"``, which saved models keep as it is,
so a model trained on one machine loads on another. ``make encoder`` makes them again.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Prefix of the name of a shipped encoder in ``encoder_checkpoint``
SHIPPED_PREFIX = "shipped:"
#: The folder of the shipped encoders
DIRECTORY = Path(__file__).resolve().parent
#: The HILP encoder of the grasping env's wrist images (``VacuumGrasp-v0``), which the image main job uses
VACUUM_GRASP = "hilp_vacuum_grasp"


def shipped_encoders() -> list[str]:
    """:return: The names of the shipped encoders (those with a checkpoint and a manifest)"""
    return sorted(path.stem for path in DIRECTORY.glob("*.pt") if path.with_suffix(".json").exists())


def shipped_encoder_path(name: str) -> Path:
    """
    :param name: A shipped encoder's name, with or without ``SHIPPED_PREFIX``
    :return: Its checkpoint file
    :raises FileNotFoundError: Naming the encoders there are, and how to make them
    """
    name = name.removeprefix(SHIPPED_PREFIX)
    path = DIRECTORY / f"{name}.pt"
    if not path.exists() or not path.with_suffix(".json").exists():
        raise FileNotFoundError(
            f"No shipped encoder {name!r} (checkpoint and manifest in {DIRECTORY.name}/): the package has "
            f"{shipped_encoders() or 'none'}; `make encoder` makes {VACUUM_GRASP!r}"
        )
    return path


def resolve_encoder_checkpoint(checkpoint: str | os.PathLike) -> Path:
    """
    :param checkpoint: A checkpoint file, or ``"shipped:<name>"``
    :return: The checkpoint file
    """
    if isinstance(checkpoint, str) and checkpoint.startswith(SHIPPED_PREFIX):
        return shipped_encoder_path(checkpoint)
    return Path(checkpoint)
