"""``online3r-bench SUITE ROOT``: run the app headless on every sequence of a benchmark and print the paper's table.

Suites and the layout of ROOT (as the official downloads unpack):

* ``tum`` - TUM RGB-D fr1: ``ROOT/rgbd_dataset_freiburg1_{360,desk,desk2,floor,plant,room,rpy,teddy,xyz}/``;
* ``7scenes`` - 7-Scenes, MASt3R-SLAM's list (``seq-01`` of each scene):
  ``ROOT/{chess,fire,heads,office,pumpkin,redkitchen,stairs}/seq-01/``;
* ``nrgbd`` - NRGBD: ``ROOT/{breakfast_room,complete_kitchen,green_room,grey_white_room,kitchen,morning_apartment,
  staircase,thin_geometry,whiteroom}/``.

Each sequence's run goes to ``OUT/<sequence>/`` (``online3r-app`` outputs); the table (per sequence and average ATE
RMSE in m, frames/s, and Acc / Comp / Chamfer where the suite has geometry and the evaluation package can score it)
is printed as Markdown and written to ``OUT/results.md`` and ``OUT/results.json``. Sequences missing under ROOT are
listed and skipped; ``--sequences`` picks a subset. Exit code 0 when every selected sequence ran, 1 when some run
failed, 2 for bad input (no sequence found, bad flags).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.config import TUNING_MODES, ConfigError, RunConfig, config_from_dict, load_config
from app.lifecycle import EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_OK, BadInput

TUM_FR1 = tuple(f"rgbd_dataset_freiburg1_{s}" for s in ("360", "desk", "desk2", "floor", "plant", "room", "rpy",
                                                          "teddy", "xyz"))
SEVEN_SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
NRGBD = ("breakfast_room", "complete_kitchen", "green_room", "grey_white_room", "kitchen", "morning_apartment",
         "staircase", "thin_geometry", "whiteroom")


@dataclass(frozen=True)
class Suite:
    """A benchmark: its sequences, where each lies under ROOT, and whether it is scored for geometry."""

    name: str
    """Suite name on the command line."""
    sequences: tuple[str, ...]
    """Sequence names in table order."""
    layout: str
    """Relative path of a sequence under ROOT, with ``{seq}``."""
    fmt: str
    """``--dataset-format`` of its sequences."""
    geometry: bool
    """True when the paper reports Acc / Comp / Chamfer on it."""

    def short(self, seq: str) -> str:
        """Column name of a sequence (the paper's abbreviations)."""
        return seq.replace("rgbd_dataset_freiburg1_", "")


SUITES = {
    "tum": Suite("tum", TUM_FR1, "{seq}", "tum", False),
    "7scenes": Suite("7scenes", SEVEN_SCENES, "{seq}/seq-01", "7scenes", True),
    "nrgbd": Suite("nrgbd", NRGBD, "{seq}", "nrgbd", True),
}


def find_sequences(suite: Suite, root: Path, only: list[str] | None = None) -> tuple[list[tuple[str, Path]],
                                                                                  list[str]]:
    """``(present [(name, path)], missing [name])`` of the suite's sequences under ``root``."""
    names = list(suite.sequences)
    if only:
        unknown = [s for s in only if s not in names and suite.short(s) not in [suite.short(n) for n in names]]
        if unknown:
            raise BadInput(f"unknown {suite.name} sequences {unknown}; the suite has {', '.join(names)}")
        names = [n for n in names if n in only or suite.short(n) in only]
    present, missing = [], []
    for n in names:
        p = root / suite.layout.format(seq=n)
        if not p.exists() and suite.name == "7scenes" and (root / n).is_dir():
            p = root / n
        (present.append((n, p)) if p.exists() else missing.append(n))
    return present, missing


def _geometry(out: Path, seq_path: Path) -> dict[str, Any] | None:
    """Acc / Comp / Chamfer of ``out/map.ply`` against the sequence's ground truth, when the evaluation package
    provides a reconstruction scorer for it (``evaluation.reconstruction.score_run``); None otherwise."""
    try:
        from evaluation.reconstruction import score_run  # type: ignore[import-not-found]
    except ImportError:
        return None
    try:
        res = score_run(run_dir=out, sequence=seq_path)
    except Exception as exc:  # a scorer failure must not lose the other sequences' results
        print(f"online3r-bench: {seq_path.name}: geometry not scored: {type(exc).__name__}: {exc}", file=sys.stderr)
        return {"geometry_error": f"{type(exc).__name__}: {exc}"}
    return {k: float(res[k]) for k in ("accuracy", "completion", "chamfer") if k in res}


def run_suite(suite: Suite, root: Path, *, out: Path, base: RunConfig, only: list[str] | None = None) -> dict:
    """Run every present sequence; returns the results (also written to ``out/results.json``)."""
    from app.run import run  # lazy: the run machinery (zmq, frame sources) stays out of --help

    present, missing = find_sequences(suite, root, only)
    if not present:
        raise BadInput(f"no {suite.name} sequence found under {root} (expected e.g. "
                       f"{root / suite.layout.format(seq=suite.sequences[0])})")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, path in present:
        cfg = load_config_copy(base)
        cfg.source.dataset, cfg.source.dataset_format = str(path), suite.fmt
        cfg.viewer.enabled = False
        cfg.output.out = str(out / name)
        print(f"online3r-bench: {suite.name}/{name} ...", file=sys.stderr, flush=True)
        try:
            code = run(cfg)
        except (BadInput, ConfigError, ValueError) as exc:
            print(f"online3r-bench: {name}: {exc}", file=sys.stderr)
            rows.append({"sequence": name, "exit_code": EXIT_BAD_INPUT, "error": str(exc)})
            continue
        row: dict[str, Any] = {"sequence": name, "exit_code": code}
        summ = out / name / "summary.json"
        if summ.exists():
            s = json.loads(summ.read_text())
            row.update(ate_rmse=s.get("ate_rmse"), fps=s.get("fps"), frames=s.get("frames"),
                       keyframes=s.get("keyframes"), trajectory_length=s.get("trajectory_length"))
            if suite.geometry:
                g = _geometry(out / name, path)
                if g:
                    row.update(g)
        rows.append(row)
    results = {"suite": suite.name, "root": str(root), "tuning": base.tuning.mode,
               "calibrated": base.calibrated, "missing": missing, "rows": rows, "average": _average(rows)}
    (out / "results.json").write_text(json.dumps(results, indent=2))
    md = markdown_table(suite, results)
    (out / "results.md").write_text(md)
    return results


def _given(d: dict) -> dict:
    """``d`` without the None values (flags not given) and the sections left empty."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            v = _given(v)
            if not v:
                continue
        if v is not None:
            out[k] = v
    return out


def load_config_copy(base: RunConfig) -> RunConfig:
    """A deep copy of ``base`` (each sequence changes its own copy)."""
    return config_from_dict(base.to_dict())


def _average(rows: list[dict]) -> dict[str, float | None]:
    avg: dict[str, float | None] = {}
    for key in ("ate_rmse", "fps", "accuracy", "completion", "chamfer"):
        vals = [r[key] for r in rows if r.get(key) is not None]
        avg[key] = sum(vals) / len(vals) if vals and len(vals) == len(rows) else None
    return avg


def _f(v: Any, nd: int = 3) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def markdown_table(suite: Suite, results: dict) -> str:
    """The paper-style table: one column per sequence plus the average, rows ATE (and geometry) and frames/s."""
    rows = results["rows"]
    cols = [suite.short(r["sequence"]) for r in rows] + ["avg"]
    mode = "calibrated" if results["calibrated"] else "uncalibrated"
    lines = [f"**{suite.name}** (tuning {results['tuning']}, {mode})",
             "", "| metric | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    metrics = [("ATE (m)", "ate_rmse", 3)]
    if suite.geometry:
        metrics += [("Acc", "accuracy", 3), ("Comp", "completion", 3), ("Chamfer", "chamfer", 3)]
    metrics.append(("frames/s", "fps", 1))
    for label, key, nd in metrics:
        vals = [_f(r.get(key), nd) for r in rows] + [_f(results["average"].get(key), nd)]
        lines.append(f"| {label} | " + " | ".join(vals) + " |")
    failed = [r["sequence"] for r in rows if r.get("exit_code") not in (0, None)]
    if failed:
        lines += ["", f"failed: {', '.join(failed)}"]
    if results["missing"]:
        lines += ["", f"not found under the root: {', '.join(results['missing'])}"]
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    """Arguments of online3r-bench."""
    p = argparse.ArgumentParser(prog="online3r-bench", description="Run online3r-app on every sequence of a "
                                "benchmark and print the paper-style table (Markdown + JSON).")
    p.add_argument("suite", choices=sorted(SUITES), help="benchmark: tum (fr1), 7scenes, nrgbd")
    p.add_argument("root", type=Path, help="folder holding the benchmark as its official download unpacks")
    p.add_argument("--calibrated", action="store_true", help="use the datasets' intrinsics (calibrated mode)")
    p.add_argument("--tuning", choices=TUNING_MODES, default=None,
                   help="prompt tuning mode (default full; off with the oracle predictor)")
    p.add_argument("--checkpoint", help="MASt3R checkpoint (default: the bundled demo network)")
    p.add_argument("--predictor", choices=("network", "oracle"), default=None, help="network (default) or oracle")
    p.add_argument("--device", default=None, help="torch device (default auto)")
    p.add_argument("--sequences", nargs="+", help="only these sequences (names or the table's short names)")
    p.add_argument("--max-frames", type=int, help="at most N frames per sequence (quick checks)")
    p.add_argument("--single-process", action="store_true", help="run each sequence in one process")
    p.add_argument("--config", help="YAML run config applied to every sequence")
    p.add_argument("--out", type=Path, help="results folder (default ./online3r-bench/<suite>)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Console entry point of online3r-bench."""
    # lazy: as app.cli.main, the run machinery stays out of --help
    from app.outdir import OutputError
    from frontend.sources import SourceError

    args = build_parser().parse_args(argv)
    try:
        if not args.root.is_dir():
            raise BadInput(f"benchmark root {args.root} is not a folder")
        base = load_config(args.config) if args.config else RunConfig()
        flags: dict = {"tuning": {"mode": args.tuning},
                       "model": {"checkpoint": args.checkpoint, "predictor": args.predictor, "device": args.device},
                       "source": {"max_frames": args.max_frames},
                       "runtime": {"single_process": True if args.single_process else None},
                       "calibrated": True if args.calibrated else None}
        base = config_from_dict(_given(flags), base=base)
        suite = SUITES[args.suite]
        out = args.out or Path("online3r-bench") / suite.name
        results = run_suite(suite, args.root, out=out, base=base, only=args.sequences)
    except (BadInput, ConfigError, OutputError, SourceError) as exc:
        print(f"online3r-bench: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("online3r-bench: interrupted", file=sys.stderr)
        return 130
    print(markdown_table(suite, results))
    print(f"online3r-bench: results in {out / 'results.md'} and {out / 'results.json'}", file=sys.stderr)
    return EXIT_OK if all(r.get("exit_code") == 0 for r in results["rows"]) else EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
