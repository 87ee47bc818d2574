"""The output folder: created (or a fresh timestamped one) and checked for writing before anything starts."""

from __future__ import annotations

import os
import tempfile
from datetime import datetime
from pathlib import Path


class OutputError(ValueError):
    """The output folder cannot be created or written."""


def prepare_out_dir(out: str | None, *, base: str | Path = "online3r-runs") -> Path:
    """Create (or reuse, if empty) the output folder and check it is writable; a fresh timestamped folder under
    ``base`` when ``out`` is None. Raises :class:`OutputError` with what to do."""
    if out is None:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        path = Path(base) / stamp
        n = 1
        while path.exists():
            path = Path(base) / f"{stamp}-{n}"
            n += 1
    else:
        path = Path(out)
    if path.exists() and not path.is_dir():
        raise OutputError(f"--out {path} exists and is not a folder; pass a folder path")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"cannot write to the output folder {path}: {exc.strerror or exc}; pass a writable "
                          "--out") from exc
    return path
