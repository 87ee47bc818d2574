"""Named suites of synthetic sequences with fixed seeds: the domain-shift experiment and its in-domain control.

``online3r-synth --suite shift --out ROOT`` (or ``indomain``) renders every sequence of a suite into
``ROOT/<name>/`` (the TUM layout of :mod:`synth.writer`, with ``gt.ply`` and ``calibration.yaml``), at the demo
network's input size 128x96 and 150 frames unless told otherwise; ``online3r-bench shift ROOT --build`` does the
same before it runs the table. The same suite name, frame count and image size always give the same files.

* ``shift`` - what the bundled demo network never saw in training (it was trained on ``apartment``, ``office``,
  ``workshop`` and ``varied`` at a 65 degree horizontal field of view, ``training/synth_pairs.py``): the two
  held-out families ``neon`` and ``lowtex`` (two scenes each), and training families seen through a wide-angle lens
  (100 degrees: a focal length 0.55 of the training one).
* ``indomain`` - training families at the training field of view (``online3r-bench indomain`` adds the bundled
  demo sequence, ``app/demo_sequence``, which lies outside the suite root).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import yaml

from synth.families import get_family
from synth.sequence import SynthConfig, SynthResult, generate_sequence


@dataclass(frozen=True)
class SuiteSequence:
    """One sequence of a suite."""

    name: str
    """Folder name under the suite root (and the table's column name)."""
    family: str
    """Scene family (``synth.families.FAMILIES``)."""
    seed: int
    """Scene and path seed."""
    hfov_deg: float = 65.0
    """Horizontal field of view, degrees (65 = the training one)."""
    shift: str = "none"
    """What differs from the demo network's training data (one word: ``none``, ``family``, ``focal``)."""


SUITES: dict[str, tuple[SuiteSequence, ...]] = {
    "shift": (
        SuiteSequence("neon-11", "neon", 11, shift="family"),
        SuiteSequence("neon-12", "neon", 12, shift="family"),
        SuiteSequence("lowtex-21", "lowtex", 21, shift="family"),
        SuiteSequence("lowtex-22", "lowtex", 22, shift="family"),
        SuiteSequence("wide-apartment-31", "apartment", 31, hfov_deg=100.0, shift="focal"),
        SuiteSequence("wide-office-32", "office", 32, hfov_deg=100.0, shift="focal"),
    ),
    "indomain": (
        SuiteSequence("apartment-9191", "apartment", 9191),
        SuiteSequence("workshop-51", "workshop", 51),
    ),
}
"""The suites by name; sequences in table order."""

SUITE_FRAMES = 150
"""Default frames per sequence (the demo sequence's length)."""
SUITE_SIZE = (128, 96)
"""Default image size (width, height): the demo network's input size."""


def suite_sequences(name: str) -> tuple[SuiteSequence, ...]:
    """The sequences of suite ``name``; raises ``ValueError`` listing the known suites."""
    try:
        return SUITES[name]
    except KeyError:
        raise ValueError(f"unknown synthetic suite {name!r}; use one of {', '.join(SUITES)}") from None


def suite_configs(name: str, root: str | Path, *, frames: int = SUITE_FRAMES, width: int = SUITE_SIZE[0],
                  height: int = SUITE_SIZE[1], video: bool = False, threads: int = 1) -> list[SynthConfig]:
    """The :class:`SynthConfig` of every sequence of suite ``name``, writing to ``root/<sequence name>``."""
    out = []
    for s in suite_sequences(name):
        get_family(s.family)
        out.append(SynthConfig(out=Path(root) / s.name, seed=s.seed, frames=frames, family=s.family, width=width,
                               height=height, hfov_deg=s.hfov_deg, video=video, point_cloud=True, threads=threads))
    return out


def is_complete(config: SynthConfig) -> bool:
    """Whether ``config.out`` already holds the finished sequence ``config`` describes (``scene.yaml``, written
    last, records its seed, family, frame count, image size and field of view)."""
    p = Path(config.out)
    if not ((p / "scene.yaml").is_file() and (p / "gt.ply").is_file() and (p / "groundtruth.txt").is_file()):
        return False
    meta = yaml.safe_load((p / "scene.yaml").read_text()) or {}
    want = {"seed": config.seed, "family": config.family, "frames": config.frames, "width": config.width,
            "height": config.height, "hfov_deg": config.hfov_deg}
    return all(meta.get(k) == v for k, v in want.items())


def write_suite(name: str, root: str | Path, *, frames: int = SUITE_FRAMES, width: int = SUITE_SIZE[0],
                height: int = SUITE_SIZE[1], video: bool = False, threads: int = 1,
                overwrite: bool = False) -> list[SynthResult | None]:
    """Render suite ``name`` into ``root``; a sequence already complete there (same frame count) is kept unless
    ``overwrite``, and its entry in the returned list is None."""
    Path(root).mkdir(parents=True, exist_ok=True)
    results: list[SynthResult | None] = []
    for cfg in suite_configs(name, root, frames=frames, width=width, height=height, video=video, threads=threads):
        if not overwrite and is_complete(cfg):
            results.append(None)
            continue
        results.append(generate_sequence(cfg))
    return results
