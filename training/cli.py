"""``online3r-train-demo``: make pair pools, train, evaluate and export the bundled demo network.

Subcommands::

    online3r-train-demo pool   --out runs/pool_train --capacity 9600 [--family apartment,office,workshop] [--seed 1]
    online3r-train-demo train  --pool runs/pool_train --out runs/demo [--eval-pool runs/pool_val] ...
    online3r-train-demo eval   --weights runs/demo/last.pt --pool runs/pool_val [--json FILE]
    online3r-train-demo export --run runs/demo --out model/weights/demo.safetensors
    online3r-train-demo track  --weights model/weights/demo.safetensors --sequence app/demo_sequence
    online3r-train-demo descpath --weights model/weights/demo.safetensors --pool runs/pool_ft --out NEW.safetensors
    online3r-train-demo card   --weights model/weights/demo.safetensors --evals train=E1.json stripes=E2.json ...

Exit codes: 0 ok, 1 internal error, 2 bad input, 130 interrupted. ``train`` resumes from ``OUT/last.pt`` when it
exists; ``--init-weights FILE`` starts from bundled weights with a fresh optimizer state.
"""

from __future__ import annotations

import json
import signal
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated

import torch
import tyro

from frontend.network import NetworkPredictor
from model.checkpoint import load_checkpoint
from model.config import MASt3RConfig
from model.errors import ModelError
from model.network import MASt3R
from model.prompt_io import load_prompt
from training.checkpoint import TrainCheckpointError, export_weights, load_train_checkpoint
from training.config import TrainConfig
from training.desc_finetune import DescPathConfig, add_patch_path, finetune
from training.evaluate import evaluate_pairs
from training.loop import train
from training.model_card import write_model_card
from training.pool import PairPool, PoolError, generate_pool
from training.synth_pairs import SynthSource, synth_pair_config
from training.track_eval import oracle_predictor, track_sequence

REPO = Path(__file__).resolve().parents[1]
DEMO_SEQUENCE = REPO / "app" / "demo_sequence"
"""The bundled held-out demo sequence (TUM layout, written by ``online3r-synth``)."""
DEMO_WEIGHTS = REPO / "model" / "weights" / "demo.safetensors"
"""The bundled demo network."""


@dataclass
class PoolCommand:
    """Render a pool of training pairs from ``synth`` camera paths (resumable: run again to continue)."""

    out: str
    """Pool folder to create or continue."""
    capacity: int = 9600
    """Number of pairs."""
    family: str = "apartment,office,workshop"
    """``synth`` scene family, or several joined by commas (training: apartment, office, workshop; held out:
    neon, lowtex)."""
    max_gap: int = 20
    """Largest frame gap of a pair (30 frames/s paths)."""
    path_frames: int = 240
    """Poses per camera path; a loop path turns 360 degrees over them (150: about 2.4 degrees per frame, the
    demo sequence's rate; 240: 1.5)."""
    seed: int = 1
    """Base seed (use different seeds for training and held-out pools)."""
    threads: int = 1
    """CPU threads for torch."""
    workers: int = 1
    """Rendering processes (use the machine's cores on a GPU machine; the pool is identical either way)."""
    width: int = 128
    """Image width, pixels (a multiple of 16)."""
    height: int = 96
    """Image height, pixels (a multiple of 16)."""
    noise: float = 0.01
    """Pixel noise standard deviation (intensity in [0, 1])."""
    min_overlap: float = 0.3
    """Drop pairs where fewer view-2 pixels than this fraction have a ground-truth correspondence."""


@dataclass
class EvalCommand:
    """Evaluate weights on a held-out pool (stage-1 and matching criteria)."""

    weights: str
    """A training checkpoint (``last.pt``) or an exported ``.safetensors``."""
    pool: str
    """Held-out pool folder."""
    pairs: int | None = None
    """Evaluate only the first N pairs (default: all)."""
    match: bool = True
    """Also run the frontend matcher (matching criterion)."""
    prompt: str | None = None
    """Condition the network with this prompt (``prompt.safetensors`` of an ``online3r-app`` run); the result then
    also holds ``prompt_scale``, how much the prompt rescales the output against the zero prompt."""
    decompose: bool = False
    """Also decompose the matching figure: ground-truth pointmaps with the network's descriptors, and projective
    matching alone (no descriptor refinement) with predicted and ground-truth pointmaps (needs matching on)."""
    json: str | None = None
    """Also write the result to this JSON file."""
    threads: int = 1
    """CPU threads for torch."""
    device: str = "cpu"
    """Torch device."""


@dataclass
class ExportCommand:
    """Export a run's network as bundled weights (float16 safetensors + JSON config)."""

    run: str
    """Run folder holding ``last.pt``."""
    out: str = "model/weights/demo.safetensors"
    """Output ``.safetensors`` path (the ``.json`` is written beside it)."""
    full_precision: bool = False
    """Store float32 instead of float16."""


@dataclass
class TrackCommand:
    """Stage-2 check: track a TUM-layout sequence with the frontend (no backend) and report the ATE."""

    sequence: str = str(DEMO_SEQUENCE)
    """Sequence folder (TUM layout with groundtruth.txt, e.g. written by online3r-synth)."""
    weights: str | None = None
    """Network weights (``last.pt`` or ``.safetensors``); None with ``--oracle``."""
    oracle: bool = False
    """Use the frontend's oracle predictor (ground-truth depth and poses) instead of a network."""
    max_frames: int | None = None
    """Track at most this many frames."""
    q_conf: float | None = None
    """Diagnostic: override the tracker's match-quality gate sqrt(Q1 Q2) > 1.5 (stage-2 figures use the default)."""
    calibrated: bool = False
    """Track in calibrated mode (pixel + log-depth residuals) with the sequence's ``calibration.yaml``."""
    json: str | None = None
    """Also write the result to this JSON file."""
    threads: int = 1
    """CPU threads for torch."""


@dataclass
class CardCommand:
    """Write the model card from measured files (exported weights, evaluation JSONs, the run log)."""

    weights: str = str(DEMO_WEIGHTS)
    """Exported weights (the ``.json`` beside it is read too)."""
    evals: tuple[str, ...] = ()
    """Evaluation results as ``NAME=FILE.json`` (the first one decides the verdicts)."""
    log: str = "runs/demo/log.jsonl"
    """The run's learning-curve log."""
    tracks: tuple[str, ...] = ()
    """Stage-2 results of ``online3r-train-demo track --json`` as ``NAME=FILE.json``."""
    hardware: str = "a shared 2-core CPU (torch 1 thread)"
    """Where training ran, in words."""
    notes: str | None = None
    """A Markdown file placed after the recipe (intended use, measured results, limitations)."""
    commands: str | None = None
    """A file with the commands that reproduce the network (shown in a code block)."""
    evaluated: str = ""
    """What the ``--evals`` and ``--tracks`` files measured, in words (shown above their tables)."""
    out: str = "docs/MODEL_CARD.md"
    """Output path."""


@dataclass
class DescPathCommand:
    """Add the linear patch descriptor path and the detached confidence head to a trained network, then
    fine-tune only its descriptor path and confidence (trunk and pointmaps frozen); writes a new checkpoint."""

    weights: str
    """The trained network to start from (``.safetensors`` or ``last.pt``)."""
    pool: str
    """Pair pool for the principal components and the fine-tune."""
    out: str
    """Output ``.safetensors`` (float16, its ``.json`` beside it)."""
    settings: DescPathConfig = field(default_factory=DescPathConfig)
    """Patch path, refinement and fine-tune settings."""
    eval_pool: str | None = None
    """Held-out pool evaluated after the fine-tune (printed as JSON)."""
    log: str | None = None
    """Append the fine-tune's logged rows (JSON lines) to this file."""
    full_precision: bool = False
    """Store float32 instead of float16 (for a checkpoint that training continues from)."""


Command = (Annotated[PoolCommand, tyro.conf.subcommand("pool")]
           | Annotated[TrainConfig, tyro.conf.subcommand("train")]
           | Annotated[EvalCommand, tyro.conf.subcommand("eval")]
           | Annotated[ExportCommand, tyro.conf.subcommand("export")]
           | Annotated[TrackCommand, tyro.conf.subcommand("track")]
           | Annotated[DescPathCommand, tyro.conf.subcommand("descpath")]
           | Annotated[CardCommand, tyro.conf.subcommand("card")])


class BadInput(Exception):
    """A user error: printed as one line, exit code 2."""


def load_network(path: str):
    """A network from a training checkpoint (``.pt``) or an Online3R ``.safetensors`` file (float32, CPU)."""
    p = Path(path)
    if not p.is_file():
        raise BadInput(f"weights file not found: {path}")
    if p.suffix == ".pt":
        state = load_train_checkpoint(p)
        net = MASt3R(MASt3RConfig.from_dict(state["model_config"]))
        net.load_state_dict(state["model"])
        return net.eval(), state
    return load_checkpoint(p), None


def _run_pool(cmd: PoolCommand) -> int:
    torch.set_num_threads(cmd.threads)
    try:
        synth = SynthSource(family=cmd.family, max_gap=cmd.max_gap, path_frames=cmd.path_frames)
        synth.check()
        pairs = synth_pair_config(cmd.width, cmd.height, noise=cmd.noise, min_overlap=cmd.min_overlap)
    except (ValueError, KeyError) as exc:
        raise BadInput(str(exc)) from None
    n = generate_pool(cmd.out, capacity=cmd.capacity, pairs=pairs, seed=cmd.seed, progress=True,
                      workers=cmd.workers, synth=synth)
    print(f"pool {cmd.out}: {n} pairs")
    return 0


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _run_train(cfg: TrainConfig) -> int:
    signal.signal(signal.SIGTERM, _raise_interrupt)  # a killed background run still writes its checkpoint
    summary = train(cfg)
    print(json.dumps(summary))
    return 0


def _run_eval(cmd: EvalCommand) -> int:
    if cmd.decompose and not cmd.match:
        raise BadInput("--decompose needs the matcher: drop --no-match")
    torch.set_num_threads(cmd.threads)
    net, _ = load_network(cmd.weights)
    net = net.to(cmd.device)
    prompt = None
    if cmd.prompt is not None:
        prompt = load_prompt(cmd.prompt, like=net.new_prompt()).prompt.to(cmd.device)
    res = evaluate_pairs(net, PairPool(cmd.pool), n_pairs=cmd.pairs, match=cmd.match, decompose=cmd.decompose,
                         device=cmd.device, prompt=prompt)
    text = json.dumps({"weights": cmd.weights, "pool": cmd.pool, "prompt": cmd.prompt, **res.as_dict()}, indent=1)
    print(text)
    if cmd.json:
        Path(cmd.json).parent.mkdir(parents=True, exist_ok=True)
        Path(cmd.json).write_text(text + "\n")
    return 0


def _run_descpath(cmd: DescPathCommand) -> int:
    torch.set_num_threads(cmd.settings.threads)
    net, _ = load_network(cmd.weights)
    pool = PairPool(cmd.pool)
    new = add_patch_path(net, pool, config=cmd.settings)
    rows = finetune(new, pool, config=cmd.settings, log_path=cmd.log) if cmd.settings.steps else []
    meta = json.loads(Path(cmd.weights).with_suffix(".json").read_text()) if cmd.weights.endswith(
        ".safetensors") else {}
    extra = {**meta.get("training", {}), "descpath": {"from": cmd.weights, "pool": cmd.pool,
                                                      "settings": asdict(cmd.settings),
                                                      "last": rows[-1] if rows else None}}
    w, m = export_weights(new, cmd.out, half=not cmd.full_precision, extra=extra)
    print(f"wrote {w} and {m} (desc_token_scale {new.config.desc_token_scale:.4f})")
    if cmd.eval_pool:
        res = evaluate_pairs(new, PairPool(cmd.eval_pool), n_pairs=96)
        print(json.dumps({"weights": cmd.out, "pool": cmd.eval_pool, **res.as_dict()}, indent=1))
    return 0


def _run_export(cmd: ExportCommand) -> int:
    path = Path(cmd.run) / "last.pt"
    net, state = load_network(str(path))
    extra = {"step": state["step"], "pairs_seen": state["pairs_seen"], "wall_s": round(state["wall_s"], 1),
             "train_config": state["train_config"]}
    pool_meta = Path(state["train_config"].get("pool", "")) / "meta.json"
    if pool_meta.is_file():  # the input the network was trained on: what an app should feed it
        pool = json.loads(pool_meta.read_text())
        pairs = pool["pairs"]
        extra["input"] = {"width": pairs["width"], "height": pairs["height"], "focal_px": pairs["focal"]}
        synth = pool["synth"]
        extra["data"] = {"source": "synth", "family": synth["family"], "max_gap": synth["max_gap"]}
    w, m = export_weights(net, cmd.out, half=not cmd.full_precision, extra=extra)
    print(f"wrote {w} ({w.stat().st_size / 1e6:.1f} MB) and {m}")
    return 0


def _run_track(cmd: TrackCommand) -> int:
    torch.set_num_threads(cmd.threads)
    if not (Path(cmd.sequence) / "groundtruth.txt").is_file():
        raise BadInput(f"{cmd.sequence} is not a sequence with ground truth (no groundtruth.txt)")
    if cmd.oracle == (cmd.weights is not None):
        raise BadInput("give exactly one of --weights FILE or --oracle")
    if cmd.oracle:
        predictor = oracle_predictor(cmd.sequence)
    else:
        net, _ = load_network(cmd.weights)
        predictor = NetworkPredictor(net, cache_size=8, output_device="cpu")
    if cmd.q_conf is not None and cmd.q_conf < 0:
        raise BadInput(f"--q-conf must be >= 0, got {cmd.q_conf}")
    res = track_sequence(predictor, cmd.sequence, max_frames=cmd.max_frames, q_conf=cmd.q_conf,
                         calibrated=cmd.calibrated)
    text = json.dumps({"sequence": cmd.sequence, "weights": cmd.weights, "oracle": cmd.oracle,
                       "q_conf": cmd.q_conf, "calibrated": cmd.calibrated, **res.as_dict()}, indent=1)
    print(text)
    if cmd.json:
        Path(cmd.json).parent.mkdir(parents=True, exist_ok=True)
        Path(cmd.json).write_text(text + "\n")
    return 0


def _run_card(cmd: CardCommand) -> int:
    def named(items: tuple[str, ...], flag: str) -> dict[str, str]:
        found = {}
        for item in items:
            name, sep, path = item.partition("=")
            if not sep or not name or not Path(path).is_file():
                raise BadInput(f"{flag} entries must be NAME=FILE.json with an existing file, got {item!r}")
            found[name] = path
        return found

    evals = named(cmd.evals, "--evals")
    tracks = named(cmd.tracks, "--tracks")
    for path in (cmd.weights, Path(cmd.weights).with_suffix(".json"), cmd.log):
        if not Path(path).is_file():
            raise BadInput(f"file not found: {path}")
    out = write_model_card(cmd.out, weights=cmd.weights, evals=evals, log=cmd.log, hardware=cmd.hardware,
                           notes=cmd.notes, commands=cmd.commands, tracks=tracks, evaluated=cmd.evaluated)
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``online3r-train-demo``; returns the exit code."""
    try:
        cmd = tyro.cli(Command, args=argv, description=__doc__.split("\n\n")[0])
    except SystemExit as exc:  # tyro prints usage errors itself
        return 0 if exc.code in (0, None) else 2
    except ValueError as exc:  # a config's own validation
        print(f"online3r-train-demo: error: {exc}", file=sys.stderr)
        return 2
    try:
        if isinstance(cmd, PoolCommand):
            return _run_pool(cmd)
        if isinstance(cmd, TrainConfig):
            return _run_train(cmd)
        if isinstance(cmd, EvalCommand):
            return _run_eval(cmd)
        if isinstance(cmd, TrackCommand):
            return _run_track(cmd)
        if isinstance(cmd, CardCommand):
            return _run_card(cmd)
        if isinstance(cmd, DescPathCommand):
            return _run_descpath(cmd)
        return _run_export(cmd)
    except KeyboardInterrupt:
        print("online3r-train-demo: interrupted (checkpoint written where training ran)", file=sys.stderr)
        return 130
    except (BadInput, PoolError, TrainCheckpointError, ModelError, ValueError, FloatingPointError) as exc:
        print(f"online3r-train-demo: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - last-resort handler: one line, exit code 1
        print(f"online3r-train-demo: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
