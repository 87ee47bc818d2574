"""The model card of the bundled demo network (``docs/MODEL_CARD.md``), written from measured files only.

Inputs: the exported weights' JSON (architecture and training provenance), the evaluation JSONs written by
``online3r-train-demo eval --json`` (one per held-out family), the run's ``log.jsonl`` (learning curves), an
optional notes file (``training/card_notes.md``: intended use, the bundled network's measured results,
limitations; placed after the recipe) and an optional commands file (``training/card_commands.sh``: the Reproduce
section). The stage-1 and matching verdicts are computed here from the measured numbers against the issue's
thresholds, never typed in by hand. ``tests/test_docs.py`` checks that ``docs/MODEL_CARD.md`` holds the notes and
the commands verbatim and the "What it is" section this module writes for ``model/weights/demo.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

STAGE1_ROT_DEG = 2.0
"""Stage 1: mean relative-rotation error at most this (degrees)."""
STAGE1_VIEW2 = 0.10
"""Stage 1: view-2 relative error at most this."""
MATCH_FRACTION = 0.80
"""Matching: at least this fraction of pixels with a ground-truth correspondence matched within 2 px."""


def verdicts(ev: dict) -> dict[str, bool]:
    """Which acceptance checks an evaluation result passes."""
    conf_ok = ev["err_high_conf"] < ev["err_low_conf"]
    return {"rotation": ev["rot_err_mean"] <= STAGE1_ROT_DEG, "view2": ev["view2_err"] <= STAGE1_VIEW2,
            "confidence": bool(conf_ok), "stage1": ev["rot_err_mean"] <= STAGE1_ROT_DEG
            and ev["view2_err"] <= STAGE1_VIEW2 and bool(conf_ok),
            "matching": ev["match_within2px"] >= MATCH_FRACTION}


def _f(x: float, digits: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _yes(b: bool) -> str:
    return "**yes**" if b else "no"


def _curve(rows: list[dict], keys: tuple[str, ...], max_rows: int) -> list[str]:
    if not rows:
        return ["(no rows)"]
    stride = max(1, math.ceil(len(rows) / max_rows))
    pick = rows[::stride]
    if pick[-1] is not rows[-1]:
        pick.append(rows[-1])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in pick:
        lines.append("| " + " | ".join(_f(r[k], 3) if isinstance(r.get(k), float) else str(r.get(k, ""))
                                       for k in keys) + " |")
    return lines


def _has(ev: dict, key: str) -> bool:
    v = ev.get(key)
    return isinstance(v, float) and not math.isnan(v)


def _phases(log_rows: list[dict]) -> list[str]:
    """One phrase per ``start`` event of a run log: the step it (re)started at and its loss settings."""
    out = []
    for r in log_rows:
        if r.get("event") != "start":
            continue
        c = r.get("config", {})
        out.append(f"from step {r.get('step')}: q_weight {c.get('q_weight', 1.0)}, lr {c.get('lr')}, steps "
                   f"{c.get('steps')}, {'bf16' if c.get('bf16') else 'fp32'}")
    return out


def _stage2(tracks: dict[str, dict]) -> list[str]:
    out = ["## Stage 2: tracking (frontend tracker, no backend)", "",
           "ATE RMSE after Sim(3) alignment over the frames tracked before the first failure, as a percentage of the "
           "ground-truth length of those frames (`online3r-train-demo track`). Target: <= 5 % on held-out sequences.",
           "", "| run | frames fed | tracked | keyframes | ATE (m) | length (m) | ATE % |",
           "|---|---|---|---|---|---|---|"]
    for name, t in tracks.items():
        out.append(f"| {name} | {t['frames']} | {t['tracked']} | {t['keyframes']} | {_f(t['ate_rmse'], 4)} | "
                   f"{_f(t['length'], 3)} | {_f(t['ate_pct'], 2)} |")
    return out


def _held_out(evals: dict[str, dict]) -> list[str]:
    rows = []
    for name, ev in evals.items():
        p1 = ev.get("plane_view1_err", math.nan)
        gain = 1 - ev["view1_err"] / p1 if p1 and not math.isnan(p1) else math.nan
        rows.append(f"{name}: view-1 error {_f(ev['view1_err'])} vs plane {_f(p1)} (improvement over the plane "
                    f"{_f(100 * gain, 1)} %), rotation error {_f(ev['rot_err_mean'], 2)} deg")
    return ["## Held-out family (for test-time prompt tuning)", "",
            "Frozen network, same metrics, in-domain family first: " + "; ".join(rows) + ".",
            "A split is only meaningful for prompt tuning once the in-domain figures clearly beat the plane "
            "baselines; the numbers above state where this network stands."]


def _data_line(data: dict | None) -> str:
    """The card's training-data bullet from the export's ``training.data`` record (pool source and family)."""
    if data and data.get("source") == "synth":
        return (f"- Training data: the project's synthetic scenes (`synth/`, `online3r-synth`), families "
                f"{data.get('family')}: pairs of frames of one camera path at 30 frames/s, 1 to {data.get('max_gap')} "
                "frames apart; exact ground-truth pointmaps and pixel correspondences.")
    return ("- Training data: procedural box rooms of the first network's private renderer (since removed in favour of "
            "`synth/`; 3-6 m rooms, 3-8 boxes, tileable "
            "noise/stripe/checker/blob textures, Lambertian point light, pixel noise 0.01); pairs with camera 2 "
            "moved 0-30 cm and turned 0-15 degrees; exact ground-truth pointmaps and pixel correspondences.")


def _descriptor_lines(cfg: dict) -> list[str]:
    """What-it-is bullets for the demo-only descriptor parts, the refinement settings and the prompt size."""
    out = []
    if cfg.get("desc_patch"):
        k = cfg["desc_patch"]
        out.append(f"- Demo-only linear patch descriptor path (`desc_patch={k}`): a {k} x {k} convolution 3 -> "
                   f"{cfg['desc_dim']} of the image, initialised from principal components of mean-subtracted "
                   "training patches, added to the token path's descriptor times `desc_token_scale="
                   f"{cfg.get('desc_token_scale', 1.0):.3f}` before the L2 norm.")
    if cfg.get("desc_conf_head") == "detached":
        out.append("- Demo-only descriptor-confidence head on detached inputs (`desc_conf_head='detached'`), trained "
                   "with the official MASt3R confidence loss; it cannot move the descriptors.")
    if cfg.get("refine_radius") is not None:
        out.append(f"- Refinement settings made for it: `refine_radius={cfg['refine_radius']}`, "
                   f"`refine_dilation_max={cfg.get('refine_dilation_max')}` (the tracker and the backend read them "
                   "where the run sets none).")
    if cfg.get("prompt_tokens") is not None:
        out.append(f"- Prompt size: {cfg['prompt_tokens']} tokens per encoder layer (`prompt_tokens`; used when "
                   "`tuning.n_tokens` is unset).")
    return out


def _descpath_line(dp: dict | None) -> list[str]:
    """The recipe's bullet for an ``online3r-train-demo descpath`` fine-tune recorded in the export's JSON."""
    if not dp:
        return []
    st = dp.get("settings", {})
    last = dp.get("last", {})
    what = ("the descriptors and the confidence head" if st.get("train_descriptors")
            else "the confidence head alone")
    minutes = f"; {_f(last['wall_s'] / 60, 1)} min" if isinstance(last.get("wall_s"), float) else ""
    return [f"- Then the descriptor path (`online3r-train-demo descpath`, pool `{dp.get('pool')}`): patch filters "
            f"from the principal components of {st.get('pca_images')} images, then {st.get('steps')} steps (batch "
            f"{st.get('batch')}, lr {st.get('q_lr')}) of {what}, everything else frozen{minutes}."]


def render_card(*, weights_json: dict, weights_mb: float, evals: dict[str, dict], log_rows: list[dict],
                hardware: str, notes: str = "", commands: str = "", tracks: dict[str, dict] | None = None,
                evaluated: str = "") -> str:
    """The Markdown text of the model card.

    ``notes`` (Markdown with its own ``##`` sections) goes after the recipe; ``evaluated`` says in words what the
    evaluation and tracking files measured (e.g. a checkpoint before a later fine-tune), shown above their tables.
    """
    cfg = weights_json["config"]
    tr = weights_json.get("training", {})
    tcfg = tr.get("train_config", {})
    first = next(iter(evals.values())) if evals else None
    v = verdicts(first) if first else {}
    out = ["# Model card: the bundled Online3R demo network", ""]
    if first:
        status = "reaches stage 1" if v["stage1"] else "does NOT reach stage 1"
        out += [f"**Status: this network {status}** (mean rotation error <= {STAGE1_ROT_DEG} deg, view-2 error <= "
                f"{STAGE1_VIEW2:.0%}, informative confidence). Matching criterion (>= {MATCH_FRACTION:.0%} within "
                f"2 px): {'met' if v['matching'] else 'not met'}. It is a small network for the bundled synthetic "
                "demo: it was trained on synthetic rooms only and does not reconstruct real footage (use the "
                "official MASt3R checkpoint for that).", ""]
    out += ["## What it is", "",
            f"- Architecture: the project's MASt3R code (`model.MASt3R`, `catmlp+dpt` head, RoPE100, patch "
            f"{cfg['patch_size']}), encoder {cfg['enc_embed_dim']} x {cfg['enc_depth']} blocks "
            f"({cfg['enc_num_heads']} heads), two decoders {cfg['dec_embed_dim']} x {cfg['dec_depth']} "
            f"({cfg['dec_num_heads']} heads), DPT widths {cfg['dpt_layer_dims']} -> {cfg['dpt_feature_dim']}, "
            f"descriptors {cfg['desc_dim']}-D. Prompt width = encoder width = {cfg['enc_embed_dim']}.",
            f"- Files: `model/weights/demo.safetensors` (float16, {weights_mb:.1f} MB) + `demo.json` (config and "
            "training provenance); loads with `model.load_checkpoint` (cast to float32).",
            "- Input: 128 x 96 RGB in [-1, 1], pinhole focal about 100 px (65 degree horizontal field of view).",
            _data_line(tr.get("data")), "", "## Recipe", ""]
    if cfg.get("pixel_branch"):
        out.insert(out.index("## Recipe") - 1,
                   f"- Demo-only pixel branch (`pixel_branch={cfg['pixel_branch']}`, `model/pixel_branch.py`): three "
                   "3x3 convolutions on the full-resolution image whose features are fused into the descriptors "
                   "and their confidence by a two-layer 1x1 projection"
                   + (" and added to the DPT output" if cfg.get("pixel_branch_dpt") else "")
                   + ("; the local-feature MLP emits that many features per token, upsampled bilinearly "
                      "(`desc_upsample='bilinear'`) instead of pixel-shuffled"
                      if cfg.get("desc_upsample") == "bilinear" else "")
                   + "; off in the official preset and in every other checkpoint.")
    at = out.index("## Recipe") - 1
    out[at:at] = _descriptor_lines(cfg)
    if tcfg:
        cur = tcfg.get("curriculum", {})
        out += [f"- Steps {tr.get('step')} x batch {tcfg.get('batch')} = {tr.get('pairs_seen')} pairs seen; wall "
                f"time {_f(tr.get('wall_s', float('nan')) / 60, 1)} min on {hardware}.",
                f"- AdamW lr {tcfg.get('lr')} (betas {tcfg.get('betas')}, weight decay {tcfg.get('weight_decay')}), "
                f"{tcfg.get('warmup')} warm-up steps, cosine to {tcfg.get('min_lr_ratio')} x lr over "
                f"{tcfg.get('steps')} steps, gradient clip {tcfg.get('clip')}, "
                + ("bf16 autocast forward, fp32 weights, optimizer state and losses." if tcfg.get("bf16") else "fp32."),
                f"- Losses: DUSt3R confidence-aware regression of both pointmaps (alpha {tcfg.get('alpha')}, each side "
                f"normalised by its mean distance) + {tcfg.get('scale_weight')} x |log scale ratio| + "
                f"{tcfg.get('desc_weight')} x MASt3R InfoNCE over ground-truth correspondences (temperature "
                f"{tcfg.get('temperature')}, {tcfg.get('desc_samples')} samples per pair, negatives: a 9 x 9 window "
                "around the true match + the other samples' matches) + "
                f"{tcfg.get('q_weight', 1.0)} x descriptor-confidence loss (Q -> 1/CE) in the last phase.",
                ("- Baseline curriculum: none (every pair from the first step)." if cur.get("start", 0.0) >= 1.0
                 else f"- Baseline curriculum: difficulty limit {cur.get('start')} -> 1 over the first "
                 f"{cur.get('full_at')} of the steps.")
                + " Augmentation: view swap, horizontal flip, brightness/contrast.",
                f"- Pool: `{tcfg.get('pool')}`; seed {tcfg.get('seed')}."]
        phases = _phases(log_rows)
        if phases:
            out.append("- Phases (the `start` events of the run's log): " + "; ".join(phases) + ".")
    out += _descpath_line(tr.get("descpath"))
    if notes:
        out += ["", notes.strip()]
    out += ["", "## Measured accuracy (held-out pairs)", ""]
    if evaluated:
        out += [f"Measured on: {evaluated}", ""]
    out += [
            "Scale: one median scale per pair over both views. Rotation: Umeyama Sim(3) between the swapped pass's "
            "view-2 map and view 2 in camera 1, on the pixel grid. Matching: `frontend.matching.match` on the "
            "predicted pointmaps and descriptors.", ""]
    keys = [("view1_err", "view-1 rel. error"), ("plane_view1_err", "  constant-depth plane baseline"),
            ("view2_err", "view-2 rel. error"), ("plane_view2_err", "  plane + identity-pose baseline"),
            ("rot_err_mean", "rotation error, mean (deg)"), ("rot_err_median", "rotation error, median (deg)"),
            ("rot_identity_mean", "no-rotation baseline (deg)"), ("trans_dir_err_median", "translation dir. (deg)"),
            ("err_high_conf", "error, high-confidence half"), ("err_low_conf", "error, low-confidence half"),
            ("conf_mean", "mean confidence"), ("desc_top1", "descriptor top-1 (InfoNCE candidates)"),
            ("match_within2px", "matched within 2 px"),
            ("match_valid_frac", "matcher-valid fraction"), ("qconf_mean", "mean descriptor confidence"),
            ("pairs", "pairs")]
    names = list(evals)
    if any(_has(evals[n], "match_gtpts_proj_within2px") for n in names):  # eval --decompose results
        at = keys.index(("match_within2px", "matched within 2 px")) + 1
        keys[at:at] = [("match_proj_within2px", "  predicted pointmaps, projective only"),
                       ("match_gtpts_within2px", "  ground-truth pointmaps + network descriptors"),
                       ("match_gtpts_proj_within2px", "  ground-truth pointmaps, projective only")]
    out += ["| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k, label in keys:
        out.append(f"| {label} | " + " | ".join(_f(float(evals[n].get(k, math.nan)), 3) if k != "pairs"
                                               else str(evals[n][k]) for n in names) + " |")
    if first:
        out += ["", f"Acceptance ({names[0]}): rotation <= {STAGE1_ROT_DEG} deg: {_yes(v['rotation'])}; view-2 "
                f"<= {STAGE1_VIEW2:.0%}: {_yes(v['view2'])}; confidence informative: {_yes(v['confidence'])}; "
                f"matching >= {MATCH_FRACTION:.0%}: {_yes(v['matching'])}."]
    if tracks:
        out += [""] + _stage2(tracks)
    if len(evals) > 1:
        out += [""] + _held_out(evals)
    out += ["", "## Learning curves", "", "Training rows (smoothed over each logging period):", ""]
    train_rows = [r for r in log_rows if "loss" in r and not r.get("val")]
    val_rows = [r for r in log_rows if r.get("val")]
    out += _curve(train_rows, ("step", "pairs", "wall_s", "limit", "loss", "regr", "conf", "nce", "acc",
                               "pairs_per_s"), 16)
    out += ["", "Validation rows (held-out pairs):", ""]
    out += _curve(val_rows, ("step", "pairs", "view1_err", "plane_view1_err", "view2_err", "rot_err_mean",
                             "rot_identity_mean", "trans_dir_err_median", "err_high_conf", "err_low_conf",
                             "desc_top1"), 12)
    if commands:
        out += ["", "## Reproduce", "", "```sh", commands.strip(), "```"]
    return "\n".join(out) + "\n"


def write_model_card(out: str | Path, *, weights: str | Path, evals: dict[str, str | Path], log: str | Path,
                     hardware: str, notes: str | Path | None = None, commands: str | Path | None = None,
                     tracks: dict[str, str | Path] | None = None, evaluated: str = "") -> Path:
    """Read the measured files and write the card to ``out``; returns its path."""
    w = Path(weights)
    meta = json.loads(w.with_suffix(".json").read_text())
    ev = {name: json.loads(Path(p).read_text()) for name, p in evals.items()}
    rows = [json.loads(line) for line in Path(log).read_text().splitlines() if line.strip()]
    text = render_card(weights_json=meta, weights_mb=w.stat().st_size / 1e6, evals=ev, log_rows=rows,
                       hardware=hardware, notes=Path(notes).read_text() if notes else "",
                       commands=Path(commands).read_text() if commands else "",
                       tracks={n: json.loads(Path(p).read_text()) for n, p in (tracks or {}).items()},
                       evaluated=evaluated)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return out
