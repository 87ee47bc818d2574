"""The frontend's section of a run config (``frontend.config.FrontendConfig``) under the one config policy
(``ipc.config.from_plain``): overrides such as the speed options reach the typed configs, bad ones name their path."""

from __future__ import annotations

import pytest

from frontend.config import FrontendConfig
from ipc.config import ConfigError, from_plain


def test_no_frontend_section_gives_the_defaults():
    assert from_plain(FrontendConfig, {}) == FrontendConfig()
    assert from_plain(FrontendConfig, None) == FrontendConfig()


def test_overrides_reach_the_configs():
    cfg = from_plain(FrontendConfig, {"matching": {"refine_compile": "inductor", "radius": 1},
                                      "tracking": {"subsample": 2}}, path="frontend")
    m = cfg.matching.resolved()
    assert (m.refine_compile, m.radius, m.dilation_max) == ("inductor", 1, 5)
    assert cfg.tracking.subsample == 2 and cfg.tracking.Q_conf == 1.5


@pytest.mark.parametrize(("fe", "msg"), [({"matchin": {}}, "unknown config key 'frontend.matchin'"),
                                         ({"matching": {"radiu": 1}}, "'frontend.matching.radiu'"),
                                         ({"tracking": {"subsample": 0}}, "frontend.tracking.subsample: "),
                                         ({"tracking": {"filtering_mode": "x"}}, "frontend.tracking.filtering_mode")])
def test_bad_overrides_are_config_errors_with_their_path(fe, msg):
    with pytest.raises(ConfigError, match=msg):
        from_plain(FrontendConfig, fe, path="frontend")
