import math

import torch

from training.pairs import look_rotation
from training.render import PinholeCamera, render
from training.scenes import Scene, SceneConfig, make_textures, sample_scene


def _empty_room(boxes: int = 0) -> Scene:
    gen = torch.Generator().manual_seed(0)
    n = 6 + 6 * boxes
    return Scene(size=torch.tensor([4.0, 3.0, 5.0]), box_center=torch.tensor([[2.0, -0.5, 3.0]])[:boxes],
                 box_half=torch.tensor([[0.5, 0.5, 0.5]])[:boxes], box_yaw=torch.zeros(boxes),
                 textures=make_textures(n, family="train", size=16, gen=gen), tiles=torch.ones(n),
                 light=torch.tensor([2.0, -2.5, 2.5]), ambient=0.3)


def _pose(c: list[float], yaw: float = 0.0, pitch: float = 0.0) -> torch.Tensor:
    T = torch.eye(4)
    T[:3, :3] = look_rotation(yaw, pitch, 0.0)
    T[:3, 3] = torch.tensor(c)
    return T


def test_depth_of_the_far_wall_is_exact():
    cam = PinholeCamera.centred(width=33, height=17, focal=20.0)
    rgb, depth = render(_empty_room(), cam, _pose([2.0, -1.5, 1.0]))
    assert rgb.shape == (17, 33, 3) and rgb.dtype == torch.uint8
    # looking along +z from z = 1: the wall z = 5 is at depth 4 for every pixel that sees it
    assert abs(float(depth[8, 16]) - 4.0) < 1e-4
    # a pixel near the left border: still the far wall (the side walls start at larger angles)
    assert abs(float(depth[8, 10]) - 4.0) < 1e-4


def test_box_in_front_occludes_the_wall():
    cam = PinholeCamera.centred(width=33, height=17, focal=20.0)
    _, depth = render(_empty_room(boxes=1), cam, _pose([2.0, -0.5, 1.0]))
    # the box's near face is z = 2.5, 1.5 m in front of the camera
    assert abs(float(depth[8, 16]) - 1.5) < 1e-4


def test_turned_camera_sees_the_side_wall():
    cam = PinholeCamera.centred(width=9, height=9, focal=8.0)
    _, depth = render(_empty_room(), cam, _pose([1.0, -1.5, 2.5], yaw=math.pi / 2))
    # yaw +90 degrees looks along +x: the wall x = 4 is 3 m away
    assert abs(float(depth[4, 4]) - 3.0) < 1e-4


def test_sample_scene_is_seeded_and_boxes_stay_in_the_room():
    cfg = SceneConfig()
    a = sample_scene(cfg, torch.Generator().manual_seed(3))
    b = sample_scene(cfg, torch.Generator().manual_seed(3))
    assert torch.equal(a.textures, b.textures) and torch.equal(a.box_center, b.box_center)
    assert a.textures.min() >= 0 and a.textures.max() <= 1
    assert (a.box_center[:, 1] < 0).all()


def test_stripes_family_uses_a_palette_the_training_family_avoids():
    gen = torch.Generator().manual_seed(0)
    stripes = make_textures(32, family="stripes", size=16, gen=gen)
    train = make_textures(32, family="train", size=16, gen=gen)
    # purple/magenta: blue and red both clearly above green
    def purple(t: torch.Tensor) -> float:
        r, g, b = t[..., 0], t[..., 1], t[..., 2]
        return float(((b - g > 0.15) & (r - g > 0.05)).float().mean())
    assert purple(stripes) > 0.3
    assert purple(train) < purple(stripes) / 3
