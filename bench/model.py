"""Speed of the MASt3R network: ms per pair, with and without a visual prompt, and prompt tuning steps.

For each preset (random weights) or a given checkpoint, and each resolution, prints one table row with:
- ``fwd``: one pair forward (encode both views, both decoders, both heads), no prompt, ms;
- ``fwd+P``: the same with a ``P``-token prompt in every encoder layer, ms;
- ``ttt``: one prompt-tuning step as in Test3R (two prompted pair forwards (i, j), (i, k) sharing view i's
  encoding, L1 between the two view-1 pointmaps, backward to the prompt), ms;
- GFLOP of one pair forward (matmul/conv work counted by ``torch.utils.flop_counter`` on the meta device) and,
  on CUDA, the achieved TFLOP/s and its share of the card's dense bf16 peak.

Times are medians over ``--reps`` runs after ``--warmup`` calls, as wall time and (on CPU) as process CPU time,
which is the steadier figure on a shared machine. Compare rows only within one run.

    python bench/model.py --quick                # small presets, a few seconds (used by `make demo`)
    python bench/model.py                        # adds the official ViT-L preset at 512x384 (minutes on CPU)
    python bench/model.py --checkpoint FILE      # a real checkpoint instead of presets
    python bench/model.py --device cuda --amp bf16 --sizes 512x384 --presets official
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

import model  # noqa: E402
from model.errors import ModelError  # noqa: E402
from model.run_config import resolve_device  # noqa: E402

# Dense bf16 tensor-core peaks in TFLOP/s, by substring of the CUDA device name.
BF16_PEAK_TFLOPS = {"H200": 989.0, "H100 PCIe": 756.0, "H100": 989.0, "A100": 312.0, "L40S": 362.0,
                    "L4": 121.0, "A10": 125.0, "4090": 165.0, "3090": 71.0}


@dataclass
class Row:
    name: str
    size: str
    params_m: float
    gflop: float
    fwd: tuple[float, float]
    """(wall ms, process CPU ms) of one pair forward without a prompt."""
    fwd_prompt: tuple[float, float]
    """The same with a prompt."""
    ttt: tuple[float, float] | None
    """The same for one prompt-tuning step, or None when skipped."""


def parse_size(text: str) -> tuple[int, int]:
    """``WxH`` -> ``(W, H)``; both multiples of 16."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ModelError(f"--sizes entries must look like 512x384 (WxH), got {text!r}") from None
    if w <= 0 or h <= 0 or w % 16 or h % 16:
        raise ModelError(f"size {text} must have positive sides that are multiples of 16")
    return w, h


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], object], *, device: torch.device, reps: int, warmup: int) -> tuple[float, float]:
    """Median wall time and median process CPU time of ``fn``, in ms, after ``warmup`` untimed calls.

    On a shared CPU the CPU time (all threads of this process) is the steadier measure of work done.
    """
    for _ in range(warmup):
        fn()
    sync(device)
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        sync(device)
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return statistics.median(wall), statistics.median(cpu)


def pair_gflop(cfg: model.MASt3RConfig, w: int, h: int) -> float:
    """GFLOP of one pair forward (2 x multiply-adds of matmuls/convs), counted on the meta device."""
    with torch.device("meta"):
        net = model.MASt3R(cfg)
        img = torch.zeros(1, 3, h, w)
    with FlopCounterMode(display=False) as counter:
        net.pair(img, img)
    return counter.get_total_flops() / 1e9


def bench_net(net: model.MASt3R, name: str, w: int, h: int, *, reps: int, warmup: int, n_prompt: int,
              ttt: bool) -> Row:
    device = net.device
    gen = torch.Generator(device="cpu").manual_seed(0)
    imgs = [(torch.rand(1, 3, h, w, generator=gen) * 2 - 1).to(device) for _ in range(3)]
    prompt = net.new_prompt(n_prompt)
    fwd = timed(lambda: net.pair(imgs[0], imgs[1]), device=device, reps=reps, warmup=warmup)
    fwd_p = timed(lambda: net.pair(imgs[0], imgs[1], prompt=prompt), device=device, reps=reps, warmup=warmup)
    ttt_ms = None
    if ttt:
        p = prompt.clone().requires_grad_(True)

        def step() -> None:
            fi = net.encode(imgs[0], prompt=p)
            a, _ = net.pointmap1(fi, net.encode(imgs[1], prompt=p))
            b, _ = net.pointmap1(fi, net.encode(imgs[2], prompt=p))
            (a - b).abs().mean().backward()
            p.grad = None

        ttt_ms = timed(step, device=device, reps=reps, warmup=warmup)
    params = sum(t.numel() for t in net.parameters()) / 1e6
    return Row(name, f"{w}x{h}", params, pair_gflop(net.config, w, h), fwd, fwd_p, ttt_ms)


def random_network(cfg: model.MASt3RConfig, *, device: torch.device, dtype: torch.dtype) -> model.MASt3R:
    """A network with seeded random weights, allocated directly on ``device`` (no double init)."""
    with torch.device("meta"):
        net = model.MASt3R(cfg)
    net = net.to_empty(device=device)
    gen = torch.Generator(device="cpu").manual_seed(0)
    with torch.no_grad():
        for n, p in net.named_parameters():
            if n.endswith("bias"):
                p.zero_()
            elif p.dim() == 1:
                p.fill_(1.0)
            else:
                fan_in = p[0].numel()
                p.copy_(torch.randn(p.shape, generator=gen) * fan_in ** -0.5)
    return net.to(dtype=dtype)


def print_table(rows: list[Row], *, device: torch.device, n_prompt: int) -> None:
    """One line per row. On CPU the ratios use process CPU time (steadier on a shared machine), on CUDA wall time."""
    cuda = device.type == "cuda"
    peak = None
    if cuda:
        dev_name = torch.cuda.get_device_name(device)
        peak = next((v for k, v in BF16_PEAK_TFLOPS.items() if k in dev_name), None)
    pick = 0 if cuda else 1
    head = f"{'network':<14}{'size':>9}{'params(M)':>11}{'GFLOP':>9}{'fwd ms':>10}{f'fwd+P{n_prompt}':>10}"
    head += f"{'ttt ms':>10}"
    if not cuda:
        head += f"{'fwd cpu':>10}{f'+P{n_prompt} cpu':>10}{'ttt cpu':>10}"
    head += f"{'P/fwd':>7}{'ttt/fwd':>8}"
    if cuda:
        head += f"{'TFLOP/s':>9}{'% peak':>8}"
    print(head)
    print("-" * len(head))
    for r in rows:
        ttt_wall = f"{r.ttt[0]:10.1f}" if r.ttt else f"{'-':>10}"
        line = f"{r.name:<14}{r.size:>9}{r.params_m:11.2f}{r.gflop:9.1f}{r.fwd[0]:10.1f}{r.fwd_prompt[0]:10.1f}"
        line += ttt_wall
        if not cuda:
            ttt_cpu = f"{r.ttt[1]:10.1f}" if r.ttt else f"{'-':>10}"
            line += f"{r.fwd[1]:10.1f}{r.fwd_prompt[1]:10.1f}{ttt_cpu}"
        ratio_ttt = f"{r.ttt[pick] / r.fwd[pick]:8.2f}" if r.ttt else f"{'-':>8}"
        line += f"{r.fwd_prompt[pick] / r.fwd[pick]:7.2f}{ratio_ttt}"
        if cuda:
            tflops = r.gflop / r.fwd[0]  # GFLOP / ms = TFLOP/s
            line += f"{tflops:9.1f}" + (f"{100 * tflops / peak:7.1f}%" if peak else f"{'n/a':>8}")
        print(line)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small presets and sizes only (seconds)")
    parser.add_argument("--checkpoint", type=Path, help="benchmark this checkpoint (.pth or .safetensors)")
    parser.add_argument("--presets", nargs="+", help="presets to run (default: test-small mid official)")
    parser.add_argument("--sizes", nargs="+", help="WxH sizes (default 512x384; --quick: 224x160)")
    parser.add_argument("--reps", type=int, default=None, help="timed repetitions (default 3, --quick 1)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed calls before timing (default 1)")
    parser.add_argument("--prompt-tokens", type=int, default=32, help="prompt tokens per encoder layer")
    parser.add_argument("--no-ttt", action="store_true", help="skip the prompt-tuning (forward+backward) column")
    parser.add_argument("--device", default="auto", help="torch device; auto = cuda when available, else cpu")
    parser.add_argument("--amp", choices=["bf16", "fp16"], help="autocast the encoder/decoders (CUDA)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the network stages")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    args = parser.parse_args(argv)
    try:
        device = torch.device(resolve_device(args.device))
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ModelError("--device cuda was asked for but no CUDA device is available")
        if args.threads:
            torch.set_num_threads(args.threads)
        if device.type == "cuda":
            torch.backends.cuda.matmul.allow_tf32 = True  # as the official code does
            torch.backends.cudnn.allow_tf32 = True
        sizes = [parse_size(s) for s in (args.sizes or (["224x160"] if args.quick else ["512x384"]))]
        reps = args.reps if args.reps is not None else (1 if args.quick else 3)
        if reps <= 0 or args.warmup < 0:
            raise ModelError("--reps must be positive and --warmup non-negative")
        nets: list[tuple[str, Callable[[], model.MASt3R]]] = []
        if args.checkpoint is not None:
            net0 = model.load_checkpoint(args.checkpoint, device=device)
            nets.append((args.checkpoint.stem[:14], lambda: net0))
        else:
            names = args.presets or (["test-small", "mid"] if args.quick else ["test-small", "mid", "official"])
            for name in names:
                cfg = model.get_preset(name)
                nets.append((name, lambda cfg=cfg: random_network(cfg, device=device, dtype=torch.float32)))
        print(f"device: {device}" + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else
                                     f", {torch.get_num_threads()} threads") +
              f"; torch {torch.__version__}; amp {args.amp or 'off'}; compile {args.compile}; "
              f"median of {reps} run(s)")
        rows = []
        for name, make in nets:
            net = make()
            if args.amp:
                net.set_autocast(torch.bfloat16 if args.amp == "bf16" else torch.float16)
            if args.compile:
                net.compile_stages()
            for w, h in sizes:
                rows.append(bench_net(net, name, w, h, reps=reps, warmup=args.warmup, n_prompt=args.prompt_tokens,
                                      ttt=not args.no_ttt))
            del net
        print_table(rows, device=device, n_prompt=args.prompt_tokens)
        return 0
    except ModelError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
