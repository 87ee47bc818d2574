"""Errors raised by the frontend for bad input (CLIs turn them into a one-line message and exit code 2)."""

from __future__ import annotations


class FrontendError(ValueError):
    """Bad input to a frontend function: the message says what is wrong and what to do."""


class FrontendConfigError(FrontendError):
    """An invalid frontend configuration value."""
