"""The synthetic data set's grid of 32 sequence names and its four-camera rig.

Names `traj{1-4}-{class}-{round}` (`GRID`): 4 preset trajectories x 4 interference classes
(`INTERFERENCE`) x 2 rounds (`ROUNDS`); `parse_name` splits one.

Rig (body = IMU frame, x forward, y left, z up; cameras x right, y down, z forward):
`visible_left`/`visible_right` (ZED-like, default 640x480, f = 0.75 W, baseline 0.12 m) and
`thermal_left`/`thermal_right` (FLIR Vue Pro-like, default 320x256, f = 0.95 W, baseline
0.25 m, mounted 3 cm behind and 8 cm below the visible pair).

Public names: `GRID`, `INTERFERENCE`, `ROUNDS`, `CAMERAS`, `DEFAULT_RESOLUTION`,
`THERMAL_DEFAULT`, `rig`, `parse_name`.
"""

import jax.numpy as jnp
import numpy as np

from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera

INTERFERENCE = ("none", "visible", "thermal", "both")
ROUNDS = ("empty", "objects")
GRID: tuple[str, ...] = tuple(
    f"traj{t}-{c}-{r}" for r in ROUNDS for c in INTERFERENCE for t in range(1, 5)
)
CAMERAS = ("visible_left", "visible_right", "thermal_left", "thermal_right")
DEFAULT_RESOLUTION = (640, 480)
THERMAL_DEFAULT = (320, 256)
_R_BC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera -> body axes


def _body_from_camera(x: float, y: float, z: float) -> se3.Pose:
    return se3.Pose(jnp.asarray(_R_BC), jnp.asarray(np.array([x, y, z])))


def rig(resolution: tuple[int, int] = DEFAULT_RESOLUTION) -> dict[str, tuple]:
    """The four cameras: name -> (modality, PinholeCamera, (width, height), body_from_camera).

    `resolution` is the visible (width, height); the thermal resolution scales with it from
    320x256 at 640x480.
    """
    w, h = (int(v) for v in resolution)
    if w < 8 or h < 8:
        raise ValueError(f"resolution must be at least 8x8, got {resolution}")
    tw = max(8, round(THERMAL_DEFAULT[0] * w / DEFAULT_RESOLUTION[0]))
    th = max(8, round(THERMAL_DEFAULT[1] * h / DEFAULT_RESOLUTION[1]))
    vis = PinholeCamera(0.75 * w, 0.75 * w, (w - 1) / 2.0, (h - 1) / 2.0)
    thm = PinholeCamera(0.95 * tw, 0.95 * tw, (tw - 1) / 2.0, (th - 1) / 2.0)
    return {
        "visible_left": ("visible", vis, (w, h), _body_from_camera(0.15, 0.06, 0.30)),
        "visible_right": ("visible", vis, (w, h), _body_from_camera(0.15, -0.06, 0.30)),
        "thermal_left": ("thermal", thm, (tw, th), _body_from_camera(0.12, 0.125, 0.22)),
        "thermal_right": ("thermal", thm, (tw, th), _body_from_camera(0.12, -0.125, 0.22)),
    }


def parse_name(name: str) -> tuple[str, str, str]:
    """(trajectory, interference class, round) of a GRID name; ValueError listing valid ones."""
    if name not in GRID:
        raise ValueError(f"unknown synthetic sequence {name!r}; valid names: {', '.join(GRID)}")
    traj, cls, rnd_ = name.split("-")
    return traj, cls, rnd_
