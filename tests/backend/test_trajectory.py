"""All-frame poses follow the keyframes."""

from __future__ import annotations

import pytest
import torch

from backend.errors import BackendError
from backend.trajectory import FrameTrajectory, all_frame_poses
from geometry import sim3
from tests.backend.synthetic import random_poses


def test_all_frame_poses_follow_moved_keyframes():
    g = torch.Generator().manual_seed(0)
    kf_true = random_poses(4, generator=g)
    frames_true = random_poses(10, generator=g)
    kf_of = torch.tensor([0, 0, 1, 1, 1, 2, 2, 3, 3, 3])
    rel = sim3.relative(kf_true[kf_of], frames_true)
    torch.testing.assert_close(all_frame_poses(kf_poses=kf_true, kf_index=kf_of, T_kf_cam=rel), frames_true)
    # Move keyframe 1 (as the backend would): its frames move with it, the others stay.
    moved = kf_true.clone()
    D = random_poses(1, generator=g)[0]
    moved[1] = sim3.compose(D, kf_true[1])
    out = all_frame_poses(kf_poses=moved, kf_index=kf_of, T_kf_cam=rel)
    torch.testing.assert_close(out[kf_of != 1], frames_true[kf_of != 1])
    torch.testing.assert_close(out[kf_of == 1], sim3.compose(D.expand(3, 8), frames_true[kf_of == 1]))


def test_recorder_skips_lost_frames_and_writes_tum():
    tr = FrameTrajectory()
    kf = sim3.identity(2, dtype=torch.float64)
    kf[1, 0] = 2.0
    rel = sim3.identity(dtype=torch.float64)
    rel[1] = 0.5
    tr.add(frame_id=0, timestamp=0.0, kf_index=0, T_kf_cam=rel)
    tr.add(frame_id=1, timestamp=0.1, kf_index=-1, T_kf_cam=rel)
    tr.add(frame_id=2, timestamp=0.2, kf_index=1, T_kf_cam=rel)
    assert len(tr) == 2
    lines = tr.tum_lines(kf)
    assert lines[1].split()[:3] == ["0.200000", "2.000000000", "0.500000000"]
    assert len(lines[0].split()) == 8


def test_bad_shapes_raise():
    with pytest.raises(BackendError, match="outside"):
        all_frame_poses(kf_poses=sim3.identity(2), kf_index=torch.tensor([2]), T_kf_cam=sim3.identity(1))
    with pytest.raises(BackendError, match="T_kf_cam"):
        all_frame_poses(kf_poses=sim3.identity(2), kf_index=torch.tensor([0, 1]), T_kf_cam=sim3.identity(1))
