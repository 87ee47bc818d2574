import socket

import pytest

from viewer.config import ViewerConfig
from viewer.errors import ViewerError
from viewer.server import display_host


def test_defaults_bind_to_localhost_only(make_viewer):
    assert ViewerConfig().host == "127.0.0.1"
    v = make_viewer()
    assert v.server.get_host() == "127.0.0.1"
    assert v.url == f"http://127.0.0.1:{v.port}/"
    # reachable on loopback
    with socket.create_connection(("127.0.0.1", v.port), timeout=5):
        pass


def test_busy_port_moves_to_a_free_one(make_viewer):
    a = make_viewer()
    b = make_viewer(port=a.port)
    assert b.port != a.port


@pytest.mark.parametrize("kwargs,match", [
    ({"port": -1}, "port"), ({"max_points": 0}, "max_points"), ({"voxel_size": -1.0}, "voxel_size"),
    ({"point_size": 0.0}, "point_size"), ({"conf_percentile": 100.0}, "conf_percentile"),
    ({"colour_mode": "x"}, "colour_mode"), ({"thumbnail_side": 2}, "thumbnail_side"), ({"nice": 30}, "nice"),
    ({"max_update_hz": 0.0}, "max_update_hz"),
])
def test_bad_options_are_named(kwargs, match):
    with pytest.raises(ViewerError, match=match):
        ViewerConfig(**kwargs).validate()


def test_display_host():
    assert display_host("0.0.0.0") == "127.0.0.1"
    assert display_host("192.168.1.5") == "192.168.1.5"
