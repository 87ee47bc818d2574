import json
import math

from training.cli import main
from training.config import TrainConfig
from training.data import CurriculumConfig
from training.loop import train


def test_bad_input_exits_with_code_2(tmp_path, capsys):
    assert main(["train", "--pool", str(tmp_path / "missing"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "not a pair pool" in err and "Traceback" not in err
    assert main(["eval", "--weights", str(tmp_path / "none.pt"), "--pool", str(tmp_path)]) == 2
    assert main(["pool", "--out", str(tmp_path / "p"), "--family", "nope", "--capacity", "1"]) == 2
    assert main(["train", "--steps", "0"]) == 2


def test_eval_and_export_of_a_trained_run(tiny_pool, tmp_path, capsys):
    run = tmp_path / "run"
    train(TrainConfig(pool=str(tiny_pool), out=str(run), preset="demo-tiny-pix", steps=1, batch=2, warmup=1,
                      desc_samples=8, progress=False, curriculum=CurriculumConfig(start=1.0)))
    out_json = tmp_path / "eval.json"
    assert main(["eval", "--weights", str(run / "last.pt"), "--pool", str(tiny_pool), "--pairs", "3",
                 "--json", str(out_json)]) == 0
    res = json.loads(out_json.read_text())
    assert res["pairs"] == 3
    for key in ("view1_err", "view2_err", "rot_err_mean", "rot_identity_mean", "match_within2px", "desc_top1"):
        assert math.isfinite(res[key]), key
    assert 0.5 < res["rot_identity_mean"] < 15.0  # the true rotations of the pool: 0-15 degrees
    weights = tmp_path / "w" / "demo.safetensors"
    assert main(["export", "--run", str(run), "--out", str(weights)]) == 0
    meta = json.loads(weights.with_suffix(".json").read_text())
    assert meta["training"]["step"] == 1 and meta["format"] == "online3r-mast3r"
    assert main(["eval", "--weights", str(weights), "--pool", str(tiny_pool), "--pairs", "2", "--no-match"]) == 0
    capsys.readouterr()


def test_model_card_is_written_from_measured_files(tiny_pool, tmp_path, capsys):
    run = tmp_path / "run"
    train(TrainConfig(pool=str(tiny_pool), out=str(run), preset="demo-tiny", steps=2, batch=2, warmup=1,
                      desc_samples=8, log_every=1, progress=False, curriculum=CurriculumConfig(start=1.0)))
    weights = tmp_path / "demo.safetensors"
    assert main(["export", "--run", str(run), "--out", str(weights)]) == 0
    ev = tmp_path / "ev.json"
    assert main(["eval", "--weights", str(weights), "--pool", str(tiny_pool), "--pairs", "2", "--no-match",
                 "--json", str(ev)]) == 0
    card = tmp_path / "CARD.md"
    assert main(["card", "--weights", str(weights), "--evals", f"train={ev}", "--log", str(run / "log.jsonl"),
                 "--evaluated", "a 2-step network", "--out", str(card)]) == 0
    text = card.read_text()
    assert "Measured on: a 2-step network" in text
    res = json.loads(ev.read_text())
    assert "does NOT reach stage 1" in text  # a 2-step network cannot
    assert f"{res['rot_err_mean']:.3f}" in text and "| 2 | 4 |" in text  # measured figure, last curve row
    assert main(["card", "--weights", str(weights), "--evals", "train=/nope.json", "--log", str(run / "log.jsonl"),
                 "--out", str(card)]) == 2
    capsys.readouterr()


def test_pool_command_passes_the_path_length_and_families(tmp_path, capsys):
    """``--path-frames`` (the turn rate of loop paths) and the ``varied`` family reach the pool's synth source."""
    out = tmp_path / "p"
    assert main(["pool", "--out", str(out), "--capacity", "8", "--family", "varied", "--path-frames", "150",
                 "--max-gap", "6"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["synth"] == {"family": "varied", "path_frames": 150, "max_gap": 6} and meta["count"] == 8
    assert main(["pool", "--out", str(tmp_path / "q"), "--capacity", "8", "--path-frames", "6",
                 "--max-gap", "6"]) == 2  # a gap as long as the path
    capsys.readouterr()


def test_eval_with_a_prompt_reports_how_it_rescales_the_output(tiny_pool, tmp_path, capsys):
    """``eval --prompt``: the zero prompt rescales nothing (prompt_scale 1), a large prompt changes the output."""
    import torch

    from model.prompt_io import save_prompt
    from model.prompt_version import PromptVersion

    run = tmp_path / "run"
    train(TrainConfig(pool=str(tiny_pool), out=str(run), preset="demo-tiny-pix", steps=1, batch=2, warmup=1,
                      desc_samples=8, progress=False, curriculum=CurriculumConfig(start=1.0)))
    weights = tmp_path / "w" / "demo.safetensors"
    assert main(["export", "--run", str(run), "--out", str(weights)]) == 0
    from model import load_checkpoint

    zero = load_checkpoint(weights).new_prompt()
    results = {}
    for name, p in (("zero", zero), ("big", 3.0 * torch.randn(zero.shape, generator=torch.Generator().manual_seed(0)))):
        save_prompt(tmp_path / f"{name}.safetensors", PromptVersion.snapshot(p, version=1))
        out = tmp_path / f"{name}.json"
        assert main(["eval", "--weights", str(weights), "--pool", str(tiny_pool), "--pairs", "2", "--no-match",
                     "--prompt", str(tmp_path / f"{name}.safetensors"), "--json", str(out)]) == 0
        results[name] = json.loads(out.read_text())
    assert results["zero"]["prompt_scale"] == 1.0
    assert math.isfinite(results["big"]["prompt_scale"]) and results["big"]["prompt_scale"] != 1.0
    assert results["big"]["view1_err"] != results["zero"]["view1_err"]
    plain = tmp_path / "plain.json"
    assert main(["eval", "--weights", str(weights), "--pool", str(tiny_pool), "--pairs", "2", "--no-match",
                 "--json", str(plain)]) == 0
    assert math.isnan(json.loads(plain.read_text())["prompt_scale"])
    (tmp_path / "bad.safetensors").write_bytes(b"not a prompt")
    assert main(["eval", "--weights", str(weights), "--pool", str(tiny_pool), "--prompt",
                 str(tmp_path / "bad.safetensors")]) == 2
    capsys.readouterr()
