import torch

from training.evaluate import pose_from_pointmaps, rotation_angle_deg
from training.pairs import PairConfig, PairSampler, pair_geometry
from training.scenes import SceneConfig


def test_ground_truth_correspondences_point_at_the_same_surface():
    cfg = PairConfig()
    sampler = PairSampler(SceneConfig(), cfg, seed=5)
    pair = sampler.sample()
    geo = pair_geometry(pair.depth1, pair.depth2, pair.T_c1_c2, cfg.camera())
    corr = geo["corr"]
    ok = corr >= 0
    assert ok.float().mean() >= cfg.min_overlap
    p1 = geo["pts1"].reshape(-1, 3)[corr[ok]]
    p2 = geo["pts2"].reshape(-1, 3)[ok]
    # nearest-pixel rounding: within about one pixel footprint (depth / focal) plus the 3 % visibility tolerance
    dist = (p1 - p2).norm(dim=-1) / p2[:, 2]
    assert float(dist.median()) < 0.01
    # colours agree far better than for random pairings
    c1 = pair.rgb1.reshape(-1, 3).float()[corr[ok]]
    c2 = pair.rgb2.reshape(-1, 3).float()[ok]
    assert float((c1 - c2).abs().mean()) < 0.4 * float((c1 - c2[torch.randperm(len(c2))]).abs().mean())


def test_umeyama_on_ground_truth_recovers_the_relative_pose():
    cfg = PairConfig()
    pair = PairSampler(SceneConfig(), cfg, seed=6).sample()
    geo = pair_geometry(pair.depth1[None], pair.depth2[None], pair.T_c1_c2[None], cfg.camera())
    R, t, s = pose_from_pointmaps(geo["pts2_own"], geo["pts2"])
    err = rotation_angle_deg(R.transpose(-1, -2) @ pair.T_c1_c2[None, :3, :3].double())
    assert float(err.max()) < 0.05
    assert abs(float(s[0]) - 1.0) < 1e-4
    assert torch.allclose(t.float(), pair.T_c1_c2[None, :3, 3], atol=1e-3)


def test_motion_stays_in_the_configured_range():
    cfg = PairConfig(max_baseline=0.1, max_angle_deg=5.0)
    sampler = PairSampler(SceneConfig(), cfg, seed=8)
    for _ in range(4):
        p = sampler.sample()
        assert float(p.T_c1_c2[:3, 3].norm()) <= 0.1 + 1e-5
        assert float(rotation_angle_deg(p.T_c1_c2[:3, :3].double())) <= 5.0 + 1e-3
        assert 0.0 <= p.difficulty <= 1.0 + 1e-6
