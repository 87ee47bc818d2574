"""``--prompt FILE`` is read before the run starts, whether or not the predictor uses a prompt: a file that is not a
prompt is exit 2 with one clear line (also with the oracle, whose tracker never reads it); a valid prompt that no
worker will use is said so."""

from __future__ import annotations

import pytest
import torch

from app import demo
from app.cli import main
from app.config import config_from_dict
from app.run import resolve
from model.prompt_io import save_prompt
from model.prompt_version import PromptVersion


@pytest.fixture
def demo_seq():
    if demo.demo_sequence() is None:
        pytest.skip("the bundled demo sequence is not installed")
    return demo.demo_sequence()


@pytest.mark.parametrize("content", [b"not a prompt", b""], ids=["text", "empty"])
@pytest.mark.parametrize("predictor", ["oracle", "network"])
def test_a_file_that_is_not_a_prompt_is_exit_2(tmp_path, demo_seq, content, predictor, capsys):
    bad = tmp_path / "prompt.safetensors"
    bad.write_bytes(content)
    code = main(["--demo", "--max-frames", "2", "--predictor", predictor, "--prompt", str(bad), "--no-viewer", "--out",
                 str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith(f"online3r-app: error: --prompt {bad} is not a prompt file") and err.count("\n") == 1, err
    assert "Traceback" not in err and not (tmp_path / "o" / "summary.json").exists()


def test_a_prompt_of_the_wrong_layout_is_refused_and_an_unused_one_is_said(tmp_path, demo_seq, capsys):
    from safetensors.torch import save_file

    flat = tmp_path / "flat.safetensors"
    save_file({"prompt": torch.zeros(4, 8)}, str(flat))  # a safetensors file, but not [layers, tokens, dim]
    assert main(["--demo", "--prompt", str(flat), "--no-viewer", "--out", str(tmp_path / "o")]) == 2
    assert "is not a prompt file" in capsys.readouterr().err
    good = save_prompt(tmp_path / "good.safetensors", PromptVersion(version=3, prompt=torch.zeros(6, 2, 192)))
    cfg = config_from_dict({"source": {"demo": True}, "model": {"prompt": str(good)}})  # the oracle, tuning off
    notes = resolve(cfg).notes
    assert any(f"--prompt {good} is a valid prompt but goes unused" in n for n in notes)
