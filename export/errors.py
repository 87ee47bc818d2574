"""The export's one error type."""


class ExportError(ValueError):
    """Bad input for an export (not a run folder, no keyframes, a missing input or package); the CLI prints the
    message and exits with code 2."""
