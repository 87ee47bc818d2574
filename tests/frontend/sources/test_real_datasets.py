"""Readers on the real data in ../shared/data: 7-Scenes redkitchen (250 frames) and the 17-frame TUM excerpt."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.tum_io import read_tum
from frontend.sources import open_source
from frontend.sources.sevenscenes import SevenScenesSource
from frontend.sources.tum import TumSource


@pytest.fixture(scope="module")
def kitchen(shared_dir):
    return shared_dir / "data" / "7scenes_redkitchen"


@pytest.fixture(scope="module")
def tum_excerpt(shared_dir):
    return shared_dir / "data" / "tum_fr3_long_office_household_excerpt"


def test_7scenes_redkitchen(kitchen):
    src = open_source(kitchen, max_frames=40)
    assert isinstance(src, SevenScenesSource)
    recs = list(src)
    assert len(recs) == 40 and len(open_source(kitchen)) == 250
    # timestamps are the frame numbers in the file names (every 2nd frame is present)
    assert [r.timestamp for r in recs] == [float(2 * i) for i in range(40)]
    assert [r.index for r in recs] == list(range(40))
    r = recs[0]
    assert r.rgb.dtype == np.uint8 and r.rgb.shape == (480, 640, 3)
    assert r.depth is not None and r.depth.dtype == np.float32 and r.depth.shape == (480, 640)
    valid = r.depth[r.depth > 0]
    assert valid.size > 0.5 * r.depth.size and 0.3 < np.median(valid) < 5.0  # metres, a kitchen
    assert r.intrinsics is not None and (r.intrinsics.fx, r.intrinsics.cx, r.intrinsics.cy) == (585.0, 320.0, 240.0)
    for rec in recs:
        T = rec.T_world_cam
        assert T is not None and T.dtype == np.float64
        # KinectFusion GT is only near-rigid; the reader re-orthonormalises the rotation (SVD)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    first = np.loadtxt(kitchen / "seq-01" / "frame-000000.pose.txt")
    np.testing.assert_allclose(recs[0].T_world_cam[:3, 3], first[:3, 3])
    np.testing.assert_allclose(recs[0].T_world_cam[:3, :3], first[:3, :3], atol=1e-3)
    # the camera moves smoothly: consecutive centres less than 10 cm apart
    steps = np.linalg.norm(np.diff([rec.T_world_cam[:3, 3] for rec in recs], axis=0), axis=1)
    assert steps.max() < 0.1 and steps.sum() > 0.05


def test_7scenes_selection_and_ground_truth(kitchen):
    src = open_source(kitchen / "seq-01", start=10, stride=5, max_frames=4)
    assert [r.timestamp for r in src] == [20.0, 30.0, 40.0, 50.0]
    ts, T = src.ground_truth()
    assert len(ts) == 250 and T.shape == (250, 4, 4) and ts[-1] == 498.0


def test_tum_excerpt(tum_excerpt):
    src = open_source(tum_excerpt)
    assert isinstance(src, TumSource)
    recs = list(src)
    assert len(recs) == 17
    listed = [float(line.split()[0]) for line in (tum_excerpt / "rgb.txt").read_text().splitlines()
              if line and not line.startswith("#")]
    assert [r.timestamp for r in recs] == listed  # the dataset's own timestamps, unchanged
    # fr3 intrinsics from the folder name, no distortion
    intr = recs[0].intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.distortion) == (535.4, 539.2, 320.1, 247.6, ())
    # 16 of 17 frames have ground truth within 20 ms; the first precedes the GT start
    assert recs[0].T_world_cam is None and all(r.T_world_cam is not None for r in recs[1:])
    gts, gposes = read_tum(tum_excerpt / "groundtruth.txt")
    k = int(np.argmin(np.abs(gts - recs[5].timestamp)))
    np.testing.assert_allclose(recs[5].T_world_cam[:3, 3], gposes[k, :3])
    assert recs[0].depth is None
    ts, T = src.ground_truth()
    assert len(ts) == len(gts) > 8000 and T.shape == (len(gts), 4, 4)
    np.testing.assert_array_equal(ts, gts)
