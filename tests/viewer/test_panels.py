import math

import numpy as np

from viewer.panels import stats_markdown
from viewer.state import RunStats, TuningSample


def test_stats_markdown_lists_every_statistic():
    md = stats_markdown(RunStats(fps=14.25, frames=120, keyframes=9, backend_iterations=31, relocalisations=2,
                                 prompt_version=4, tuning_enabled=False, paused=True))
    for text in ("frames/s | **14.2", "frames | **120", "keyframes | **9", "backend iterations | **31",
                 "relocalisations | **2", "prompt version | **4", "tuning | **off", "state | **paused"):
        assert text in md


def test_images_stats_and_tuning_plot(make_viewer):
    v = make_viewer()
    v.panels.set_current_image(np.zeros((480, 640, 3), np.uint8))
    assert v.panels._current_img.image.shape == (192, 256, 3)  # shrunk to panel_image_side
    v.set_stats(RunStats(frames=3, prompt_version=2))
    assert "frames | **3**" in v.panels._stats_md.content
    assert v.panels._prompt_md.content == "prompt version **2**"
    v.add_tuning(TuningSample(keyframe=1, terms={"local": 0.5}, prompt_version=1))
    v.add_tuning(TuningSample(keyframe=2, terms={"local": 0.4}, prompt_version=2))
    plot = v.panels._plot
    assert [s["label"] for s in plot.series] == ["keyframes", "local"]
    v.add_tuning(TuningSample(keyframe=3, terms={"local": 0.3, "global": 0.9}, prompt_version=3))
    plot = v.panels._plot  # a new loss term rebuilds the plot with one more line
    assert [s["label"] for s in plot.series] == ["keyframes", "local", "global"]
    x, local, glob = plot.data
    np.testing.assert_array_equal(x, [1, 2, 3])
    np.testing.assert_allclose(local, [0.5, 0.4, 0.3])
    assert math.isnan(glob[0]) and math.isnan(glob[1]) and glob[2] == 0.9
    assert v.panels.tuning_points == 3
    assert v.panels._prompt_md.content == "prompt version **3**"
