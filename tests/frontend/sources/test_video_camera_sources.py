"""Video-file and live-camera readers, and format detection."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from frontend.sources import SourceError, open_source
from frontend.sources.detect import camera_index, detect_format
from frontend.sources.live import CameraSource
from frontend.sources.video import VideoSource


def _write_video(path, n=12, fps=10.0, size=(64, 48)):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    assert vw.isOpened()
    for k in range(n):
        img = np.zeros((size[1], size[0], 3), np.uint8)
        img[:, :, 2] = 20 * k  # red grows with the frame number (BGR order)
        vw.write(img)
    vw.release()


def test_video_timestamps_and_selection(tmp_path):
    path = tmp_path / "clip.mp4"
    _write_video(path)
    src = open_source(path)
    assert isinstance(src, VideoSource) and src.fps == pytest.approx(10.0) and len(src) == 12
    recs = list(src)
    assert len(recs) == 12 and recs[0].rgb.shape == (48, 64, 3)
    assert [r.timestamp for r in recs] == pytest.approx([k / 10.0 for k in range(12)])
    red = [float(r.rgb[:, :, 0].mean()) for r in recs]
    assert np.all(np.diff(red) > 10)  # frames come in order, RGB not BGR
    sel = list(open_source(path, start=2, stride=3, max_frames=3))
    assert [r.timestamp for r in sel] == pytest.approx([0.2, 0.5, 0.8])
    assert [r.index for r in sel] == [0, 1, 2]
    np.testing.assert_allclose(sel[1].rgb[:, :, 0].mean(), red[5], atol=3)
    assert len(list(src)) == 12  # iteration restarts


def test_video_without_frame_count(tmp_path, monkeypatch):
    path = tmp_path / "clip.avi"
    _write_video(path, n=7)
    real = cv2.VideoCapture

    class NoCount:
        """Wraps OpenCV's capture but hides the frame count (as some containers do)."""

        def __init__(self, *args):
            self._cap = real(*args)

        def get(self, prop):
            return 0.0 if prop == cv2.CAP_PROP_FRAME_COUNT else self._cap.get(prop)

        def __getattr__(self, name):
            return getattr(self._cap, name)

    monkeypatch.setattr(cv2, "VideoCapture", NoCount)
    src = open_source(path, stride=2)
    assert src.frame_count == 0
    assert [r.timestamp for r in src] == pytest.approx([0.0, 0.2, 0.4, 0.6])
    with pytest.raises(TypeError):
        len(src)


def test_video_bad_files(tmp_path):
    with pytest.raises(SourceError, match="does not exist"):
        open_source(tmp_path / "missing.mp4")
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00" * 1000)
    with pytest.raises(SourceError):
        open_source(bad)
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    with pytest.raises(SourceError, match="not a video"):
        open_source(txt)


class FakeCapture:
    """Stands in for cv2.VideoCapture: a few frames, one failed read, then a dead device."""

    def __init__(self, index, frames=6, fail_at=(2,)):
        self.opened = index == 0
        self.k = 0
        self.frames = frames
        self.fail_at = set(fail_at)
        self.released = False

    def isOpened(self):  # noqa: N802 - OpenCV's name
        return self.opened

    def read(self):
        self.k += 1
        if self.k - 1 in self.fail_at or self.k > self.frames + len(self.fail_at):
            return False, None
        return True, np.full((8, 10), self.k, np.uint8)  # grayscale camera

    def release(self):
        self.released = True


def test_live_camera_with_fake_device():
    t = iter(np.arange(100.0, 200.0, 0.5))
    caps = []

    def factory(i):
        caps.append(FakeCapture(i))
        return caps[-1]

    src = CameraSource(0, capture_factory=factory, clock=lambda: float(next(t)))
    recs = list(src)
    assert len(recs) == 6 and recs[0].rgb.shape == (8, 10, 3) and recs[0].timestamp == 0.5
    assert np.all(np.diff([r.timestamp for r in recs]) > 0)
    with pytest.raises(TypeError):
        len(src)
    src.close()
    assert caps[0].released
    with pytest.raises(SourceError, match="cannot be opened"):
        CameraSource(3, capture_factory=factory)


def test_live_camera_stride():
    from frontend.sources.base import SourceOptions

    src = CameraSource(0, options=SourceOptions(start=1, stride=2, max_frames=2),
                       capture_factory=lambda i: FakeCapture(i, frames=10, fail_at=()))
    values = [int(r.rgb[0, 0, 0]) for r in src]
    assert values == [2, 4]  # frames 1 and 3 of the stream (the fake counts from 1)


def test_detection(tmp_path):
    assert camera_index("camera:2") == 2 and camera_index("webcam") == 0 and camera_index("3") == 3
    assert camera_index("video.mp4") is None
    assert detect_format("camera:1") == "camera"
    (tmp_path / "tum").mkdir()
    (tmp_path / "tum" / "rgb.txt").write_text("")
    assert detect_format(str(tmp_path / "tum")) == "tum"
    (tmp_path / "scene" / "seq-01").mkdir(parents=True)
    (tmp_path / "scene" / "seq-01" / "frame-000000.color.png").write_bytes(b"")
    assert detect_format(str(tmp_path / "scene")) == "7scenes"
    (tmp_path / "nr" / "images").mkdir(parents=True)
    (tmp_path / "nr" / "poses.txt").write_text("")
    assert detect_format(str(tmp_path / "nr")) == "nrgbd"
    (tmp_path / "eu" / "mav0" / "cam0").mkdir(parents=True)
    assert detect_format(str(tmp_path / "eu")) == "euroc"
    (tmp_path / "imgs").mkdir()
    (tmp_path / "imgs" / "a.jpg").write_bytes(b"")
    assert detect_format(str(tmp_path / "imgs")) == "folder"
    # an explicit kind overrides detection: the TUM folder read as a plain folder has no images
    with pytest.raises(SourceError, match="no images"):
        open_source(tmp_path / "tum", kind="folder")
