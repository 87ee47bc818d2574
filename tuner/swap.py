"""Prompt versions and the tracker's swap rule: they live in ``model.prompt_version`` (below the tracker and the
tuner, which both use them); re-exported here for the tuner's modules."""

from model.prompt_version import PromptBoard, PromptVersion, TrackerPrompt
from model.prompts import check_prompt

__all__ = ["PromptBoard", "PromptVersion", "TrackerPrompt", "check_prompt"]
