from types import SimpleNamespace

import numpy as np

from tests.viewer.conftest import synthetic_keyframe
from viewer import ply
from viewer.state import RunStats


def test_run_commands_go_to_the_callback_and_follow_the_run_state(make_viewer):
    got = []
    v = make_viewer(on_command=got.append)
    c = v.controls
    assert not c.pause_button.disabled
    c._toggle_pause(SimpleNamespace(client=object(), client_id=4))
    assert [(x.name, x.client_id) for x in got] == [("pause", 4)]
    assert c.pause_button.label == "Resume"
    c._toggle_pause(SimpleNamespace(client=None, client_id=-1))
    assert got[-1].name == "resume" and c.pause_button.label == "Pause"
    c.tuning_box.value = False
    c._toggle_tuning(SimpleNamespace(client=None, client_id=-1))
    assert got[-1].name == "tuning_off"
    n = len(got)
    v.set_stats(RunStats(paused=True, tuning_enabled=True))  # the runtime's state is shown, no command is sent
    assert c.pause_button.label == "Resume" and c.tuning_box.value is True and len(got) == n


def test_finished_run_disables_run_controls(make_viewer):
    v = make_viewer()
    assert v.controls.pause_button.disabled and v.controls.tuning_box.disabled
    assert not v.controls.export_button.disabled


def test_export_is_the_drawn_map_in_the_world_frame(make_viewer, tmp_path):
    v = make_viewer(conf_percentile=0.0)
    for i in range(2):
        v.add_keyframe(synthetic_keyframe(i))
    f = tmp_path / "map.ply"
    f.write_bytes(v.controls.export_bytes())
    pts, cols = ply.read_ply(f)
    want_pts, want_cols = v.scene.world_points()
    np.testing.assert_allclose(pts, want_pts)
    np.testing.assert_array_equal(cols, want_cols)
    assert len(pts) == 2 * 48 * 64


def test_display_controls_act_on_the_scene(make_viewer):
    v = make_viewer(conf_percentile=0.0)
    v.add_keyframe(synthetic_keyframe(0))
    n = v.scene.shown_points()
    v.controls.percentile.value = 50.0  # assigning from Python runs the same update callbacks as the browser
    v.flush()
    import time
    deadline = time.time() + 5
    while v.scene.shown_points() == n and time.time() < deadline:
        time.sleep(0.02)
    assert abs(v.scene.shown_points() - n // 2) <= 1
