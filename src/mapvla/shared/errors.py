"""The errors a user's mistake raises, so that the command line can answer them in one line.

:class:`UserError` is the root: the CLI catches it, prints ``error: <message>`` and exits with code 2,
before any work starts where the check allows. Everything else that escapes is a bug and keeps its
traceback. Library errors that describe bad input (a dataset, a library, a checkpoint, a protocol)
derive from :class:`InputError` and still derive from ``ValueError``, as they did before.
"""

from __future__ import annotations

__all__ = ["UserError", "InputError"]


class UserError(Exception):
    """A mistake in what the user asked for or handed in; its message names the file, field or value."""


class InputError(UserError, ValueError):
    """Bad input data or settings (a ``ValueError`` too, for callers that catch that)."""
