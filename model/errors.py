"""Errors raised by the model package.

Every error a user can cause (a bad checkpoint file, an image of the wrong shape, a prompt of the wrong size)
is a :class:`ModelError`; command-line tools turn it into a one-line message and exit code 2.
"""

from __future__ import annotations


class ModelError(Exception):
    """Base class of the model package's user-facing errors."""


class CheckpointError(ModelError):
    """A checkpoint file is missing, unreadable, truncated, or does not match the network."""


class ModelInputError(ModelError, ValueError):
    """An input tensor (image, prompt, cached features) has the wrong shape, dtype or device."""


class PromptError(ModelInputError):
    """A visual prompt, a prompt version or a prompt file is unusable (shape, values, version number, file)."""


class ConfigError(ModelError, ValueError):
    """A network configuration is inconsistent (e.g. a width not divisible by the number of heads)."""
