"""`Pairs`: the batch of consecutive frame pairs every network of `msjax.nets` takes.

The container only (numpy or JAX arrays); `msjax.nets.data` builds it from synthetic and real
sequences.
"""

from typing import NamedTuple

import numpy as np
from jaxtyping import ArrayLike, Bool, Float


class Pairs(NamedTuple):
    """A batch of n consecutive frame pairs (k, k+1); numpy or JAX arrays.

    Attributes:
        visible: (n, 2, h, w) float32 in [0, 1]: left visible grey images of frames k, k+1.
        thermal: (n, 2, h, w) float32 in [0, 1]: left thermal, AGC-normalised, resized to (h, w).
        imu: (n, m, 6) float32 `[gyro rad/s, accel m/s^2]` samples with `t_k <= t < t_{k+1}`.
        pose: (n, 6) float32 body k+1 in body k: `[t (m), so3.log(R) (rad)]`.
        flow_visible: (n, 2, h, w) float32 `(du, dv)` pixels from visible frame k to k+1.
        flow_valid_visible: (n, h, w) bool, where `flow_visible` is defined.
        flow_thermal: (n, 2, h, w) float32 thermal flow in pixels of the (h, w) image.
        flow_valid_thermal: (n, h, w) bool.
        edges_visible: (n, h, w) bool Canny edges of the clean visible render of frame k.
        edges_thermal: (n, h, w) bool.
        keypoints_visible: (n, h, w) bool GFTT keypoint map of the clean render of frame k.
        keypoints_thermal: (n, h, w) bool.
    """

    visible: Float[ArrayLike, "n 2 h w"]
    thermal: Float[ArrayLike, "n 2 h w"]
    imu: Float[ArrayLike, "n m 6"]
    pose: Float[ArrayLike, "n 6"]
    flow_visible: Float[ArrayLike, "n 2 h w"]
    flow_valid_visible: Bool[ArrayLike, "n h w"]
    flow_thermal: Float[ArrayLike, "n 2 h w"]
    flow_valid_thermal: Bool[ArrayLike, "n h w"]
    edges_visible: Bool[ArrayLike, "n h w"]
    edges_thermal: Bool[ArrayLike, "n h w"]
    keypoints_visible: Bool[ArrayLike, "n h w"]
    keypoints_thermal: Bool[ArrayLike, "n h w"]

    @property
    def num_pairs(self) -> int:
        """Number of pairs n (`len()` would count the fields of the tuple)."""
        return int(np.shape(self.pose)[0])
