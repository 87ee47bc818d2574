"""Tuner benchmark: seconds per keyframe update, and tracking frames/s with tuning ``full`` against ``off``.

    python bench/tuner.py                      # test-small preset, 64x48, 7-Scenes frames from ../shared
    python bench/tuner.py --preset mid --width 224 --height 160 --iters 32
    python bench/tuner.py --consistency        # second-half consistency table, modes full/local/global vs zero
    python bench/tuner.py --track NET.safetensors --sequence DIR [DIR ...] --size 224
                                               # domain-shift table: ATE and Accuracy, off vs full/local/global

Tracking is modelled by its network work, the dominant cost: per frame, encode the frame with the current prompt
and decode it against the cached keyframe features (both heads, as the tracker needs); a keyframe every
``--kf-every`` frames. With ``full`` a separate tuner process (its own copy of the frozen network, one torch
thread, like the tracker) receives every keyframe with its fused pointmap and publishes whole prompt versions;
the tracking loop swaps them in between frames and re-encodes the keyframe features. Both settings run in the same
invocation, alternated ``--repeats`` times (off, full, off, full, ...), and the ratio of the mean frames/s is
printed. On a machine where the tuner shares cores with the tracker (e.g. a 2-core CPU with other load) the ratio
says how much the tracker lost to that sharing, not what a dedicated tuner device would give.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import queue
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
import math  # noqa: E402

import cv2  # noqa: E402

import model  # noqa: E402
from synth import PathOptions, build_scene, camera_path, default_intrinsics, render  # noqa: E402
from tuner.config import TuningConfig  # noqa: E402
from tuner.evaluate import consistency_on_sequence  # noqa: E402
from tuner.inline import run_inline  # noqa: E402
from tuner.swap import PromptVersion, TrackerPrompt  # noqa: E402
from tuner.tracking_run import load_sequence, track_with_tuning  # noqa: E402
from tuner.tuner import PromptTuner  # noqa: E402


def load_frames(root: Path, *, count: int, stride: int, width: int, height: int) -> list[torch.Tensor]:
    """``count`` 7-Scenes redkitchen frames ``[3, H, W]`` in [-1, 1]."""
    files = sorted((root / "data" / "7scenes_redkitchen" / "seq-01").glob("frame-*.color.jpg"))[::stride][:count]
    if len(files) < count:
        raise SystemExit(f"error: only {len(files)} frames under {root}/data/7scenes_redkitchen; pass --shared")
    out = []
    for f in files:
        rgb = cv2.cvtColor(cv2.resize(cv2.imread(str(f)), (width, height), interpolation=cv2.INTER_AREA),
                           cv2.COLOR_BGR2RGB)
        out.append(torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 127.5 - 1.0)
    return out


def build_net(preset: str, seed: int):  # noqa: ANN201

    torch.manual_seed(seed)
    return model.MASt3R(model.get_preset(preset)).eval()


def tuner_process(preset: str, seed: int, iters: int, inbox: mp.Queue, outbox: mp.Queue) -> None:
    """The tuner side: its own network copy; keyframes in, whole prompt versions out."""
    torch.set_num_threads(1)

    net = build_net(preset, seed)
    tuner = PromptTuner(net, config=TuningConfig(mode="full", iters_per_keyframe=iters))
    outbox.put(("ready", 0, None))
    while True:
        try:
            item = inbox.get(timeout=0.005 if tuner.backlog else 1.0)
        except queue.Empty:
            item = None
        if item == "stop":
            times = [s.step_time_s for s in tuner.history if not s.skipped]
            outbox.put(("done", times, tuner.dropped_total))
            return
        if item is not None:
            kf_id, image, prev_pts, prev_conf = item
            if prev_pts is not None:
                tuner.update_pointmap(kf_id=kf_id - 1, pts=torch.from_numpy(prev_pts),
                                      conf=torch.from_numpy(prev_conf))
            tuner.add_keyframe(kf_id=kf_id, image=torch.from_numpy(image))
            continue
        if tuner.backlog:
            stats = tuner.step()
            if stats is not None and stats.published:
                outbox.put(("prompt", tuner.version, tuner.latest.prompt.numpy().copy()))


@torch.no_grad()
def track(net, frames: list[torch.Tensor], *, kf_every: int, inbox: mp.Queue | None,  # noqa: ANN001
          outbox: mp.Queue | None) -> tuple[float, int]:
    """The tracking loop; returns (frames/s, prompt swaps)."""
    state = TrackerPrompt(PromptVersion.snapshot(net.new_prompt(), version=0))
    kf_img = frames[0]
    kf_feat = net.encode(kf_img[None], prompt=state.current.prompt, prompt_version=0)
    fused_pts, fused_conf = None, None
    kf_id = 0
    if inbox is not None:
        inbox.put((0, kf_img.numpy(), None, None))
    t0 = time.perf_counter()
    for t in range(1, len(frames)):
        v = state.begin_frame()
        f = net.encode(frames[t][None], prompt=v.prompt, prompt_version=v.version)
        v1, _ = net.decode(kf_feat, f)
        pts, conf = v1.pts3d[0], v1.conf[0]
        if fused_pts is None:
            fused_pts, fused_conf = pts.clone(), conf.clone()
        else:
            c = conf.unsqueeze(-1)
            fused_pts = (fused_conf.unsqueeze(-1) * fused_pts + c * pts) / (fused_conf.unsqueeze(-1) + c)
            fused_conf = fused_conf + conf
        if t % kf_every == 0:
            kf_id += 1
            if inbox is not None:
                inbox.put((kf_id, frames[t].numpy(), fused_pts.numpy().copy(), fused_conf.numpy().copy()))
            kf_img, kf_feat, fused_pts, fused_conf = frames[t], f, None, None
        state.end_frame()
        if outbox is not None:
            try:
                while True:
                    kind, version, prompt = outbox.get_nowait()
                    if kind == "prompt":
                        state.offer(PromptVersion(version=version, prompt=torch.from_numpy(prompt)))
            except queue.Empty:
                pass
            if (new := state.swap()) is not None:  # refresh the prompt-dependent cached features
                kf_feat = net.encode(kf_img[None], prompt=new.prompt, prompt_version=new.version)
    return (len(frames) - 1) / (time.perf_counter() - t0), state.swaps


def consistency_table(a: argparse.Namespace) -> int:
    """Tune on the first half of each sequence (modes full, local, global), measure the consistency losses of the
    second half's keyframes without updating, against the zero prompt (the table in tuner/README.md)."""
    net = build_net(a.preset, a.seed)
    seqs: dict[str, tuple[list[torch.Tensor], int]] = {}
    files = sorted((a.shared / "data" / "7scenes_redkitchen" / "seq-01").glob("frame-*.color.jpg"))
    for start in (0, 50, 150):
        frames = load_frames(a.shared, count=24 * 4 + start, stride=1, width=a.width, height=a.height)[start::4]
        seqs[f"7scenes {files[start].name[:12]}.. every 8th original"] = (frames, 3)

    tum = sorted((a.shared / "data" / "tum_fr3_long_office_household_excerpt" / "rgb").glob("*.png"))[:16]
    seqs["tum excerpt 16 frames"] = ([torch.from_numpy(np.ascontiguousarray(cv2.cvtColor(cv2.resize(
        cv2.imread(str(f)), (a.width, a.height), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB))).permute(
        2, 0, 1).float() / 127.5 - 1.0 for f in tum], 2)
    try:
        for fam in ("neon", "lowtex"):
            for seed in (1, 2):
                scene = build_scene(seed=seed, family=fam)
                poses = camera_path(scene, seed=seed, options=PathOptions(n_frames=24))
                out = render(scene, T_world_cam=poses, intrinsics=default_intrinsics(a.width, a.height))
                seqs[f"synth {fam} seed {seed}"] = ([torch.from_numpy(np.ascontiguousarray(r)).permute(2, 0, 1)
                                                     .float() / 127.5 - 1.0 for r in out.rgb], 3)
    except Exception as exc:  # synth is another package; the table goes on without it
        print(f"(synthetic sequences skipped: {exc})")
    modes = ("full", "local", "global")
    print("sequence | zero local | zero global | " + " | ".join(f"{m}: local, global" for m in modes))
    for name, (frames, kfe) in seqs.items():
        half = len(frames) // 2
        ev = -(-half // kfe)
        zero = consistency_on_sequence(net, frames, prompt=net.new_prompt(), keyframe_every=kfe, eval_from_kf=ev)
        row = [name, f"{zero.local:.3e}", f"{zero.global_:.3e}"]
        for m in modes:
            tu = PromptTuner(net, config=TuningConfig(mode=m, iters_per_keyframe=a.iters))
            run_inline(frames[:half], tuner=tu, keyframe_every=kfe)
            c = consistency_on_sequence(net, frames, prompt=tu.latest.prompt, keyframe_every=kfe, eval_from_kf=ev)
            row.append(f"{c.local:.3e} ({c.local / zero.local - 1:+.0%}), {c.global_:.3e} "
                       f"({c.global_ / zero.global_ - 1:+.0%})")
        print(" | ".join(row), flush=True)
    return 0


def track_table(a: argparse.Namespace) -> int:
    """Tracking with tuning off / full / local / global on each sequence (same frames, same seeds): ATE RMSE and
    map Accuracy, and their change against ``off``; the mean change over the sequences."""

    net = model.load_checkpoint(a.track)
    size: int | tuple[int, int] = a.size if a.size in (224, 512) else (a.width, a.height)
    modes = ("off", "full", "local", "global")
    changes: dict[str, dict[str, list[float]]] = {m: {"ate": [], "acc": []} for m in modes[1:]}
    print("sequence | " + " | ".join(f"{m}: ATE, Acc (tracked/frames)" for m in modes))
    for seq in a.sequence:
        frames, K = load_sequence(seq, size=size, stride=a.stride, max_frames=a.frames)
        res = {m: track_with_tuning(net, frames, config=TuningConfig(mode=m, iters_per_keyframe=a.iters,
                                                                     seed=a.seed), intrinsics=K) for m in modes}
        row = [Path(seq).name]
        for m in modes:
            r = res[m]
            cell = f"{r.ate_rmse:.4f}, {r.accuracy:.4f} ({r.tracked}/{r.frames})"
            if m != "off":
                for key, val, base in (("ate", r.ate_rmse, res["off"].ate_rmse),
                                       ("acc", r.accuracy, res["off"].accuracy)):
                    if math.isfinite(val) and math.isfinite(base) and base > 0:
                        changes[m][key].append(val / base - 1)
                cell += f" [{r.ate_rmse / res['off'].ate_rmse - 1:+.0%}, {r.accuracy / res['off'].accuracy - 1:+.0%}]"
            row.append(cell)
        print(" | ".join(row), flush=True)
    for m, ch in changes.items():
        mean = {k: (sum(v) / len(v) if v else float("nan")) for k, v in ch.items()}
        print(f"mean change {m} vs off over {len(ch['ate'])} sequences: ATE {mean['ate']:+.1%}, "
              f"Accuracy {mean['acc']:+.1%} (goal for full: <= -10% both)")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="test-small")
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--kf-every", type=int, default=6)
    ap.add_argument("--iters", type=int, default=32, help="iterations per keyframe (paper: 32)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shared", type=Path, default=REPO.parent / "shared")
    ap.add_argument("--consistency", action="store_true",
                    help="print the second-half consistency table instead of timing (use --iters 4 as in the tests)")
    ap.add_argument("--track", type=Path, metavar="CHECKPOINT",
                    help="print the tracking table (ATE, Accuracy; off/full/local/global) with this network")
    ap.add_argument("--sequence", nargs="+", default=[], help="dataset folders for --track")
    ap.add_argument("--size", type=int, default=0, help="--track: network size 512 or 224 (else --width/--height)")
    ap.add_argument("--stride", type=int, default=1, help="--track: frame stride")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    if a.consistency:
        return consistency_table(a)
    if a.track is not None:
        if not a.sequence:
            print("error: --track needs --sequence DIR [DIR ...]", file=sys.stderr)
            return 2
        return track_table(a)
    frames = load_frames(a.shared, count=a.frames, stride=2, width=a.width, height=a.height)
    net = build_net(a.preset, a.seed)

    # 1. seconds per keyframe update, synchronous (nothing else running in this process)

    sync = PromptTuner(net, config=TuningConfig(mode="full", iters_per_keyframe=a.iters))
    res = run_inline(frames[: 4 * a.kf_every + 1], tuner=sync, keyframe_every=a.kf_every)
    upd = [s.step_time_s for s in res.stats if not s.skipped]
    print(f"preset {a.preset} {a.width}x{a.height}, {a.iters} iterations per keyframe, torch threads 1")
    print(f"keyframe update (inline): {statistics.mean(upd):.3f} s mean over {len(upd)} updates "
          f"({statistics.mean(upd) / a.iters * 1e3:.1f} ms per iteration)")

    # 2. tracking frames/s, off vs full, alternated
    ctx = mp.get_context("spawn")
    fps: dict[str, list[float]] = {"off": [], "full": []}
    for r in range(a.repeats):
        f_off, _ = track(net, frames, kf_every=a.kf_every, inbox=None, outbox=None)
        fps["off"].append(f_off)
        inbox, outbox = ctx.Queue(), ctx.Queue()
        proc = ctx.Process(target=tuner_process, args=(a.preset, a.seed, a.iters, inbox, outbox), daemon=True)
        proc.start()
        ready = outbox.get(timeout=300)  # the tuner has built its network copy before tracking starts
        assert ready[0] == "ready"
        f_full, swaps = track(net, frames, kf_every=a.kf_every, inbox=inbox, outbox=outbox)
        inbox.put("stop")
        times, dropped = [], 0
        while True:
            msg = outbox.get(timeout=120)
            if msg[0] == "done":
                times, dropped = msg[1], msg[2]
                break
        proc.join(30)
        fps["full"].append(f_full)
        async_upd = f"{statistics.mean(times):.3f} s" if times else "n/a"
        print(f"run {r + 1}: off {f_off:.2f} fps | full {f_full:.2f} fps, {swaps} prompt swaps, "
              f"async update {async_upd} mean over {len(times)}, {dropped} keyframes dropped (backlog 'newest')")
    off, full = statistics.mean(fps["off"]), statistics.mean(fps["full"])
    print(f"tracking frames/s: off {off:.2f}, full {full:.2f}; ratio full/off = {full / off:.3f} "
          f"(goal >= 0.9 with a dedicated tuner device; CPU cores here: {mp.cpu_count()})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
