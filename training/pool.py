"""A precomputed pool of training pairs on disk (numpy memory maps), written resumably and read at random.

Layout of a pool folder::

    meta.json        {"format": "online3r-pair-pool", "version": 1, "capacity": N, "count": n, "seed": s,
                      "pairs": {...PairConfig}, "synth": {...SynthSource}}
    rgb.npy          [N, 2, H, W, 3] uint8
    depth.npy        [N, 2, H, W]    float32, metres
    pose.npy         [N, 4, 4]       float32, T_c1_c2
    difficulty.npy   [N]             float32 in [0, 1]

Only the first ``count`` entries are valid; ``count`` is rewritten after every chunk, so generation stopped at
any point resumes where it ended (chunk ``c`` of pairs always comes from the scene and path seeded by
``seed * 1000003 + c``). Pools of the first demo network (``synth: null``, pairs of the since-removed box-room
renderer) are refused with a message.
"""

from __future__ import annotations

import json
import multiprocessing as mp
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from training.pairs import PairConfig
from training.synth_pairs import SynthSource, render_synth_chunk

FORMAT = "online3r-pair-pool"
VERSION = 1
CHUNK = 64
"""Pairs generated per sampler seed (and between two updates of ``count``)."""


class PoolError(ValueError):
    """A pool folder is missing, incomplete or inconsistent."""


def _meta_path(folder: Path) -> Path:
    return folder / "meta.json"


def read_meta(folder: str | Path) -> dict:
    """The pool's ``meta.json`` (raises :class:`PoolError` when it is missing or not a pool)."""
    path = _meta_path(Path(folder))
    if not path.is_file():
        raise PoolError(f"{folder} is not a pair pool (no meta.json); make one with `online3r-train-demo pool`")
    meta = json.loads(path.read_text())
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise PoolError(f"{path} is not an online3r pair pool of version {VERSION}")
    return meta


def _render_chunk(args: tuple[SynthSource, PairConfig, int, int, int]) -> dict[str, np.ndarray]:
    """Render pairs ``[start, stop)`` of a pool (chunk ``start // CHUNK`` from its own scene and camera path)."""
    source, pairs, seed, start, stop = args
    return render_synth_chunk(source, pairs, seed=seed * 1_000_003 + start // CHUNK, n=stop - start)


def generate_pool(folder: str | Path, *, capacity: int, pairs: PairConfig, seed: int, synth: SynthSource,
                  progress: bool = False, workers: int = 1) -> int:
    """Fill ``folder`` up to ``capacity`` pairs, resuming an existing pool with the same settings.

    Pairs are frames of ``synth`` camera paths (``synth``: families and largest frame gap).

    ``workers > 1`` renders chunks in that many processes (the result is identical to one process). Returns the
    number of valid pairs. Raises :class:`PoolError` if the folder holds a pool made with other settings.
    """
    if capacity <= 0 or workers <= 0:
        raise PoolError(f"capacity and workers must be positive, got {capacity} and {workers}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    h, w = pairs.height, pairs.width
    meta = {"format": FORMAT, "version": VERSION, "capacity": int(capacity), "count": 0, "seed": int(seed),
            "pairs": asdict(pairs), "synth": asdict(synth)}
    if _meta_path(folder).is_file():
        old = read_meta(folder)
        old = {**old, "pairs": asdict(PairConfig.from_meta(old.get("pairs", {})))}
        same = all(json.dumps(old.get(k)) == json.dumps(meta[k])
                   for k in ("capacity", "seed", "pairs", "synth"))
        if not same:
            raise PoolError(f"{folder} holds a pool made with other settings; use a new folder")
        meta["count"] = int(old["count"])
        mode = "r+"
    else:
        mode = "w+"
    shapes = {"rgb": ((capacity, 2, h, w, 3), np.uint8), "depth": ((capacity, 2, h, w), np.float32),
              "pose": ((capacity, 4, 4), np.float32), "difficulty": ((capacity,), np.float32)}
    arrays = {name: np.lib.format.open_memmap(folder / f"{name}.npy", mode=mode, dtype=dt, shape=shape)
              for name, (shape, dt) in shapes.items()}
    start = meta["count"] - meta["count"] % CHUNK
    bar = None
    if progress:
        bar = tqdm(total=capacity, initial=start, desc="pool", unit="pair")
    jobs = [(synth, pairs, seed, c, min(c + CHUNK, capacity)) for c in range(start, capacity, CHUNK)]
    if workers > 1:
        ctx = mp.get_context("spawn")
        executor = ctx.Pool(workers, initializer=torch.set_num_threads, initargs=(1,))
        results = executor.imap(_render_chunk, jobs)  # in order, so count only ever covers finished chunks
    else:
        executor = None
        results = map(_render_chunk, jobs)
    try:
        for (_, _, _, chunk_start, stop), chunk in zip(jobs, results, strict=True):
            for name, a in arrays.items():
                a[chunk_start:stop] = chunk[name]
                a.flush()
            meta["count"] = stop
            tmp = folder / "meta.json.tmp"
            tmp.write_text(json.dumps(meta, indent=1))
            tmp.replace(_meta_path(folder))
            if bar is not None:
                bar.update(stop - chunk_start)
    finally:
        if executor is not None:
            executor.terminate()
    if bar is not None:
        bar.close()
    return int(meta["count"])


class PairPool:
    """Random access to the valid pairs of a pool folder (memory-mapped, read-only)."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.meta = read_meta(self.folder)
        if not self.meta.get("synth"):
            raise PoolError(f"{self.folder} is a box-room pool of the removed training/render.py; make a new pool "
                            "with `online3r-train-demo pool`")
        self.pairs = PairConfig.from_meta(self.meta["pairs"])
        self.refresh()

    def refresh(self) -> None:
        """Re-read ``count`` (a pool may still be growing) and re-open the arrays."""
        self.meta = read_meta(self.folder)
        self.count = int(self.meta["count"])
        if self.count <= 0:
            raise PoolError(f"pool {self.folder} has no pairs yet")
        self.rgb = np.load(self.folder / "rgb.npy", mmap_mode="r")
        self.depth = np.load(self.folder / "depth.npy", mmap_mode="r")
        self.pose = np.load(self.folder / "pose.npy", mmap_mode="r")
        self.difficulty = np.asarray(np.load(self.folder / "difficulty.npy", mmap_mode="r")[: self.count])

    def __len__(self) -> int:
        return self.count

    def batch(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        """Pairs ``idx`` as tensors: ``rgb [B, 2, H, W, 3]`` uint8, ``depth [B, 2, H, W]``, ``pose [B, 4, 4]``."""
        idx = np.sort(np.asarray(idx, dtype=np.int64))
        if idx.size and (idx.min() < 0 or idx.max() >= self.count):
            raise PoolError(f"pair index out of range [0, {self.count})")
        return {"rgb": torch.from_numpy(np.ascontiguousarray(self.rgb[idx])),
                "depth": torch.from_numpy(np.ascontiguousarray(self.depth[idx])),
                "pose": torch.from_numpy(np.ascontiguousarray(self.pose[idx]))}
