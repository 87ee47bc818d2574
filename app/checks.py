"""Cheap checks of user-given files before any process starts (a bad file is exit 2, never a traceback)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

from app.lifecycle import BadInput
from model.errors import PromptError
from model.prompt_io import load_prompt


def check_checkpoint(path: str | Path) -> Path:
    """Check that ``path`` is a readable checkpoint (safetensors, torch zip or legacy torch pickle).

    The network itself is loaded by the tracker, which reports a checkpoint that does not fit the model as bad
    input too; this check catches missing, empty and non-checkpoint files at once.
    """
    p = Path(path)
    if not p.exists():
        raise BadInput(f"checkpoint {p} does not exist; pass --checkpoint FILE (a MASt3R .pth or .safetensors)")
    if not p.is_file():
        raise BadInput(f"checkpoint {p} is not a file")
    try:
        with open(p, "rb") as f:
            head = f.read(16)
            if len(head) < 8:
                raise BadInput(f"checkpoint {p} is empty or truncated ({len(head)} bytes)")
            if head[:4] == b"PK\x03\x04" or head[:1] == b"\x80":
                return p  # torch zip archive / legacy pickle
            (n,) = struct.unpack("<Q", head[:8])
            if 2 <= n <= 100_000_000 and head[8:9] == b"{":
                f.seek(8)
                json.loads(f.read(n))
                return p
    except OSError as exc:
        raise BadInput(f"checkpoint {p} cannot be read: {exc.strerror or exc}") from exc
    except (ValueError, UnicodeDecodeError) as exc:
        raise BadInput(f"checkpoint {p} has a corrupt safetensors header ({exc})") from exc
    raise BadInput(f"checkpoint {p} is not a torch or safetensors checkpoint; pass a MASt3R checkpoint file")


def check_file(path: str | Path, *, what: str) -> Path:
    """``path`` must be an existing readable file."""
    p = Path(path)
    if not p.is_file():
        raise BadInput(f"{what} {p} does not exist; pass an existing file")
    return p


def check_prompt_file(path: str | Path) -> Path:
    """``path`` must be a prompt file (``prompt.safetensors`` of an earlier run: one finite ``[layers, tokens,
    dim]`` tensor named ``prompt``). Checked whether or not the run's predictor uses a prompt; the workers check
    its shape against the network when they load it."""
    p = check_file(path, what="--prompt file")
    try:
        load_prompt(p)
    except PromptError as exc:
        raise BadInput(f"--prompt {p} is not a prompt file ({exc}); pass the prompt.safetensors an earlier run "
                       "wrote") from None
    return p
