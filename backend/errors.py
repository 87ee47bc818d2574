"""The backend's error type: bad input that a caller can fix."""

from __future__ import annotations


class BackendError(ValueError):
    """Bad input to the backend (shapes, ids, options); the message says what is wrong and what to do."""
