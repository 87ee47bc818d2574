"""One copy of the frozen network's weights for every user of it: the tracker, the backend and the tuner.

The network is frozen (only the visual prompt is tuned, and the prompt is an argument of every encoder pass, never
module state), so one set of weights can serve all three users:

* **one process** (``--single-process``): :meth:`SharedWeights.network` returns the same module instance to every
  caller, so the three users hold the very same parameter storage;
* **several processes**: :meth:`SharedWeights.load` (called once by the app, before any worker starts) packs every
  parameter into **one** flat buffer: shared memory on the CPU (``Tensor.share_memory_``: a memory-mapped segment
  that the workers map), a single device allocation on CUDA. The object travels to each worker in its start
  arguments; ``torch.multiprocessing``'s pickling hands the CPU segment over as a file descriptor and the CUDA
  allocation as a CUDA IPC handle, so each worker's parameters are views into the app's buffer, not copies. One
  buffer means one descriptor / one IPC handle per worker, whatever the number of tensors (a ViT-L has about 1000).

The app must keep its :class:`SharedWeights` alive until the workers have ended (CUDA IPC requires the producer to
outlive its consumers). Parameters keep their layout (the DPT convs are stored channels-last,
``model.MASt3R.optimise_layout``), so a shared network computes exactly what the network it was packed from does.
Nobody may write to the weights: they are frozen (``requires_grad=False``) and the tuner only reads them.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.multiprocessing  # noqa: F401  # registers the pickling of shared tensors (fd / CUDA IPC) for workers
from torch import Tensor

from model.checkpoint import load_checkpoint
from model.config import MASt3RConfig
from model.network import MASt3R

__all__ = ["SharedWeights", "mapping_of"]

_ALIGN = 64  # bytes: every tensor starts on a cache line (and on any dtype's alignment)


@dataclass(frozen=True)
class _Entry:
    name: str
    dtype: torch.dtype
    shape: tuple[int, ...]
    stride: tuple[int, ...]
    offset: int  # bytes into the flat buffer


def _span(t: Tensor) -> int:
    """Elements of storage a dense tensor covers (its numel): contiguous or channels-last (checked)."""
    dense = t.is_contiguous() or t.is_contiguous(memory_format=torch.channels_last)
    if t.numel() and not dense:
        raise ValueError(f"cannot pack a tensor with gaps or overlaps (shape {tuple(t.shape)}, "
                         f"stride {t.stride()})")
    return t.numel()


def _view(flat: Tensor, e: _Entry) -> Tensor:
    itemsize = torch.empty((), dtype=e.dtype).element_size()
    n = math.prod(e.shape)
    raw = flat[e.offset:e.offset + n * itemsize].view(e.dtype)
    return raw.as_strided(e.shape, e.stride)


class SharedWeights:
    """A frozen network's parameters in one flat buffer, and the network built on views of it (see the module
    docstring). Picklable: a worker receives it in its start arguments."""

    def __init__(self, *, config: MASt3RConfig, flat: Tensor, entries: list[_Entry], aliases: dict[str, str],
                 source: str) -> None:
        self.config = config
        """The network's architecture."""
        self.flat = flat
        """The weights, ``uint8 [nbytes]`` (CPU shared memory or one device allocation)."""
        self.entries = entries
        self.aliases = aliases
        self.source = source
        """The checkpoint the weights came from (for reports)."""
        self._nets: dict[torch.dtype | None, MASt3R] = {}

    # ------------------------------------------------------------------ building
    @classmethod
    def from_network(cls, net: MASt3R, *, source: str = "", share: bool = True) -> SharedWeights:
        """Pack ``net``'s parameters (layout kept) into one flat buffer on the network's device; ``share``: on the
        CPU, put it in shared memory (so that worker processes map it instead of receiving a copy)."""
        first: dict[int, str] = {}
        aliases: dict[str, str] = {}
        tensors: list[tuple[str, Tensor]] = []
        for name, p in net.named_parameters(remove_duplicate=False):
            if id(p) in first:
                aliases[name] = first[id(p)]
                continue
            first[id(p)] = name
            tensors.append((name, p.detach()))
        if any(True for _ in net.named_buffers()):
            raise ValueError("SharedWeights packs parameters only; this network has buffers")
        entries: list[_Entry] = []
        offset = 0
        for name, t in tensors:
            entries.append(_Entry(name, t.dtype, tuple(t.shape), tuple(t.stride()), offset))
            offset += -(-(_span(t) * t.element_size()) // _ALIGN) * _ALIGN
        flat = torch.empty(max(offset, 1), dtype=torch.uint8, device=net.device)
        if share and flat.device.type == "cpu":
            flat.share_memory_()
        for e, (_, t) in zip(entries, tensors, strict=True):
            _view(flat, e).copy_(t)
        return cls(config=net.config, flat=flat, entries=entries, aliases=aliases, source=source)

    @classmethod
    def load(cls, path: str | Path, *, device: torch.device | str = "cpu",
             share: bool = True) -> SharedWeights:
        """Load checkpoint ``path`` (float32, on ``device``) once and pack it into one buffer (``share``: CPU shared
        memory, for worker processes); the temporary network is freed again. Raises
        ``model.errors.CheckpointError`` for a bad file."""
        net = load_checkpoint(path, device=device, dtype=torch.float32)
        out = cls.from_network(net, source=str(path), share=share)
        del net
        return out

    # ------------------------------------------------------------------ using
    @property
    def nbytes(self) -> int:
        """Size of the flat buffer in bytes."""
        return int(self.flat.numel())

    @property
    def device(self) -> torch.device:
        """Where the weights live."""
        return self.flat.device

    def network(self, *, autocast: torch.dtype | None = None) -> MASt3R:
        """The frozen, eval-mode network whose parameters are views of the flat buffer, its
        ``model.MASt3R.set_autocast`` set to ``autocast``: the same instance for every call with that setting in this
        process (a network's only state besides its weights is that setting; two settings are two module objects
        over the same parameter storage)."""
        net = self._nets.get(autocast)
        if net is None:
            with torch.device("meta"):
                net = MASt3R(self.config)
            state = {e.name: _view(self.flat, e) for e in self.entries}
            state.update({alias: state[canonical] for alias, canonical in self.aliases.items()})
            net.load_state_dict(state, strict=True, assign=True)
            net.requires_grad_(False)
            net.set_autocast(autocast)
            net = self._nets[autocast] = net.eval()
        return net

    def holds(self, net: torch.nn.Module) -> bool:
        """True when every parameter of ``net`` lies inside this buffer (no private copy)."""
        lo = self.flat.data_ptr()
        hi = lo + self.nbytes
        return all(p.device == self.device and lo <= p.data_ptr() < hi for p in net.parameters())

    def report(self) -> dict[str, Any]:
        """Facts for a worker's Ready info: size, device and, on the CPU, the mapping that backs the buffer."""
        out: dict[str, Any] = {"bytes": self.nbytes, "device": str(self.device), "source": self.source,
                               "in_use": bool(self._nets) and all(self.holds(n) for n in self._nets.values())}
        if self.device.type == "cpu":
            out["mapping"] = mapping_of(self.flat.data_ptr())
        return out

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_nets"] = {}  # each process builds its own module around the shared views
        return state


_MAPS_LINE = re.compile(r"^([0-9a-f]+)-([0-9a-f]+) \S+ \S+ (\S+) (\d+)\s*(.*)$")


def mapping_of(address: int, *, maps: str | Path = "/proc/self/maps") -> dict[str, Any] | None:
    """The memory mapping of this process that contains ``address``: ``{"inode": int, "device": "maj:min",
    "path": str}`` (an anonymous private mapping has inode 0 and no path); None without ``/proc`` or when no
    mapping holds it. Two processes that map the same shared segment report the same inode."""
    try:
        lines = Path(maps).read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        m = _MAPS_LINE.match(line)
        if m and int(m.group(1), 16) <= address < int(m.group(2), 16):
            return {"inode": int(m.group(4)), "device": m.group(3), "path": m.group(5).strip()}
    return None
