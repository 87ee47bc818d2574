"""The tuner process: a thin loop around ``PromptTuner`` on the message bus (``ipc``).

``TunerNode`` is an ``ipc.worker_link.Node``: ``handle`` registers keyframes from ``KeyframeAdded`` and obeys
``Control(tuning=...)``; ``step`` runs one keyframe update (``PromptTuner.step``, backlog policy of the config) and
returns a ``PromptVersion`` message (the whole tensor, published only when the update produced a new, validated
version) and a ``TuningStats`` message.

Keyframes (``ipc.keyframe_reader``): a local tuner keeps only keyframe ids and reads image, fused pointmap and
confidence (and, with the diagnostic ``tuning.target ground_truth``, the ground-truth ``depth`` and ``intrinsics``)
from the shared keyframe buffer whenever an update needs them (:class:`BufferKeyframes`), so the fused
map of the predecessor K^(l-1) is its final one (complete once K^l exists) and nothing is held twice. A remote tuner
(no buffer) keeps the arrays the ``KeyframeAdded`` messages carry (the keyframe's first map) and applies
``KeyframeUpdated`` messages that carry arrays. The tuner never blocks the tracker: it only reads the buffer, and the
tracker swaps prompts between frames when it handles the ``PromptVersion`` message.

Iterations per update follow the config's ``schedule`` (``tuner.schedule``): by default an update ends when a newer
keyframe exists (a local tuner sees it in the shared buffer, before its ``KeyframeAdded`` is handled) or when the
measured time between keyframes is spent, so versions keep pace with the tracker; between updates the tuner idles
for its duty cycle (``tuning.duty_cycle``, ``tuning.tune_every``) until the ``EndOfStream`` the tracker forwards.
The summary reports the share of the time the updates took (``busy_share``) and the process's scheduling class
(``sched_policy``, ``runtime.tuner_sched``).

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
from geometry.host import to_numpy
from ipc.config import report
from ipc.keyframe_reader import KeyframeReader
from ipc.schema import Control, EndOfStream, KeyframeAdded, KeyframeUpdated, Message, PromptVersion, TuningStats
from ipc.worker_link import WorkerLink, run_node, sched_policy
from model.errors import ModelError
from model.preprocess import rgb_to_input
from model.run_config import AUTOCAST, ModelConfig, apply_precision, resolve_device
from tuner.config import TunerError, TuningConfig
from tuner.objective import NO_TRUTH, KeyframeData, true_pointmap
from tuner.prompt_io import load_prompt
from tuner.schedule import IterationSchedule
from tuner.tuner import PromptTuner, StepStats

log = logging.getLogger("online3r.tuner")


class BufferKeyframes:
    """The tuner's ``tuner.tuner.KeyframeSource`` over the shared keyframe buffer: keyframes read when needed."""

    def __init__(self, reader: KeyframeReader, *, dtype: torch.dtype, device: torch.device,
                 truth: bool = False) -> None:
        self.reader = reader
        self.dtype = dtype
        self.device = device
        self.truth = truth
        """Also the true pointmap from the buffer's ``depth`` and ``intrinsics`` (``tuning.target ground_truth``)."""

    def get(self, kf_id: int) -> KeyframeData:
        """Keyframe ``kf_id`` now: network input, current fused pointmap ``[H, W, 3]`` and confidence ``[H, W]``
        (and with ``truth`` its true pointmap, ``tuner.objective.true_pointmap``)."""
        d = self.reader.read(kf_id, "rgb", "pointmap", "conf")
        gt = None
        if self.truth:
            if not self.reader.has("depth"):
                raise TunerError(NO_TRUTH)
            t = self.reader.read(kf_id, "depth", "intrinsics")
            gt = true_pointmap(torch.from_numpy(t["depth"]), t["intrinsics"].tolist()).to(self.device, self.dtype)
        return KeyframeData(kf_id=kf_id, image=rgb_to_input(d["rgb"], dtype=self.dtype).to(self.device),
                            pts=torch.from_numpy(d["pointmap"]).to(device=self.device, dtype=self.dtype),
                            conf=torch.from_numpy(d["conf"]).to(device=self.device, dtype=self.dtype), gt_pts=gt)


class TunerNode:
    """The tuner as a bus node (no sockets, no threads); see the module docstring."""

    ROLE: ClassVar[str] = "tuner"
    SUBSCRIBE: ClassVar[tuple[type[Message], ...]] = (KeyframeAdded, KeyframeUpdated, Control, EndOfStream)

    def __init__(self, tuner: PromptTuner, *, keyframe_dir: str | None = None) -> None:
        self.tuner = tuner
        self.enabled = tuner.config.mode != "off"
        """Tuning on/off (``Control.tuning``); keyframes are registered either way."""
        self.reader = KeyframeReader(keyframe_dir, role="tuner", attach_timeout_s=5.0)
        """Resolves keyframe arrays (the shared buffer when ``keyframe_dir`` is given, else the messages)."""
        if self.reader.shared:
            p = tuner.latest.prompt
            tuner.read_keyframes_from(BufferKeyframes(self.reader, dtype=p.dtype, device=p.device,
                                                      truth=tuner.config.target == "ground_truth"))
            tuner.newer_keyframe = self._newer_in_buffer
        self.n_steps = 0
        self.n_published = 0
        self.info: dict[str, Any] = {"tuning": tuner.config.effective_mode,
                                     "prompt_shape": list(tuner.latest.prompt.shape)}

    def _newer_in_buffer(self, kf_id: int) -> bool:
        """True when the shared buffer already holds a keyframe after ``kf_id`` (its message may still be queued)."""
        return len(self.reader.buffer()) > kf_id + 1

    def _dtype(self) -> torch.dtype:
        return self.tuner.latest.prompt.dtype

    # --------------------------------------------------------------------------------------------- node API
    def handle(self, msg: Message) -> list[Message]:
        """Register keyframes and pointmap updates; apply controls. Publishes nothing."""
        if isinstance(msg, KeyframeAdded):
            ids = self.tuner.keyframe_ids
            if ids and msg.kf_id < ids[-1]:
                # e.g. a keyframe slot re-used after a failed relocalisation: tuning goes on with the keyframes it has
                log.warning("tuner: keyframe %d arrived after %d; ignored", msg.kf_id, ids[-1])
                return []
            if self.reader.shared:  # the arrays stay in the buffer (BufferKeyframes)
                self.tuner.add_keyframe(kf_id=msg.kf_id)
                return []
            rgb = self.reader.read(msg.kf_id, "rgb", msg=msg)["rgb"]
            dt = self._dtype()
            gt = None
            if self.tuner.config.target == "ground_truth":  # a remote tuner: the message's depth and intrinsics
                if msg.depth is None or msg.intrinsics is None:
                    raise TunerError(NO_TRUTH)
                gt = true_pointmap(torch.from_numpy(np.array(msg.depth, np.float32)), list(msg.intrinsics)).to(dt)
            self.tuner.add_keyframe(
                kf_id=msg.kf_id, image=rgb_to_input(rgb, dtype=dt),
                pts=None if msg.pointmap is None else torch.from_numpy(np.array(msg.pointmap)).to(dt),
                conf=None if msg.conf is None else torch.from_numpy(np.array(msg.conf)).to(dt), gt_pts=gt)
        elif isinstance(msg, KeyframeUpdated):
            if not self.reader.shared and msg.pointmap is not None and msg.kf_id in self.tuner.keyframe_ids:
                dt = self._dtype()
                self.tuner.update_pointmap(
                    kf_id=msg.kf_id, pts=torch.from_numpy(np.array(msg.pointmap)).to(dt),
                    conf=None if msg.conf is None else torch.from_numpy(np.array(msg.conf)).to(dt))
        elif isinstance(msg, Control) and msg.tuning is not None:
            self.enabled = bool(msg.tuning) and self.tuner.config.mode != "off"
        elif isinstance(msg, EndOfStream) and self.tuner.schedule is not None:
            self.tuner.schedule.note_stream_end()  # the tracker is done: no more idling between updates
        return []

    def step(self) -> list[Message]:
        """One keyframe update when tuning is on, a keyframe is pending and the schedule lets it start (the duty
        cycle's idle time is over, ``tune_every``); ``[]`` otherwise (the pending keyframes wait)."""
        kf_id = self.tuner.next_pending()
        if not self.enabled or kf_id is None or not self.tuner.may_start():
            return []
        prev = self.tuner.predecessor(kf_id)
        stats = self.tuner.step()
        assert stats is not None
        self.n_steps += 1
        out: list[Message] = []
        if stats.published:
            v = self.tuner.latest
            sample_ids = [i for i in (prev, kf_id) if i is not None]
            out.append(PromptVersion(version=v.version, prompt=to_numpy(v.prompt.detach().cpu().to(torch.float32)),
                                     kf_ids=sample_ids))
            self.n_published += 1
        out.append(stats_message(stats, step=self.n_steps))
        return out

    def summary(self) -> dict[str, Any]:
        """Counts, losses per keyframe, prompt version and norm, step times, backlog drops."""
        hist = self.tuner.history
        times = [s.step_time_s for s in hist if not s.skipped]
        iters = [s.iters for s in hist if not s.skipped]
        sched = self.tuner.schedule
        return {"mode": self.tuner.config.effective_mode, "steps": self.n_steps, "published": self.n_published,
                "schedule": self.tuner.config.schedule,
                "duty_cycle": self.tuner.config.duty_cycle, "tune_every": self.tuner.config.tune_every,
                "busy_share": None if sched is None else sched.busy_share(),
                "sched_policy": sched_policy(),
                "mean_iters": (sum(iters) / len(iters)) if iters else 0.0,
                "keyframe_interval_s": None if sched is None else sched.keyframe_interval_s,
                "version": self.tuner.version, "prompt_norm": self.tuner.latest.norm,
                "dropped_keyframes": self.tuner.dropped_total,
                "keyframes_held": self.tuner.stored_keyframes,
                "discarded_iterations": sum(s.discarded for s in hist),
                "refused_updates": self.tuner.refused_total,
                "mean_step_s": (sum(times) / len(times)) if times else 0.0,
                "per_keyframe": [_plain_stats(s) for s in hist]}

    def close(self) -> None:
        """Unmap the keyframe buffer."""
        self.reader.close()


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
def build_tuner(*, model_config: ModelConfig, tuning: TuningConfig, weights: Any = None,
                overlapped: bool = True, frontend: Any = None) -> PromptTuner:
    """The tuner of a run from its ``model`` and ``tuning`` sections: the frozen network (on ``weights``, the run's
    shared ``model.shared_weights.SharedWeights``, when given, else its own copy of ``checkpoint`` or the bundled
    demo network; float32 weights under the run's ``model.autocast``), the starting prompt (``prompt`` file or
    zeros) and the iteration schedule (``tuning.schedule``; ``overlapped``: the tuner runs beside the tracker, else
    the stream waits for each update, ``tuner.schedule.IterationSchedule``); ``frontend``: the run's
    ``frontend.config.FrontendConfig``, which ``tuning.gate`` matches with."""
    ckpt = model_config.checkpoint  # the app resolves the default (the bundled demo network) before any worker starts
    autocast = AUTOCAST[model_config.autocast]  # the tracker's precision: the prompt is tuned as it is used
    if weights is not None:
        net = weights.network(autocast=autocast)  # in one process the tracker's own module object
    elif ckpt is None:
        raise TunerError("the tuner needs a network (model.checkpoint) and none is given or bundled; pass "
                         "--checkpoint FILE or run with --tuning off")
    device = resolve_device(model_config.device)
    apply_precision(model_config, device)
    if weights is None:
        net = model.load_checkpoint(ckpt, device=torch.device(device))
        net.set_autocast(autocast)
    initial = None
    if model_config.prompt:
        initial = load_prompt(model_config.prompt, like=net.new_prompt(tuning.n_tokens))
    return PromptTuner(net, config=tuning, initial=initial,
                       schedule=IterationSchedule(tuning, overlapped=overlapped), frontend=frontend)


def make_node(spec: Any, *, overlapped: bool = False) -> TunerNode:
    """The node for a ``WorkerSpec``: single-process entry (``overlapped=False``: the stream waits for each update),
    and ``run_worker``'s (``overlapped=True``)."""
    node = TunerNode(build_tuner(model_config=spec.config.model, tuning=spec.config.tuning, weights=spec.weights,
                                 overlapped=overlapped, frontend=spec.config.frontend),
                     keyframe_dir=spec.keyframe_dir)
    node.info["config"] = report(spec.config, "model", "runtime", tuning=node.tuner.config)
    if spec.weights is not None:
        node.info["weights"] = spec.weights.report()
    return node


def run_worker(spec: Any) -> int:
    """Process entry: build the node (bad input -> WorkerError with ``bad_input``, exit 2), then the standard loop."""

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the app owns Ctrl-C and sends Shutdown
    t0 = time.perf_counter()
    try:
        node = make_node(spec, overlapped=True)
    except (ValueError, FileNotFoundError, ModelError) as exc:  # bad checkpoint, prompt file or tuning config
        link = WorkerLink(spec)
        link.error(str(exc), bad_input=True)
        link.finish(summary={})
        return 2
    log.info("tuner ready in %.1f s (tuning %s, prompt %s)", time.perf_counter() - t0, node.info["tuning"],
             node.info["prompt_shape"])
    return run_node(spec, node, info=node.info)
