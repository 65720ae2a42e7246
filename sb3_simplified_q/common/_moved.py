"""Old import paths of modules that moved to another package: each stays importable for one release, with a warning."""

from __future__ import annotations

import importlib
import sys
import warnings


def alias_moved_module(old_name: str, new_name: str) -> None:
    """
    Make the module ``old_name`` the module ``new_name`` (the same object, so pickles, ``isinstance`` checks and
    monkeypatches see one module) and warn that the old path goes in the next release.

    :param old_name: The module being imported (its ``__name__``)
    :param new_name: Where it lives now
    """
    warnings.warn(
        f"{old_name} moved to {new_name}; the old import path will be removed in the next release",
        DeprecationWarning,
        stacklevel=3,
    )
    sys.modules[old_name] = importlib.import_module(new_name)
