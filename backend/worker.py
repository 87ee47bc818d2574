"""The backend process: keyframes and relocalisation requests in, optimised poses and relocalisation results out.

:class:`BackendNode` is a thin ``ipc.worker_link.Node`` around :class:`backend.backend.Backend`:

* ``KeyframeAdded`` → the keyframe joins the node's keyframe store and is queued; ``step`` then builds its edges,
  runs the global solve, writes the poses into the buffer's ``T_world_cam`` field and publishes ``PosesUpdated``
  (all keyframe poses, the graph's edges). The store (``backend.keyframes``) reads the keyframe arrays from the
  shared buffer as zero-copy views (``ipc.keyframe_reader``), so the backend always optimises on the tracker's
  current maps and holds no copy of them; without a buffer it keeps the arrays the messages carry;
* ``KeyframeUpdated`` → with a buffer nothing to do (the views are current); without one, a message with arrays
  replaces the stored map;
* ``PromptVersion`` → the tuner's new visual prompt (or the tracker's initial one) is validated and queued; ``step``
  swaps it in between two units of work, as the tracker does between frames (``model.prompt_version.TrackerPrompt``:
  whole, finite, newer versions of the same shape only), so every edge the backend decodes (consecutive, loop,
  relocalisation) uses the tracker's prompt. The swap drops the predictor's cached encoder features (they were made
  with the old prompt; ``frontend.network.NetworkPredictor.set_prompt``): a keyframe used again is re-encoded with
  the new version. The retrieval tokens (``backend.backend.EncoderTokens``) are the encoder's without a prompt and
  do not change. Edges already in the graph keep the correspondences they were matched with;
* ``EndOfStream`` (the tracker's, with the version of its last frame) → keyframes still queued are decoded with that
  version: newer ones, which the tuner publishes for the saved prompt after the end, are not taken;
* ``RelocRequest`` → only the newest request is kept; ``step`` verifies it (retrieval + match fraction) and
  publishes ``RelocResult``. On success the tracker turns the frame into a keyframe (it is the only appender) and
  announces it with ``KeyframeAdded``; the node recognises the frame index and joins that keyframe to the verified
  candidates instead of to the previous keyframe.

Relocalisation is answered before queued keyframes (the tracker is waiting for it); one unit of work per ``step``:
one keyframe and a solve, or, when ``BackendConfig.max_batch`` > 1 and keyframes queued while the backend worked,
up to that many keyframes and one solve.
The predictor comes from ``frontend.network.make_predictor`` (network or oracle, built as the tracker builds it); the
oracle needs each keyframe's depth (the buffer's ``depth`` field, or the message's) and ground-truth pose (the
message's ``T_world_cam_gt``); without them the node keeps the poses as tracked and says so in its summary (it never
stops the run).
"""

from __future__ import annotations

import logging
from collections import deque
from typing import Any, ClassVar

import numpy as np
import torch

from backend.backend import Backend, EncoderTokens, PredictionTokens, TokenSource
from backend.config import BackendConfig
from backend.errors import BackendError
from backend.keyframes import MessageKeyframeStore, SharedKeyframeStore
from frontend.config import MatchingConfig
from frontend.fusion import init_map
from frontend.keyframes import Frame, Keyframe, rgb_to_input
from frontend.matching import kernels_in_use
from frontend.network import load_network, make_predictor
from frontend.predictor import Predictor
from geometry import sim3
from geometry.camera import Intrinsics
from geometry.host import to_numpy
from ipc.config import report
from ipc.keyframe_reader import KeyframeReader
from ipc.schema import (
    EndOfStream,
    KeyframeAdded,
    KeyframeUpdated,
    Message,
    PosesUpdated,
    PromptVersion,
    RelocRequest,
    RelocResult,
)
from ipc.worker_link import run_node
from model.errors import PromptError
from model.prompt_version import PromptVersion as ModelPromptVersion
from model.prompt_version import TrackerPrompt
from model.run_config import ModelConfig, resolve_device

log = logging.getLogger("online3r.backend")

CPU_PIXELS_PER_EDGE = BackendConfig().cpu_max_pixels_per_edge
"""Default correspondences per directed edge the solve uses when the backend runs on a CPU
(``BackendConfig.cpu_max_pixels_per_edge``)."""


class BackendNode:
    """The runtime's backend (see the module docstring)."""

    ROLE: ClassVar[str] = "backend"
    SUBSCRIBE: ClassVar[tuple[type[Message], ...]] = (KeyframeAdded, KeyframeUpdated, RelocRequest, PromptVersion,
                                                      EndOfStream)

    def __init__(self, *, make_predictor: Any, config: BackendConfig | None = None, keyframe_dir: str | None = None,
                 tokens: Any = None, device: str = "cpu", matching: MatchingConfig | None = None) -> None:
        self.make_predictor = make_predictor
        """``(intrinsics or None) -> Predictor or None``, called on the first keyframe."""
        self.config = config or BackendConfig()
        self.matching = matching or MatchingConfig()
        """The run's matcher settings (``frontend.matching``: the tracker's), used for every edge's matches."""
        self.keyframe_dir = keyframe_dir
        self.make_tokens = tokens
        """Optional ``(predictor) -> TokenSource``."""
        self.device = device
        self.reader = KeyframeReader(keyframe_dir, role="backend", attach_timeout_s=5.0)
        """Resolves keyframe arrays (the shared buffer when ``keyframe_dir`` is given, else the messages)."""
        self.store: SharedKeyframeStore | MessageKeyframeStore = (
            SharedKeyframeStore(self.reader) if self.reader.shared else MessageKeyframeStore())
        self.backend: Backend | None = None
        self.weights: Any = None
        """The run's shared network weights (``model.shared_weights.SharedWeights``) the predictor is built on, or
        None; its report goes into the summary (``in_use``: this process's network lies in the shared buffer)."""
        self.predictor: Predictor | None = None
        self.disabled_reason = ""
        self.queue: deque[int] = deque()
        self.pending_reloc: RelocRequest | None = None
        self.reloc_candidates: dict[int, list[int]] = {}
        self.oracle = False
        """True for ``--predictor oracle`` runs (keyframes then need depth and ground truth)."""
        self.version = 0
        self.batched = 0
        """Keyframes joined in a batch with an earlier one (no solve of their own; ``config.max_batch``)."""
        self.info: dict[str, Any] = {}
        self.prompt_state: TrackerPrompt | None = None
        """The backend's prompt versions (``model.prompt_version.TrackerPrompt``): offered by ``PromptVersion``
        messages, swapped in by ``step`` between two units of work."""
        self.decoded_prompt_version: int | None = None
        """Prompt version of the last step that ran the network on keyframe pairs or a lost frame (None: none yet)."""
        self.prompt_swaps = 0
        """Prompt versions swapped into the backend's predictor."""
        self.prompts_refused = 0
        """Prompt messages refused (non-finite, stale or of another shape than the backend's prompt)."""
        self.stream_prompt_version: int | None = None
        """The tracker's last version (its ``EndOfStream``): the backend takes no newer one after the end."""
        self.prompts_after_end = 0
        """Prompt versions newer than the tracker's last, published after the end of the stream, not used."""

    # ------------------------------------------------------------------ setup
    def _build(self, msg: KeyframeAdded, hw: tuple[int, int]) -> None:
        K = None
        if msg.intrinsics is not None and all(np.isfinite(msg.intrinsics)):
            fx, fy, cx, cy = (float(v) for v in msg.intrinsics)
            K = Intrinsics(fx, fy, cx, cy, hw[1], hw[0])
        try:
            self.predictor = self.make_predictor(K)
        except Exception as exc:  # a missing adapter must not kill the run: poses stay as tracked
            self.predictor, self.disabled_reason = None, f"no predictor for the backend ({exc})"
        if self.predictor is None:
            self.disabled_reason = self.disabled_reason or "no predictor for the backend"
            log.warning("backend disabled: %s; keyframe poses are not optimised globally", self.disabled_reason)
            return
        cfg = self.config
        if cfg.solver.use_calib and K is None:  # the app refuses such runs at the start; never solve uncalibrated
            raise BackendError(f"keyframe {msg.kf_id}: the calibrated backend (--calibrated) needs intrinsics, and "
                               "this keyframe message has none; pass --calib FILE or run without --calibrated")
        tokens: TokenSource | None = self.make_tokens(self.predictor) if self.make_tokens is not None else None
        net = getattr(self.predictor, "net", None)  # match with the refinement the network was trained for
        matching = self.matching.resolved(getattr(net, "config", None))
        self.backend = Backend(predictor=self.predictor, keyframes=self.store, config=cfg, intrinsics=K,
                               tokens=tokens, device=self.device, matching=matching)
        prompt = getattr(self.predictor, "prompt", None)
        if self.prompt_state is None and prompt is not None and hasattr(self.predictor, "set_prompt"):
            version = int(getattr(self.predictor, "prompt_version", None) or 0)
            self.prompt_state = TrackerPrompt(ModelPromptVersion.from_array(to_numpy(prompt.float()), version=version))

    # ------------------------------------------------------------------ messages
    def handle(self, msg: Message) -> list[Message]:
        """Queue keyframes and relocalisation requests; refresh fused maps."""
        if isinstance(msg, KeyframeAdded):
            if msg.kf_id != len(self.store):
                log.warning("backend: keyframe %d arrived, expected %d; ignoring it", msg.kf_id, len(self.store))
                return []
            gt = _ground_truth(msg)
            T_WC = torch.from_numpy(np.array(msg.T_world_cam, np.float64))
            if isinstance(self.store, SharedKeyframeStore):
                self.store.register(msg.kf_id, frame_id=msg.frame_index, timestamp=msg.timestamp, T_WC=T_WC,
                                    T_WC_gt=gt)
                has_depth = self.reader.has("depth")
            else:
                a = self.reader.read(msg.kf_id, "rgb", "pointmap", "conf", msg=msg)
                rgb = torch.from_numpy(a["rgb"])
                state = init_map(torch.from_numpy(a["pointmap"]).reshape(-1, 3).float(),
                                 torch.from_numpy(a["conf"]).reshape(-1).float())
                depth = None if msg.depth is None else torch.from_numpy(np.array(msg.depth, np.float32))
                has_depth = depth is not None
                self.store.append(Keyframe(frame_id=msg.frame_index, timestamp=msg.timestamp, rgb=rgb,
                                           img=rgb_to_input(rgb), T_WC=T_WC, X=state.X, C=state.C, depth=depth,
                                           T_WC_gt=gt))
            if self.backend is None and not self.disabled_reason:
                self._build(msg, self.store[msg.kf_id].shape)
            if self.oracle and (not has_depth or gt is None) and self.backend is not None:
                self.backend, self.disabled_reason = None, "the oracle predictor needs depth and ground truth, " \
                    "which these keyframe messages do not carry"
                log.warning("backend disabled: %s", self.disabled_reason)
            self.queue.append(msg.kf_id)
        elif isinstance(msg, KeyframeUpdated):
            # With the shared buffer the store's views are the current maps: nothing to do.
            if isinstance(self.store, MessageKeyframeStore) and 0 <= msg.kf_id < len(self.store) and \
                    msg.pointmap is not None and msg.conf is not None:
                self.store.update_map(msg.kf_id, init_map(
                    torch.from_numpy(np.array(msg.pointmap)).reshape(-1, 3).float(),
                    torch.from_numpy(np.array(msg.conf)).reshape(-1).float()))
        elif isinstance(msg, RelocRequest):
            self.pending_reloc = msg
        elif isinstance(msg, PromptVersion):
            self._offer_prompt(msg)
        elif isinstance(msg, EndOfStream) and msg.prompt_version is not None:
            # the map is final: the keyframes still queued are decoded with the tracker's last version
            self.stream_prompt_version = int(msg.prompt_version)
            if self.prompt_state is not None and self.prompt_state.discard_newer_than(self.stream_prompt_version):
                self.prompts_after_end += 1
        return []

    # ------------------------------------------------------------------ prompts
    def _offer_prompt(self, msg: PromptVersion) -> None:
        """Queue a prompt message for the next swap if it is a whole, finite, newer version of the right shape."""
        try:
            v = ModelPromptVersion.from_array(msg.prompt, version=int(msg.version))
        except PromptError as exc:
            self.prompts_refused += 1
            log.warning("backend: prompt version %s refused: %s", msg.version, exc)
            return
        if self.stream_prompt_version is not None and v.version > self.stream_prompt_version:
            self.prompts_after_end += 1
            return
        if self.prompt_state is None:  # before the first keyframe: the first valid message sets the shape
            zero = ModelPromptVersion.from_array(np.zeros_like(to_numpy(v.prompt)), version=0)
            self.prompt_state = TrackerPrompt(zero)
        before = self.prompt_state.refused
        if not self.prompt_state.offer(v) and self.prompt_state.refused > before:
            self.prompts_refused += 1
            log.warning("backend: prompt version %d refused (stale or of another shape)", msg.version)

    def _swap_prompt(self) -> None:
        """Between two units of work: adopt the newest offered prompt in the predictor, which drops the encoder
        features it cached with the old one (keyframes are re-encoded when next decoded)."""
        if self.prompt_state is None or self.predictor is None:
            return
        setter = getattr(self.predictor, "set_prompt", None)
        if setter is None:  # the oracle: no network, no prompt
            return
        new = self.prompt_state.swap()
        if new is None:
            return
        net = getattr(self.predictor, "net", None)
        t = new.prompt
        if net is not None:
            t = t.to(device=next(net.parameters()).device, dtype=next(net.parameters()).dtype)
        setter(t, new.version)
        self.prompt_swaps += 1

    @property
    def prompt_version(self) -> int | None:
        """The version the backend's predictor holds (None without a prompt, e.g. the oracle)."""
        if self.prompt_state is None or self.predictor is None or not hasattr(self.predictor, "set_prompt"):
            return None
        return self.prompt_state.current.version

    def step(self) -> list[Message]:
        """One unit of work: answer the pending relocalisation, else join the queued keyframes (up to
        ``config.max_batch``, oldest first) to the graph and optimise once."""
        if self.pending_reloc is not None:
            req, self.pending_reloc = self.pending_reloc, None
            self._swap_prompt()
            return self._reloc(req)
        if not self.queue:
            return []
        batch = [self.queue.popleft() for _ in range(min(self.config.max_batch, len(self.queue)))]
        if self.backend is None:
            return []
        self._swap_prompt()
        added = {}
        for kf_id in batch:
            frame_index = self.store[kf_id].frame_id
            rep = self.backend.add_keyframe(kf_id, reloc_candidates=self.reloc_candidates.pop(frame_index, None))
            added[kf_id] = rep.added
            if rep.candidates:  # keyframe pairs were decoded
                self.decoded_prompt_version = self.prompt_version
        self.batched += len(batch) - 1
        solve_s = self.backend.seconds["solve"]
        loops = self.backend.window_stats["loop_passes"]
        res = self.backend.optimise()
        solve_s = self.backend.seconds["solve"] - solve_s
        if res is None:
            return []  # nothing to optimise yet (the first keyframe)
        if self.backend.window_stats["loop_passes"] > loops:
            log.info("backend: loop closure at keyframe(s) %s: pose-graph pass over %d keyframes (%.0f ms so far in "
                     "%d passes), then the windowed solve", batch, len(self.backend.graph.keyframes()),
                     1e3 * self.backend.window_stats["loop_s"], self.backend.window_stats["loop_passes"])
        log.debug("backend: keyframe(s) %s: edges to %s; solve %d iterations, cost %s, step norms %s", batch,
                  added, res.n_iters, " ".join(f"{c:.4g}" for c in res.costs),
                  " ".join(f"{s:.3g}" for s in res.step_norms))
        return [self._poses(solve_seconds=solve_s)]

    def _poses(self, *, solve_seconds: float = 0.0) -> PosesUpdated:
        assert self.backend is not None
        self.version += 1
        T = to_numpy(self.store.poses())
        edges = np.array(self.backend.graph.edges, np.int64).reshape(-1, 2)
        return PosesUpdated(version=self.version, kf_ids=np.arange(len(self.store), dtype=np.int64),
                            T_world_cam=T, edges=edges, n_relocalisations=self.backend.n_relocs,
                            solve_seconds=float(solve_seconds))

    def _reloc(self, req: RelocRequest) -> list[Message]:
        if self.backend is None or self.predictor is None:
            return [RelocResult(index=req.index, success=False)]
        rgb = torch.from_numpy(np.array(req.rgb))
        depth, gt = None, _ground_truth(req)
        frame = Frame(frame_id=req.index, timestamp=req.timestamp, rgb=rgb, depth=depth, T_WC_gt=gt)
        self.decoded_prompt_version = self.prompt_version
        try:
            p = self.predictor.mono(frame)
        except Exception as exc:
            log.warning("backend: cannot predict the lost frame %d (%s)", req.index, exc)
            return [RelocResult(index=req.index, success=False)]
        out, _, _, _ = self.backend.verify_reloc(frame, init_map(p.X, p.C))
        if not out.success:
            self.backend.n_reloc_failures += 1
            return [RelocResult(index=req.index, success=False)]
        self.backend.n_relocs += 1
        self.reloc_candidates[req.index] = out.candidates
        assert out.T_world_cam is not None
        return [RelocResult(index=req.index, success=True, kf_id=out.anchor, T_world_cam=to_numpy(out.T_world_cam))]

    def summary(self) -> dict[str, Any]:
        """Counts and seconds (``summary.json``)."""
        s: dict[str, Any] = {"poses_versions": self.version, "keyframes_received": len(self.store),
                             "keyframes_batched": self.batched,
                             "keyframe_store": "shared buffer" if self.reader.shared else "messages",
                             "prompt_version": self.decoded_prompt_version, "prompt_version_held": self.prompt_version,
                             "prompt_swaps": self.prompt_swaps, "prompts_refused": self.prompts_refused,
                             "prompts_after_end": self.prompts_after_end}
        if self.backend is not None:
            s.update(self.backend.summary())
            # the matcher kernels its edges ran (the run's frontend.matching, as the tracker's summary reports them)
            s["kernels"] = kernels_in_use(self.backend.matching, device=self.device)
        if self.disabled_reason:
            s["disabled"] = self.disabled_reason
        if self.weights is not None:
            s["weights"] = self.weights.report()
        return s

    def close(self) -> None:
        """Unmap the keyframe buffer."""
        self.reader.close()


def _ground_truth(msg: Message) -> torch.Tensor | None:
    """The optional ``T_world_cam_gt`` of a message (Sim(3) ``[8]`` or ``[4, 4]``) as Sim(3) ``[8]``, for oracle
    runs (read only if the schema carries it)."""
    gt = getattr(msg, "T_world_cam_gt", None)
    if gt is None:
        return None
    g = torch.from_numpy(np.array(gt, np.float64))
    return sim3.from_matrix(g) if g.shape == (4, 4) else g.reshape(8)


def _predictor_factory(m: ModelConfig, *, n_tokens: int | None = None, weights: Any = None) -> Any:
    """``(intrinsics) -> Predictor``: ``frontend.network.make_predictor`` for the run's model section (the same
    builder the tracker uses: the network adapter around the run's shared weights ``weights``, or the backend's own
    copy of the network when None, or the oracle), with the tracker's starting prompt (``--prompt`` file, else zeros
    of ``n_tokens`` = ``tuning.n_tokens`` tokens per layer, the tuner's shape, so that its versions fit)."""
    def make(K: Intrinsics | None) -> Predictor | None:
        network = load_network(m, n_tokens=n_tokens, weights=weights) if m.predictor == "network" else None
        # the backend works on the same device
        return make_predictor(m, K, output_device=resolve_device(m.device), network=network)

    return make


def _tokens_for(predictor: Any) -> TokenSource:
    """Frozen encoder tokens when the predictor exposes its network (``net`` or ``model``), else pooled
    descriptors of the predictor's own-view prediction."""
    net = getattr(predictor, "net", None) or getattr(predictor, "model", None)
    if net is not None and hasattr(net, "encode"):
        return EncoderTokens(net)
    return PredictionTokens(predictor)


def make_node(spec: Any) -> BackendNode:
    """The backend node for a worker spec (single-process mode uses it directly): the run's ``backend`` section
    (``solver.use_calib`` follows the run's ``calibrated``), ``model`` section and the matcher settings of its
    ``frontend`` section (edges are matched as the tracker matches)."""
    m: ModelConfig = spec.config.model
    device = resolve_device(m.device)
    # On a CPU the solve uses at most cpu_max_pixels_per_edge correspondences per directed edge (bench/backend.py);
    # on a GPU every correspondence, as MASt3R-SLAM.
    bcfg: BackendConfig = spec.config.backend.for_device(device)
    matching: MatchingConfig = spec.config.frontend.matching
    node = BackendNode(make_predictor=_predictor_factory(m, n_tokens=spec.config.tuning.n_tokens, weights=spec.weights),
                       config=bcfg, keyframe_dir=spec.keyframe_dir, device=device, tokens=_tokens_for,
                       matching=matching)
    node.oracle = m.predictor == "oracle"
    node.info = {"config": report(spec.config, "model", "runtime", backend=bcfg, matching=matching),
                 "device": str(device)}
    if spec.weights is not None and m.predictor == "network":
        node.weights = spec.weights  # the network is built on the first keyframe: the summary reports it
    log.info("backend: %s global solve (%s residuals)", "calibrated" if bcfg.solver.use_calib else "uncalibrated",
             "pixel + log-depth" if bcfg.solver.use_calib else "ray + distance")
    return node


def run_worker(spec: Any) -> int:
    """Process entry: the standard node loop (``ipc.worker_link.run_node``)."""
    torch.set_grad_enabled(False)
    node = make_node(spec)
    return run_node(spec, node, info=node.info)
