"""What a tuned prompt does to the quantity the tracker's keyframe rule reads, with and without the holds and gate.

Runs Algorithm 1 in one process (``tuner.inline.run_inline``: pose-free fusion, a keyframe every ``--every``
frames, ``--iters`` iterations per keyframe, deterministic) on the first ``--frames`` frames of a sequence with the
bundled demo network, once per tuning variant, then scores the final prompt on held-out frame pairs of the rest of
the sequence (frame t as the frame, frame t - ``--gap`` as the keyframe):

* ``kf score``: the tracker's keyframe quantity ``min(match_frac, unique_frac)`` (``tuner.gate.keyframe_score``,
  the run's default frontend settings), mean over the pairs; the zero prompt's in the first row;
* ``pts change``: mean ``‖X_tuned - X_zero‖₂ / mean ‖X_zero‖₂`` of view 1 (how much the prompt moves the pointmaps);
* ``scale``: mean ratio of the view-1 mean distances, tuned / zero (below 1: the output shrank).

    python bench/tuning_hold.py --variant full hold1 gate        # one line per variant

Each variant can run in its own process (``--variant NAME``) and print its own line.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository first: bench/model.py is a script

import model  # noqa: E402
from frontend.config import FrontendConfig  # noqa: E402
from model.preprocess import rgb_to_input  # noqa: E402
from tuner.config import TuningConfig  # noqa: E402
from tuner.gate import gate_settings, keyframe_score  # noqa: E402
from tuner.inline import run_inline  # noqa: E402
from tuner.objective import KeyframeData  # noqa: E402
from tuner.tuner import PromptTuner  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
VARIANTS: dict[str, dict[str, object]] = {
    "full": {},
    "hold1": {"hold_weight": 1.0},
    "hold10": {"hold_weight": 10.0},
    "scale1": {"scale_hold_weight": 1.0},
    "gate": {"gate": True},
    "lr1e-5": {"lr": 1e-5},
}
"""Tuning variants on top of ``mode=full, schedule=fixed``."""


def load_frames(seq: Path, *, size: tuple[int, int]) -> list[torch.Tensor]:
    """Every frame of ``seq/rgb`` (sorted) at ``size`` (width, height) as network input ``[3, H, W]``."""
    out = []
    for p in sorted((seq / "rgb").glob("*.png"), key=lambda q: float(q.stem)):
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        rgb = cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), size, interpolation=cv2.INTER_AREA)
        out.append(rgb_to_input(rgb))
    return out


@torch.no_grad()
def score(net: torch.nn.Module, prompt: torch.Tensor, zero: torch.Tensor, frames: list[torch.Tensor],
          pairs: list[tuple[int, int]]) -> tuple[float, float, float]:
    """(mean keyframe score, mean relative pointmap change, mean scale ratio) of ``prompt`` on ``pairs``."""
    matching, q_conf = gate_settings(FrontendConfig(), net)
    ks, ch, sc = [], [], []
    for t, k in pairs:
        f, kf = KeyframeData(kf_id=t, image=frames[t]), KeyframeData(kf_id=k, image=frames[k])
        ks.append(keyframe_score(net, prompt, f, kf, matching=matching, q_conf=q_conf))
        x, _ = net.pair(frames[t][None], frames[k][None], prompt=prompt)
        x0, _ = net.pair(frames[t][None], frames[k][None], prompt=zero)
        d0 = x0.pts3d.norm(dim=-1).mean()
        ch.append(float((x.pts3d - x0.pts3d).norm(dim=-1).mean() / d0))
        sc.append(float(x.pts3d.norm(dim=-1).mean() / d0))
    n = len(pairs)
    return sum(ks) / n, sum(ch) / n, sum(sc) / n


def _avg(stats: list, key: str, sl: slice) -> str:
    v = [getattr(x, key) for x in stats[sl] if getattr(x, key) is not None]
    return f"{sum(v) / len(v):.4f}" if v else "-"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequence", type=Path, default=REPO / "app" / "demo_sequence")
    ap.add_argument("--checkpoint", type=Path, default=REPO / "model" / "weights" / "demo.safetensors")
    ap.add_argument("--frames", type=int, default=30, help="frames tuned on (from the start)")
    ap.add_argument("--every", type=int, default=3, help="a keyframe every N frames")
    ap.add_argument("--iters", type=int, default=4, help="iterations per keyframe")
    ap.add_argument("--gap", type=int, default=4, help="held-out pairs: frame t against frame t - gap")
    ap.add_argument("--pairs", type=int, default=8, help="held-out pairs, spread over the frames after --frames")
    ap.add_argument("--variant", nargs="+", default=["full", "hold1", "gate"], choices=sorted(VARIANTS))
    ap.add_argument("--zero", action="store_true", help="also print the zero prompt's row")
    a = ap.parse_args(argv)
    torch.manual_seed(0)
    net = model.load_checkpoint(a.checkpoint, device="cpu", dtype=torch.float32).eval()
    w, h = 128, 96
    frames = load_frames(a.sequence, size=(w, h))
    if len(frames) < a.frames + a.gap + 1:
        print(f"error: {a.sequence} has {len(frames)} frames, need more than --frames + --gap", file=sys.stderr)
        return 2
    rest = list(range(a.frames + a.gap, len(frames)))
    step = max(1, len(rest) // a.pairs)
    pairs = [(t, t - a.gap) for t in rest[::step][:a.pairs]]
    zero = net.new_prompt()
    if a.zero:
        k, c, s = score(net, zero, zero, frames, pairs)
        print(f"zero prompt: kf score {k:.4f} pts change {c:.4f} scale {s:.4f}", flush=True)
    for name in a.variant:
        t0 = time.perf_counter()
        cfg = TuningConfig(mode="full", schedule="fixed", iters_per_keyframe=a.iters, **VARIANTS[name])  # type: ignore[arg-type]
        tuner = PromptTuner(net, config=cfg)
        res = run_inline(frames[:a.frames], tuner=tuner, keyframe_every=a.every)
        st = [s for s in res.stats if not s.skipped]
        k, c, s = score(net, tuner.latest.prompt, zero, frames, pairs)
        first, last = slice(0, 3), slice(-3, None)
        print(f"{name}: kf score {k:.4f} pts change {c:.4f} scale {s:.4f} | version {tuner.version} "
              f"refused {tuner.refused_total} norm {tuner.latest.norm:.4f} | local {_avg(st, 'local_first', first)}"
              f" -> {_avg(st, 'local_last', last)} global {_avg(st, 'global_first', first)} -> "
              f"{_avg(st, 'global_last', last)} hold {_avg(st, 'hold_last', last)} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
