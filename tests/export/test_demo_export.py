"""Both formats from the demo's output folder, read back by their real readers (pycolmap; nerfstudio's documented
transforms.json convention)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

from app.demo import DEMO_SEQUENCE
from evaluation.ply import read_ply
from evaluation.tum_io import read_tum
from export.cli import main
from export.nerfstudio import OPENCV_TO_OPENGL
from tests.export.conftest import DEMO_FRAMES

pytestmark = pytest.mark.slow  # the session's demo run (12 frames, single process)


def _keyframes(run):
    kfs = []
    for f in sorted((run / "keyframes").glob("*.npz")):
        with np.load(f) as d:
            kfs.append((int(d["frame_index"]), np.asarray(d["T_world_cam"], np.float64)))
    return kfs


def _rotation(q):
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.fixture(scope="module")
def colmap_model(demo_run, tmp_path_factory, pycolmap):
    out = tmp_path_factory.mktemp("colmap") / "export"
    assert main([str(demo_run), "--format", "colmap", "--out", str(out)]) == 0
    return out, pycolmap.Reconstruction(str(out / "sparse" / "0"))


def test_colmap_cameras_are_the_run_keyframes_with_the_calibration(demo_run, colmap_model):
    out, rec = colmap_model
    kfs = _keyframes(demo_run)
    assert len(kfs) >= 2 and rec.num_images() == len(kfs) and rec.num_cameras() == 1
    by_name = {im.name: im for im in rec.images.values()}
    for frame_index, T in kfs:
        im = by_name[f"frame_{frame_index:06d}.png"]
        np.testing.assert_allclose(im.projection_center(), T[:3], atol=1e-6)  # COLMAP stores world -> camera
        np.testing.assert_allclose(np.asarray(im.cam_from_world().rotation.matrix()), _rotation(T[3:7]).T,
                                   atol=1e-6)
        assert (out / "images" / im.name).exists()
    calib = yaml.safe_load((DEMO_SEQUENCE / "calibration.yaml").read_text())
    cam = rec.camera(1)
    assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (calib["width"], calib["height"])
    # COLMAP's pixel centres are at +0.5 (its image corner is the origin); the calibration's are integers
    np.testing.assert_allclose(cam.params, [calib["fx"], calib["fy"], calib["cx"] + 0.5, calib["cy"] + 0.5],
                               rtol=1e-9)
    assert json.loads((out / "export.json").read_text())["intrinsics"] == "calibration"


def test_colmap_points_project_onto_their_track_pixels(colmap_model):
    out, rec = colmap_model
    assert 1000 < rec.num_points3D() <= 200_000
    images = {iid: cv2.imread(str(out / "images" / im.name))[..., ::-1] for iid, im in rec.images.items()}
    worst, n, colour_ok = 0.0, 0, 0
    for pid, p in list(rec.points3D.items())[::7]:
        assert p.track.length() >= 1
        for el in p.track.elements:
            im = rec.image(el.image_id)
            xy = np.asarray(im.points2D[el.point2D_idx].xy)
            assert im.points2D[el.point2D_idx].point3D_id == pid
            proj = rec.camera(im.camera_id).img_from_cam(np.asarray(im.cam_from_world() * p.xyz)[None])[0]
            worst = max(worst, float(np.abs(proj - xy).max()))
            col = images[el.image_id][int(xy[1]), int(xy[0])]  # the pixel the corner-convention xy falls in
            colour_ok += int(np.array_equal(col, p.color))
            n += 1
    assert worst < 1.0, f"a point projects {worst:.3f} px from its track's pixel"
    assert colour_ok == n  # the point's colour is the image's colour at its pixel: u and v not swapped


def test_colmap_text_format_holds_the_same_model(demo_run, colmap_model, tmp_path, pycolmap):
    _, binary = colmap_model
    out = tmp_path / "text"
    assert main([str(demo_run), "--format", "colmap", "--out", str(out), "--text", "--max-points", "5000"]) == 0
    model = out / "sparse" / "0"
    assert (model / "cameras.txt").exists() and not (model / "cameras.bin").exists()
    rec = pycolmap.Reconstruction(str(model))
    assert rec.num_images() == binary.num_images() and 2500 <= rec.num_points3D() <= 5000


def test_nerfstudio_transforms_round_trip_to_the_run_poses(demo_run, tmp_path):
    out = tmp_path / "ns"
    assert main([str(demo_run), "--format", "nerfstudio", "--out", str(out)]) == 0
    t = json.loads((out / "transforms.json").read_text())
    kfs = dict(_keyframes(demo_run))
    assert len(t["frames"]) == len(kfs)
    for fr in t["frames"]:
        M = np.asarray(fr["transform_matrix"])
        T = kfs[fr["frame_index"]]
        np.testing.assert_allclose(M[:3, :3] @ OPENCV_TO_OPENGL, _rotation(T[3:7]), atol=1e-6)
        np.testing.assert_allclose(M[:3, 3], T[:3], atol=1e-9)
        assert (out / fr["file_path"]).exists()
    xyz, rgb = read_ply(out / t["ply_file_path"])
    assert len(xyz) > 1000 and rgb is not None


def test_all_frames_follow_the_trajectory(demo_run, tmp_path):
    out = tmp_path / "all"
    assert main([str(demo_run), "--format", "nerfstudio", "--out", str(out), "--frames", "all"]) == 0
    t = json.loads((out / "transforms.json").read_text())
    _, rows = read_tum(demo_run / "trajectory.txt")
    assert len(t["frames"]) == len(rows) == DEMO_FRAMES
    kfs = dict(_keyframes(demo_run))
    for fr, row in zip(t["frames"], rows, strict=True):
        M = np.asarray(fr["transform_matrix"])
        np.testing.assert_allclose(M[:3, 3], row[:3], atol=1e-5)
        np.testing.assert_allclose(M[:3, :3] @ OPENCV_TO_OPENGL, _rotation(row[3:7]), atol=1e-5)
    # frames read again from the input (with the run's stride) are the images the run tracked: every keyframe's
    # equals its saved image
    for kf_file, frame_index in zip(sorted((demo_run / "keyframes").glob("*.png")), sorted(kfs), strict=True):
        again = cv2.imread(str(out / "images" / f"frame_{frame_index:06d}.png"))
        np.testing.assert_array_equal(again, cv2.imread(str(kf_file)))
    assert max(kfs) > 0
