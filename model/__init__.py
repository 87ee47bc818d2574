"""The MASt3R two-view network with online-tunable visual prompts.

Public API::

    net = model.load_checkpoint(path, device="cpu", dtype=torch.float32)
    view1, view2 = net.pair(img1, img2, prompt=None)     # View.pts3d/conf/desc/desc_conf
    feat = net.encode(img, prompt=p, prompt_version=v)   # cache per frame
    view1, view2 = net.decode(feat_i, feat_j)
    prompt = net.new_prompt(n_tokens=32)                 # zeros [enc_depth, 32, enc_dim]
    pre = model.preprocess_image(rgb, size=512, intrinsics=K)
"""

from model.checkpoint import build_network, load_checkpoint, read_checkpoint, save_checkpoint
from model.config import MASt3RConfig
from model.errors import CheckpointError, ConfigError, ModelError, ModelInputError
from model.network import MASt3R
from model.preprocess import PreprocessedImage, normalize_rgb, preprocess_image
from model.presets import PRESETS, get_preset
from model.views import Features, View

__all__ = [
    "PRESETS", "CheckpointError", "ConfigError", "Features", "MASt3R", "MASt3RConfig", "ModelError",
    "ModelInputError", "PreprocessedImage", "View", "build_network", "get_preset", "load_checkpoint",
    "normalize_rgb", "preprocess_image", "read_checkpoint", "save_checkpoint",
]
