"""Stereo rectification from calibration: the `Rectifier` of one camera pair.

The constructions ("opencv", "fusiello", "auto") and why each exists are described in the module
note of `msjax.vision.stereo`, which re-exports `Rectifier`; "module note" below means that one.
"""

import cv2
import numpy as np

from msjax.data.calibration import CameraCalibration, RigCalibration
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera

_METHODS = ("auto", "opencv", "fusiello")


def _k(camera: PinholeCamera) -> np.ndarray:
    fx, fy, cx, cy = (float(np.asarray(v)) for v in camera)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _pose_np(pose: se3.Pose) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(pose.rotation, np.float64), np.asarray(pose.translation, np.float64)


def _numpy_pose(r: np.ndarray, t: np.ndarray) -> se3.Pose:
    return se3.Pose(np.asarray(r, np.float64), np.asarray(t, np.float64))  # type: ignore[arg-type]


def _distortion(stream: CameraCalibration) -> np.ndarray:
    d = np.asarray(stream.distortion, np.float64).reshape(-1)
    return np.zeros(4) if d.size == 0 else d


class Rectifier:
    """Rectification of one stereo pair (two `CameraCalibration`s), maps computed once.

    Attributes:
        camera: the shared rectified `PinholeCamera` (numpy floats).
        baseline: distance between the optical centres, metres (> 0).
        size: (width, height) of both rectified images.
        body_from_rectified_left: `T_b,rl`, the rectified left camera frame in the body frame.
        rect_from_left, rect_from_right: (3, 3) rotations from each original camera frame into
            the rectified frame.
        method: the construction used ("opencv" or "fusiello").
        identity: True when rectification changes no pixel (then `rectify` copies nothing).
        valid_left, valid_right: (H, W) bool, rectified pixels that come from inside the
            original images (eroded by a few pixels so that corners avoid the black border).
    """

    def __init__(
        self,
        left: CameraCalibration,
        right: CameraCalibration,
        *,
        method: str = "auto",
        size: tuple[int, int] | None = None,
    ):
        """Build the rectification of the pair (`left`, `right`).

        Args:
            left, right: the two cameras (intrinsics, radial-tangential distortion,
                `body_from_camera`, resolution).
            method: "auto", "opencv" or "fusiello" (module note).
            size: (width, height) of the rectified images; default the left resolution.
        """
        for side, cam in (("left", left), ("right", right)):
            if not isinstance(cam, CameraCalibration):
                raise ValueError(
                    f"{side} must be a CameraCalibration (CameraStream.calibration), "
                    f"got {type(cam).__name__}"
                )
        if method not in _METHODS:
            raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
        self.size = tuple(int(v) for v in (size or left.resolution))
        if len(self.size) != 2 or min(self.size) < 8:
            raise ValueError(f"size must be (width, height) >= 8, got {size}")
        r_bl, t_bl = _pose_np(left.body_from_camera)
        r_br, t_br = _pose_np(right.body_from_camera)
        # x_r = R x_l + T (right from left).
        rot = r_br.T @ r_bl
        trans = r_br.T @ (t_bl - t_br)
        if np.linalg.norm(trans) < 1e-9:
            raise ValueError(f"cameras {left.name} and {right.name} have no baseline")
        k_l, k_r = _k(left.camera), _k(right.camera)
        d_l, d_r = _distortion(left), _distortion(right)
        result = None
        if method in ("auto", "opencv"):
            result = self._opencv(k_l, d_l, k_r, d_r, left.resolution, rot, trans)
            if result is None and method == "opencv":
                raise ValueError(
                    f"method='opencv': cv2.stereoRectify makes {left.name}/{right.name} a "
                    "vertical pair or puts the right camera on the left; use 'fusiello'"
                )
        self.method = "opencv" if result is not None else "fusiello"
        if result is None:
            result = self._fusiello(k_l, left.resolution, rot, trans)
        r1, r2, k_new, baseline = result
        self.rect_from_left, self.rect_from_right = r1, r2
        self.k = k_new
        self.camera = PinholeCamera(
            float(k_new[0, 0]), float(k_new[1, 1]), float(k_new[0, 2]), float(k_new[1, 2])
        )
        self.baseline = float(baseline)
        self.body_from_rectified_left = _numpy_pose(r_bl @ r1.T, t_bl)
        self.left_name, self.right_name = left.name, right.name
        self.input_left, self.input_right = tuple(left.resolution), tuple(right.resolution)
        self.identity = (
            self.size == self.input_left == self.input_right
            and np.allclose(r1, np.eye(3), atol=1e-12) and np.allclose(r2, np.eye(3), atol=1e-12)
            and np.allclose(k_l, k_new, atol=1e-9) and np.allclose(k_r, k_new, atol=1e-9)
            and not np.any(d_l) and not np.any(d_r)
        )  # fmt: skip
        self._maps = []
        self.valid_left, self.valid_right = (np.ones(self.size[::-1], bool),) * 2
        if not self.identity:
            for k, d, r in ((k_l, d_l, r1), (k_r, d_r, r2)):
                m1, m2 = cv2.initUndistortRectifyMap(k, d, r, k_new, self.size, cv2.CV_16SC2)
                self._maps.append((m1, m2))
            ones = [np.full(s[::-1], 255, np.uint8) for s in (left.resolution, right.resolution)]
            kernel = np.ones((7, 7), np.uint8)
            valid = [
                cv2.erode(cv2.remap(o, m1, m2, cv2.INTER_NEAREST), kernel) > 0
                for o, (m1, m2) in zip(ones, self._maps, strict=True)
            ]
            self.valid_left, self.valid_right = valid

    def _opencv(self, k_l, d_l, k_r, d_r, res, rot, trans):
        r1, r2, p1, p2, *_ = cv2.stereoRectify(
            k_l, d_l, k_r, d_r, tuple(int(v) for v in res), rot, trans.reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0, newImageSize=self.size,
        )  # fmt: skip
        horizontal = abs(p2[1, 3]) < 1e-9 * max(1.0, abs(p2[0, 3])) and p2[0, 3] < 0.0
        if not horizontal:
            return None
        return r1, r2, p1[:, :3].copy(), -p2[0, 3] / p2[0, 0]

    def _fusiello(self, k_l, res, rot, trans):
        centre_r = -rot.T @ trans  # right optical centre in the left camera frame
        x = centre_r / np.linalg.norm(centre_r)
        y = np.cross([0.0, 0.0, 1.0], x)
        if np.linalg.norm(y) < 1e-6:
            raise ValueError("baseline is along the optical axis: the pair cannot be rectified")
        y /= np.linalg.norm(y)
        z = np.cross(x, y)
        r1 = np.stack([x, y, z])  # rows: rectified axes in the left frame
        r2 = r1 @ rot.T  # x_l = R^T (x_r - T): right frame -> left -> rectified
        f = 0.5 * (k_l[0, 0] + k_l[1, 1]) * self.size[0] / float(res[0])
        # Principal point: where the mean of the two optical axes lands, put at the image
        # centre, so that the common field of view is centred (the rectified axis z is tilted
        # from both optical axes when the baseline has a forward component).
        axis = r1 @ np.array([0.0, 0.0, 1.0]) + r2 @ np.array([0.0, 0.0, 1.0])
        w, h = self.size
        cx = (w - 1) / 2.0 - f * axis[0] / axis[2]
        cy = (h - 1) / 2.0 - f * axis[1] / axis[2]
        k_new = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        return r1, r2, k_new, float(np.linalg.norm(centre_r))

    @classmethod
    def for_pair(cls, rig: RigCalibration, pair: str, **kwargs) -> "Rectifier":
        """The rectifier of `rig.stereo_pairs[pair]` (e.g. "visible", "multispectral")."""
        if not isinstance(rig, RigCalibration):
            raise ValueError(
                f"rig must be a RigCalibration (Sequence.rig), got {type(rig).__name__}"
            )
        if pair not in rig.stereo_pairs:
            raise ValueError(f"pair {pair!r} not in the rig: {sorted(rig.stereo_pairs)}")
        left, right = rig.pair(pair)
        return cls(left, right, **kwargs)

    def _one(self, image: np.ndarray, side: int, name: str) -> np.ndarray:
        img = np.asarray(image)
        expected = (self.input_left, self.input_right)[side]
        if img.ndim != 2 or img.shape != (expected[1], expected[0]):
            raise ValueError(
                f"{name} must be a (H, W) = ({expected[1]}, {expected[0]}) grey image, "
                f"got shape {img.shape}"
            )
        if self.identity:
            return img
        m1, m2 = self._maps[side]
        return cv2.remap(img, m1, m2, cv2.INTER_LINEAR)

    def rectify_left(self, image: np.ndarray) -> np.ndarray:
        """The rectified left image (same dtype), shape (H, W) of `size`."""
        return self._one(image, 0, "left")

    def rectify_right(self, image: np.ndarray) -> np.ndarray:
        """The rectified right image (same dtype), shape (H, W) of `size`."""
        return self._one(image, 1, "right")

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both images rectified: `(left_r, right_r)`, each (H, W) of `size`, dtype kept."""
        return self.rectify_left(left), self.rectify_right(right)
