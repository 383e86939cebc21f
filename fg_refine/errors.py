"""The one exception family of fg_refine.

Every public entry point validates its input and raises :class:`FgRefineError` (a ``ValueError``)
with a message that names the argument, the offending value and what to pass instead.
"""

from __future__ import annotations

__all__ = ["FgRefineError"]


class FgRefineError(ValueError):
    """Bad input to fg_refine: the message names the argument and the offending value."""
