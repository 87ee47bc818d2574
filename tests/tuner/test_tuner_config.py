"""TuningConfig validation and the mode weights."""

from __future__ import annotations

import pytest

from tuner.config import TunerError, TuningConfig


def test_defaults_follow_the_paper() -> None:
    cfg = TuningConfig()
    # n_tokens None: the network's own count (the paper's 32 for the official checkpoint; test_prompt_tokens)
    assert (cfg.mode, cfg.lam, cfg.lr, cfg.n_tokens, cfg.iters_per_keyframe) == ("auto", 0.5, 1e-4, None, 32)
    assert cfg.weights == (0.5, 0.5) and cfg.uses_local and cfg.uses_global  # auto = full inside the tuner


@pytest.mark.parametrize(("mode", "weights", "local", "glob"), [
    ("off", (0.0, 0.0), False, False), ("local", (1.0, 0.0), True, False),
    ("global", (0.0, 1.0), False, True), ("full", (0.25, 0.75), True, True)])
def test_mode_weights(mode: str, weights: tuple[float, float], local: bool, glob: bool) -> None:
    cfg = TuningConfig(mode=mode, lam=0.25)  # type: ignore[arg-type]
    assert cfg.weights == weights and cfg.uses_local is local and cfg.uses_global is glob


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"mode": "fast"}, "off|local|global|full"), ({"lam": 1.5}, "lam"), ({"lr": 0.0}, "lr"),
    ({"n_tokens": 0}, "n_tokens"), ({"iters_per_keyframe": 0}, "iters_per_keyframe"),
    ({"backlog": "lifo"}, "backlog"), ({"max_backlog": 0}, "max_backlog"), ({"reduction": "max"}, "reduction"),
    ({"max_prompt_norm": -1.0}, "max_prompt_norm"), ({"max_norm_growth": 1.0}, "max_norm_growth"),
    ({"betas": (0.9, 1.0)}, "betas")])
def test_bad_values_raise_clear_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(TunerError, match=match):
        TuningConfig(**kwargs)


def test_paper_preset_accepts_overrides() -> None:
    cfg = TuningConfig.paper(mode="local", iters_per_keyframe=4)
    assert cfg.reduction == "sum" and cfg.mode == "local" and cfg.iters_per_keyframe == 4
