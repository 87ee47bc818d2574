"""The shared keyframe buffer: keyframe images, pointmaps, confidences and poses in shared memory.

Storage: memory-mapped files in a private directory on a RAM file system (``/dev/shm`` when present, see
:func:`default_buffer_dir`), so that the tracker, backend and tuner processes read the same pages without copies
(``torch.from_numpy`` on a field view is zero-copy too). The buffer grows without a fixed cap: slots live in chunks of
``chunk_slots`` keyframes, one file per chunk, created by the tracker when it appends past the last chunk and mapped
lazily by the others.

**Who writes what (the one rule).** Every field has one owner role (:class:`FieldSpec.owner`). The tracker creates
the buffer and appends slots; while it fills a new slot (before :meth:`KeyframeBuffer.append` returns and the count
grows) it writes every field, the initial pose included. Once a slot is published, each field is written only by its
owner: with the default layout the tracker keeps fusing ``pointmap`` / ``conf`` / ``n_fused`` (``tracker`` group)
and the backend writes ``T_world_cam`` (``backend`` group); the tuner and viewer only read. :meth:`write` refuses
fields the opening role does not own. Each owner group of each slot has a sequence counter (a seqlock): writers make it
odd while they write, readers retry until they see the same even value before and after copying, so a read never
mixes two versions of a group.

**The one copy.** For local processes the buffer is the only holder of keyframe arrays: messages carry ids, poses
and versions (arrays only for workers on another machine), and every process resolves a keyframe's arrays through
``ipc.keyframe_reader.KeyframeReader``; :meth:`KeyframeBuffer.slots` gives zero-copy views of many slots at once (the
backend's global solve reads every keyframe's map that way).

Shapes: ``rgb uint8 [H, W, 3]``; ``pointmap float32 [H, W, 3]`` (canonical, in the keyframe's camera frame);
``conf float32 [H, W]`` (average confidence); ``depth float32 [H, W]`` (sensor depth in metres, 0 = invalid; only in
layouts made with ``depth=True``, for the oracle predictor); ``T_world_cam float64 [8]`` Sim(3) ``[t, q_xyzw, s]``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import mmap
import os
import shutil
import stat
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from geometry.host import to_numpy

BUFFER_VERSION = 1
"""Version of the on-disk layout; a buffer written by another version is refused."""

_MAGIC = 0x4F4E4C33524B4642  # "ONL3RKFB"
_HEADER_WORDS = 8  # magic, version, count, chunk_slots, reserved...
ROLES = ("tracker", "backend", "tuner", "viewer", "app")


class KeyframeBufferError(RuntimeError):
    """The buffer is missing, of another version, full of another layout, or used against its ownership rule."""


@dataclass(frozen=True)
class FieldSpec:
    """One per-slot field of the buffer."""

    name: str
    """Field name."""
    dtype: str
    """numpy dtype string (e.g. ``"float32"``)."""
    shape: tuple[int, ...]
    """Per-slot shape (``()`` for a scalar)."""
    owner: str
    """Role that writes the field after the slot is published (``tracker`` or ``backend``)."""

    @property
    def nbytes(self) -> int:
        """Bytes per slot."""
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize


log = logging.getLogger("online3r.ipc")

CHUNK_BYTES = 256 * 1024 * 1024
"""Default size of one chunk file (:func:`chunk_slots_for`). Files are sparse: only written slots take memory, so a
large chunk costs nothing up front and keeps the slots of a typical run contiguous (zero-copy :meth:`slots`)."""


def default_layout(*, height: int, width: int, depth: bool = False) -> tuple[FieldSpec, ...]:
    """The standard fields for keyframes of ``height x width`` pixels (``depth``: also the sensor depth)."""
    if height <= 0 or width <= 0:
        raise KeyframeBufferError(f"keyframe size must be positive, got {width}x{height}")
    extra = (FieldSpec("depth", "float32", (height, width), "tracker"),) if depth else ()
    return (
        FieldSpec("rgb", "uint8", (height, width, 3), "tracker"),
        FieldSpec("pointmap", "float32", (height, width, 3), "tracker"),
        FieldSpec("conf", "float32", (height, width), "tracker"),
        FieldSpec("n_fused", "int64", (), "tracker"),
        FieldSpec("frame_index", "int64", (), "tracker"),
        FieldSpec("timestamp", "float64", (), "tracker"),
        FieldSpec("intrinsics", "float64", (4,), "tracker"),
        FieldSpec("T_world_cam", "float64", (8,), "backend"),
    ) + extra


def chunk_slots_for(fields: tuple[FieldSpec, ...], *, chunk_bytes: int = CHUNK_BYTES) -> int:
    """Slots per chunk so that one chunk file is about ``chunk_bytes`` (at least 32)."""
    per_slot = sum(f.nbytes for f in fields) or 1
    return max(32, chunk_bytes // per_slot)


SHM_DIR = "/dev/shm"
"""The RAM file system the buffer prefers."""
SHM_MIN_FREE_BYTES = 2 * CHUNK_BYTES
"""Free space ``/dev/shm`` must have for the buffer to use it (two chunk files); with less, a full RAM file system
would kill the tracker with SIGBUS a few keyframes into the run (Docker gives containers 64 MB by default)."""


def shm_free_bytes(path: str = SHM_DIR) -> int:
    """Bytes free for an unprivileged writer on the file system of ``path`` (``os.statvfs``)."""
    st = os.statvfs(path)
    return int(st.f_bavail) * int(st.f_frsize)


def default_buffer_dir(*, prefix: str = "online3r-kf-", min_free_bytes: int = SHM_MIN_FREE_BYTES) -> Path:
    """A fresh private (0700) directory on ``/dev/shm`` if it exists, is writable and has ``min_free_bytes`` free
    (:func:`shm_free_bytes`), else in the temp dir: a file-backed buffer (the same mapped files, on disk; the page
    cache keeps them shared), with a warning saying so and how to give a Docker container more (``--shm-size``)."""
    base = tempfile.gettempdir()
    if os.path.isdir(SHM_DIR) and os.access(SHM_DIR, os.W_OK):
        free = shm_free_bytes(SHM_DIR)
        if free >= min_free_bytes:
            base = SHM_DIR
        else:
            log.warning("only %.0f MiB free on %s (the keyframe buffer grows in %d MiB files); using a file-backed "
                        "keyframe buffer in %s instead. In Docker, give the container more shared memory, e.g. "
                        "docker run --shm-size=2g", free / 2**20, SHM_DIR, CHUNK_BYTES // 2**20, base)
    path = Path(tempfile.mkdtemp(prefix=prefix, dir=base))
    os.chmod(path, stat.S_IRWXU)
    return path


def folder_buffer_dir(parent: str | Path, *, prefix: str = ".keyframe-buffer-") -> Path:
    """A fresh private (0700) directory inside ``parent`` (the run's output folder) for a file-backed buffer: its
    chunk files are memory-mapped from disk, so their pages are page cache the kernel may drop and read back."""
    path = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    os.chmod(path, stat.S_IRWXU)
    return path


def _align(n: int, a: int = 64) -> int:
    return (n + a - 1) // a * a


class _Chunk:
    """One mapped chunk file: per field a ``[chunk_slots, *shape]`` array, plus one seq counter per owner group."""

    def __init__(self, path: Path, fields: tuple[FieldSpec, ...], groups: tuple[str, ...], slots: int,
                 *, create: bool) -> None:
        offsets: dict[str, int] = {}
        off = 0
        for g in groups:
            offsets["seq:" + g] = off
            off = _align(off + 8 * slots)
        for f in fields:
            offsets[f.name] = off
            off = _align(off + f.nbytes * slots)
        size = max(off, 64)
        flags = os.O_RDWR | (os.O_CREAT | os.O_EXCL if create else 0)
        fd = os.open(path, flags, 0o600)
        try:
            if create:
                os.ftruncate(fd, size)
            elif os.fstat(fd).st_size < size:
                raise KeyframeBufferError(f"keyframe buffer chunk {path} is shorter than its layout says")
            self._mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self.arrays: dict[str, np.ndarray] = {}
        for g in groups:
            self.arrays["seq:" + g] = np.frombuffer(self._mm, np.uint64, slots, offsets["seq:" + g])
        for f in fields:
            n = slots * int(np.prod(f.shape, dtype=np.int64))
            arr = np.frombuffer(self._mm, np.dtype(f.dtype), n, offsets[f.name])
            self.arrays[f.name] = arr.reshape((slots, *f.shape))

    def close(self) -> None:
        self.arrays.clear()
        with contextlib.suppress(BufferError):
            self._mm.close()


class KeyframeBuffer:
    """A growing, shared array of keyframe slots. Create with :meth:`create` (tracker) or :meth:`attach`."""

    def __init__(self, directory: Path, fields: tuple[FieldSpec, ...], chunk_slots: int, role: str,
                 *, owner_of_files: bool) -> None:
        if role not in ROLES:
            raise KeyframeBufferError(f"unknown role {role!r}; use one of {', '.join(ROLES)}")
        self.directory = directory
        self.fields = {f.name: f for f in fields}
        self.chunk_slots = chunk_slots
        self.role = role
        self._groups = tuple(sorted({f.owner for f in fields}))
        self._owner_of_files = owner_of_files
        self._chunks: list[_Chunk] = []
        fd = os.open(directory / "header.bin", os.O_RDWR)
        try:
            self._hmm = mmap.mmap(fd, _HEADER_WORDS * 8)
        finally:
            os.close(fd)
        self._header = np.frombuffer(self._hmm, np.int64, _HEADER_WORDS)

    # ------------------------------------------------------------------------------------------------ opening

    @classmethod
    def create(cls, directory: str | Path, *, fields: tuple[FieldSpec, ...], chunk_slots: int | None = None
               ) -> KeyframeBuffer:
        """Create an empty buffer in ``directory`` (must exist, should be private) as the ``tracker``;
        ``chunk_slots`` default: :func:`chunk_slots_for`."""
        directory = Path(directory)
        if chunk_slots is None:
            chunk_slots = chunk_slots_for(tuple(fields))
        if chunk_slots < 1:
            raise KeyframeBufferError(f"chunk_slots must be >= 1, got {chunk_slots}")
        names = [f.name for f in fields]
        if len(set(names)) != len(names):
            raise KeyframeBufferError(f"duplicate field names in layout: {names}")
        for f in fields:
            if f.owner not in ("tracker", "backend"):
                raise KeyframeBufferError(f"field {f.name}: owner must be 'tracker' or 'backend', not {f.owner!r}")
            np.dtype(f.dtype)
        if not directory.is_dir():
            raise KeyframeBufferError(f"keyframe buffer directory {directory} does not exist")
        if (directory / "header.bin").exists():
            raise KeyframeBufferError(f"a keyframe buffer already exists in {directory}")
        layout = {"version": BUFFER_VERSION, "chunk_slots": chunk_slots,
                  "fields": [{**asdict(f), "shape": list(f.shape)} for f in fields]}
        tmp = directory / "layout.json.tmp"
        tmp.write_text(json.dumps(layout))
        os.replace(tmp, directory / "layout.json")
        header = np.zeros(_HEADER_WORDS, np.int64)
        header[:4] = (_MAGIC, BUFFER_VERSION, 0, chunk_slots)
        tmp = directory / "header.bin.tmp"
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, header.tobytes())
        finally:
            os.close(fd)
        os.replace(tmp, directory / "header.bin")
        return cls(directory, tuple(fields), chunk_slots, "tracker", owner_of_files=True)

    @classmethod
    def attach(cls, directory: str | Path, *, role: str, timeout_s: float = 0.0) -> KeyframeBuffer:
        """Open an existing buffer as ``role``, waiting up to ``timeout_s`` seconds for the tracker to create it."""
        directory = Path(directory)
        deadline = time.monotonic() + timeout_s
        while not (directory / "header.bin").exists():
            if time.monotonic() >= deadline:
                raise KeyframeBufferError(f"no keyframe buffer in {directory}; is the tracker running?")
            time.sleep(0.01)
        layout = json.loads((directory / "layout.json").read_text())
        if layout.get("version") != BUFFER_VERSION:
            raise KeyframeBufferError(f"keyframe buffer {directory} has version {layout.get('version')}, "
                                      f"this code reads {BUFFER_VERSION}")
        fields = tuple(FieldSpec(d["name"], d["dtype"], tuple(d["shape"]), d["owner"]) for d in layout["fields"])
        buf = cls(directory, fields, int(layout["chunk_slots"]), role, owner_of_files=False)
        if int(buf._header[0]) != _MAGIC:
            buf.close()
            raise KeyframeBufferError(f"{directory / 'header.bin'} is not a keyframe buffer header")
        return buf

    # ------------------------------------------------------------------------------------------------ helpers

    def __len__(self) -> int:
        return int(self._header[2])

    @property
    def shape_hw(self) -> tuple[int, int] | None:
        """``(H, W)`` of the ``rgb`` field when the layout has one."""
        f = self.fields.get("rgb")
        return (f.shape[0], f.shape[1]) if f is not None else None

    def _chunk(self, chunk: int) -> _Chunk:
        while len(self._chunks) <= chunk:
            i = len(self._chunks)
            path = self.directory / f"chunk_{i:05d}.bin"
            create = self.role == "tracker" and self._owner_of_files and not path.exists()
            if not create and not path.exists():
                raise KeyframeBufferError(f"keyframe buffer chunk {path} is missing")
            self._chunks.append(_Chunk(path, tuple(self.fields.values()), self._groups, self.chunk_slots,
                                       create=create))
        return self._chunks[chunk]

    def _locate(self, slot: int) -> tuple[_Chunk, int]:
        if not 0 <= slot < len(self):
            raise KeyframeBufferError(f"keyframe slot {slot} does not exist (buffer holds {len(self)})")
        return self._chunk(slot // self.chunk_slots), slot % self.chunk_slots

    def _check_fields(self, names) -> None:
        unknown = [n for n in names if n not in self.fields]
        if unknown:
            raise KeyframeBufferError(f"unknown keyframe fields {unknown}; the layout has {list(self.fields)}")

    # ------------------------------------------------------------------------------------------------ writing

    def append(self, **values: np.ndarray) -> int:
        """Tracker only: fill a new slot with ``values`` (every field must be given) and publish it; return the slot."""
        if self.role != "tracker":
            raise KeyframeBufferError(f"only the tracker appends keyframes, not the {self.role}")
        self._check_fields(values)
        missing = [n for n in self.fields if n not in values]
        if missing:
            raise KeyframeBufferError(f"append needs every field; missing {missing}")
        slot = len(self)
        chunk = self._chunk(slot // self.chunk_slots)
        i = slot % self.chunk_slots
        for name, value in values.items():
            chunk.arrays[name][i] = self._coerce(name, value)
        for g in self._groups:
            chunk.arrays["seq:" + g][i] = 2
        self._header[2] = slot + 1  # publish
        return slot

    def _coerce(self, name: str, value) -> np.ndarray:
        f = self.fields[name]
        arr = to_numpy(value) if hasattr(value, "detach") else np.asarray(value)
        if tuple(arr.shape) != f.shape:
            raise KeyframeBufferError(f"keyframe field {name}: shape {tuple(arr.shape)} != layout {f.shape}")
        return arr.astype(f.dtype, copy=False)

    def write(self, slot: int, **values) -> None:
        """Overwrite fields of a published slot; every field must be owned by this buffer's role."""
        self._check_fields(values)
        wrong = [n for n in values if self.fields[n].owner != self.role]
        if wrong:
            owners = {n: self.fields[n].owner for n in wrong}
            raise KeyframeBufferError(f"the {self.role} may not write {owners} (each field has one writer)")
        chunk, i = self._locate(slot)
        for g in {self.fields[n].owner for n in values}:
            seq = chunk.arrays["seq:" + g]
            seq[i] += 1  # odd: write in progress
        for name, value in values.items():
            chunk.arrays[name][i] = self._coerce(name, value)
        for g in {self.fields[n].owner for n in values}:
            chunk.arrays["seq:" + g][i] += 1

    def write_poses(self, slots, poses) -> None:
        """Backend: write ``T_world_cam`` for ``slots`` (``[K]``) from ``poses`` (``[K, 8]``)."""
        poses = np.asarray(to_numpy(poses) if hasattr(poses, "detach") else poses, np.float64)
        slots = [int(s) for s in np.asarray(slots).reshape(-1)]
        if poses.shape != (len(slots), 8):
            raise KeyframeBufferError(f"poses must be [{len(slots)}, 8], got {list(poses.shape)}")
        for s, p in zip(slots, poses, strict=True):
            self.write(s, T_world_cam=p)

    # ------------------------------------------------------------------------------------------------ reading

    def read(self, slot: int, *names: str, timeout_s: float = 1.0) -> dict[str, np.ndarray]:
        """A consistent copy of ``names`` (default: every field) of ``slot``."""
        names = names or tuple(self.fields)
        self._check_fields(names)
        chunk, i = self._locate(slot)
        groups = sorted({self.fields[n].owner for n in names})
        deadline = time.monotonic() + timeout_s
        while True:
            before = [int(chunk.arrays["seq:" + g][i]) for g in groups]
            if all(b % 2 == 0 for b in before):
                out = {n: np.array(chunk.arrays[n][i]) for n in names}
                after = [int(chunk.arrays["seq:" + g][i]) for g in groups]
                if before == after:
                    return out
            if time.monotonic() > deadline:
                raise KeyframeBufferError(f"keyframe slot {slot} stayed locked for {timeout_s} s; a writer died?")
            time.sleep(0)

    def version(self, slot: int, owner: str) -> int:
        """Write counter of ``owner``'s fields in ``slot`` (grows by 2 per write); for change detection."""
        chunk, i = self._locate(slot)
        return int(chunk.arrays["seq:" + owner][i])

    def view(self, slot: int, name: str) -> np.ndarray:
        """Zero-copy view of one field of a slot (no consistency guarantee; writes only by the owner)."""
        self._check_fields([name])
        chunk, i = self._locate(slot)
        arr = chunk.arrays[name][i, ...]  # a view, 0-d for scalar fields
        if self.fields[name].owner != self.role:
            arr = arr.view()
            arr.flags.writeable = False
        return arr

    def slots(self, name: str, n: int) -> np.ndarray | None:
        """Zero-copy read-only view ``[n, *shape]`` of field ``name`` of slots ``0 .. n-1`` when they lie in one chunk
        (every run below :func:`chunk_slots_for` keyframes), else None. No consistency guarantee: a slot its owner is
        writing may be read half old, half new (each element is whole)."""
        self._check_fields([name])
        if not 0 < n <= len(self):
            raise KeyframeBufferError(f"slots: need 0 < n <= {len(self)}, got {n}")
        if (n - 1) // self.chunk_slots != 0:
            return None
        arr = self._chunk(0).arrays[name][:n]
        if self.fields[name].owner != self.role:
            arr = arr.view()
            arr.flags.writeable = False
        return arr

    def poses(self) -> np.ndarray:
        """``float64 [N, 8]`` consistent copies of every published keyframe's ``T_world_cam``."""
        n = len(self)
        out = np.zeros((n, 8), np.float64)
        for s in range(n):
            out[s] = self.read(s, "T_world_cam")["T_world_cam"]
        return out

    # ------------------------------------------------------------------------------------------------ closing

    def close(self) -> None:
        """Unmap everything (views handed out become invalid only once they are dropped)."""
        for c in self._chunks:
            c.close()
        self._chunks.clear()
        self._header = None  # type: ignore[assignment]
        with contextlib.suppress(BufferError):
            self._hmm.close()

    def unlink(self) -> None:
        """Delete the buffer's files and directory (the creator does this at the end of the run)."""
        self.close()
        shutil.rmtree(self.directory, ignore_errors=True)

    def __enter__(self) -> KeyframeBuffer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
