"""The user documents: no numbered work-period labels in any tracked file, the README's status note stays short,
relative links resolve, and ``docs/MODEL_CARD.md`` is what ``training/model_card.py`` writes from its sources."""

from __future__ import annotations

import json
import math
import re
import subprocess
from pathlib import Path

import pytest

from training.model_card import render_card

REPO = Path(__file__).resolve().parents[1]

_ORDINALS = "first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth"
LABEL = re.compile(
    r"\bsess" r"ions?[ -]?\d+"  # the word, singular or plural, then a number (spaced or hyphenated)
    r"|\bS\d{1,2}\b(?!\.\d)"  # "S9", "S10" (case-sensitive; "s1" variables are fine)
    rf"|\b(?i:{_ORDINALS})\s+sess" r"ions?\b"  # an ordinal before the word
    r"|\bper" r"iods? \d+",  # the other word, then a number
    re.IGNORECASE,
)
"""A numbered work-period label. "session" alone is a word with other meanings (a pytest session, an SSH session,
a process session) and stays allowed."""


def _labels(text: str) -> list[str]:
    # re.IGNORECASE would also make "\bS\d" match variables such as s1: check that part case-sensitively
    found = []
    for m in LABEL.finditer(text):
        hit = m.group(0)
        if re.fullmatch(r"[sS]\d{1,2}", hit) and hit[0] == "s":
            continue
        found.append(hit)
    return found


_S, _P = "sess" "ion", "per" "iod"  # split, so that this file carries no label itself


@pytest.mark.parametrize("text", [f"the model card's {_S} 9", f"({_S} 10)", f"{_S.title()}-4 weights", "S9 figures",
                                  f"{_S}s 3 and 4", f"a fourth {_S}", f"{_P} 2's run", f"{_S} 3's network"])
def test_the_label_pattern_finds_numbered_work_periods(text):
    assert _labels(text), text


@pytest.mark.parametrize("text", ["@pytest.fixture(scope=\"session\")", "an SSH session", "the same session: a new "
                                  "session would", "one test session", "s1, s2 = a, b", "session_dir", "sessions",
                                  "a logging period", "SE3", "Sim(3)"])
def test_the_label_pattern_leaves_other_sessions_alone(text):
    assert not _labels(text), text


def _tracked_text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    files = []
    for name in out.decode().split("\0"):
        path = REPO / name
        if not name or not path.is_file() or path.stat().st_size > 2_000_000:
            continue
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue  # binary (images, weights, video)
        files.append(path)
    return files


def test_no_tracked_file_carries_a_work_period_label():
    hits = []
    for path in _tracked_text_files():
        if path == Path(__file__).resolve():
            continue  # this file names labels on purpose, as the pattern's examples
        text = path.read_text(errors="replace")
        for lineno, line in enumerate(text.splitlines(), 1):
            for hit in _labels(line):
                hits.append(f"{path.relative_to(REPO)}:{lineno}: {hit!r}")
    assert not hits, ("name the date, the commit or the experiment instead of a work-period label:\n"
                      + "\n".join(hits))


def test_readme_status_note_is_at_most_12_lines():
    lines = (REPO / "README.md").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("> **Status"))
    end = next(i for i in range(start, len(lines)) if not lines[i].startswith(">"))
    assert 1 <= end - start <= 12


def test_relative_links_of_the_user_documents_resolve():
    broken = []
    for doc in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text()):
            if "://" in target:
                continue
            if not (doc.parent / target).exists():
                broken.append(f"{doc.relative_to(REPO)}: {target}")
    assert not broken, broken


def _sections(text: str) -> dict[str, str]:
    parts = re.split(r"(?m)^(## .*)$", text)
    return {parts[i]: parts[i + 1] for i in range(1, len(parts), 2)}


def test_model_card_is_the_generators_output_for_its_sources():
    card = (REPO / "docs" / "MODEL_CARD.md").read_text()
    notes = (REPO / "training" / "card_notes.md").read_text()
    commands = (REPO / "training" / "card_commands.sh").read_text()
    assert notes.strip() in card  # the hand-written sections come from the notes file, verbatim
    assert "## Reproduce\n\n```sh\n" + commands.strip() + "\n```\n" in card
    meta = json.loads((REPO / "model" / "weights" / "demo.json").read_text())
    mb = (REPO / "model" / "weights" / "demo.safetensors").stat().st_size / 1e6
    ev = {k: math.nan for k in ("view1_err", "view2_err", "rot_err_mean", "err_high_conf", "err_low_conf",
                                "match_within2px", "match_gtpts_proj_within2px")} | {"pairs": 1}
    track = {"frames": 1, "tracked": 1, "keyframes": 1, "ate_rmse": math.nan, "length": math.nan,
             "ate_pct": math.nan}
    names = [line.split("|")[2:-1] for line in card.splitlines() if line.startswith("| metric |")][0]
    fresh = render_card(weights_json=meta, weights_mb=mb, evals={n.strip(): ev for n in names}, log_rows=[],
                        hardware="", notes=notes, commands=commands, tracks={"t": track}, evaluated="x")
    have, want = _sections(card), _sections(fresh)
    assert list(have) == list(want)  # the same sections in the generator's order
    assert have["## What it is"] == want["## What it is"]  # architecture and files from demo.json
    recipe = [line for line in have["## Recipe"].splitlines() if line.strip() and not line.startswith("- Phases")]
    assert recipe[1:] == [line for line in want["## Recipe"].splitlines() if line.strip()][1:]  # from demo.json
    hardware = re.search(r"wall time [\d.]+ min on (.*)\.$", recipe[0]).group(1)
    assert f'--hardware "{hardware}"' in commands  # the card command of the Reproduce section wrote it
