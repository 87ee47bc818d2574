"""Saving and loading prompts (safetensors)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from model.errors import PromptError
from tuner.prompt_io import load_prompt, save_prompt
from tuner.swap import PromptVersion


def test_round_trip_is_bitwise(tmp_path: Path) -> None:
    p = torch.randn(3, 5, 7, dtype=torch.float64)
    path = save_prompt(tmp_path / "out" / "prompt.safetensors", PromptVersion.snapshot(p, version=12, kf_id=40),
                       metadata={"scene": "kitchen"})
    v = load_prompt(path)
    assert torch.equal(v.prompt, p) and v.version == 12 and v.kf_id == 40
    like = torch.zeros(3, 5, 7, dtype=torch.float32)
    v32 = load_prompt(path, like=like)
    assert v32.prompt.dtype == torch.float32 and torch.allclose(v32.prompt, p.float())
    assert not list((tmp_path / "out").glob("*.tmp"))


def test_errors_say_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(PromptError, match="does not exist"):
        load_prompt(tmp_path / "missing.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file at all")
    with pytest.raises(PromptError, match="cannot read"):
        load_prompt(junk)
    other = tmp_path / "other.safetensors"
    save_file({"weights": torch.zeros(2)}, str(other))
    with pytest.raises(PromptError, match="no tensor named 'prompt'"):
        load_prompt(other)
    good = save_prompt(tmp_path / "p.safetensors", PromptVersion.snapshot(torch.zeros(2, 4, 8), version=1))
    with pytest.raises(PromptError, match="another model"):
        load_prompt(good, like=torch.zeros(2, 32, 8))
    nan = tmp_path / "nan.safetensors"
    save_file({"prompt": torch.full((2, 4, 8), float("nan"))}, str(nan))
    with pytest.raises(PromptError, match="non-finite"):
        load_prompt(nan)
