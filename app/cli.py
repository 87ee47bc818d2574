"""``online3r-app``: run Online3R on a video, a dataset, a camera or the bundled demo.

Two kinds of flags: the short ones of the README (``--video``, ``--tuning``, ...), written here as aliases of
leaves of the run config, and one flag per leaf of the config tree, generated from it (``--tuning.lam 0.3``,
``--backend.solver.max_iters 5``; help from the field's docstring), so a new config field is a flag without an edit
here. Values of the generated flags are YAML scalars or flow lists; everything is validated by the one policy of
``ipc.config.from_plain`` (dotted path in the message, exit 2). Precedence: ``--config`` file < generated flags <
short flags.

Exit codes: 0 ok, 1 internal error (or the tracker / backend / ingestion died), 2 bad input, 130 interrupted (a
Ctrl-C while the viewer only serves a finished run, ``viewer.keep``, ends it with the run's own code, 0).
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

import yaml

from app.config import DERIVED, TUNING_MODES, ConfigError, RunConfig, config_from_dict, config_yaml, load_config
from app.lifecycle import EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED, BadInput
from ipc.config import accepts_str, leaf_specs

TREE_DEST = "tree:"
"""Prefix of the argparse destinations of the generated per-leaf flags."""

EPILOG = """\
outputs (in --out): trajectory.txt (every frame, TUM), keyframes.txt (TUM), map.ply, keyframes/,
prompt.safetensors, summary.json, run.log.

remote tuner or viewer: run with --bus tcp --bus-host 0.0.0.0 --bus-keys run --remote tuner; the app prints the
scp command that copies the bus keys and the python -m app.remote command (with --keys) for the other machine,
which connects to tcp://HOST:P and tcp://HOST:P+1 (CURVE: encrypted, unknown clients refused).

exit codes: 0 ok, 1 internal error (or the tracker/backend died), 2 bad input, 130 interrupted (outputs written).
In a terminal the viewer keeps serving the finished run's map until Ctrl-C (--no-viewer-keep: end at once); that
Ctrl-C ends a complete run with exit code 0. online3r-view OUTDIR shows a run again later.
"""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (every flag's help says what it does and its default)."""
    p = argparse.ArgumentParser(
        prog="online3r-app",
        usage="online3r-app (--video FILE | --dataset DIR | --camera INDEX | --demo) [options] "
              "[--SECTION.FIELD VALUE ...]",
        description="Real-time dense monocular SLAM with online visual-prompt tuning. Give one input: --video, "
                    "--dataset, --camera or --demo. Every field of the run config is also a flag "
                    "(--SECTION.FIELD VALUE, listed after the short flags).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_argument_group("input (exactly one)")
    src.add_argument("--video", metavar="FILE", help="video file to run on (replay: no frame is dropped)")
    src.add_argument("--dataset", metavar="DIR", help="dataset sequence folder: TUM RGB-D, 7-Scenes, NRGBD, EuRoC "
                     "or a folder of images")
    src.add_argument("--dataset-format", default=None, metavar="FMT",
                     help="format of --dataset: auto (default), tum, 7scenes, nrgbd, euroc, folder")
    src.add_argument("--camera", type=int, metavar="INDEX", help="live camera device index (live mode: frames are "
                     "dropped when the tracker lags, and counted)")
    src.add_argument("--demo", action="store_true", default=None, help="run on the bundled demo sequence")
    sel = p.add_argument_group("frames")
    sel.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames (default: all)")
    sel.add_argument("--stride", type=int, metavar="N", help="use every N-th frame (default 1)")
    sel.add_argument("--realtime", action="store_true", default=None, help="pace a video or dataset at its frame "
                     "rate and drop frames when the tracker lags (tests live mode without a camera)")
    sel.add_argument("--calib", metavar="FILE", help="calibration YAML (fx, fy, cx, cy[, distortion]) overriding "
                     "the source's intrinsics (implies --calibrated)")
    cal = sel.add_mutually_exclusive_group()
    cal.add_argument("--calibrated", action="store_true", default=None, help="calibrated mode: track with the "
                     "source's intrinsics (default: uncalibrated, as the paper; calibrated for --demo)")
    cal.add_argument("--uncalibrated", action="store_true", default=None, help="uncalibrated mode (ray + distance "
                     "residuals) also for --demo")
    mdl = p.add_argument_group("network")
    mdl.add_argument("--checkpoint", metavar="FILE", help="MASt3R checkpoint (default: $ONLINE3R_CHECKPOINT, else "
                     "checkpoints/MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth, else that file in "
                     "~/.cache/online3r/, else the bundled demo network, which cannot reconstruct real footage)")
    mdl.add_argument("--image-size", type=int, default=None, metavar="N",
                     help="network input: 512 (long side; another multiple of 16 from 64 to 1024 is a long side "
                     "too), 224 (square) or 0 (the source's own size, cropped to multiples of 16); default 512 with "
                     "a MASt3R checkpoint, the demo network's own size (128) with the demo network, 0 for --demo")
    mdl.add_argument("--predictor", choices=("network", "oracle"), default=None,
                     help="network (default) or oracle (ground-truth depth and poses; testing only)")
    mdl.add_argument("--device", default=None, help="torch device: auto (default: cuda if available), cpu, cuda:N")
    mdl.add_argument("--tuning", choices=TUNING_MODES, default=None,
                     help="online prompt tuning: off, local, global, full, or auto (the default: full, but off with "
                     "--predictor oracle)")
    mdl.add_argument("--prompt", metavar="FILE", help="start from this prompt (prompt.safetensors of an earlier run)")
    view = p.add_argument_group("viewer")
    view.add_argument("--no-viewer", action="store_true", default=None, help="run headless (default: viewer on)")
    view.add_argument("--viewer-host", default=None, help="viewer interface (default 127.0.0.1; 0.0.0.0 = network)")
    view.add_argument("--viewer-port", type=int, default=None, help="viewer port (default 8080; next free if busy)")
    keep = view.add_mutually_exclusive_group()
    keep.add_argument("--viewer-keep", action="store_true", default=None, help="after the run, keep serving the "
                      "final map until Ctrl-C (default: when stdin and stdout are a terminal)")
    keep.add_argument("--no-viewer-keep", action="store_true", default=None, help="end when the run ends, even in "
                      "a terminal")
    view.add_argument("--viewer-wait", type=float, default=None, metavar="SECONDS",
                      help="hold the start until a browser opens the viewer, at most SECONDS (default 0: no wait)")
    run = p.add_argument_group("run")
    run.add_argument("--out", metavar="DIR", help="output folder (default: a new ./online3r-runs/<timestamp>/)")
    run.add_argument("--single-process", action="store_true", default=None,
                     help="run every component in this process, deterministically (tests, benchmarks)")
    run.add_argument("--bus", choices=("ipc", "tcp"), default=None,
                     help="message bus: ipc (default; private socket folder) or tcp (remote tuner / viewer)")
    run.add_argument("--bus-host", default=None, help="tcp bus interface (default 127.0.0.1)")
    run.add_argument("--bus-port", type=int, default=None, help="first tcp bus port (default 5750; uses P and P+1)")
    run.add_argument("--bus-keys", default=None, metavar="DIR",
                     help="CURVE keys of the tcp bus: run (new keys per run) or DIR (kept across runs, made when "
                     "DIR does not exist; remote workers copy DIR/remote); default: per-run keys on loopback, "
                     "required beyond it")
    run.add_argument("--bus-insecure", action="store_true", default=None,
                     help="plaintext tcp bus without authentication (trusted networks only)")
    run.add_argument("--remote", nargs="+", choices=("tuner", "viewer"), default=None, metavar="ROLE",
                     help="do not start these workers (tuner, viewer): they join from another machine with "
                     "python -m app.remote (needs --bus tcp)")
    run.add_argument("--config", metavar="FILE", help="YAML run config (app.config.RunConfig); flags override it")
    run.add_argument("--print-config", action="store_true", help="print the effective run config (--config and "
                     "the flags applied) as YAML that --config accepts, and exit")
    run.add_argument("--log-level", default=None, choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                     help="log level of run.log (default INFO)")
    add_tree_flags(p)
    return p


def tree_flags() -> dict[str, list[str]]:
    """The generated flags of every settable leaf (``DERIVED`` leaves follow others; top-level leaves with a short
    flag keep it): dotted path -> option strings (``--tuning.iters_per_keyframe``, ``--tuning.iters-per-keyframe``)."""
    out = {}
    for path in leaf_specs(RunConfig):
        if path in DERIVED or "." not in path:
            continue
        opts = [f"--{path}"]
        if "_" in path:
            opts.append(f"--{path.replace('_', '-')}")
        out[path] = opts
    return out


def add_tree_flags(p: argparse.ArgumentParser) -> None:
    """One flag per leaf of the run config, documented by the field's docstring."""
    specs = leaf_specs(RunConfig)
    groups: dict[str, Any] = {}
    for path, opts in tree_flags().items():
        section = path.split(".")[0]
        if section not in groups:
            groups[section] = p.add_argument_group(
                f"run config: {section} (every field; VALUE in YAML syntax: 3, 0.5, true, null, [a, b])")
        _, doc = specs[path]
        groups[section].add_argument(*opts, dest=TREE_DEST + path, metavar="VALUE", default=None,
                                     help=doc.replace("%", "%%"))


def _leaf_value(path: str, raw: str) -> Any:
    """A generated flag's value: a YAML scalar or flow list; free-text leaves keep the text as given."""
    tp = leaf_specs(RunConfig)[path][0]
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as exc:
        raise ConfigError(f"--{path}: {raw!r} is not a YAML value ({exc})") from None
    if accepts_str(tp) and not isinstance(value, str) and value is not None:
        return raw
    return value


def tree_flag_values(args: argparse.Namespace) -> dict[str, Any]:
    """The generated flags given, as nested plain data for ``config_from_dict``."""
    out: dict[str, Any] = {}
    for dest, raw in vars(args).items():
        if not dest.startswith(TREE_DEST) or raw is None:
            continue
        path = dest[len(TREE_DEST):]
        *parents, last = path.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[last] = _leaf_value(path, raw)
    return out


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """RunConfig from ``--config`` (if any) with the given flags on top."""
    if args.calib and args.uncalibrated:
        raise ConfigError("--calib FILE gives intrinsics for calibrated mode; drop --uncalibrated or --calib")
    cfg = load_config(args.config) if args.config else RunConfig()
    cfg = config_from_dict(tree_flag_values(args), base=cfg)
    flags = {
        "source": {"video": args.video, "dataset": args.dataset, "dataset_format": args.dataset_format,
                   "camera": args.camera, "demo": args.demo, "calib": args.calib, "max_frames": args.max_frames,
                   "stride": args.stride, "realtime": args.realtime},
        "model": {"checkpoint": args.checkpoint, "predictor": args.predictor, "device": args.device,
                  "prompt": args.prompt, "image_size": args.image_size},
        "tuning": {"mode": args.tuning},
        "viewer": {"enabled": None if args.no_viewer is None else not args.no_viewer, "host": args.viewer_host,
                   "port": args.viewer_port, "wait_for_browser_s": args.viewer_wait,
                   "keep": True if args.viewer_keep else (False if args.no_viewer_keep else None)},
        "runtime": {"single_process": args.single_process, "bus": args.bus, "bus_host": args.bus_host,
                    "bus_port": args.bus_port, "bus_keys": args.bus_keys, "bus_insecure": args.bus_insecure,
                    "remote_roles": args.remote},
        "output": {"out": args.out},
        "log_level": args.log_level,
        "calibrated": True if (args.calibrated or args.calib) else (False if args.uncalibrated else None),
    }

    def given(d):
        return {k: (given(v) if isinstance(v, dict) else v) for k, v in d.items()
                if v is not None and not (isinstance(v, dict) and not given(v))}

    return config_from_dict(given(flags), base=cfg)


def main(argv: list[str] | None = None) -> int:
    """Console entry point; returns (and exits with) the exit code."""
    # lazy: the run machinery (zmq, frame sources) stays out of --help and --print-config
    from app.outdir import OutputError
    from app.run import run
    from frontend.sources import SourceError

    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        if args.print_config:
            sys.stdout.write(config_yaml(cfg))
            return 0
        return run(cfg)
    except (BadInput, ConfigError, OutputError, SourceError) as exc:
        print(f"online3r-app: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("online3r-app: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # a bug: one line for the user, the traceback in the log
        logging.getLogger("online3r.app").exception("internal error")
        print(f"online3r-app: internal error: {type(exc).__name__}: {exc} (details in run.log)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
