"""frontend.worker.frontend_config: the run config's optional frontend overrides (speed options)."""

from __future__ import annotations

import pytest

from frontend.config import FrontendConfig
from frontend.worker import frontend_config


def test_no_frontend_section_gives_the_defaults():
    assert frontend_config({}, use_calib=False) == FrontendConfig()
    assert frontend_config({"frontend": None}, use_calib=True) == FrontendConfig(use_calib=True)


def test_overrides_reach_the_configs():
    cfg = frontend_config({"frontend": {"matching": {"refine_compile": "inductor", "radius": 1},
                                        "tracking": {"subsample": 2}}}, use_calib=False)
    assert (cfg.matching.refine_compile, cfg.matching.radius, cfg.matching.dilation_max) == ("inductor", 1, 5)
    assert cfg.tracking.subsample == 2 and cfg.tracking.Q_conf == 1.5


@pytest.mark.parametrize(("fe", "msg"), [({"matchin": {}}, "unknown section"), ({"matching": {"radiu": 1}}, "radiu"),
                                         ({"tracking": {"subsample": 0}}, "subsample")])
def test_bad_overrides_are_bad_input(fe, msg):
    with pytest.raises(ValueError, match=msg):
        frontend_config({"frontend": fe}, use_calib=False)
