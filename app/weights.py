"""The run's one copy of the frozen network weights (``model.shared_weights``), loaded by the app before any worker
starts and handed to the tracker, the backend and the tuner in their ``WorkerSpec`` (``weights``).

Multiprocess runs pack the weights into CPU shared memory (or one CUDA allocation, shared by CUDA IPC); before a
CPU segment is made the app checks that ``/dev/shm`` has room for it (a container's default 64 MB would kill the
workers with SIGBUS when they touch the weights), and otherwise lets each worker load its own copy, with a warning.
"""

from __future__ import annotations

import logging
import os

import torch

from app.config import RunConfig
from app.lifecycle import BadInput
from model.errors import CheckpointError
from model.run_config import resolve_device
from model.shared_weights import SharedWeights

log = logging.getLogger("online3r.app")

SHM_DIR = "/dev/shm"
SHM_MARGIN_BYTES = 512 * 2**20
"""Room left in ``/dev/shm`` beside the weights (the keyframe buffer lives there too)."""


def network_users(cfg: RunConfig, roles: list[str]) -> list[str]:
    """The roles of this machine that run the network: the tracker and the backend with the network predictor, the
    tuner always."""
    users = []
    for role in ("tracker", "backend"):
        if role in roles and cfg.model.predictor == "network":
            users.append(role)
    if "tuner" in roles:
        users.append("tuner")
    return users


def shm_free_bytes(path: str = SHM_DIR) -> int | None:
    """Bytes an unprivileged process may still write to ``path`` (None when it cannot be read)."""
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def load_shared(cfg: RunConfig, roles: list[str], *, across_processes: bool) -> SharedWeights | None:
    """The weights every network user of this run shares, or None (sharing off, fewer than two users, no
    checkpoint, or, across processes on the CPU, too little room in ``/dev/shm``). A bad checkpoint is
    :class:`~app.lifecycle.BadInput`."""
    m = cfg.model
    users = network_users(cfg, roles)
    if not m.share_weights or not m.checkpoint or len(users) < 2:
        return None
    device = torch.device(resolve_device(m.device))  # "auto" resolved on this machine
    if across_processes and device.type == "cpu":
        size = os.path.getsize(m.checkpoint)  # about the weights' size (float32 files)
        free = shm_free_bytes()
        if free is not None and free < size + SHM_MARGIN_BYTES:
            log.warning("%s has %.0f MiB free, too little to share the network's weights (%.0f MiB): the %s load "
                        "their own copies. Give it more room (docker run --shm-size=8g) to share them",
                        SHM_DIR, free / 2**20, size / 2**20, ", ".join(users))
            return None
    try:
        weights = SharedWeights.load(m.checkpoint, device=device, share=across_processes)
    except CheckpointError as exc:
        raise BadInput(str(exc)) from exc
    log.info("network weights loaded once (%.0f MiB on %s) for the %s", weights.nbytes / 2**20, device,
             ", ".join(users))
    return weights
