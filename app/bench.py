"""``online3r-bench SUITE ROOT``: run the app headless on every sequence of a benchmark and print the paper's table.

Suites and the layout of ROOT (as the official downloads unpack):

* ``tum`` - TUM RGB-D fr1: ``ROOT/rgbd_dataset_freiburg1_{360,desk,desk2,floor,plant,room,rpy,teddy,xyz}/``;
* ``7scenes`` - 7-Scenes, MASt3R-SLAM's list (``seq-01`` of each scene):
  ``ROOT/{chess,fire,heads,office,pumpkin,redkitchen,stairs}/seq-01/``;
* ``nrgbd`` - NRGBD: ``ROOT/{breakfast_room,complete_kitchen,green_room,grey_white_room,kitchen,morning_apartment,
  staircase,thin_geometry,whiteroom}/``;
* ``shift`` / ``indomain`` - the synthetic domain-shift suite and its in-domain control (``synth.suites``: fixed
  seeds, 150 frames at 128x96, ``gt.ply`` and ``calibration.yaml``), ``ROOT/<sequence>/`` as ``online3r-synth
  --suite NAME --out ROOT`` writes it; ``--build`` renders the missing ones first. ``indomain`` also runs the bundled
  demo sequence (``app/demo_sequence``).

``--modes off local global full second upper`` runs each sequence once per tuning mode, the modes of one sequence
one after the other (so that load on the machine affects them alike); ``second`` is ``full`` started from the prompt
the sequence's ``full`` run saved (``--prompt``); ``upper`` is ``full`` tuned on the ground-truth pointmaps instead
of the fused ones (``tuning.target ground_truth``, a diagnostic upper bound; only the suites with exact depth:
``shift`` and ``indomain``). Each run goes to ``OUT/<sequence>/<mode>/`` and the table has one
row per sequence and mode, ATE also in % of the ground-truth path length, the tracked fraction (frames not lost),
frames/s and its ratio to ``off``, and per mode the averages and their change against ``off``. The synthetic suites
run all six modes unless ``--modes`` or ``--tuning`` says otherwise.

Without ``--modes``, each sequence's run goes to ``OUT/<sequence>/`` (``online3r-app`` outputs); the table (per
sequence and average ATE RMSE in m, frames/s, and Acc / Comp / Chamfer where the suite has geometry and the
evaluation package can score it) is printed as Markdown and written to ``OUT/results.md`` and
``OUT/results.json``. Sequences missing under ROOT are listed and skipped; ``--sequences`` picks a subset.
Exit code 0 when every selected sequence ran, 1 when some run failed, 2 for bad input (no sequence found, bad
flags), 130 when interrupted (the table of the finished rows is written).

Each row is a job (``app.executors.BenchJob``) run by an executor: by default one after the other in this process;
with ``--ray ADDRESS`` as Ray tasks on a cluster (``local``: a Ray instance on this machine), a ``second`` row after
its sequence's ``full`` row, each run retried once, the rows gathered into the same tables as they arrive
(``app/executors.py``, ``docs/cluster.md``). ``results.json`` records the ``executor`` and per row the ``node`` that
ran it and its ``attempts``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.config import TUNING_MODES, ConfigError, RunConfig, config_from_dict, load_config
from app.demo import DEMO_SEQUENCE
from app.executors import BenchJob, Executor, RayExecutor, SequentialExecutor, failed_row, import_ray
from app.lifecycle import EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_OK, BadInput
from synth.suites import SUITES as SYNTH_SUITES
from synth.suites import write_suite

TUM_FR1 = tuple(f"rgbd_dataset_freiburg1_{s}" for s in ("360", "desk", "desk2", "floor", "plant", "room", "rpy",
                                                          "teddy", "xyz"))
SEVEN_SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
NRGBD = ("breakfast_room", "complete_kitchen", "green_room", "grey_white_room", "kitchen", "morning_apartment",
         "staircase", "thin_geometry", "whiteroom")

BENCH_MODES = ("off", "local", "global", "full", "second", "upper")
"""Rows of ``--modes``: the tuning modes, ``second``: ``full`` from the prompt of the sequence's ``full`` run, and
``upper``: ``full`` on the ground-truth target (``tuning.target ground_truth``; suites with ``Suite.depth`` only)."""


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
    synth: str | None = None
    """Name of the ``synth.suites`` suite that ``--build`` renders under ROOT (None: a downloaded benchmark)."""
    extra: tuple[tuple[str, Path], ...] = ()
    """Sequences outside ROOT, ``(name, absolute path)``, run before the others (the bundled demo sequence)."""
    depth: bool = False
    """True when every sequence has exact ground-truth depth (rendered), so the ``upper`` row can run."""

    def short(self, seq: str) -> str:
        """Column name of a sequence (the paper's abbreviations)."""
        return seq.replace("rgbd_dataset_freiburg1_", "")


SUITES = {
    "tum": Suite("tum", TUM_FR1, "{seq}", "tum", False),
    "7scenes": Suite("7scenes", SEVEN_SCENES, "{seq}/seq-01", "7scenes", True),
    "nrgbd": Suite("nrgbd", NRGBD, "{seq}", "nrgbd", True),
    "shift": Suite("shift", tuple(q.name for q in SYNTH_SUITES["shift"]), "{seq}", "tum", True, synth="shift",
                   depth=True),
    "indomain": Suite("indomain", ("demo", *(q.name for q in SYNTH_SUITES["indomain"])), "{seq}", "tum", True,
                      synth="indomain", extra=(("demo", DEMO_SEQUENCE),), depth=True),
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
    extra = dict(suite.extra)
    for n in names:
        p = extra[n] if n in extra else root / suite.layout.format(seq=n)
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


def run_suite(suite: Suite, root: Path, *, out: Path, base: RunConfig, only: list[str] | None = None,
              modes: list[str] | None = None, executor: Executor | None = None) -> dict:
    """Run every present sequence (once per mode of ``modes``, see the module docstring; once with ``base`` when
    None) with ``executor`` (default: :class:`app.executors.SequentialExecutor`); returns the results (also written
    to ``out/results.json`` after every row)."""
    executor = executor or SequentialExecutor()
    if modes is not None:
        return _run_modes(suite, root, out=out, base=base, only=only, modes=modes, executor=executor)
    present, missing = find_sequences(suite, root, only)
    if not present:
        raise BadInput(f"no {suite.name} sequence found under {root} (expected e.g. "
                       f"{root / suite.layout.format(seq=suite.sequences[0])})")
    out.mkdir(parents=True, exist_ok=True)
    jobs = []
    for name, path in present:
        change = {"source": {"dataset": str(path.absolute()), "dataset_format": suite.fmt}}
        jobs.append(_job(suite, name, path, None, change=change, base=base, run_dir=out / name))

    def write(rows: list[dict]) -> dict:
        results = {"suite": suite.name, "root": str(root), "tuning": base.tuning.mode,
                   "calibrated": base.calibrated, "missing": missing, "executor": executor.name,
                   **executor.describe(), "rows": rows, "average": _average(rows)}
        (out / "results.json").write_text(json.dumps(results, indent=2))
        (out / "results.md").write_text(markdown_table(suite, results))
        return results

    return _Table(jobs, write).run(executor)


def _job(suite: Suite, name: str, path: Path, mode: str | None, *, change: dict, base: RunConfig, run_dir: Path,
         needs: tuple[str, str | None] | None = None) -> BenchJob:
    """The job of one row: ``base`` with ``change``, the viewer off and the run folder set."""
    cfg = config_from_dict(change, base=load_config_copy(base))
    cfg.viewer.enabled = False
    cfg.output.out = str(run_dir.absolute())
    return BenchJob(sequence=name, mode=mode, config=cfg.to_dict(), dataset=str(path.absolute()),
                    out=str(run_dir.absolute()), geometry=suite.geometry, needs=needs)


class _Table:
    """The rows of a table as they arrive, in table order (the jobs'), rewritten after every row."""

    def __init__(self, jobs: list[BenchJob], write) -> None:
        self.jobs, self.write = jobs, write
        self.rows: dict[tuple[str, str | None], dict[str, Any]] = {}
        self.results: dict = {}

    def add(self, job: BenchJob, row: dict[str, Any]) -> None:
        self.rows[job.key] = {k: v for k, v in row.items() if not k.startswith("_")}  # _prompt: for `second` only
        self.flush()

    def flush(self) -> None:
        self.results = self.write([self.rows[j.key] for j in self.jobs if j.key in self.rows])

    def run(self, executor: Executor) -> dict:
        try:
            executor.run(self.jobs, run_job=run_job, on_row=self.add)
        except KeyboardInterrupt:
            self.flush()  # the table of the finished rows
            raise
        return self.results


def run_job(job: BenchJob, prior: dict[str, Any] | None) -> dict[str, Any]:
    """One row: the app run of ``job`` (on the machine that runs the job), its summary and scores. A ``second`` job
    starts from the prompt in ``prior``, its ``full`` row (``_prompt``: the path and the bytes, written into this
    run's folder when that path does not hold them here); a ``full`` row carries its prompt so."""
    cfg = config_from_dict(job.config)
    if job.mode == "second":
        prompt = _start_prompt(job, prior)
        if prompt is None:
            return failed_row(job, "the full run saved no prompt "
                              f"({Path(job.out).parent / 'full' / 'prompt.safetensors'})")
        cfg = config_from_dict({"model": {"prompt": str(prompt)}}, base=cfg)
    row = _run_one(cfg, name=job.sequence, path=Path(job.dataset), out=Path(job.out), geometry=job.geometry)
    if job.mode is not None:
        row = {"mode": job.mode, **row}
    saved = Path(job.out) / "prompt.safetensors"
    if job.mode == "full" and saved.is_file():
        row["_prompt"] = {"path": str(saved), "bytes": saved.read_bytes()}
    return row


def _start_prompt(job: BenchJob, prior: dict[str, Any] | None) -> Path | None:
    """Where a ``second`` job's starting prompt lies on this machine (None: its full run saved none)."""
    got = (prior or {}).get("_prompt")
    if not got:
        return None
    path = Path(got["path"])
    if path.is_file() and path.read_bytes() == got["bytes"]:  # a shared folder, or the same machine
        return path
    local = Path(job.out) / "start_prompt.safetensors"
    local.parent.mkdir(parents=True, exist_ok=True)
    local.write_bytes(got["bytes"])
    return local


def summary_row(s: dict[str, Any]) -> dict[str, Any]:
    """A table row's figures from one run's ``summary.json``: ATE (m, % of the path), frames/s, counts, tracked
    fraction, the tuner's niceness relative to the tracker, ``ms_per_frame`` (the tracker's stages,
    ``stage_ms_per_frame``; ``tracker_ms`` its total) and ``peak_private_mib`` per process (``memory``; ``peak_mib``
    the largest)."""
    row: dict[str, Any] = dict(ate_rmse=s.get("ate_rmse"), fps=s.get("fps"), frames=s.get("frames"),
                               keyframes=s.get("keyframes"), trajectory_length=s.get("trajectory_length"),
                               lost_frames=s.get("lost_frames"), relocalisations=s.get("relocalisations"),
                               tuning_steps=(s.get("tuning") or {}).get("steps"))
    if row["ate_rmse"] is not None and row["trajectory_length"]:
        row["ate_pct"] = 100.0 * row["ate_rmse"] / row["trajectory_length"]
    if row["frames"]:
        row["tracked"] = 1.0 - (row["lost_frames"] or 0) / row["frames"]
    info = s.get("worker_info") or {}
    if "tuner" in info and "tracker" in info and "nice" in info["tuner"]:
        row["tuner_nice"] = info["tuner"]["nice"] - info["tracker"].get("nice", 0)
    ms = s.get("stage_ms_per_frame") or {}
    row["ms_per_frame"] = ms
    row["tracker_ms"] = ms.get("tracker_total")
    mem = {role: round(m["peak_private_bytes"] / 2**20) for role, m in (s.get("memory") or {}).items()
           if isinstance(m, dict) and "peak_private_bytes" in m}
    row["peak_private_mib"] = mem
    row["peak_mib"] = max(mem.values()) if mem else None
    return row


def per_run_lines(rows: list[dict]) -> list[str]:
    """Markdown lines after a table: one per run, the tracker's ms per frame by stage and the peak private memory
    of each process (none when no run has either)."""
    out = []
    for r in rows:
        ms = " ".join(f"{k} {v:.1f}" for k, v in sorted((r.get("ms_per_frame") or {}).items()))
        mem = " ".join(f"{k} {v}" for k, v in sorted((r.get("peak_private_mib") or {}).items()))
        if ms or mem:
            name = r["sequence"] + (f" / {MODE_LABELS[r['mode']]}" if "mode" in r else "")
            out.append(f"- {name}: ms/frame {ms or '-'}; peak private MiB {mem or '-'}")
    if not out:
        return []
    return ["", "Per run: the tracker's milliseconds per frame by stage; peak private memory per process:", "", *out]


def _run_one(cfg: RunConfig, *, name: str, path: Path, out: Path, geometry: bool) -> dict[str, Any]:
    """Run the app with ``cfg`` on ``path`` into ``out``; the row of the table (``summary.json`` and scores)."""
    from app.run import run  # lazy: the run machinery (zmq, frame sources) stays out of --help

    cfg.viewer.enabled = False
    cfg.output.out = str(out)
    try:
        code = run(cfg)
    except (BadInput, ConfigError, ValueError) as exc:
        print(f"online3r-bench: {name}: {exc}", file=sys.stderr)
        return {"sequence": name, "exit_code": EXIT_BAD_INPUT, "error": str(exc)}
    if code == EXIT_INTERRUPTED:  # the app caught Ctrl-C / SIGTERM and stopped its run: stop the table too
        raise KeyboardInterrupt
    row: dict[str, Any] = {"sequence": name, "exit_code": code}
    summ = out / "summary.json"
    if summ.exists():
        row.update(summary_row(json.loads(summ.read_text())))
        if geometry:
            g = _geometry(out, path)
            if g:
                row.update(g)
    return row


def _run_modes(suite: Suite, root: Path, *, out: Path, base: RunConfig, only: list[str] | None,
               modes: list[str], executor: Executor) -> dict:
    bad = [m for m in modes if m not in BENCH_MODES]
    if bad or not modes:
        raise BadInput(f"--modes takes {', '.join(BENCH_MODES)}, got {modes}")
    if "second" in modes and "full" not in modes[:modes.index("second")]:
        raise BadInput("--modes: 'second' starts from the prompt of the sequence's full run; list full before it")
    if "upper" in modes and not suite.depth:
        raise BadInput(f"--modes upper tunes on exact ground-truth depth, which only the synthetic suites have "
                       f"(shift, indomain), not {suite.name}")
    present, missing = find_sequences(suite, root, only)
    if not present:
        raise BadInput(f"no {suite.name} sequence found under {root} (expected e.g. "
                       f"{root / suite.layout.format(seq=suite.sequences[0])})")
    out.mkdir(parents=True, exist_ok=True)
    jobs = []
    for name, path in present:
        for mode in modes:
            change: dict[str, Any] = {"source": {"dataset": str(path.absolute()), "dataset_format": suite.fmt},
                                      "tuning": {"mode": "full" if mode in ("second", "upper") else mode}}
            if mode == "upper":
                change["tuning"]["target"] = "ground_truth"
            needs = (name, "full") if mode == "second" else None  # run_job adds the full run's prompt
            jobs.append(_job(suite, name, path, mode, change=change, base=base, run_dir=out / name / mode,
                             needs=needs))
    return _Table(jobs, lambda rows: _write_modes(suite, root, out=out, base=base, modes=modes, rows=rows,
                                                  missing=missing, n_sequences=len(present),
                                                  executor=executor)).run(executor)


def _with_fps_vs_off(rows: list[dict]) -> list[dict]:
    """``rows`` with ``fps_vs_off``: each row's frames/s over its sequence's ``off`` row's."""
    off = {r["sequence"]: r.get("fps") for r in rows if r.get("mode") == "off"}
    out = []
    for r in rows:
        r = dict(r)
        r.pop("fps_vs_off", None)
        if off.get(r["sequence"]) and r.get("fps") is not None:
            r["fps_vs_off"] = r["fps"] / off[r["sequence"]]
        out.append(r)
    return out


def _write_modes(suite: Suite, root: Path, *, out: Path, base: RunConfig, modes: list[str], rows: list[dict],
                 missing: list[str], n_sequences: int, executor: Executor) -> dict:
    rows = _with_fps_vs_off(rows)
    results = {"suite": suite.name, "root": str(root), "modes": modes, "calibrated": base.calibrated,
               "single_process": base.runtime.single_process, "tuner_nice": base.runtime.tuner_nice,
               "max_frames": base.source.max_frames, "image_size": base.model.image_size,
               "missing": missing, "executor": executor.name, **executor.describe(), "rows": rows,
               "average": _mode_averages(rows, modes, n_sequences=n_sequences)}
    (out / "results.json").write_text(json.dumps(results, indent=2))
    (out / "results.md").write_text(markdown_modes(suite, results))
    return results


MODE_METRICS = ("ate_rmse", "ate_pct", "tracked", "accuracy", "completion", "chamfer", "fps", "fps_vs_off")
"""Per-row metrics the mode tables average."""


def _mode_averages(rows: list[dict], modes: list[str], *, n_sequences: int) -> dict[str, dict[str, Any]]:
    """Per mode: the mean of each metric over the sequences that have it (``n``: how many), and for ATE and the
    geometry the relative change against ``off`` over the sequences both modes have (negative = lower = better)."""
    out: dict[str, dict[str, Any]] = {}
    by = {(r["sequence"], r["mode"]): r for r in rows}
    seqs = list(dict.fromkeys(r["sequence"] for r in rows))
    for mode in modes:
        avg: dict[str, Any] = {"sequences": n_sequences}
        for key in MODE_METRICS:
            vals = [by[(q, mode)][key] for q in seqs if by.get((q, mode), {}).get(key) is not None]
            avg[key] = sum(vals) / len(vals) if vals else None
            avg[f"{key}_n"] = len(vals)
        if "off" in modes:
            for key in ("ate_rmse", "ate_pct", "accuracy", "completion", "chamfer"):
                both = [q for q in seqs if by.get((q, mode), {}).get(key) is not None
                        and by.get((q, "off"), {}).get(key) is not None]
                if both:
                    a = sum(by[(q, mode)][key] for q in both) / len(both)
                    b = sum(by[(q, "off")][key] for q in both) / len(both)
                    avg[f"{key}_vs_off"] = a / b - 1.0 if b else None
        out[mode] = avg
    return out


MODE_LABELS = {"off": "off", "local": "local", "global": "global", "full": "full", "second": "full, 2nd pass",
               "upper": "full on ground truth"}
"""Table labels of the ``--modes`` rows."""


def _pct(v: Any) -> str:
    return "-" if v is None else f"{100 * v:+.1f} %"


def _avg_cell(a: dict, key: str, nd: int) -> str:
    """An average's cell, with ``(n/N)`` when only n of the N sequences have the metric."""
    v = _f(a.get(key), nd)
    n = a.get(f"{key}_n")
    return v if n in (None, a["sequences"]) or v == "-" else f"{v} ({n}/{a['sequences']})"


def markdown_modes(suite: Suite, results: dict) -> str:
    """The ``--modes`` tables: one row per sequence and mode (in run order), then one per mode with averages."""
    calib = "calibrated" if results["calibrated"] else "uncalibrated"
    proc = "single-process" if results["single_process"] else "multiprocess"
    frames = f", at most {results['max_frames']} frames" if results.get("max_frames") else ""
    size = {None: "auto", 0: "native"}.get(results.get("image_size"), results.get("image_size"))
    lines = [f"**{suite.name}** ({calib}, {proc}, network input {size}, runtime.tuner_nice {results['tuner_nice']}"
             f"{frames})", "",
             "| sequence | tuning | ATE (m) | ATE (% path) | tracked | Acc (m) | Comp (m) | Chamfer (m) | frames/s "
             "| fps / off |", "|---" * 10 + "|"]
    for r in results["rows"]:
        if r.get("exit_code") not in (0, None) and r.get("ate_rmse") is None:
            lines.append(f"| {r['sequence']} | {MODE_LABELS[r['mode']]} | failed (exit {r.get('exit_code')}) "
                         + "| - " * 7 + "|")
            continue
        lines.append(f"| {r['sequence']} | {MODE_LABELS[r['mode']]} | {_f(r.get('ate_rmse'))} | "
                     f"{_f(r.get('ate_pct'), 2)} | {_f(r.get('tracked'), 2)} | {_f(r.get('accuracy'))} | "
                     f"{_f(r.get('completion'))} | {_f(r.get('chamfer'))} | {_f(r.get('fps'), 2)} | "
                     f"{_f(r.get('fps_vs_off'), 2)} |")
    lines += ["", f"**{suite.name}, average over {len(dict.fromkeys(r['sequence'] for r in results['rows']))} "
              "sequences** (change against off over the sequences both rows have; negative = lower = better)", "",
              "| tuning | ATE (m) | ATE (% path) | tracked | Acc (m) | Comp (m) | Chamfer (m) | frames/s | fps / off "
              "| ATE vs off | ATE % vs off | Acc vs off | Chamfer vs off |", "|---" * 13 + "|"]
    for mode, a in results["average"].items():
        cells = [_avg_cell(a, k, nd) for k, nd in (("ate_rmse", 3), ("ate_pct", 2), ("tracked", 2), ("accuracy", 3),
                                                   ("completion", 3), ("chamfer", 3), ("fps", 2), ("fps_vs_off", 2))]
        lines.append(f"| {MODE_LABELS[mode]} | " + " | ".join(cells) + " |"
                     f" {_pct(a.get('ate_rmse_vs_off'))} | {_pct(a.get('ate_pct_vs_off'))} "
                     f"| {_pct(a.get('accuracy_vs_off'))} | {_pct(a.get('chamfer_vs_off'))} |")
    lines += per_run_lines(results["rows"])
    failed = sorted({f"{r['sequence']}/{r['mode']}" for r in results["rows"] if r.get("exit_code") not in (0, None)})
    if failed:
        lines += ["", f"runs with a non-zero exit code: {', '.join(failed)}"]
    if results["missing"]:
        lines += ["", f"not found under the root: {', '.join(results['missing'])}"]
    return "\n".join(lines) + "\n"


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
    for key in ("ate_rmse", "fps", "accuracy", "completion", "chamfer", "tracker_ms", "peak_mib"):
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
    metrics += [("frames/s", "fps", 1), ("tracker ms/frame", "tracker_ms", 1), ("peak MiB (largest process)",
                                                                              "peak_mib", 0)]
    for label, key, nd in metrics:
        vals = [_f(r.get(key), nd) for r in rows] + [_f(results["average"].get(key), nd)]
        lines.append(f"| {label} | " + " | ".join(vals) + " |")
    lines += per_run_lines(rows)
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
    p.add_argument("suite", choices=sorted(SUITES), help="benchmark: tum (fr1), 7scenes, nrgbd, or the synthetic "
                   "shift / indomain suites")
    p.add_argument("root", type=Path, help="folder holding the benchmark as its official download unpacks")
    p.add_argument("--calibrated", action="store_true", help="use the datasets' intrinsics (calibrated mode)")
    p.add_argument("--tuning", choices=TUNING_MODES, default=None,
                   help="prompt tuning mode (default full; off with the oracle predictor)")
    p.add_argument("--checkpoint", help="MASt3R checkpoint (default: the bundled demo network)")
    p.add_argument("--predictor", choices=("network", "oracle"), default=None, help="network (default) or oracle")
    p.add_argument("--device", default=None, help="torch device (default auto)")
    p.add_argument("--image-size", type=int, choices=(0, 224, 512), default=None,
                   help="network input size (the app's --image-size; default 512, and 0 = the sequences' own size "
                   "for shift / indomain, rendered at the demo network's 128x96)")
    p.add_argument("--sequences", nargs="+", help="only these sequences (names or the table's short names)")
    p.add_argument("--max-frames", type=int, help="at most N frames per sequence (quick checks)")
    p.add_argument("--single-process", action="store_true", help="run each sequence in one process")
    p.add_argument("--config", help="YAML run config applied to every sequence")
    p.add_argument("--out", type=Path, help="results folder (default ./online3r-bench/<suite>)")
    p.add_argument("--modes", nargs="+", choices=BENCH_MODES, default=None,
                   help="one run per sequence and mode, interleaved per sequence (second: full from the prompt of "
                   "the full run; upper: full on the ground-truth target, shift / indomain only); default for "
                   "shift / indomain: all six, else one run with --tuning")
    p.add_argument("--build", action="store_true", help="shift / indomain: first render the sequences missing "
                   "under ROOT (online3r-synth --suite)")
    p.add_argument("--ray", metavar="ADDRESS", help="run every (sequence, mode) as a Ray task: 'local' starts Ray on "
                   "this machine, else the address of a running cluster (HOST:6379 on a cluster node, or "
                   "ray://HOST:10001); ROOT and --out must be paths every node sees (docs/cluster.md; needs the "
                   "cluster extra: pip install -e .[cluster])")
    p.add_argument("--ray-cpus-per-task", type=float, metavar="N", help="CPUs each Ray task reserves (default 1 "
                   "for --single-process runs, else 4, at most the largest node's)")
    p.add_argument("--ray-gpus-per-task", type=float, metavar="N", help="GPUs each Ray task reserves (default 1 "
                   "when --device is cuda, or auto and the cluster has GPUs; else 0)")
    return p


def make_executor(args: argparse.Namespace, base: RunConfig) -> Executor:
    """The executor the flags ask for: Ray with --ray, else sequential."""
    if args.ray is None:
        given = [f for f, v in (("--ray-cpus-per-task", args.ray_cpus_per_task),
                                ("--ray-gpus-per-task", args.ray_gpus_per_task)) if v is not None]
        if given:
            raise BadInput(f"{' and '.join(given)} apply to --ray runs only; add --ray ADDRESS")
        return SequentialExecutor()
    return RayExecutor(args.ray, cpus_per_task=args.ray_cpus_per_task, gpus_per_task=args.ray_gpus_per_task,
                       device=base.model.device, single_process=base.runtime.single_process)


def main(argv: list[str] | None = None) -> int:
    """Console entry point of online3r-bench."""
    # lazy: as app.cli.main, the run machinery stays out of --help
    from app.outdir import OutputError
    from frontend.sources import SourceError

    args = build_parser().parse_args(argv)
    executor: Executor | None = None
    try:
        if args.ray is not None:
            import_ray()  # before anything runs: without Ray, say how to install it
        suite = SUITES[args.suite]
        if args.build:
            if suite.synth is None:
                raise BadInput(f"--build renders the synthetic suites only (shift, indomain), not {suite.name}")
            write_suite(suite.synth, args.root)
        if not args.root.is_dir():
            raise BadInput(f"benchmark root {args.root} is not a folder")
        base = load_config(args.config) if args.config else RunConfig()
        image_size = args.image_size
        if image_size is None and suite.synth is not None and base.model.image_size is None:
            image_size = 0  # the synthetic suites are rendered at the demo network's own input size
        flags: dict = {"tuning": {"mode": args.tuning},
                       "model": {"checkpoint": args.checkpoint, "predictor": args.predictor, "device": args.device,
                                 "image_size": image_size},
                       "source": {"max_frames": args.max_frames},
                       "runtime": {"single_process": True if args.single_process else None},
                       "calibrated": True if args.calibrated else None}
        base = config_from_dict(_given(flags), base=base)
        out = args.out or Path("online3r-bench") / suite.name
        modes = args.modes
        if modes is None and suite.synth is not None and args.tuning is None:
            modes = list(BENCH_MODES)
        executor = make_executor(args, base)
        results = run_suite(suite, args.root, out=out, base=base, only=args.sequences, modes=modes,
                            executor=executor)
    except (BadInput, ConfigError, OutputError, SourceError) as exc:
        print(f"online3r-bench: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("online3r-bench: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if isinstance(executor, RayExecutor):
            executor.close()
    print(markdown_table(suite, results) if modes is None else markdown_modes(suite, results))
    print(f"online3r-bench: results in {out / 'results.md'} and {out / 'results.json'}", file=sys.stderr)
    return EXIT_OK if all(r.get("exit_code") == 0 for r in results["rows"]) else EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
