"""Render a COLMAP export's points from one of its cameras, beside that camera's image (docs/export_render.png).

    python docs/export_render.py EXPORT_DIR --image frame_000075.png --out docs/export_render.png

The model is read back with pycolmap; each point fills the pixel it projects into (drawn 3x enlarged) with a
z-buffer, the nearest point winning. Left: the exported image; right: the points seen by its exported camera.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import pycolmap


def render(rec: pycolmap.Reconstruction, image: pycolmap.Image, *, zoom: int = 3) -> np.ndarray:
    """``uint8 [H*zoom, W*zoom, 3]``: the model's points from ``image``'s camera, white where none lands."""
    cam = rec.camera(image.camera_id)
    W, H = cam.width * zoom, cam.height * zoom
    fx, fy, cx, cy = (float(v) * zoom for v in cam.params)
    ids = list(rec.point3D_ids())
    xyz = np.array([rec.points3D[i].xyz for i in ids])
    rgb = np.array([rec.points3D[i].color for i in ids], np.uint8)
    M = np.asarray(image.cam_from_world().matrix())
    p = xyz @ M[:, :3].T + M[:, 3]
    front = p[:, 2] > 1e-6
    p, rgb = p[front], rgb[front]
    x = (np.floor((fx * p[:, 0] / p[:, 2] + cx) / zoom) * zoom).astype(np.int64)
    y = (np.floor((fy * p[:, 1] / p[:, 2] + cy) / zoom) * zoom).astype(np.int64)
    out = np.full((H, W, 3), 255, np.uint8)
    depth = np.full((H, W), np.inf)
    order = np.argsort(-p[:, 2])  # far to near: the nearest point is written last
    for dx in range(zoom):  # each point covers the zoom x zoom block of its pixel
        for dy in range(zoom):
            xx, yy = x[order] + dx, y[order] + dy
            ok = (xx >= 0) & (xx < W) & (yy >= 0) & (yy < H)
            xx, yy, z, c = xx[ok], yy[ok], p[order][ok, 2], rgb[order][ok]
            nearer = z <= depth[yy, xx]
            out[yy[nearer], xx[nearer]] = c[nearer]
            depth[yy[nearer], xx[nearer]] = z[nearer]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("export_dir", type=Path)
    p.add_argument("--image", required=True, help="name of the exported image to render from")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    rec = pycolmap.Reconstruction(str(args.export_dir / "sparse" / "0"))
    image = rec.find_image_with_name(args.image)
    if image is None:
        raise SystemExit(f"no image {args.image} in the model")
    view = render(rec, image)
    photo = cv2.imread(str(args.export_dir / "images" / args.image))[..., ::-1]
    photo = cv2.resize(photo, (view.shape[1], view.shape[0]), interpolation=cv2.INTER_NEAREST)
    gap = np.full((view.shape[0], 8, 3), 255, np.uint8)
    cv2.imwrite(str(args.out), cv2.cvtColor(np.concatenate([photo, gap, view], 1), cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
