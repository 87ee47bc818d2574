"""The network adapter (model API -> Predictor protocol), on the tiny official-format fixture checkpoint."""

from __future__ import annotations

import pytest
import torch

import model  # part of this project: an import failure must fail the suite, not skip these tests
from frontend.errors import FrontendError
from frontend.keyframes import Frame
from frontend.network import NetworkPredictor
from frontend.predictor import Predictor
from frontend.tracker import Tracker


@pytest.fixture(scope="module")
def net(shared_dir):
    return model.load_checkpoint(shared_dir / "fixtures" / "mast3r_tiny" / "checkpoint.pth")


def _frame(i: int, seed: int) -> Frame:
    g = torch.Generator().manual_seed(seed)
    rgb = (torch.rand(48, 64, 3, generator=g) * 255).to(torch.uint8)
    return Frame(frame_id=i, timestamp=float(i), rgb=rgb)


def test_pair_and_mono_shapes_and_cache(net):
    p = NetworkPredictor(net)
    assert isinstance(p, Predictor)
    a, b = _frame(0, 0), _frame(1, 1)
    p1, p2 = p.pair(a, b)
    n = 48 * 64
    assert p1.X.shape == (n, 3) and p2.C.shape == (n,) and p1.D.shape == (n, 24) and p2.Q.shape == (n,)
    assert (p1.C >= 1).all() and (p2.Q >= 0).all()
    torch.testing.assert_close(p1.D.norm(dim=-1), torch.ones(n), atol=1e-4, rtol=0)
    assert p.encodes == 2
    m = p.mono(a)
    assert p.encodes == 2  # cached features reused
    # Same as decoding the image against itself through the model API.
    f = net.encode(a.img[None])
    v1, _ = net.decode(f, f)
    torch.testing.assert_close(m.X, v1.pts3d[0].reshape(n, 3))
    # The pair's view 1 equals the model's own pair() output.
    w1, w2 = net.pair(a.img[None], b.img[None])
    torch.testing.assert_close(p2.X, w2.pts3d[0].reshape(n, 3), atol=1e-5, rtol=1e-5)
    p.set_prompt(net.new_prompt(4), 1)
    p.mono(a)
    assert p.encodes == 3  # a new prompt invalidates the cache


def test_tracker_runs_on_the_network(net):
    tr = Tracker(NetworkPredictor(net))
    out = [tr.step(_frame(i, 7)) for i in range(3)]
    assert out[0].new_keyframe
    # Random weights: tracking may succeed or ask for relocalisation, but it must never raise.
    assert all(r.X.shape == (48 * 64, 3) for r in out)


def test_bad_cache_size():
    with pytest.raises(FrontendError, match="cache_size"):
        NetworkPredictor(torch.nn.Linear(1, 1), cache_size=1)


def test_refinement_settings_come_from_the_network_unless_the_run_sets_them():
    from dataclasses import replace

    from frontend.config import MatchingConfig
    from model.config import MASt3RConfig

    base = MatchingConfig()
    assert (base.radius, base.dilation_max) == (None, None)  # unset: resolved when the network is known
    official = MASt3RConfig()  # stores none: MASt3R-SLAM's 3 and 5
    assert (base.resolved(official).radius, base.resolved(official).dilation_max) == (3, 5)
    assert (base.resolved().radius, base.resolved().dilation_max) == (3, 5)
    demo = replace(MASt3RConfig(), refine_radius=2, refine_dilation_max=3)
    got = base.resolved(demo)
    assert (got.radius, got.dilation_max) == (2, 3)
    run_set = replace(base, radius=1)  # the run sets radius: it wins, dilation still follows the network
    got = run_set.resolved(demo)
    assert (got.radius, got.dilation_max) == (1, 3)
    assert got.resolved(official) is got  # nothing left to fill in


def test_predictions_go_to_the_output_device(net):
    a, b = _frame(0, 0), _frame(1, 1)
    here = NetworkPredictor(net).pair(a, b)
    moved = NetworkPredictor(net, output_device="meta").pair(a, b)  # a device other than the network's
    assert all(t.device.type == "meta" for p in moved for t in (p.X, p.C, p.D, p.Q))
    assert all(t.device == next(net.parameters()).device for p in here for t in (p.X, p.C, p.D, p.Q))
    assert [tuple(t.shape) for p in moved for t in (p.X, p.C, p.D, p.Q)] == \
        [tuple(t.shape) for p in here for t in (p.X, p.C, p.D, p.Q)]


def test_load_network_applies_the_model_sections_autocast(shared_dir):
    from frontend.network import load_network
    from model.run_config import ModelConfig

    ckpt = str(shared_dir / "fixtures" / "mast3r_tiny" / "checkpoint.pth")
    plain, _, _ = load_network(ModelConfig(checkpoint=ckpt, device="cpu"))
    half, _, _ = load_network(ModelConfig(checkpoint=ckpt, device="cpu", autocast="bfloat16"))
    assert plain.autocast_dtype is None and half.autocast_dtype is torch.bfloat16
    a = NetworkPredictor(plain).pair(_frame(0, 1), _frame(1, 2))[1].X
    b = NetworkPredictor(half).pair(_frame(0, 1), _frame(1, 2))[1].X
    assert b.dtype == torch.float32 and not torch.equal(a, b)  # a speed option that changes the predictions
    assert (a - b).abs().max() < 0.1 * a.abs().max()
    with pytest.raises(ValueError, match="autocast"):
        ModelConfig(autocast="float8")  # type: ignore[arg-type]
