"""The tuner process: a thin loop around ``PromptTuner`` on the message bus (``ipc``).

``TunerNode`` is an ``ipc.worker_link.Node``: ``handle`` registers keyframes from ``KeyframeAdded`` (image, initial
pointmap, confidence; from the message or from the shared keyframe buffer) and fused-pointmap updates from
``KeyframeUpdated``, and obeys ``Control(tuning=...)``; ``step`` runs one keyframe update (``PromptTuner.step``,
backlog policy of the config) and returns a ``PromptVersion`` message (the whole tensor, published only when the
update produced a new, validated version) and a ``TuningStats`` message. Right before an update, the fused pointmap
of the predecessor K^(l-1) is refreshed from the keyframe buffer (it is complete once K^l exists). The tuner never
blocks the tracker: it only reads the buffer, and the tracker swaps prompts between frames when it handles the
``PromptVersion`` message.

``run_worker(spec)`` is the process entry (``app.lifecycle``); ``make_node(spec)`` the single-process one.
"""

from __future__ import annotations

import logging
import math
import signal
import time
from typing import Any, ClassVar

import numpy as np
import torch

import model
from ipc.config import report
from ipc.keyframe_buffer import KeyframeBuffer
from ipc.schema import Control, KeyframeAdded, KeyframeUpdated, Message, PromptVersion, TuningStats
from ipc.worker_link import WorkerLink, run_node
from model.errors import ModelError
from model.preprocess import rgb_to_input
from model.run_config import ModelConfig, resolve_device
from tuner.config import TunerError, TuningConfig
from tuner.prompt_io import load_prompt
from tuner.tuner import PromptTuner, StepStats

log = logging.getLogger("online3r.tuner")


class TunerNode:
    """The tuner as a bus node (no sockets, no threads); see the module docstring."""

    ROLE: ClassVar[str] = "tuner"
    SUBSCRIBE: ClassVar[tuple[type[Message], ...]] = (KeyframeAdded, KeyframeUpdated, Control)

    def __init__(self, tuner: PromptTuner, *, keyframe_dir: str | None = None) -> None:
        self.tuner = tuner
        self.enabled = tuner.config.mode != "off"
        """Tuning on/off (``Control.tuning``); keyframes are registered either way."""
        self._kf_dir = keyframe_dir
        self._buffer: Any = None
        self.n_steps = 0
        self.n_published = 0
        self.info: dict[str, Any] = {"tuning": tuner.config.effective_mode,
                                     "prompt_shape": list(tuner.latest.prompt.shape)}

    # --------------------------------------------------------------------------------------------- buffer
    def _buf(self) -> Any:
        if self._buffer is None and self._kf_dir is not None:
            self._buffer = KeyframeBuffer.attach(self._kf_dir, role="tuner", timeout_s=5.0)
        return self._buffer

    def _dtype(self) -> torch.dtype:
        return self.tuner.latest.prompt.dtype

    def _refresh_pointmap(self, kf_id: int) -> None:
        buf = self._buf()
        if buf is None or kf_id >= len(buf):
            return
        d = buf.read(kf_id, "pointmap", "conf")
        self.tuner.update_pointmap(kf_id=kf_id, pts=torch.from_numpy(d["pointmap"]).to(self._dtype()),
                                   conf=torch.from_numpy(d["conf"]).to(self._dtype()))

    # --------------------------------------------------------------------------------------------- node API
    def handle(self, msg: Message) -> list[Message]:
        """Register keyframes and pointmap updates; apply controls. Publishes nothing."""
        if isinstance(msg, KeyframeAdded):
            ids = self.tuner.keyframe_ids
            if ids and msg.kf_id < ids[-1]:
                # e.g. a keyframe slot re-used after a failed relocalisation: tuning goes on with the keyframes it has
                log.warning("tuner: keyframe %d arrived after %d; ignored", msg.kf_id, ids[-1])
                return []
            rgb = msg.rgb
            if rgb is None:
                buf = self._buf()
                if buf is None:
                    raise TunerError(f"keyframe {msg.kf_id} came without an image and there is no keyframe buffer")
                rgb = buf.read(msg.kf_id, "rgb")["rgb"]
            dt = self._dtype()
            self.tuner.add_keyframe(
                kf_id=msg.kf_id, image=rgb_to_input(rgb, dtype=dt),
                pts=None if msg.pointmap is None else torch.from_numpy(np.array(msg.pointmap)).to(dt),
                conf=None if msg.conf is None else torch.from_numpy(np.array(msg.conf)).to(dt))
        elif isinstance(msg, KeyframeUpdated):
            if msg.pointmap is not None and msg.kf_id in self.tuner.keyframe_ids:
                dt = self._dtype()
                self.tuner.update_pointmap(
                    kf_id=msg.kf_id, pts=torch.from_numpy(np.array(msg.pointmap)).to(dt),
                    conf=None if msg.conf is None else torch.from_numpy(np.array(msg.conf)).to(dt))
        elif isinstance(msg, Control) and msg.tuning is not None:
            self.enabled = bool(msg.tuning) and self.tuner.config.mode != "off"
        return []

    def step(self) -> list[Message]:
        """One keyframe update when tuning is on and a keyframe is pending; ``[]`` otherwise."""
        kf_id = self.tuner.next_pending()
        if not self.enabled or kf_id is None:
            return []
        prev = self.tuner.predecessor(kf_id)
        if prev is not None:
            self._refresh_pointmap(prev)
        stats = self.tuner.step()
        assert stats is not None
        self.n_steps += 1
        out: list[Message] = []
        if stats.published:
            v = self.tuner.latest
            sample_ids = [i for i in (prev, kf_id) if i is not None]
            out.append(PromptVersion(version=v.version, prompt=v.prompt.detach().cpu().to(torch.float32).numpy(),
                                     kf_ids=sample_ids))
            self.n_published += 1
        out.append(stats_message(stats, step=self.n_steps))
        return out

    def summary(self) -> dict[str, Any]:
        """Counts, losses per keyframe, prompt version and norm, step times, backlog drops."""
        hist = self.tuner.history
        times = [s.step_time_s for s in hist if not s.skipped]
        return {"mode": self.tuner.config.effective_mode, "steps": self.n_steps, "published": self.n_published,
                "version": self.tuner.version, "prompt_norm": self.tuner.latest.norm,
                "dropped_keyframes": self.tuner.dropped_total,
                "discarded_iterations": sum(s.discarded for s in hist),
                "mean_step_s": (sum(times) / len(times)) if times else 0.0,
                "per_keyframe": [_plain_stats(s) for s in hist]}

    def close(self) -> None:
        """Unmap the keyframe buffer."""
        if self._buffer is not None:
            self._buffer.close()
            self._buffer = None


def _plain_stats(s: StepStats) -> dict[str, Any]:
    d = s.as_dict()
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def stats_message(s: StepStats, *, step: int) -> TuningStats:
    """The bus form of one update's statistics."""
    losses = {k: v for k, v in (("local", s.local_first), ("global", s.global_first), ("total", s.total_first),
                                ("local_last", s.local_last), ("global_last", s.global_last),
                                ("total_last", s.total_last)) if v is not None and math.isfinite(v)}
    losses.update({"prompt_norm": s.prompt_norm, "backlog": float(s.backlog), "dropped": float(s.dropped),
                   "kf_id": float(s.kf_id), "accepted": float(s.accepted), "discarded": float(s.discarded)})
    return TuningStats(version=s.version, step=step, losses=losses, seconds=s.step_time_s)


# ------------------------------------------------------------------------------------------------- building
def build_tuner(*, model_config: ModelConfig, tuning: TuningConfig) -> PromptTuner:
    """The tuner of a run from its ``model`` and ``tuning`` sections: its own copy of the frozen network
    (``checkpoint`` or the bundled demo network) and the starting prompt (``prompt`` file or zeros)."""
    ckpt = model_config.checkpoint  # the app resolves the default (the bundled demo network) before any worker starts
    if ckpt is None:
        raise TunerError("the tuner needs a network (model.checkpoint) and none is given or bundled; pass "
                         "--checkpoint FILE or run with --tuning off")
    net = model.load_checkpoint(ckpt, device=torch.device(resolve_device(model_config.device)))
    initial = None
    if model_config.prompt:
        initial = load_prompt(model_config.prompt, like=net.new_prompt(tuning.n_tokens))
    return PromptTuner(net, config=tuning, initial=initial)


def make_node(spec: Any) -> TunerNode:
    """Single-process entry: the node for a ``WorkerSpec``."""
    node = TunerNode(build_tuner(model_config=spec.config.model, tuning=spec.config.tuning),
                     keyframe_dir=spec.keyframe_dir)
    node.info["config"] = report(spec.config, "model", "runtime", tuning=node.tuner.config)
    return node


def run_worker(spec: Any) -> int:
    """Process entry: build the node (bad input -> WorkerError with ``bad_input``, exit 2), then the standard loop."""

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the app owns Ctrl-C and sends Shutdown
    t0 = time.perf_counter()
    try:
        node = make_node(spec)
    except (ValueError, FileNotFoundError, ModelError) as exc:  # bad checkpoint, prompt file or tuning config
        link = WorkerLink(spec)
        link.error(str(exc), bad_input=True)
        link.finish(summary={})
        return 2
    log.info("tuner ready in %.1f s (tuning %s, prompt %s)", time.perf_counter() - t0, node.info["tuning"],
             node.info["prompt_shape"])
    return run_node(spec, node, info=node.info)
