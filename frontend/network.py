"""The MASt3R network as a frontend :class:`~frontend.predictor.Predictor` (through the model's public API).

The project's one adapter from a network to predictions: the tracker worker, the backend worker, the tuner's
tracking harness (``tuner.tracking_run``) and the training's tracking check (``training.track_eval``) all use
:class:`NetworkPredictor`.

Encoder features are cached per frame id (a keyframe reuses the features computed when it was tracked as a frame)
and tied to the prompt version: :meth:`NetworkPredictor.set_prompt` drops the cache, because features made with an
older prompt must not be decoded against new ones. Every call runs under ``torch.inference_mode``.

:func:`make_predictor` is the one place that turns the run's model section (``model.run_config.ModelConfig``) into a
predictor: the oracle (``predictor: oracle``) or this adapter around the network of ``checkpoint``
(:func:`load_network`). The tracker worker and the backend worker both call it.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import torch

import model
from frontend.errors import FrontendError
from frontend.predictor import OraclePredictor, Prediction, ViewLike
from model.prompt_io import load_prompt
from model.run_config import AUTOCAST, ModelConfig, apply_precision, resolve_device

__all__ = ["NetworkPredictor", "OnDevice", "load_network", "make_predictor", "view_to_prediction"]


def view_to_prediction(view: object, b: int = 0, *, device: torch.device | str | None = None) -> Prediction:
    """Flatten batch element ``b`` of a ``model.View`` (pts3d ``[B, H, W, 3]``, conf ``[B, H, W]``, desc
    ``[B, H, W, F]``, desc_conf ``[B, H, W]``) into a float32 :class:`Prediction` (``X [H*W, 3]``, ``C [H*W]``,
    ``D [H*W, F]``, ``Q [H*W]``, in the frame the view was predicted in), on ``device`` (None: where the network put
    them)."""
    pts3d, conf = view.pts3d[b], view.conf[b]  # type: ignore[attr-defined]
    desc, desc_conf = view.desc[b], view.desc_conf[b]  # type: ignore[attr-defined]
    H, W = conf.shape
    X, C = pts3d.reshape(H * W, 3).float(), conf.reshape(H * W).float()
    D, Q = desc.reshape(H * W, -1).float(), desc_conf.reshape(H * W).float()
    if device is not None:
        X, C, D, Q = X.to(device), C.to(device), D.to(device), Q.to(device)
    return Prediction(X=X, C=C, D=D, Q=Q)


class NetworkPredictor:
    """Adapter from ``model.MASt3R`` (``encode`` / ``decode``) to the frontend's predictor protocol.

    ``prompt`` ``[n_enc_layers, n_tokens, dim]`` (None: no prompt) is moved to the network's device for every
    encoder pass; ``cache_size`` frames' encoder features are kept (at least a frame and its keyframe);
    ``output_device`` is where the predictions go (None: the network's device; ``"cpu"`` for a tracker that runs
    on the CPU next to a network on a GPU)."""

    def __init__(self, net: torch.nn.Module, *, prompt: torch.Tensor | None = None, prompt_version: int | None = None,
                 cache_size: int = 64, output_device: torch.device | str | None = None) -> None:
        if cache_size < 2:
            raise FrontendError(f"NetworkPredictor: cache_size must be >= 2 (a frame and its keyframe), "
                                f"got {cache_size}")
        self.net = net
        self.prompt = prompt
        self.prompt_version = prompt_version
        self.cache_size = cache_size
        self.output_device = output_device
        self._cache: OrderedDict[int, object] = OrderedDict()
        self.encodes = 0
        """Number of encoder passes run (for tests and benchmarks)."""

    def set_prompt(self, prompt: torch.Tensor | None, version: int | None) -> None:
        """Use a new visual prompt ``[n_enc_layers, n_tokens, dim]`` (version ``version``) from now on (call between
        frames); cached features of the old one are dropped."""
        self.prompt, self.prompt_version = prompt, version
        self._cache.clear()

    def features(self, view: ViewLike) -> object:
        """Encoder features of ``view`` (cached by frame id for the current prompt version)."""
        key = int(view.frame_id)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        if view.img is None:
            raise FrontendError(f"frame {view.frame_id} has no network input image")
        device = next(self.net.parameters()).device
        prompt = None if self.prompt is None else self.prompt.to(device)
        with torch.inference_mode():
            feat = self.net.encode(view.img[None].to(device), prompt=prompt,  # type: ignore[operator]
                                   prompt_version=self.prompt_version)
        self.encodes += 1
        self._cache[key] = feat
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return feat

    def mono(self, view: ViewLike) -> Prediction:
        """Decode the view against itself; its own points in its own frame."""
        f = self.features(view)
        with torch.inference_mode():
            v1, _ = self.net.decode(f, f)  # type: ignore[operator]
        return view_to_prediction(v1, device=self.output_device)

    def pair(self, view1: ViewLike, view2: ViewLike) -> tuple[Prediction, Prediction]:
        """One asymmetric decode: ``(view 1 in frame 1, view 2 in frame 1)``."""
        f1, f2 = self.features(view1), self.features(view2)
        with torch.inference_mode():
            v1, v2 = self.net.decode(f1, f2)  # type: ignore[operator]
        return view_to_prediction(v1, device=self.output_device), view_to_prediction(v2, device=self.output_device)


class OnDevice:
    """A predictor whose predictions are moved to ``device`` (the oracle computes on the CPU)."""

    def __init__(self, inner: Any, *, device: torch.device | str) -> None:
        self.inner = inner
        self.device = device

    def _move(self, p: Prediction) -> Prediction:
        d = self.device
        return Prediction(X=p.X.to(d), C=p.C.to(d), D=None if p.D is None else p.D.to(d), Q=p.Q.to(d))

    def mono(self, view: ViewLike) -> Prediction:
        """The inner predictor's ``mono`` on ``device``."""
        return self._move(self.inner.mono(view))

    def pair(self, view1: ViewLike, view2: ViewLike) -> tuple[Prediction, Prediction]:
        """The inner predictor's ``pair`` on ``device``."""
        a, b = self.inner.pair(view1, view2)
        return self._move(a), self._move(b)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def load_network(m: ModelConfig, *, n_tokens: int | None = None,
                 weights: Any = None) -> tuple[Any, torch.Tensor, int]:
    """The network of the run's model section (``checkpoint`` on ``device``, float32, eval mode, its ``autocast``
    set; built on ``weights``, the run's shared ``model.shared_weights.SharedWeights``, when given, else loaded
    from the file) and its initial prompt ``[n_enc_layers, n_tokens, dim]``: the ``prompt`` file when given (with
    its saved version), else the network's zero prompt of ``n_tokens`` tokens per layer (version 0; the run's
    ``tuning.n_tokens``, so that the tracker and the tuner start from the same prompt; None = the network's own
    count). Raises
    ``model.errors.CheckpointError`` / ``model.errors.PromptError`` (``ValueError``s) for a bad checkpoint or prompt
    file."""
    if weights is not None:
        net = weights.network(autocast=AUTOCAST[m.autocast])
    elif not m.checkpoint:
        raise FrontendError("the network predictor needs model.checkpoint (--checkpoint FILE); "
                            "or run with --predictor oracle")
    device = resolve_device(m.device)
    apply_precision(m, device)
    if weights is None:
        net = model.load_checkpoint(m.checkpoint, device=device, dtype=torch.float32)
        net.eval()
        net.set_autocast(AUTOCAST[m.autocast])
    zero = net.new_prompt(n_tokens)
    if m.prompt:
        pv = load_prompt(m.prompt, like=zero)
        return net, pv.prompt, int(pv.version)
    return net, zero, 0


def make_predictor(m: ModelConfig, K: Any = None, *, output_device: torch.device | str,
                   network: tuple[Any, torch.Tensor, int] | None = None, weights: Any = None) -> Any:
    """The predictor the run's model section asks for (``predictor``), whose predictions land on ``output_device``
    (the caller's working device, named explicitly: a tracker or backend on ``cuda`` gets CUDA tensors, one on the
    CPU host tensors, whatever device the network runs on); ``weights``: the run's shared network weights
    (``model.shared_weights.SharedWeights``) or None to load the checkpoint.

    * ``oracle``: ``frontend.predictor.OraclePredictor(K)``; needs the working-resolution intrinsics ``K``
      (``geometry.camera.Intrinsics``) and, per view, depth and ground-truth pose.
    * ``network``: :class:`NetworkPredictor` around ``network`` = ``(net, prompt, version)`` when given (a caller
      that already loaded it, e.g. to report its size), else around :func:`load_network` ``(m, weights=weights)``
      (``weights``: the run's shared ``model.shared_weights.SharedWeights``, or None to load the checkpoint).
    """
    kind = m.predictor
    if kind == "oracle":
        if K is None:
            raise FrontendError("the oracle predictor needs the working-resolution intrinsics; use a source with "
                                "calibration, depth and ground truth (TUM RGB-D, 7-Scenes, synthetic)")

        oracle = OraclePredictor(K)
        return oracle if torch.device(output_device).type == "cpu" else OnDevice(oracle, device=output_device)
    if kind != "network":
        raise FrontendError(f"model.predictor must be 'network' or 'oracle', got {kind!r}")
    net, prompt, version = network if network is not None else load_network(m, weights=weights)
    return NetworkPredictor(net, prompt=prompt, prompt_version=version, output_device=output_device)
