import math

import numpy as np
import torch
import torch.nn.functional as F

from training.losses import descriptor_loss, regression_loss
from training.schedule import lr_at


def _maps(b=2, h=8, w=12):
    g = torch.Generator().manual_seed(0)
    gt1 = torch.randn(b, h, w, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 2.0])
    gt2 = torch.randn(b, h, w, 3, generator=g) * 0.3 + torch.tensor([0.1, 0.0, 2.2])
    return gt1, gt2


def test_regression_loss_is_scale_invariant_and_minimal_at_the_truth():
    gt1, gt2 = _maps()
    ones = torch.ones(gt1.shape[:-1])
    l_true, m_true = regression_loss(gt1 * 3, gt2 * 3, ones, ones, gt1, gt2, scale_weight=0.0)
    assert float(m_true["regr"]) < 1e-5
    noisy1 = gt1 + 0.1 * torch.randn_like(gt1)
    l_noisy, m_noisy = regression_loss(noisy1, gt2, ones, ones, gt1, gt2, scale_weight=0.0)
    assert float(l_noisy) > float(l_true) + 1e-3 and float(m_noisy["regr"]) > 0.01
    # the scale term penalises a non-metric prediction
    l_scaled, m_scaled = regression_loss(gt1 * 3, gt2 * 3, ones, ones, gt1, gt2, scale_weight=1.0)
    assert abs(float(m_scaled["scale"]) - float(torch.log(torch.tensor(3.0)))) < 1e-4


def test_confidence_gradient_raises_confidence_where_error_is_small():
    gt1, gt2 = _maps()
    pred1 = gt1.clone()
    pred1[:, :4] += 0.5  # large error in the top rows
    logit = torch.zeros(gt1.shape[:-1], requires_grad=True)
    conf = 1 + logit.exp()
    loss, _ = regression_loss(pred1, gt2, conf, torch.ones_like(conf), gt1, gt2, alpha=0.2)
    loss.backward()
    # gradient descent lowers the logit where the error is large and raises it where it is zero
    assert float(logit.grad[:, :4].mean()) > 0 > float(logit.grad[:, 4:].mean())


def test_descriptor_loss_rewards_distinctive_correct_descriptors():
    b, h, w, f = 2, 10, 12, 24
    g = torch.Generator().manual_seed(1)
    base = F.normalize(torch.randn(b, h, w, f, generator=g), dim=-1)
    # view 2 is view 1 shifted right by 2 pixels: view-2 pixel (u, v) sees view-1 pixel (u - 2, v)
    d2 = torch.roll(base, shifts=2, dims=2)
    u = torch.arange(w).repeat(h)
    v = torch.arange(h).repeat_interleave(w)
    corr = torch.where(u >= 2, v * w + (u - 2), torch.full_like(u, -1)).expand(b, -1).clone()
    q = torch.ones(b, h, w)
    good, m_good = descriptor_loss(base, d2, q, q, corr, n_samples=32)
    rand, m_rand = descriptor_loss(base, F.normalize(torch.randn(b, h, w, f, generator=g), dim=-1), q, q, corr,
                                   n_samples=32)
    assert float(m_good["acc"]) == 1.0 and float(m_rand["acc"]) < 0.5
    assert float(m_good["nce"]) < float(m_rand["nce"])


def test_lr_schedule_warms_up_then_decays_to_the_floor():
    kw = {"base_lr": 1e-3, "warmup": 10, "total": 110, "min_ratio": 0.1}
    assert abs(lr_at(0, **kw) - 1e-4) < 1e-12
    assert abs(lr_at(9, **kw) - 1e-3) < 1e-12
    assert abs(lr_at(60, **kw) - 0.55e-3) < 1e-9
    assert abs(lr_at(110, **kw) - 1e-4) < 1e-12 and abs(lr_at(500, **kw) - 1e-4) < 1e-12
    assert all(lr_at(s, **kw) >= lr_at(s + 1, **kw) for s in range(10, 120))


def test_q_weight_zero_trains_the_descriptors_alone():
    b, h, w, f = 2, 6, 8, 24
    g = torch.Generator().manual_seed(2)
    d1 = F.normalize(torch.randn(b, h, w, f, generator=g), dim=-1)
    d2 = F.normalize(torch.randn(b, h, w, f, generator=g), dim=-1)
    corr = torch.arange(h * w).expand(b, -1).clone()
    q1 = torch.full((b, h, w), 2.0, requires_grad=True)
    q2 = torch.full((b, h, w), 2.0, requires_grad=True)
    loss0, m0 = descriptor_loss(d1, d2, q1, q2, corr, n_samples=16, q_weight=0.0,
                                gen=torch.Generator().manual_seed(0))
    assert torch.allclose(loss0, m0["nce"])
    loss0.backward()
    assert q1.grad is None or float(q1.grad.abs().max()) == 0.0
    loss1, m1 = descriptor_loss(d1, d2, q1, q2, corr, n_samples=16, gen=torch.Generator().manual_seed(0))
    assert torch.allclose(m1["nce"], m0["nce"]) and float(loss1) != float(loss0)


def _overfit_two_pairs(pool_dir, *, q_weight: float, steps: int = 40) -> tuple[float, float, float]:
    """Train a fresh ``demo-tiny-pixb`` net on the descriptor loss of two fixed pairs (no augmentation).

    Returns (InfoNCE at step 0, mean InfoNCE of the last 5 steps, per-pixel descriptor std at the end)."""
    from training.data import AugmentConfig, make_batch
    from training.loop import build_trainable, param_groups
    from training.pool import PairPool
    from training.presets import train_preset

    torch.set_num_threads(1)
    pool = PairPool(pool_dir)
    batch = make_batch(pool.batch(np.array([0, 1])), pool, augment=AugmentConfig(swap=False, flip=False, jitter=0.0),
                       gen=torch.Generator().manual_seed(0))
    net = build_trainable(train_preset("demo-tiny-pixb"), seed=0, device="cpu")
    opt = torch.optim.AdamW(param_groups(net, 0.0), lr=3e-3)
    nces = []
    for step in range(steps):
        v1, v2 = net.pair(batch["img1"], batch["img2"])
        loss, m = descriptor_loss(v1.desc, v2.desc, v1.desc_conf, v2.desc_conf, batch["corr"], n_samples=128,
                                  q_weight=q_weight, gen=torch.Generator().manual_seed(step))
        opt.zero_grad()
        loss.backward()
        opt.step()
        nces.append(float(m["nce"]))
    std = float(v1.desc.detach().reshape(2, -1, v1.desc.shape[-1]).std(dim=1).mean())
    return nces[0], sum(nces[-5:]) / 5, std


def test_two_pair_overfit_learns_descriptors_without_the_q_loss(tiny_pool):
    """InfoNCE on two fixed pairs must fall well below chance: it does not when the descriptors collapse (as the
    descriptor-confidence loss made fresh descriptors do: std 0.0007, InfoNCE flat at chance)."""
    chance = math.log(9 * 9 + 128 - 1)  # the window of local negatives + the other samples' matches
    first, last, std = _overfit_two_pairs(tiny_pool, q_weight=0.0)
    assert abs(first - chance) < 0.1  # a fresh net is at chance
    assert last < chance - 0.4, (first, last)  # measured: 4.75 against 5.34 (the Q loss on: 5.33)
    assert std > 0.05, std  # not collapsed (measured 0.12; the Q loss on: 0.0007)
