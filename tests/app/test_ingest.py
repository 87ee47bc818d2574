"""Ingestion: MASt3R-SLAM resize/crop plan, intrinsics follow the pixels, stream end and truncation messages."""

from __future__ import annotations

import numpy as np
import pytest

from frontend.ingest import Ingestor, apply_resize, plan_resize
from geometry.camera import Intrinsics
from ipc.schema import EndOfStream, FrameMsg


@pytest.mark.parametrize("size,expected", [
    ((640, 480), (512, 384)), ((752, 480), (512, 320)), ((739, 458), (512, 304)), ((500, 500), (512, 384)),
])
def test_plan_512_matches_mast3r_slam_examples(size, expected):
    p = plan_resize(*size, size=512)
    assert p.crop[2:] == expected
    assert p.crop[2] % 16 == 0 and p.crop[3] % 16 == 0


def test_plan_224_is_a_centred_square():
    p = plan_resize(640, 480, size=224)
    assert p.resized == (299, 224) and p.crop == (37, 0, 224, 224)


def test_intrinsics_follow_resize_and_crop():
    K = Intrinsics(500.0, 500.0, 376.0, 240.0, 752, 480)
    rgb = np.zeros((480, 752, 3), np.uint8)
    p = plan_resize(752, 480)
    out, _, K2 = apply_resize(rgb, p, intrinsics=K)
    assert out.shape == (320, 512, 3) and (K2.width, K2.height) == (512, 320)
    s = 512 / 752
    assert K2.fx == pytest.approx(500 * s) and K2.cx == pytest.approx(376 * s - p.crop[0])
    assert K2.cy == pytest.approx(240 * 327 / 480 - p.crop[1])


class _Src:
    def __init__(self, n, announce, fail_at=None):
        self.n, self.announce, self.fail_at, self.skipped = n, announce, fail_at, 0

    def __len__(self):
        return self.announce

    def __iter__(self):
        from frontend.sources import FrameRecord

        for i in range(self.n):
            if i == self.fail_at:
                raise OSError("disk error")
            yield FrameRecord(index=i, timestamp=i / 30, rgb=np.zeros((48, 64, 3), np.uint8),
                              depth=np.ones((48, 64), np.float32), T_world_cam=np.eye(4))


def test_stream_end_and_truncation_messages():
    msgs = list(Ingestor(_Src(3, 3), image_size=224, with_ground_truth=True).messages())
    assert [type(m) for m in msgs] == [FrameMsg] * 3 + [EndOfStream]
    assert msgs[0].rgb.shape == (224, 224, 3) and msgs[0].depth.shape == (224, 224)
    assert msgs[-1].error == "" and msgs[-1].n_frames == 3
    msgs = list(Ingestor(_Src(3, 10), image_size=224).messages())
    assert msgs[0].depth is None and msgs[0].T_world_cam_gt is None
    assert "ended after 3 of 10" in msgs[-1].error
    msgs = list(Ingestor(_Src(5, 5, fail_at=2), image_size=224).messages())
    assert len(msgs) == 3 and "failed after 2" in msgs[-1].error
