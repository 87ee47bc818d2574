from training.model_card import render_card, verdicts

GOOD = {"view1_err": 0.05, "view2_err": 0.08, "view1_inlier10": 0.9, "view2_inlier10": 0.8, "rot_err_mean": 1.5,
        "rot_err_median": 1.2, "rot_identity_mean": 8.7, "trans_dir_err_median": 10.0, "err_high_conf": 0.04,
        "err_low_conf": 0.1, "conf_mean": 3.0, "match_within2px": 0.85, "match_valid_within2px": 0.9,
        "match_valid_frac": 0.7, "qconf_mean": 4.0, "pairs": 128}


def test_verdicts_follow_the_issue_thresholds():
    assert verdicts(GOOD) == {"rotation": True, "view2": True, "confidence": True, "stage1": True,
                              "matching": True}
    assert not verdicts({**GOOD, "rot_err_mean": 2.5})["stage1"]
    assert not verdicts({**GOOD, "view2_err": 0.11})["stage1"]
    assert not verdicts({**GOOD, "err_high_conf": 0.2})["stage1"]  # confidence not informative
    assert not verdicts({**GOOD, "match_within2px": 0.79})["matching"]


def test_card_states_the_measured_status():
    meta = {"config": {"patch_size": 16, "enc_embed_dim": 192, "enc_depth": 6, "enc_num_heads": 3,
                       "dec_embed_dim": 128, "dec_depth": 6, "dec_num_heads": 2, "dpt_layer_dims": [32, 64, 96, 128],
                       "dpt_feature_dim": 32, "desc_dim": 24}}
    track = {"frames": 150, "tracked": 150, "keyframes": 9, "ate_rmse": 0.05, "length": 3.0, "ate_pct": 1.667}
    good = render_card(weights_json=meta, weights_mb=18.0, evals={"train": GOOD, "stripes": {**GOOD, "view1_err": 0.2}},
                       log_rows=[], hardware="cpu", tracks={"demo": track})
    assert "| demo | 150 | 150 | 9 | 0.0500 | 3.000 | 1.67 |" in good
    assert "stripes: view-1 error 0.200" in good
    assert "this network reaches stage 1" in good and "| view-1 rel. error | 0.050 | 0.200 |" in good
    bad = render_card(weights_json=meta, weights_mb=18.0, evals={"train": {**GOOD, "rot_err_mean": 9.0}},
                      log_rows=[], hardware="cpu")
    assert "does NOT reach stage 1" in bad


def test_card_names_the_synth_data_and_the_pixel_branch():
    meta = {"config": {"patch_size": 16, "enc_embed_dim": 192, "enc_depth": 6, "enc_num_heads": 3,
                       "dec_embed_dim": 128, "dec_depth": 6, "dec_num_heads": 2, "dpt_layer_dims": [32, 64, 96, 128],
                       "dpt_feature_dim": 32, "desc_dim": 24, "pixel_branch": 16, "pixel_branch_dpt": False},
            "training": {"data": {"source": "synth", "family": "apartment,office,workshop", "max_gap": 20}}}
    text = render_card(weights_json=meta, weights_mb=18.0, evals={"train": {**GOOD, "desc_top1": 0.42}},
                       log_rows=[], hardware="cpu")
    assert "families apartment,office,workshop" in text and "box rooms" not in text
    assert "`pixel_branch=16`" in text and "added to the DPT output" not in text and "bilinearly" not in text
    meta["config"]["desc_upsample"] = "bilinear"
    assert "upsampled bilinearly" in render_card(weights_json=meta, weights_mb=18.0, evals={}, log_rows=[],
                                                 hardware="cpu")
    assert "| descriptor top-1 (InfoNCE candidates) | 0.420 |" in text
    lines = text.splitlines()
    assert lines.index(next(x for x in lines if "pixel_branch=16" in x)) < lines.index("## Recipe")
    old = render_card(weights_json={"config": {**meta["config"], "pixel_branch": 0}}, weights_mb=18.0, evals={},
                      log_rows=[], hardware="cpu")
    assert "box rooms" in old and "pixel_branch=" not in old


def test_card_lists_the_run_phases_precision_and_the_matching_decomposition():
    meta = {"config": {"patch_size": 16, "enc_embed_dim": 192, "enc_depth": 6, "enc_num_heads": 3,
                       "dec_embed_dim": 128, "dec_depth": 6, "dec_num_heads": 2, "dpt_layer_dims": [32, 64, 96, 128],
                       "dpt_feature_dim": 32, "desc_dim": 24},
            "training": {"step": 10, "pairs_seen": 80, "wall_s": 60.0,
                         "train_config": {"q_weight": 1.0, "bf16": True, "steps": 10, "lr": 3e-4,
                                          "curriculum": {"start": 1.0, "full_at": 0.4}}}}
    log = [{"event": "start", "step": 0, "config": {"q_weight": 0.0, "lr": 3e-4, "steps": 10}},
           {"step": 5, "loss": 1.0},
           {"event": "start", "step": 8, "config": {"q_weight": 1.0, "lr": 3e-4, "steps": 10, "bf16": True}}]
    dec = {**GOOD, "match_proj_within2px": 0.3, "match_gtpts_within2px": 0.1, "match_gtpts_proj_within2px": 1.0}
    text = render_card(weights_json=meta, weights_mb=18.0, evals={"synth": dec}, log_rows=log, hardware="cpu")
    assert "from step 0: q_weight 0.0, lr 0.0003, steps 10, fp32; from step 8: q_weight 1.0" in text
    assert "bf16 autocast forward" in text and "Baseline curriculum: none" in text
    assert "ground-truth pointmaps, projective only | 1.000 |" in text
    assert "projective only" not in render_card(weights_json=meta, weights_mb=18.0, evals={"synth": GOOD},
                                                log_rows=log, hardware="cpu")


def test_card_describes_the_descriptor_parts_and_the_descpath_recipe_from_the_json():
    meta = {"config": {"patch_size": 16, "enc_embed_dim": 192, "enc_depth": 6, "enc_num_heads": 3,
                       "dec_embed_dim": 128, "dec_depth": 6, "dec_num_heads": 2, "dpt_layer_dims": [32, 64, 96, 128],
                       "dpt_feature_dim": 32, "desc_dim": 24, "desc_patch": 9, "desc_token_scale": 0.25,
                       "desc_conf_head": "detached", "refine_radius": 3, "refine_dilation_max": 5,
                       "prompt_tokens": 2},
            "training": {"step": 10, "pairs_seen": 80, "wall_s": 60.0, "train_config": {"steps": 10, "lr": 3e-4},
                         "descpath": {"pool": "runs/pool_ft", "settings": {"pca_images": 256, "steps": 200,
                                                                           "batch": 8, "q_lr": 0.003,
                                                                           "train_descriptors": False},
                                      "last": {"wall_s": 120.0}}}}
    text = render_card(weights_json=meta, weights_mb=14.2, evals={"synth": GOOD}, log_rows=[], hardware="cpu",
                       notes="## Intended use\n\nthe demo only", evaluated="an earlier export")
    assert "a 9 x 9 convolution 3 -> 24" in text and "`desc_token_scale=0.250`" in text
    assert "`desc_conf_head='detached'`" in text and "`refine_radius=3`, `refine_dilation_max=5`" in text
    assert "Prompt size: 2 tokens per encoder layer" in text
    assert ("200 steps (batch 8, lr 0.003) of the confidence head alone, everything else frozen; 2.0 min" in text)
    lines = text.splitlines()
    # the notes follow the recipe and come before the measured tables, which say what they measured
    assert lines.index("## Recipe") < lines.index("## Intended use") < lines.index(
        "## Measured accuracy (held-out pairs)") < lines.index("Measured on: an earlier export")
    bare = render_card(weights_json={"config": {k: v for k, v in meta["config"].items()
                                                if not k.startswith(("desc_", "refine", "prompt"))} | {"desc_dim": 24}},
                       weights_mb=14.2, evals={}, log_rows=[], hardware="cpu")
    assert "desc_patch" not in bare and "Prompt size" not in bare and "Measured on" not in bare
