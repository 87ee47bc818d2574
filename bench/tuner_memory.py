"""Activation memory of one prompt-tuning update, measured without memory: the saved tensors under ``FakeTensorMode``.

    python bench/tuner_memory.py                       # ViT-L (official preset), 512x384, 32 prompt tokens
    python bench/tuner_memory.py --preset test-small --width 64 --height 48 --prompt-tokens 4 --json out.json

The network is built on the ``meta`` device and its parameters replaced by fake tensors, so nothing is allocated:
the ViT-L preset at 512x384 runs on any machine in about a minute of CPU time. One update is the tuner's own code
(``tuner.tuner.PromptTuner.network_options`` around ``tuner.objective.consistency_losses``, then ``backward``): mode
``full`` with both terms (reduction ``sum``: ``mean`` reads a pixel count from the data), so 4 keyframes are encoded
(K^l, K^(l-1), K^h1, K^h2) as one batch, 3 pairs decoded as one batch, and head 1's DPT run on the 3 view-1 token
lists. ``torch.autograd.graph.saved_tensors_hooks`` sums the bytes of every tensor autograd keeps for the backward
pass (each storage counted once, the frozen parameters not counted: they are the weights, resident anyway), split by
stage (encoder, decoder, DPT head, losses; under autocast the bf16 copies of the frozen weights that the backward
pass needs are counted apart, as ``weight casts``: real memory, once per update). With activation checkpointing the
segments keep only their inputs (the checkpoint's own references, counted by wrapping
``torch.utils.checkpoint.checkpoint``) plus the one segment being recomputed in the backward pass (reported as
``recompute peak``, the largest segment's saved bytes, measured the same way without checkpointing).

Configurations: float32; bf16 autocast (``tuning.autocast bfloat16``: encoder and decoders in bf16, heads and losses
float32); activation checkpointing (``tuning.checkpointing``) in float32 and with bf16. The fake tensors are CPU
tensors (CPU autocast); CUDA's autocast casts the same matrix products and convolutions.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402
from torch._subclasses.fake_tensor import FakeTensorMode  # noqa: E402
from torch.multiprocessing.reductions import StorageWeakRef  # noqa: E402

import model  # noqa: E402
import model.network as model_network  # noqa: E402
from tuner.config import TuningConfig  # noqa: E402
from tuner.objective import Sample, consistency_losses  # noqa: E402
from tuner.tuner import PromptTuner  # noqa: E402

GIB = 1024 ** 3
CONFIGS = {"fp32": {}, "bf16": {"autocast": "bfloat16"}, "fp32+ckpt": {"checkpointing": True},
           "bf16+ckpt": {"autocast": "bfloat16", "checkpointing": True}}
"""The measured configurations: ``TuningConfig`` overrides."""


def fake_network(preset: str, mode: FakeTensorMode) -> model.MASt3R:
    """The preset's network with fake float32 parameters (no memory), built on ``meta`` and swapped inside ``mode``
    (each parameter keeps its strides, channels-last DPT convolutions included)."""
    with torch.device("meta"):
        net = model.MASt3R(model.get_preset(preset))
    with mode:
        for mod in net.modules():
            for key, p in list(mod._parameters.items()):
                if p is not None:
                    fake = torch.empty_strided(p.shape, p.stride(), dtype=p.dtype, device="cpu")
                    mod._parameters[key] = torch.nn.Parameter(fake, requires_grad=False)
            for key, b in list(mod._buffers.items()):
                if b is not None:
                    mod._buffers[key] = torch.empty_strided(b.shape, b.stride(), dtype=b.dtype, device="cpu")
    return net


class SavedBytes:
    """Sums the bytes of the tensors autograd saves (each storage once; ``exclude``'d storages not), by stage."""

    def __init__(self, exclude: list[torch.Tensor]) -> None:
        self._exclude = {StorageWeakRef(t.untyped_storage()).cdata for t in exclude}
        self._weight_shapes = {tuple(t.shape) for t in exclude} | {tuple(t.shape)[::-1] for t in exclude}
        self._seen: set[int] = set()
        self.stage = "other"
        self.by_stage: dict[str, int] = {}

    def add(self, t: torch.Tensor, stage: str | None = None) -> None:
        """Count ``t``'s storage under ``stage`` (default: the current stage) unless counted or excluded."""
        key = StorageWeakRef(t.untyped_storage()).cdata
        if key in self._exclude or key in self._seen:
            return
        self._seen.add(key)
        s = stage or self.stage
        if t.dtype in (torch.bfloat16, torch.float16) and tuple(t.shape) in self._weight_shapes:
            s = "weight casts"  # autocast's low-precision copy of a frozen weight, kept for the backward pass
        self.by_stage[s] = self.by_stage.get(s, 0) + t.untyped_storage().nbytes()

    def pack(self, t: torch.Tensor) -> torch.Tensor:
        self.add(t)
        return t

    @property
    def total(self) -> int:
        return sum(self.by_stage.values())

    @contextmanager
    def staged(self, name: str) -> Iterator[None]:
        prev, self.stage = self.stage, name
        try:
            yield
        finally:
            self.stage = prev


def _stage_wrapped(fn: Callable, counter: SavedBytes, name: str) -> Callable:
    def run(*args: object, **kwargs: object) -> object:
        with counter.staged(name):
            return fn(*args, **kwargs)
    return run


def measure_update(net: model.MASt3R, mode: FakeTensorMode | None, *, width: int, height: int, n_tokens: int,
                   overrides: dict[str, object]) -> dict[str, object]:
    """Saved bytes of one update (mode ``full``, both terms) of ``net`` at ``width x height`` with ``overrides``;
    ``mode`` None runs it on real tensors (a real ``net``: the tests check that both count the same bytes)."""
    # the tuner and its keyframes are built outside the fake mode (its prompt checks read values; they are small)
    # reduction ``sum``: the default ``mean`` divides by a count read from the data, which fake tensors lack (the
    # saved tensors are the same: one scalar division)
    cfg = TuningConfig(n_tokens=n_tokens, reduction="sum", **overrides)  # type: ignore[arg-type]
    tuner = PromptTuner(net, config=cfg)
    for i in range(4):
        tuner.add_keyframe(kf_id=i, image=torch.zeros(3, height, width), pts=torch.ones(height, width, 3),
                           conf=torch.ones(height, width))
    with mode or nullcontext():
        sample = Sample(cur=tuner.keyframe(3), prev=tuner.keyframe(2), h1=tuner.keyframe(0), h2=tuner.keyframe(1))
        prompt = torch.zeros(net.new_prompt(n_tokens).shape, requires_grad=True)
        counter = SavedBytes(list(net.parameters()) + list(net.buffers()))
        original_ckpt = model_network.checkpoint

        def counted_checkpoint(fn: Callable, *args: object, **kwargs: object) -> object:
            for a in list(args) + [v for x in args if isinstance(x, list) for v in x]:
                if isinstance(a, torch.Tensor):
                    counter.add(a, counter.stage + " (checkpoint inputs)")
            return original_ckpt(fn, *args, **kwargs)

        net.encode = _stage_wrapped(net.encode, counter, "encoder")  # type: ignore[method-assign]
        net._decode = _stage_wrapped(net._decode, counter, "decoder")  # type: ignore[method-assign]
        head = net.downstream_head1
        head.raw_dpt = _stage_wrapped(head.raw_dpt, counter, "dpt head")  # type: ignore[method-assign]
        model_network.checkpoint = counted_checkpoint
        t0 = time.perf_counter()
        try:
            with tuner.network_options(), torch.autograd.graph.saved_tensors_hooks(counter.pack, lambda t: t):
                with counter.staged("losses"):
                    terms = consistency_losses(net, prompt, sample, config=tuner.config)
                terms.total.backward()
        finally:
            model_network.checkpoint = original_ckpt
            for obj, name in ((net, "encode"), (net, "_decode"), (head, "raw_dpt")):
                del obj.__dict__[name]
        grad_ok = prompt.grad is not None and tuple(prompt.grad.shape) == tuple(prompt.shape)
    return {"saved_bytes": counter.total, "by_stage": dict(sorted(counter.by_stage.items())), "grad": grad_ok,
            "seconds": time.perf_counter() - t0}


def parameter_bytes(net: torch.nn.Module) -> dict[str, int]:
    """Weights of one copy: ``params`` count, ``fp32`` and ``bf16`` bytes (buffers included)."""
    n = sum(p.numel() for p in net.parameters()) + sum(b.numel() for b in net.buffers())
    return {"params": n, "fp32": 4 * n, "bf16": 2 * n}


def run(*, preset: str, width: int, height: int, n_tokens: int, configs: list[str]) -> dict[str, object]:
    """Every configuration's figures (see the module docstring) plus the weights of one copy."""
    mode = FakeTensorMode(allow_non_fake_inputs=True)
    net = fake_network(preset, mode)
    out: dict[str, object] = {"preset": preset, "width": width, "height": height, "prompt_tokens": n_tokens,
                              "torch": torch.__version__, "weights": parameter_bytes(net), "configs": {}}
    per_block: dict[str, int] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # FakeTensor data_ptr deprecation (prompt tags), autocast notes
        for name in configs:
            res = measure_update(net, mode, width=width, height=height, n_tokens=n_tokens, overrides=CONFIGS[name])
            if "ckpt" not in name:
                per_block[name] = _largest_segment(res["by_stage"], net)  # type: ignore[arg-type]
            else:
                base = name.replace("+ckpt", "")
                if base in per_block:
                    res["recompute_peak_bytes"] = per_block[base]
            out["configs"][name] = res  # type: ignore[index]
    return out


def _largest_segment(by_stage: dict[str, int], net: model.MASt3R) -> int:
    """The saved bytes of the largest checkpointed segment, from a run without checkpointing: one encoder block
    (the encoder's bytes over its blocks), one decoder block of one side, or the whole DPT head."""
    cfg = net.config
    return max(by_stage.get("encoder", 0) // cfg.enc_depth, by_stage.get("decoder", 0) // (2 * cfg.dec_depth),
               by_stage.get("dpt head", 0))


def table(res: dict[str, object]) -> str:
    """Markdown table of :func:`run`'s result."""
    w = res["weights"]  # type: ignore[index]
    lines = [f"{res['preset']} at {res['width']}x{res['height']}, {res['prompt_tokens']} prompt tokens, torch "
             f"{res['torch']}; weights per copy: {w['params'] / 1e6:.1f} M values = {w['fp32'] / GIB:.2f} GiB fp32, "
             f"{w['bf16'] / GIB:.2f} GiB bf16",
             "", "| config | saved tensors (GiB) | encoder | decoder | DPT head | post-processing + losses | "
                 "bf16 weight casts | checkpoint inputs | recompute peak |", "|---|---|---|---|---|---|---|---|---|"]
    for name, r in res["configs"].items():  # type: ignore[union-attr]
        st = r["by_stage"]
        ck = sum(v for k, v in st.items() if "checkpoint" in k)
        rp = r.get("recompute_peak_bytes")
        lines.append(f"| {name} | {r['saved_bytes'] / GIB:.3f} | {st.get('encoder', 0) / GIB:.3f} | "
                     f"{st.get('decoder', 0) / GIB:.3f} | {st.get('dpt head', 0) / GIB:.3f} | "
                     f"{st.get('losses', 0) / GIB:.3f} | {st.get('weight casts', 0) / GIB:.3f} | {ck / GIB:.3f} | "
                     f"{'-' if rp is None else f'{rp / GIB:.3f}'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="official", help="model preset (default: %(default)s, the ViT-L)")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--prompt-tokens", type=int, default=32, help="prompt tokens per encoder layer (paper: 32)")
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    a = ap.parse_args(argv)
    if a.width <= 0 or a.height <= 0 or a.width % 16 or a.height % 16:
        print(f"error: --width and --height must be positive multiples of 16, got {a.width}x{a.height}",
              file=sys.stderr)
        return 2
    try:
        model.get_preset(a.preset)
    except model.ModelError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    res = run(preset=a.preset, width=a.width, height=a.height, n_tokens=a.prompt_tokens, configs=a.configs)
    print(table(res))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
