"""Prompt files: they live in ``model.prompt_io`` (the tracker loads ``--prompt`` files too); re-exported here."""

from model.prompt_io import FILE_FORMAT, TENSOR_KEY, load_prompt, save_prompt

__all__ = ["FILE_FORMAT", "TENSOR_KEY", "load_prompt", "save_prompt"]
