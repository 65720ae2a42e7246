"""Deprecated: moved to ``sb3_simplified_q.data.datasets`` (this alias will be removed in the next release)."""

from sb3_simplified_q.common._moved import alias_moved_module

alias_moved_module(__name__, "sb3_simplified_q.data.datasets")
