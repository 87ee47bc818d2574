import math

import pytest
import torch

from training.cli import main
from training.evaluate import evaluate_pairs, within_2px
from training.loop import build_trainable
from training.pool import PairPool
from training.presets import train_preset


def test_within_2px_is_a_euclidean_radius_and_ignores_pixels_without_a_match():
    w = 10
    corr = torch.tensor([[55, 55, 55, 55, 55, -1]])
    found = torch.tensor([[55, 57, 66, 67, 35, 0]])  # same, (+2, 0), (+1, +1), (+2, +1), (0, -2), no match
    assert within_2px(found, corr, width=w).tolist() == [[True, True, True, False, True, False]]


def test_matching_decomposition_on_ground_truth_geometry_is_exact(tiny_pool, tmp_path, capsys):
    torch.set_num_threads(1)
    net = build_trainable(train_preset("demo-tiny-pixb"), seed=0, device="cpu")
    pool = PairPool(tiny_pool)
    res = evaluate_pairs(net, pool, n_pairs=2, decompose=True)
    # the projective matcher on the exact pointmaps finds (nearly) every true match: the reference of (a)-(c)
    assert res.match_gtpts_proj_within2px > 0.95
    for v in (res.match_within2px, res.match_proj_within2px, res.match_gtpts_within2px):
        assert 0.0 <= v <= 1.0
    # an untrained network's descriptors move the exact projective matches away
    assert res.match_gtpts_within2px < res.match_gtpts_proj_within2px
    plain = evaluate_pairs(net, pool, n_pairs=2)
    assert math.isnan(plain.match_gtpts_proj_within2px) and plain.match_within2px == res.match_within2px
    with pytest.raises(ValueError, match="decompose needs match"):
        evaluate_pairs(net, pool, n_pairs=1, match=False, decompose=True)
    assert main(["eval", "--weights", str(tmp_path / "x.pt"), "--pool", str(tiny_pool), "--no-match",
                 "--decompose"]) == 2
    err = capsys.readouterr().err
    assert "--decompose needs the matcher" in err and "Traceback" not in err
