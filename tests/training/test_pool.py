import json

import numpy as np
import pytest
import torch

from training.data import AugmentConfig, CurriculumConfig, make_batch, select_indices
from training.pool import PairPool, PoolError, generate_pool
from training.synth_pairs import SynthSource, synth_pair_config

SRC = SynthSource(max_gap=10)
"""The tiny pool's source (see tests/training/conftest.py)."""


def test_pool_reads_back_and_refuses_other_settings(tiny_pool, tmp_path):
    pool = PairPool(tiny_pool)
    assert len(pool) == 6
    b = pool.batch(np.array([4, 1]))
    assert b["rgb"].shape == (2, 2, 96, 128, 3) and b["rgb"].dtype == torch.uint8
    assert b["depth"].shape == (2, 2, 96, 128) and float(b["depth"].min()) > 0.2
    with pytest.raises(PoolError, match="other settings"):
        generate_pool(tiny_pool, capacity=6, pairs=synth_pair_config(), seed=8, synth=SRC)
    with pytest.raises(PoolError, match="out of range"):
        pool.batch(np.array([6]))
    with pytest.raises(PoolError, match="not a pair pool"):
        PairPool(tmp_path)


def test_interrupted_pool_generation_resumes_identically(tiny_pool, tmp_path):
    folder = tmp_path / "p"
    generate_pool(folder, capacity=6, pairs=synth_pair_config(), seed=7, synth=SRC)
    meta = json.loads((folder / "meta.json").read_text())
    meta["count"] = 0  # as if stopped before the first chunk finished
    (folder / "meta.json").write_text(json.dumps(meta))
    np.load(folder / "rgb.npy", mmap_mode="r+")[:] = 0
    generate_pool(folder, capacity=6, pairs=synth_pair_config(), seed=7, synth=SRC)
    assert np.array_equal(np.load(folder / "rgb.npy"), np.load(tiny_pool / "rgb.npy"))


def test_parallel_rendering_gives_the_same_pool(tiny_pool, tmp_path):
    generate_pool(tmp_path / "par", capacity=6, pairs=synth_pair_config(), seed=7, synth=SRC, workers=2)
    for name in ("rgb", "depth", "pose", "difficulty"):
        assert np.array_equal(np.load(tmp_path / "par" / f"{name}.npy"), np.load(tiny_pool / f"{name}.npy")), name


def test_augmentations_keep_the_ground_truth_exact(tiny_pool):
    pool = PairPool(tiny_pool)
    raw = pool.batch(np.arange(6))
    plain = make_batch(raw, pool, augment=AugmentConfig(swap=False, flip=False, jitter=0.0),
                       gen=torch.Generator().manual_seed(0))
    aug = make_batch(raw, pool, augment=AugmentConfig(swap=True, flip=True, jitter=0.0),
                     gen=torch.Generator().manual_seed(0))
    for batch in (plain, aug):
        corr = batch["corr"]
        ok = corr >= 0
        assert float(ok.float().mean()) > 0.25
        p1 = batch["pts1"].reshape(6, -1, 3)
        p2 = batch["pts2"].reshape(6, -1, 3)
        matched = torch.gather(p1, 1, corr.clamp(min=0)[..., None].expand(-1, -1, 3))
        rel = ((matched - p2).norm(dim=-1) / p2[..., 2])[ok]
        assert float(rel.median()) < 0.01
        # images agree at corresponding pixels
        i1 = batch["img1"].permute(0, 2, 3, 1).reshape(6, -1, 3)
        i2 = batch["img2"].permute(0, 2, 3, 1).reshape(6, -1, 3)
        c1 = torch.gather(i1, 1, corr.clamp(min=0)[..., None].expand(-1, -1, 3))
        assert float((c1 - i2).abs()[ok].mean()) < 0.1
    assert not torch.equal(plain["img1"], aug["img1"])  # something was augmented


def test_curriculum_limits_difficulty():
    cur = CurriculumConfig(start=0.2, full_at=0.5)
    assert cur.limit(0, 100) == pytest.approx(0.2) and cur.limit(25, 100) == pytest.approx(0.6)
    assert cur.limit(80, 100) == 1.0 and CurriculumConfig(start=1.0).limit(0, 10) == 1.0
    diff = np.array([0.1, 0.5, 0.9, 0.15])
    idx = select_indices(diff, 0.2, 50, torch.Generator().manual_seed(0))
    assert set(idx.tolist()) <= {0, 3}
    assert set(select_indices(diff, 0.01, 5, torch.Generator().manual_seed(0)).tolist()) <= {0, 1, 2, 3}


def test_synth_pool_pairs_have_consistent_ground_truth(tmp_path):
    folder = tmp_path / "synth"
    generate_pool(folder, capacity=3, pairs=synth_pair_config(), seed=5, synth=SynthSource(family="apartment",
                                                                                          max_gap=10))
    pool = PairPool(folder)
    assert pool.meta["synth"]["family"] == "apartment" and len(pool) == 3
    assert abs(pool.pairs.focal - 100.46) < 0.01  # synth's 65-degree camera at 128 px
    b = make_batch(pool.batch(np.arange(3)), pool, augment=AugmentConfig(swap=False, flip=False, jitter=0.0),
                   gen=torch.Generator().manual_seed(0))
    corr = b["corr"]
    ok = corr >= 0
    assert float(ok.float().mean()) >= 0.3
    i1 = b["img1"].permute(0, 2, 3, 1).reshape(3, -1, 3)
    i2 = b["img2"].permute(0, 2, 3, 1).reshape(3, -1, 3)
    c1 = torch.gather(i1, 1, corr.clamp(min=0)[..., None].expand(-1, -1, 3))
    assert float((c1 - i2).abs()[ok].mean()) < 0.3 * float((i1 - i2.roll(1, 0)).abs().mean())
    assert ((pool.difficulty > 0) & (pool.difficulty <= 1)).all()


def test_synth_source_with_several_families_cycles_them_per_chunk():
    src = SynthSource(family="apartment, office,workshop")
    src.check()
    assert src.families == ("apartment", "office", "workshop")
    assert [src.family_of_chunk(s) for s in range(4)] == ["apartment", "office", "workshop", "apartment"]
    assert SynthSource(family="neon").families == ("neon",)
    with pytest.raises(ValueError, match="unknown scene family 'kitchen'"):
        SynthSource(family="apartment,kitchen").check()


def test_pools_of_the_removed_box_renderer_are_refused_and_old_pair_keys_ignored(tiny_pool, tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(tiny_pool, old)
    meta = json.loads((old / "meta.json").read_text())
    meta["pairs"].update(max_baseline=0.3, max_angle_deg=15.0, pairs_per_scene=4)  # the box-room pools' keys
    (old / "meta.json").write_text(json.dumps(meta))
    assert PairPool(old).pairs == PairPool(tiny_pool).pairs
    assert generate_pool(old, capacity=6, pairs=synth_pair_config(), seed=7, synth=SRC) == 6  # same settings
    meta["synth"] = None
    (old / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(PoolError, match="box-room pool"):
        PairPool(old)
