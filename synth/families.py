"""Scene families: texture palette and style, lighting, and geometry style of procedurally generated rooms.

Four training families (``apartment``, ``office``, ``workshop``, and ``varied``, which draws every texture kind,
most hues, flat to full contrast and one to three coloured lights) and two held-out families (``neon``,
``lowtex``) for the domain-shift experiment. The held-out ``neon`` family uses hues (purple / magenta, 0.72–0.95)
that no training family draws, stripes only, coloured lights and a different geometry style (thin floating slabs and
pillars); ``lowtex`` has nearly uniform surfaces, soft flat light and a few large blocks.
"""

from __future__ import annotations

from dataclasses import dataclass

from synth.textures import Palette


@dataclass(frozen=True)
class Family:
    """Everything that distinguishes one family of scenes from another."""

    name: str
    """Family name (``--family``)."""
    held_out: bool
    """True for families reserved for testing generalisation (never used for training)."""
    description: str
    """One line for humans."""
    palette: Palette
    """Colour distribution of all textures."""
    texture_kinds: tuple[tuple[str, float], ...]
    """Texture patterns and their relative weights."""
    contrast: tuple[float, float]
    """Range of texture contrast (0 = uniform, 1 = full palette difference)."""
    grain: float
    """Fine per-texel noise amplitude."""
    tile_size: tuple[float, float]
    """Metres covered by one texture tile (range)."""
    room_size: tuple[float, float]
    """Range of the room's floor side lengths, metres."""
    room_height: tuple[float, float]
    """Range of the room's height, metres."""
    n_boxes: tuple[int, int]
    """Inclusive range of the number of box-shaped objects."""
    box_footprint: tuple[float, float]
    """Range of box width / depth, metres."""
    box_height: tuple[float, float]
    """Range of box height, metres."""
    floating: float
    """Probability that a box floats (a shelf or slab) instead of standing on the floor."""
    ambient: tuple[float, float]
    """Range of ambient light intensity."""
    light_intensity: tuple[float, float]
    """Range of each point light's intensity."""
    n_lights: tuple[int, int]
    """Inclusive range of the number of point lights."""
    light_hues: tuple[tuple[float, float], ...]
    """Hue intervals of the light colours."""
    light_saturation: tuple[float, float]
    """Saturation range of the light colours (0 = white)."""
    shadows: bool
    """Whether boxes cast shadows from the point lights."""
    tables: float = 0.0
    """Probability that an object is a table (a thin top on four legs) instead of a block."""


FAMILIES: dict[str, Family] = {f.name: f for f in [
    Family(
        name="apartment", held_out=False, description="warm homes: noise, blobs and checkers, one warm light",
        palette=Palette(hues=((0.0, 0.15), (0.25, 0.40)), saturation=(0.25, 0.75), value=(0.35, 0.95)),
        texture_kinds=(("noise", 3.0), ("blobs", 2.0), ("checker", 1.0), ("stripes", 0.5)),
        contrast=(0.5, 1.0), grain=0.03, tile_size=(0.6, 1.4),
        room_size=(3.5, 5.0), room_height=(2.4, 2.8), n_boxes=(4, 8), box_footprint=(0.4, 1.2),
        box_height=(0.4, 1.1), floating=0.15, ambient=(0.25, 0.4), light_intensity=(0.8, 1.1), n_lights=(1, 1),
        light_hues=((0.06, 0.12),), light_saturation=(0.05, 0.25), shadows=True, tables=0.3),
    Family(
        name="office", held_out=False, description="cool offices: checkers, stripes and noise, many small desks",
        palette=Palette(hues=((0.48, 0.66),), saturation=(0.05, 0.5), value=(0.4, 0.95)),
        texture_kinds=(("checker", 2.0), ("stripes", 2.0), ("noise", 2.0)),
        contrast=(0.4, 0.9), grain=0.02, tile_size=(0.4, 1.0),
        room_size=(4.5, 7.0), room_height=(2.6, 3.2), n_boxes=(7, 12), box_footprint=(0.3, 0.9),
        box_height=(0.5, 0.9), floating=0.05, ambient=(0.4, 0.55), light_intensity=(0.5, 0.8), n_lights=(2, 2),
        light_hues=((0.5, 0.65),), light_saturation=(0.0, 0.1), shadows=False, tables=0.4),
    Family(
        name="workshop", held_out=False, description="earthy workshops: rough noise, tall crates, one hard light",
        palette=Palette(hues=((0.04, 0.13),), saturation=(0.1, 0.6), value=(0.25, 0.8)),
        texture_kinds=(("noise", 4.0), ("stripes", 1.0), ("blobs", 1.0)),
        contrast=(0.6, 1.0), grain=0.05, tile_size=(0.5, 1.2),
        room_size=(4.0, 6.0), room_height=(3.0, 4.0), n_boxes=(3, 6), box_footprint=(0.6, 1.5),
        box_height=(0.8, 2.0), floating=0.3, ambient=(0.15, 0.3), light_intensity=(1.0, 1.4), n_lights=(1, 1),
        light_hues=((0.08, 0.14),), light_saturation=(0.1, 0.3), shadows=True),
    Family(
        name="varied", held_out=False,
        description="variety for generalisation: every texture kind incl. clutter, most hues, 1-3 lights",
        palette=Palette(hues=((0.0, 0.70), (0.96, 1.0)), saturation=(0.0, 0.9), value=(0.2, 1.0)),
        texture_kinds=(("noise", 2.0), ("fine", 1.0), ("stripes", 1.5), ("checker", 1.0), ("blobs", 1.0),
                       ("plain", 1.0), ("clutter", 2.5)),
        contrast=(0.15, 1.0), grain=0.03, tile_size=(0.3, 1.6),
        room_size=(3.5, 6.5), room_height=(2.4, 3.6), n_boxes=(3, 10), box_footprint=(0.2, 1.4),
        box_height=(0.2, 2.0), floating=0.25, ambient=(0.1, 0.6), light_intensity=(0.4, 1.4), n_lights=(1, 3),
        light_hues=((0.0, 0.70),), light_saturation=(0.0, 0.35), shadows=True, tables=0.3),
    Family(
        name="neon", held_out=True, description="held out: saturated purple/magenta stripes, coloured lights, slabs",
        palette=Palette(hues=((0.72, 0.95),), saturation=(0.7, 1.0), value=(0.45, 1.0)),
        texture_kinds=(("stripes", 1.0),),
        contrast=(0.7, 1.0), grain=0.02, tile_size=(0.3, 0.8),
        room_size=(3.5, 4.5), room_height=(2.5, 3.0), n_boxes=(6, 10), box_footprint=(0.15, 0.6),
        box_height=(0.1, 2.2), floating=0.5, ambient=(0.2, 0.35), light_intensity=(0.7, 1.0), n_lights=(2, 2),
        light_hues=((0.78, 0.92), (0.45, 0.55)), light_saturation=(0.4, 0.8), shadows=True),
    Family(
        name="lowtex", held_out=True, description="held out: nearly uniform pale surfaces, soft flat light",
        palette=Palette(hues=((0.0, 1.0),), saturation=(0.0, 0.15), value=(0.6, 0.9)),
        texture_kinds=(("plain", 3.0), ("noise", 1.0)),
        contrast=(0.05, 0.2), grain=0.01, tile_size=(1.0, 2.0),
        room_size=(4.0, 5.5), room_height=(2.5, 3.0), n_boxes=(2, 4), box_footprint=(0.8, 1.6),
        box_height=(0.6, 1.4), floating=0.0, ambient=(0.5, 0.6), light_intensity=(0.3, 0.5), n_lights=(1, 1),
        light_hues=((0.0, 1.0),), light_saturation=(0.0, 0.05), shadows=False),
]}
"""All families by name."""

TRAIN_FAMILIES = tuple(n for n, f in FAMILIES.items() if not f.held_out)
"""Names of the families meant for training."""

HELD_OUT_FAMILIES = tuple(n for n, f in FAMILIES.items() if f.held_out)
"""Names of the families reserved for the domain-shift test."""


def get_family(name: str) -> Family:
    """The family called ``name``; raises ``ValueError`` listing the known ones."""
    try:
        return FAMILIES[name]
    except KeyError:
        raise ValueError(f"unknown scene family {name!r}; use one of {', '.join(FAMILIES)}") from None
