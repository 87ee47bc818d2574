"""The panel's export button: its handler writes the export next to the run's outputs, or says why not."""

from __future__ import annotations

import json

from tests.export.synthetic_run import make_run
from viewer.config import ViewerConfig
from viewer.export_panel import export_next_to_run
from viewer.server import Viewer


def test_handler_refuses_without_outputs(tmp_path):
    assert export_next_to_run(None, format="colmap") == (False, "this viewer shows no run folder: nothing to export")
    ok, msg = export_next_to_run(tmp_path, format="nerfstudio")  # a live run before its outputs are written
    assert not ok and "written when the run ends" in msg
    (tmp_path / "summary.json").write_text(json.dumps({"frames": 0, "keyframes": 0}))
    ok, msg = export_next_to_run(tmp_path, format="nerfstudio")
    assert not ok and "no keyframe" in msg and not (tmp_path / "export-nerfstudio").exists()


def test_button_writes_the_export_next_to_the_run(tmp_path):
    syn = make_run(tmp_path, n_frames=6, kf_every=3)
    v = Viewer(config=ViewerConfig(port=0), run_dir=syn.path)
    try:
        panel = v.export_panel
        assert not panel.button.disabled
        panel.format.value = "nerfstudio"
        panel.frames.value = "all"
        ok, msg = panel.write()
        assert ok, msg
        t = json.loads((syn.path / "export-nerfstudio-all" / "transforms.json").read_text())
        assert len(t["frames"]) == 6 and "nerfstudio export of 6 images" in panel.status.content
        assert not panel.button.disabled
    finally:
        v.close()


def test_button_is_disabled_without_a_run_folder():
    v = Viewer(config=ViewerConfig(port=0))
    try:
        assert v.export_panel.button.disabled
        ok, msg = v.export_panel.write()
        assert not ok and "not exported" in v.export_panel.status.content
    finally:
        v.close()
