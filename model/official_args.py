"""Parse the official checkpoint's ``args.model`` constructor string with :mod:`ast` (never ``eval``).

The string looks like ``AsymmetricMASt3R(pos_embed='RoPE100', ..., desc_conf_mode=('exp', 0, inf))``. Only a
single call of ``AsymmetricMASt3R`` with keyword arguments whose values are literals (str, int, float, bool, None,
tuples/lists of those, and the names ``inf`` / ``-inf``) is accepted.
"""

from __future__ import annotations

import ast
import math
import re
from typing import Any

from model.config import MASt3RConfig
from model.errors import CheckpointError

# Defaults of the official constructors (CroCoNet, AsymmetricCroCo3DStereo, AsymmetricMASt3R) for missing keys.
OFFICIAL_DEFAULTS: dict[str, Any] = {
    "img_size": 224, "patch_size": 16, "mask_ratio": 0.9, "enc_embed_dim": 768, "enc_depth": 12,
    "enc_num_heads": 12, "dec_embed_dim": 512, "dec_depth": 8, "dec_num_heads": 16, "mlp_ratio": 4,
    "norm_layer": None, "norm_im2_in_dec": True, "pos_embed": "cosine", "output_mode": "pts3d",
    "head_type": "linear", "depth_mode": ("exp", -math.inf, math.inf), "conf_mode": ("exp", 1, math.inf),
    "freeze": "none", "landscape_only": True, "patch_embed_cls": "PatchEmbedDust3R", "desc_mode": "norm",
    "two_confs": False, "desc_conf_mode": None,
}
PATCH_EMBED_CLASSES = ("PatchEmbedDust3R", "ManyAR_PatchEmbed")


def _literal(node: ast.AST, key: str) -> Any:
    if isinstance(node, ast.Constant) and (node.value is None or isinstance(node.value, str | int | float | bool)):
        return node.value
    if isinstance(node, ast.Name) and node.id == "inf":
        return math.inf
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        value = _literal(node.operand, key)
        if isinstance(value, int | float) and not isinstance(value, bool):
            return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, ast.Tuple | ast.List):
        return tuple(_literal(e, key) for e in node.elts)
    raise CheckpointError(f"checkpoint args: the value of {key!r} is not a plain literal "
                          f"({ast.dump(node)[:80]}); refusing to evaluate it")


def parse_model_string(text: str) -> dict[str, Any]:
    """Keyword arguments of an ``AsymmetricMASt3R(...)`` constructor string."""
    if not isinstance(text, str):
        raise CheckpointError(f"checkpoint args.model must be a string, got {type(text).__name__}")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise CheckpointError(f"checkpoint args.model is not a valid constructor call: {exc.msg}") from None
    call = tree.body
    if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name):
        raise CheckpointError("checkpoint args.model must be a single call like AsymmetricMASt3R(...)")
    if call.func.id != "AsymmetricMASt3R":
        raise CheckpointError(f"checkpoint builds {call.func.id!r}; only AsymmetricMASt3R (MASt3R) checkpoints "
                              "are supported")
    if call.args or any(kw.arg is None for kw in call.keywords):
        raise CheckpointError("checkpoint args.model may only use keyword arguments")
    return {kw.arg: _literal(kw.value, kw.arg) for kw in call.keywords}


def config_from_official(kwargs: dict[str, Any]) -> MASt3RConfig:
    """Our config for the official constructor ``kwargs`` (official defaults for missing keys)."""
    unknown = sorted(set(kwargs) - set(OFFICIAL_DEFAULTS))
    if unknown:
        raise CheckpointError(f"checkpoint args.model has unknown options {unknown}")
    a = {**OFFICIAL_DEFAULTS, **kwargs}
    pos = a["pos_embed"]
    match = re.fullmatch(r"RoPE(\d+(?:\.\d*)?)", str(pos))
    if not match:
        raise CheckpointError(f"checkpoint uses pos_embed={pos!r}; only RoPE<base> (e.g. 'RoPE100') is supported")
    if a["patch_embed_cls"] not in PATCH_EMBED_CLASSES:
        raise CheckpointError(f"checkpoint uses patch_embed_cls={a['patch_embed_cls']!r}; expected one of "
                              f"{PATCH_EMBED_CLASSES}")
    if a["head_type"] != "catmlp+dpt":
        raise CheckpointError(f"checkpoint uses head_type={a['head_type']!r}; only 'catmlp+dpt' is supported")
    out = re.fullmatch(r"pts3d\+desc(\d+)", str(a["output_mode"]))
    if not out:
        raise CheckpointError(f"checkpoint uses output_mode={a['output_mode']!r}; expected 'pts3d+desc<N>'")
    if a["norm_im2_in_dec"] is not True or a["norm_layer"] is not None:
        raise CheckpointError("checkpoint changes norm_im2_in_dec/norm_layer; only the defaults are supported")
    desc_conf_mode = a["desc_conf_mode"] if a["desc_conf_mode"] is not None else a["conf_mode"]
    try:
        return MASt3RConfig(
            patch_size=a["patch_size"], enc_embed_dim=a["enc_embed_dim"], enc_depth=a["enc_depth"],
            enc_num_heads=a["enc_num_heads"], dec_embed_dim=a["dec_embed_dim"], dec_depth=a["dec_depth"],
            dec_num_heads=a["dec_num_heads"], mlp_ratio=float(a["mlp_ratio"]), rope_base=float(match.group(1)),
            desc_dim=int(out.group(1)), two_confs=bool(a["two_confs"]), desc_mode=a["desc_mode"],
            depth_mode=tuple(a["depth_mode"]), conf_mode=tuple(a["conf_mode"]),
            desc_conf_mode=tuple(desc_conf_mode))
    except Exception as exc:  # ConfigError or TypeError from odd values
        raise CheckpointError(f"checkpoint args.model describes an unsupported network: {exc}") from None
