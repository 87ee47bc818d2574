"""Frames, keyframes and the in-process keyframe store."""

from __future__ import annotations

import pytest
import torch

from frontend.errors import FrontendError
from frontend.fusion import fuse, init_map
from frontend.keyframes import Frame, Keyframe, KeyframeStore, KeyframeStoreLike, rgb_to_input
from geometry import sim3


def _kf(i: int, H: int = 4, W: int = 5) -> Keyframe:
    f = Frame(frame_id=i, timestamp=0.5 * i, rgb=torch.full((H, W, 3), 255, dtype=torch.uint8))
    return Keyframe.from_frame(f, T_WC=sim3.identity(dtype=torch.float64),
                               state=init_map(torch.ones(H * W, 3), torch.full((H * W,), 2.0)))


def test_rgb_to_input_range():
    rgb = torch.tensor([[[0, 255, 128]]], dtype=torch.uint8)
    x = rgb_to_input(rgb)
    assert x.shape == (3, 1, 1)
    torch.testing.assert_close(x[:, 0, 0], torch.tensor([-1.0, 1.0, 128 / 127.5 - 1]))
    with pytest.raises(ValueError, match="uint8"):  # model.errors.ModelInputError: the one conversion is model's
        rgb_to_input(torch.zeros(2, 2, 3))


def test_store_append_update_poses_pop():
    s = KeyframeStore()
    assert isinstance(s, KeyframeStoreLike)
    assert s.poses().shape == (0, 8)
    for i in range(3):
        assert s.append(_kf(i)) == i
    assert len(s) == 3 and s[-1].frame_id == 2 and s[1].index == 1
    T = sim3.exp(torch.tensor([[0.1, 0, 0, 0, 0, 0.1, 0.0], [0, 0.2, 0, 0.1, 0, 0, 0.05]], dtype=torch.float64))
    s.set_poses([0, 2], T)
    assert torch.equal(s.poses()[2], T[1]) and torch.equal(s.poses()[1], sim3.identity(dtype=torch.float64))
    st = fuse(s[0].map_state(), torch.zeros(20, 3), torch.full((20,), 2.0))
    s.update_map(0, st)
    assert s[0].N == 2 and s[0].N_updates == 2
    torch.testing.assert_close(s[0].X, torch.full((20, 3), 0.5))
    torch.testing.assert_close(s[0].average_conf(), torch.full((20,), 2.0))
    assert s.pop_last().frame_id == 2 and len(s) == 2


def test_store_errors():
    s = KeyframeStore()
    with pytest.raises(FrontendError, match="empty"):
        s.pop_last()
    with pytest.raises(FrontendError, match="out of range"):
        s[0]
    s.append(_kf(0))
    with pytest.raises(FrontendError, match="differs"):
        s.append(_kf(1, H=6))
    with pytest.raises(FrontendError, match="2 poses"):
        s.set_poses([0], sim3.identity(2, dtype=torch.float64))
