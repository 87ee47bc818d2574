"""The focal length a run's pointmaps imply, for runs tracked without intrinsics.

A pointmap ``X [H, W, 3]`` in its camera's frame is the camera's view: pixel ``(u, v)`` sees ``X[v, u]``. With a
pinhole camera of focal ``f`` and principal point ``(cx, cy)`` (the image centre), ``u - cx = f x / z`` and
``v - cy = f y / z``. The focal is the ``f`` that minimises the summed pixel distance (not its square, so that a few
bad points do not pull it) ``sum_i w_i || (u_i - cx, v_i - cy) - f (x_i / z_i, y_i / z_i) ||`` over confident
pixels, ``w_i`` the confidence. That is a one-dimensional Weber problem; it is solved by iteratively reweighted least
squares (Weiszfeld's iteration): each step is the weighted least-squares ``f`` with weights ``w_i / r_i``, ``r_i``
the previous step's residual, starting from the plain least-squares ``f``.
"""

from __future__ import annotations

import numpy as np

from export.errors import ExportError


def estimate_focal(pointmaps: np.ndarray, conf: np.ndarray, *, cx: float, cy: float, min_conf: float = 0.0,
                   iterations: int = 20, stride: int = 2, max_pixels: int = 500_000) -> float:
    """The focal length in pixels (``fx = fy``) that best explains ``pointmaps``.

    ``pointmaps`` is ``[K, H, W, 3]`` (or ``[H, W, 3]``), each in its own camera's frame (OpenCV axes, z forward);
    ``conf`` is ``[K, H, W]``; pixels with ``conf > min_conf`` and ``z > 0`` are used, every ``stride``-th row and
    column, at most ``max_pixels`` of them. ``(cx, cy)`` is the principal point (integer pixel centres). Raises
    :class:`ExportError` when no pixel can be used.
    """
    pm = np.asarray(pointmaps, np.float64)
    c = np.asarray(conf, np.float64)
    if pm.ndim == 3:
        pm, c = pm[None], c[None]
    if pm.ndim != 4 or pm.shape[-1] != 3 or c.shape != pm.shape[:3]:
        raise ExportError(f"estimate_focal: pointmaps [K, H, W, 3] and conf [K, H, W] expected, got {pm.shape} "
                          f"and {c.shape}")
    _, H, W, _ = pm.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride]
    pm, c = pm[:, ::stride, ::stride], c[:, ::stride, ::stride]
    a = np.broadcast_to(np.stack([u - cx, v - cy], -1), pm.shape[:3] + (2,))
    z = pm[..., 2]
    ok = (c > min_conf) & np.isfinite(pm).all(-1) & (z > 1e-9) & np.isfinite(c)
    if ok.sum() < 2:
        raise ExportError("cannot estimate a focal length: no keyframe pixel has a confident point in front of "
                          "its camera")
    b = pm[ok][:, :2] / z[ok][:, None]
    a = a[ok]
    w = c[ok]
    if len(w) > max_pixels:  # evenly spaced pixels: the estimate needs far fewer than a long run's keyframes hold
        keep = np.linspace(0, len(w) - 1, max_pixels).astype(np.int64)
        a, b, w = a[keep], b[keep], w[keep]
    ab = (a * b).sum(1)
    bb = (b * b).sum(1)
    if not np.any(bb > 0):
        raise ExportError("cannot estimate a focal length: every confident point lies on the optical axis")
    f = float((w * ab).sum() / (w * bb).sum())
    for _ in range(iterations):
        r = np.linalg.norm(a - f * b, axis=1)
        wi = w / np.maximum(r, 1e-6)
        f_new = float((wi * ab).sum() / (wi * bb).sum())
        if abs(f_new - f) <= 1e-9 * max(abs(f), 1.0):
            f = f_new
            break
        f = f_new
    if not np.isfinite(f) or f <= 0:
        raise ExportError(f"cannot estimate a focal length: the pointmaps imply f = {f}")
    return f
