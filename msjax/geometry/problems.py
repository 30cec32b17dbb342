"""Seeded synthetic 3D-2D correspondence problems with known poses, for studies and demos.

Points are drawn in front of the camera, mapped to the world by a random pose, projected with
Gaussian pixel noise, and a fraction is replaced by uniform outlier pixels. numpy only (the
Python boundary); the solvers under study are the JAX ones.
"""

from typing import NamedTuple

import numpy as np
from jaxtyping import ArrayLike, Float

from msjax.geometry.camera import PinholeCamera

DEFAULT_CAMERA = PinholeCamera(500.0, 500.0, 320.0, 240.0)


class PnPProblems(NamedTuple):
    """A batch of PnP problems (world-to-camera poses, `x_c = R x_w + t`).

    Attributes:
        points_w: (b, n, 3) world points.
        pixels: (b, n, 2) observed pixels (noisy inliers first, then outliers).
        inliers: (b, n) bool, which correspondences are true.
        rotation: (b, 3, 3) true `R`.
        translation: (b, 3) true `t`.
        mean_depth: (b,) mean depth of the points in the camera, metres.
    """

    points_w: np.ndarray
    pixels: np.ndarray
    inliers: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    mean_depth: np.ndarray


def _random_rotations(rng: np.random.Generator, count: int) -> np.ndarray:
    q = rng.normal(size=(count, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def random_pnp_problems(
    seed: int,
    count: int,
    *,
    num_points: int = 200,
    outlier_ratio: float = 0.5,
    noise_px: float = 1.0,
    camera: PinholeCamera = DEFAULT_CAMERA,
    image_size: tuple[int, int] = (640, 480),
    depth_range: tuple[float, float] = (2.0, 20.0),
) -> PnPProblems:
    """`count` seeded problems: uniform pixels at depths in `depth_range`, random world pose.

    Args:
        seed: numpy seed.
        count: number of problems.
        num_points: correspondences per problem.
        outlier_ratio: fraction in [0, 1] replaced by uniform pixels over the image.
        noise_px: standard deviation of the Gaussian pixel noise on inliers.
        camera: intrinsics; image_size: (width, height) in pixels.
        depth_range: (min, max) depth of inlier points, metres.
    """
    if not 0.0 <= outlier_ratio <= 1.0:
        raise ValueError(f"outlier_ratio must be in [0, 1], got {outlier_ratio}")
    if num_points < 1 or count < 1:
        raise ValueError("count and num_points must be >= 1")
    rng = np.random.default_rng(seed)
    fx, fy, cx, cy = (float(np.asarray(v)) for v in camera)
    w, h = image_size
    rot = _random_rotations(rng, count)
    t = rng.normal(size=(count, 3)) * 2.0
    uv = rng.uniform([0.0, 0.0], [w, h], (count, num_points, 2))
    z = rng.uniform(*depth_range, (count, num_points))
    xc = np.stack([(uv[..., 0] - cx) / fx * z, (uv[..., 1] - cy) / fy * z, z], -1)
    points_w = np.einsum("bji,bnj->bni", rot, xc - t[:, None, :])
    pixels = uv + noise_px * rng.normal(size=uv.shape)
    num_out = int(round(outlier_ratio * num_points))
    inliers = np.ones((count, num_points), bool)
    inliers[:, num_points - num_out :] = False
    pixels[:, num_points - num_out :] = rng.uniform([0.0, 0.0], [w, h], (count, num_out, 2))
    return PnPProblems(points_w, pixels, inliers, rot, t, z.mean(axis=1))


def solution_errors(
    problems: PnPProblems,
    rotation: Float[ArrayLike, "b 3 3"],
    translation: Float[ArrayLike, "b 3"],
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation error (degrees, geodesic) and translation error (% of mean depth) per problem."""
    rel = np.einsum("bji,bjk->bik", problems.rotation, np.asarray(rotation))
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    rot_deg = np.degrees(np.arccos(cos))
    t_err = np.linalg.norm(np.asarray(translation) - problems.translation, axis=-1)
    return rot_deg, 100.0 * t_err / problems.mean_depth
