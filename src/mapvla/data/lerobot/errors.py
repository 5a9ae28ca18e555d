"""The one error the dataset code raises for input it cannot read or write as asked."""

from __future__ import annotations

from mapvla.shared.errors import InputError

__all__ = ["DatasetError"]


class DatasetError(InputError):
    """A dataset that cannot be read or written as asked; the message names the file, field or episode.

    An :class:`~mapvla.shared.errors.InputError` (so the command line answers it in one line) and, as
    before, a ``ValueError``.
    """
