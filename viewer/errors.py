"""The viewer's error type: bad input that the user (or a caller) can fix."""

from __future__ import annotations


class ViewerError(ValueError):
    """Bad input to the viewer (shapes, files, options); the message says what is wrong and what to do."""
