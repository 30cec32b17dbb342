"""The synthetic indoor room: geometry, ray casting, visible albedo and thermal fields.

The room is split by what each part computes, and this module re-exports their public names:
- `msjax.data.scene_layout`: the `Scene` arrays (room, yaw-rotated boxes padded to `MAX_BOXES`,
  surface numbering, per-surface texture and thermal parameters) and `build_scene`.
- `msjax.data.scene_raycast`: analytic ray casting (`intersect`, `intersect_sphere`, `Hit`).
- `msjax.data.scene_texture`: procedural visible albedo, temperature and shading at the hits.
"""

from msjax.data.scene_layout import (
    AMBIENT_C,
    MAX_BOXES,
    N_SURFACES,
    POSTER_BLOBS,
    POSTER_CHECKER,
    POSTER_NONE,
    POSTER_TEXT,
    ROOM_HI,
    ROOM_LO,
    SLOTS,
    WARM_LAMP,
    WARM_NONE,
    WARM_PIPE,
    WARM_RADIATOR,
    Scene,
    box_footprints,
    build_scene,
)
from msjax.data.scene_raycast import Hit, intersect, intersect_sphere
from msjax.data.scene_texture import ABSORPTION_K, albedo, shading, temperature, value_noise

__all__ = [
    "ABSORPTION_K",
    "AMBIENT_C",
    "MAX_BOXES",
    "N_SURFACES",
    "POSTER_BLOBS",
    "POSTER_CHECKER",
    "POSTER_NONE",
    "POSTER_TEXT",
    "ROOM_HI",
    "ROOM_LO",
    "SLOTS",
    "WARM_LAMP",
    "WARM_NONE",
    "WARM_PIPE",
    "WARM_RADIATOR",
    "Hit",
    "Scene",
    "albedo",
    "box_footprints",
    "build_scene",
    "intersect",
    "intersect_sphere",
    "shading",
    "temperature",
    "value_noise",
]
