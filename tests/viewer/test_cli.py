import os
import re
import signal
import subprocess
import sys
import urllib.request

import numpy as np
import pytest

from tests.viewer.pixels import load_rgb
from viewer.cli import main


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a folder" in err and "Traceback" not in err
    assert main([str(tmp_path), "--conf-percentile", "100"]) == 2
    assert "conf_percentile" in capsys.readouterr().err
    assert main([str(tmp_path), "--size", "big"]) == 2


def test_serves_prints_url_and_stops_on_ctrl_c(redkitchen_run):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-m", "viewer.cli", str(redkitchen_run), "--port", "0"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = p.stdout.readline()
        m = re.search(r"open (http://127\.0\.0\.1:\d+/)", line)
        assert m, f"no URL printed: {line!r}"
        with urllib.request.urlopen(m.group(1), timeout=20) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=20) == 130
        assert "Traceback" not in p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.mark.browser
def test_screenshot_of_a_real_run_shows_the_map(redkitchen_run, chromium, tmp_path):
    out = tmp_path / "view.png"
    assert main([str(redkitchen_run), "--port", "0", "--screenshot", str(out), "--size", "1280x800",
                 "--max-points", "60000"]) == 0
    img = load_rgb(out)
    assert img.shape == (800, 1280, 3)
    canvas = img[160:, :840].reshape(-1, 3).astype(int)
    coloured = canvas[np.abs(canvas - 255).max(axis=1) > 30]  # not the white background
    assert len(coloured) > 0.08 * len(canvas), "the kitchen map covers too little of the 3D view"
    assert len(np.unique(coloured // 16, axis=0)) > 200, "the map should show the image colours, not a flat fill"
