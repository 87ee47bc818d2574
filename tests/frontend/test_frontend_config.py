"""Frontend configs carry MASt3R-SLAM's defaults (mast3r_slam.md Appendix A) and reject bad values."""

from __future__ import annotations

import dataclasses

import pytest

from frontend.config import FrontendConfig, MatchingConfig, TrackingConfig
from frontend.errors import FrontendConfigError


def test_defaults_match_mast3r_slam():
    m, t = MatchingConfig(), TrackingConfig()
    r = m.resolved()  # refinement settings left to the network, else MASt3R-SLAM's
    assert (m.max_iter, m.lambda_init, m.convergence_thresh, m.dist_thresh, r.radius, r.dilation_max) == \
        (10, 1e-8, 1e-6, 0.1, 3, 5)
    assert (t.min_match_frac, t.max_iters, t.C_conf, t.Q_conf, t.rel_error, t.delta_norm, t.huber) == \
        (0.05, 50, 0.0, 1.5, 1e-3, 1e-3, 1.345)
    assert (t.match_frac_thresh, t.sigma_ray, t.sigma_dist, t.sigma_pixel, t.sigma_depth) == \
        (0.333, 0.003, 10.0, 1.0, 10.0)
    assert (t.pixel_border, t.depth_eps, t.filtering_mode, t.filtering_score) == \
        (-10.0, 1e-6, "weighted_pointmap", "median")
    assert FrontendConfig().use_calib is False
    # the default path is MASt3R-SLAM's search on every pixel, on the fastest kernels this machine has ("auto":
    # compiled where a C++ compiler is found, the same search up to float round-off); options that change the
    # search are off
    assert (m.refine_compile, m.match_compile, m.refine_precision, t.subsample) == ("auto", "auto", "full", 1)


def test_every_field_has_a_docstring():
    import ast
    import inspect

    import frontend.config as mod

    tree = ast.parse(inspect.getsource(mod))
    for cls in (MatchingConfig, TrackingConfig, FrontendConfig):
        node = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == cls.__name__)
        body = node.body
        for i, stmt in enumerate(body):
            if isinstance(stmt, ast.AnnAssign):
                nxt = body[i + 1]
                assert isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant), \
                    f"{cls.__name__}.{stmt.target.id} has no docstring"
        assert len([f for f in dataclasses.fields(cls)]) > 0


@pytest.mark.parametrize("kwargs", [dict(max_iters=0), dict(sigma_ray=0.0), dict(min_match_frac=2.0),
                                    dict(filtering_score="max"), dict(subsample=0)])
def test_bad_tracking_values_raise(kwargs):
    with pytest.raises(FrontendConfigError):
        TrackingConfig(**kwargs)


def test_bad_matching_values_raise():
    with pytest.raises(FrontendConfigError, match="radius"):
        MatchingConfig(radius=-1)
    with pytest.raises(FrontendConfigError, match="dist_thresh"):
        MatchingConfig(dist_thresh=0.0)
