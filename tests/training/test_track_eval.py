import json
import math

import torch

from frontend.network import NetworkPredictor
from model.network import MASt3R
from training.cli import DEMO_SEQUENCE, main
from training.presets import train_preset
from training.track_eval import oracle_predictor, track_sequence


def test_oracle_tracks_the_bundled_demo_sequence(capsys, tmp_path):
    out = tmp_path / "t.json"
    assert main(["track", "--oracle", "--max-frames", "5", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["tracked"] == 5 and res["length"] > 0.01
    assert res["ate_rmse"] < 0.01  # the pipeline itself is sound: exact pointmaps track to millimetres
    capsys.readouterr()


def test_network_predictor_follows_the_frontend_protocol():
    torch.manual_seed(0)
    net = MASt3R(train_preset("demo-tiny"))
    res = track_sequence(NetworkPredictor(net, cache_size=8, output_device="cpu"), DEMO_SEQUENCE, max_frames=4)
    # an untrained network through the frontend's predictor protocol: the first frame starts the map (one
    # keyframe, one pose), the tracker's match gate refuses the second, which ends the run (frames after a failure
    # are not tracked), and with fewer than 3 poses the ATE is undefined (NaN), not made up
    assert (res.frames, res.tracked, res.keyframes) == (2, 1, 1)
    assert math.isnan(res.ate_rmse) and math.isnan(res.ate_pct) and res.length == 0.0
    # the same protocol with exact pointmaps tracks every frame to millimetres
    oracle = track_sequence(oracle_predictor(DEMO_SEQUENCE), DEMO_SEQUENCE, max_frames=4)
    assert (oracle.frames, oracle.tracked) == (4, 4) and oracle.ate_rmse < 0.01


def test_track_command_rejects_bad_input(tmp_path, capsys):
    assert main(["track", "--sequence", str(tmp_path)]) == 2
    assert main(["track", "--oracle", "--weights", "x.pt"]) == 2
    capsys.readouterr()


def test_q_conf_override_reaches_the_tracker_gate(tmp_path, capsys):
    from training.track_eval import oracle_predictor

    gated = track_sequence(oracle_predictor(DEMO_SEQUENCE), DEMO_SEQUENCE, max_frames=4, q_conf=1e9)
    assert gated.tracked < 4  # no match passes an impossible gate: lost (the oracle tracks all 4 by default)
    assert main(["track", "--oracle", "--max-frames", "2", "--q-conf", "-1"]) == 2
    capsys.readouterr()
