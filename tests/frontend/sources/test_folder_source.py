"""Image-folder reader and the shared bad-input handling of the base class."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from frontend.sources import SourceError, open_source
from frontend.sources.folder import FolderSource, natural_key


def _img(h=24, w=32, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _write_rgb(path, rgb):
    assert cv2.imwrite(str(path), rgb[:, :, ::-1])


def test_natural_sort_and_timestamps(tmp_path):
    imgs = {}
    for n in (10, 2, 1):
        imgs[n] = _img(seed=n)
        _write_rgb(tmp_path / f"img{n}.png", imgs[n])
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / ".hidden.png").write_bytes(b"")
    src = open_source(tmp_path)
    assert isinstance(src, FolderSource)
    recs = list(src)
    assert [r.name for r in recs] == ["img1.png", "img2.png", "img10.png"]
    assert [r.timestamp for r in recs] == [0.0, 1.0, 2.0]  # position in sorted order
    np.testing.assert_array_equal(recs[2].rgb, imgs[10])
    assert recs[0].intrinsics is None and recs[0].depth is None and recs[0].T_world_cam is None
    assert sorted(["a10", "a9", "a1"], key=natural_key) == ["a1", "a9", "a10"]


def test_stride_start_max_frames(tmp_path):
    for n in range(10):
        _write_rgb(tmp_path / f"{n:03d}.jpg", _img(seed=n))
    recs = list(open_source(tmp_path, start=1, stride=3))
    assert [r.timestamp for r in recs] == [1.0, 4.0, 7.0]
    assert [r.index for r in recs] == [0, 1, 2]
    assert [r.timestamp for r in open_source(tmp_path, start=2, stride=2, max_frames=2)] == [2.0, 4.0]
    assert len(open_source(tmp_path, start=2, stride=2, max_frames=2)) == 2
    for bad in ({"stride": 0}, {"start": -1}, {"max_frames": 0}):
        with pytest.raises(SourceError):
            open_source(tmp_path, **bad)


def test_missing_and_empty(tmp_path):
    with pytest.raises(SourceError, match="does not exist"):
        open_source(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SourceError, match="empty"):
        open_source(empty)
    with pytest.raises(SourceError, match="no images"):
        FolderSource(empty)
    with pytest.raises(SourceError, match="unknown source format"):
        open_source(tmp_path, kind="bogus")


def test_grayscale_rgba_16bit_converted(tmp_path):
    gray = np.arange(24 * 32, dtype=np.uint8).reshape(24, 32)
    cv2.imwrite(str(tmp_path / "a_gray.png"), gray)
    rgba = np.dstack([_img(seed=3), np.full((24, 32), 128, np.uint8)])  # RGBA
    cv2.imwrite(str(tmp_path / "b_rgba.png"), rgba[:, :, [2, 1, 0, 3]])  # OpenCV writes BGRA
    deep = (np.arange(24 * 32, dtype=np.uint32).reshape(24, 32) * 80).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "c_16bit.png"), np.dstack([deep, deep, deep]))
    recs = list(open_source(tmp_path))
    for r in recs:
        assert r.rgb.dtype == np.uint8 and r.rgb.shape == (24, 32, 3)
    np.testing.assert_array_equal(recs[0].rgb[:, :, 0], gray)
    np.testing.assert_array_equal(recs[0].rgb[:, :, 2], gray)
    np.testing.assert_array_equal(recs[1].rgb, rgba[:, :, :3])
    np.testing.assert_allclose(recs[2].rgb[:, :, 0].astype(float), deep / 257.0, atol=0.51)


def test_corrupt_frames_skipped_with_count(tmp_path, caplog):
    for n in range(4):
        _write_rgb(tmp_path / f"f{n}.png", _img(seed=n))
    (tmp_path / "f1.png").write_bytes(b"\x89PNG garbage")
    (tmp_path / "f3.png").write_bytes(b"")
    src = open_source(tmp_path)
    with caplog.at_level(logging.WARNING):
        recs = list(src)
    assert [r.name for r in recs] == ["f0.png", "f2.png"]
    assert [r.index for r in recs] == [0, 1]
    assert src.skipped == 2
    assert "2 unreadable frame(s) skipped" in caplog.text


def test_nothing_readable_is_an_error(tmp_path):
    for n in range(3):
        (tmp_path / f"f{n}.png").write_bytes(b"not a png")
    with pytest.raises(SourceError, match="none of the 3 selected frames could be read"):
        list(open_source(tmp_path))


def test_changing_frame_size_is_resized(tmp_path, caplog):
    _write_rgb(tmp_path / "0.png", _img(24, 32))
    _write_rgb(tmp_path / "1.png", _img(48, 64, seed=1))
    _write_rgb(tmp_path / "2.png", _img(24, 32, seed=2))
    src = open_source(tmp_path)
    with caplog.at_level(logging.WARNING):
        recs = list(src)
    assert all(r.rgb.shape == (24, 32, 3) for r in recs)
    assert src.resized == 1 and "resizing" in caplog.text


def test_calibration_override_sized_from_images(tmp_path):
    _write_rgb(tmp_path / "0.png", _img(24, 32))
    calib = tmp_path / "calib.yaml"
    calib.write_text("fx: 30\nfy: 31\ncx: 15.5\ncy: 11.5\n")
    r = next(iter(open_source(tmp_path, calibration=calib)))
    assert (r.intrinsics.fx, r.intrinsics.fy, r.intrinsics.width, r.intrinsics.height) == (30.0, 31.0, 32, 24)
    # a calibration for twice the size is scaled; another aspect ratio is an error
    calib.write_text("fx: 60\nfy: 62\ncx: 31\ncy: 23\nwidth: 64\nheight: 48\n")
    r = next(iter(open_source(tmp_path, calibration=calib)))
    assert (r.intrinsics.fx, r.intrinsics.cx, r.intrinsics.width) == (30.0, 15.5, 32)
    calib.write_text("fx: 60\nfy: 62\ncx: 31\ncy: 23\nwidth: 64\nheight: 64\n")
    with pytest.raises(SourceError, match="aspect ratio"):
        list(open_source(tmp_path, calibration=calib))
    with pytest.raises(SourceError, match="does not exist"):
        open_source(tmp_path, calibration=tmp_path / "missing.yaml")


def test_undistort_with_calibration(tmp_path):
    rgb = _img(48, 64)
    _write_rgb(tmp_path / "0.png", rgb)
    calib = tmp_path / "calib.yaml"
    calib.write_text("fx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\ndistortion: [0.1, -0.05, 0.0, 0.0]\n")
    r = next(iter(open_source(tmp_path, calibration=calib)))
    assert r.intrinsics.distortion == (0.1, -0.05, 0.0, 0.0)
    np.testing.assert_array_equal(r.rgb, rgb)
    u = next(iter(open_source(tmp_path, calibration=calib, undistort=True)))
    assert not u.intrinsics.has_distortion and u.rgb.shape == rgb.shape
    assert not np.array_equal(u.rgb, rgb)
