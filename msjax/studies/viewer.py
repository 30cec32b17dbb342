"""A `msjax run` as a Rerun recording (`msjax run --rerun out.rrd`; the optional `viewer` extra).

`write_recording(path, seq, result)` takes a `pipeline.run_sequence(..., details=True)` result
and writes one `.rrd` file that the Rerun viewer opens (`rerun out.rrd`). Two timelines, `frame`
(the frame index) and `time` (seconds from the first frame), and these entities:

- `world/groundtruth`: the ground-truth path (static), where there is one;
- `world/<config>/<method>/path` (static) and `world/<config>/<method>/position` (per frame):
  each configuration's INS, VO and EKF trajectories, the whole path and the pose at the frame;
- `world/<config>/ekf/covariance`: per frame, the EKF position covariance as its 95 %
  ellipsoid (`ELLIPSOID_PROBABILITY`, chi-square with 3 degrees of freedom) at the EKF position;
- `world/<config>/points/<modality>`: at frame k + 1, the stereo points the front-end
  triangulated at frame k, in the world through the configuration's EKF pose of frame k (its
  VO pose where there is no EKF);
- `frontend/<modality>/left` and `.../right`: per frame, the reference pair's images as that
  front-end works on them (grey, thermal normalised, rectified; JPEG by default, `images=`);
- `frontend/<modality>/left/tracked`: at frame k + 1, the features tracked from frame k, and
  `.../left/tracks` their motion (the triangulated point projected into frame k, to where it
  was tracked in frame k + 1); `frontend/<modality>/right/matched`: their stereo matches in
  the right image of frame k + 1 (the points the stereo BA uses);
- `summary`: the run's table (`report.format_table`), static.

World coordinates are those of the run (metres); rerun stores them as float32. Everything a
`run_sequence` result without `details` lacks (the front-end's arrays, the covariances) is
left out, not invented.
"""

import math
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
import numpy as np

from msjax import files
from msjax.data.sequence import Sequence
from msjax.errors import InputError
from msjax.geometry import camera, quaternion, se3
from msjax.vio import configs as camera_configs

__all__ = ["ELLIPSOID_PROBABILITY", "ELLIPSOID_SCALE", "IMAGE_FORMATS", "available",
           "ellipsoid", "write_recording"]  # fmt: skip

ELLIPSOID_PROBABILITY = 0.95
ELLIPSOID_SCALE = math.sqrt(7.814727903251178)
"""The half-axes of the logged ellipsoid are this times the standard deviations along the
covariance's principal axes: the chi-square 95 % quantile of 3 degrees of freedom, square-rooted."""

IMAGE_FORMATS = ("jpeg", "png", "none")

_COLORS = {"groundtruth": (40, 40, 40), "ins": (230, 140, 20), "vo": (40, 120, 220),
           "ekf": (200, 30, 60)}  # fmt: skip


def available() -> bool:
    """Whether the optional `rerun-sdk` is installed (`pip install 'msjax[viewer]'`)."""
    try:
        import rerun  # noqa: F401
    except ImportError:
        return False
    return True


def ellipsoid(covariance: np.ndarray, scale: float = ELLIPSOID_SCALE):
    """Half-axes (..., 3) and orientations (quaternions `[w, x, y, z]`, (..., 4)) of the
    ellipsoids `x^T C^-1 x = scale^2` of 3x3 covariances (..., 3, 3): the eigenvalues' square
    roots times `scale`, along the eigenvectors (made proper rotations)."""
    c = np.asarray(covariance, np.float64)
    values, vectors = np.linalg.eigh(0.5 * (c + np.swapaxes(c, -1, -2)))
    flip = np.linalg.det(vectors) < 0
    vectors[..., :, -1] = np.where(flip[..., None], -vectors[..., :, -1], vectors[..., :, -1])
    half = scale * np.sqrt(np.clip(values, 0.0, None))
    return half, np.asarray(quaternion.from_matrix(vectors))


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    return np.asarray(q_wxyz)[..., [1, 2, 3, 0]]


def _world_points(arrays: Any, source: Any) -> np.ndarray:
    """(N-1, C, 3) each pair's stereo points (in the rectified camera at frame k) in the world,
    through pose k of the trajectory `source` and the camera's `body_from_camera`."""
    m = arrays.points.shape[0]
    world_from_body = se3.Pose(quaternion.to_matrix(np.asarray(source.quaternions)[:m]),
                               jnp.asarray(source.positions)[:m])  # fmt: skip
    bc = arrays.body_from_camera
    body_from_camera = se3.Pose(jnp.broadcast_to(jnp.asarray(bc.rotation), (m, 3, 3)),
                                jnp.broadcast_to(jnp.asarray(bc.translation), (m, 3)))  # fmt: skip
    world_from_camera = se3.compose(world_from_body, body_from_camera)
    return np.asarray(se3.transform_points(world_from_camera, arrays.points))


def _encoded(image: np.ndarray, images: str):
    import cv2
    import rerun as rr

    ext = ".png" if images == "png" else ".jpg"
    params = [] if images == "png" else [cv2.IMWRITE_JPEG_QUALITY, 90]
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(image), params)
    if not ok:
        raise ValueError(f"could not encode an image of shape {image.shape} as {ext}")
    media = "image/png" if images == "png" else "image/jpeg"
    return rr.EncodedImage(contents=buf.tobytes(), media_type=media)


def _pose_source(trajs: Mapping[str, Any]):
    """The trajectory that places a configuration's stereo points: EKF, else VO (or None)."""
    return trajs["ekf"] if "ekf" in trajs else trajs.get("vo")


def _frame_times(result: Mapping[str, Any], n: int) -> np.ndarray:
    """The frame times: any trajectory's (all are at the frames), else the ground truth's, else
    the frame indices."""
    for trajs in result.get("trajectories", {}).values():
        for traj in trajs.values():
            return np.asarray(traj.timestamps)
    gt = result.get("groundtruth")
    return np.arange(n, dtype=np.float64) if gt is None else np.asarray(gt.timestamps)


def write_recording(
    path,
    seq: Sequence,
    result: Mapping[str, Any],
    *,
    images: str = "jpeg",
    application_id: str = files.RRD_APPLICATION,
    table: str | None = None,
) -> dict[str, int]:
    """Write a `run_sequence` result as a Rerun recording at `path` (module docstring).

    Args:
        path: the `.rrd` file (written as is; `msjax run` writes it atomically).
        seq: the sequence the result ran on (its images).
        result: `pipeline.run_sequence(seq, ..., details=True)`; without "details" there are
            no front-end entities and no covariance ellipsoids.
        images: "jpeg" (default; quality 90), "png" (lossless) or "none" (features without
            images).
        application_id: the recording's application id in the viewer (the default marks the
            file as msjax's own, `msjax.files.is_own_file`, so a rerun may replace it).
        table: text logged as the static `summary` document (e.g. `report.format_table`).

    Returns:
        What was logged: `{"frames", "images", "tracked", "points", "ellipsoids"}` counts.

    Raises:
        InputError: `rerun-sdk` is not installed.
    """
    if images not in IMAGE_FORMATS:
        raise ValueError(f"images must be one of {IMAGE_FORMATS}, got {images!r}")
    try:
        import rerun as rr
    except ImportError as e:
        raise InputError("the viewer needs the optional rerun-sdk: "
                         "pip install 'msjax[viewer]'") from e  # fmt: skip
    from msjax import vision

    n = int(result["frames"])
    trajectories: Mapping[str, Mapping[str, Any]] = result.get("trajectories", {})
    gt = result.get("groundtruth")
    details = result.get("details") or {}
    fronts: Mapping[str, Any] = details.get("frontend", {})
    covariances: Mapping[str, np.ndarray] = details.get("pose_covariance", {})
    options = details.get("frontend_options")
    times = _frame_times(result, n)
    counts = {"frames": n, "images": 0, "tracked": 0, "points": 0, "ellipsoids": 0}

    rec = rr.RecordingStream(application_id)
    rec.save(str(path))
    if table:
        rec.log("summary", rr.TextDocument(table), static=True)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if gt is not None:
        rec.log("world/groundtruth", rr.LineStrips3D([np.asarray(gt.positions)],
                                                     colors=[_COLORS["groundtruth"]]),
                static=True)  # fmt: skip
    for config, trajs in trajectories.items():
        for method, traj in trajs.items():
            rec.log(f"world/{config}/{method}/path",
                    rr.LineStrips3D([np.asarray(traj.positions)],
                                    colors=[_COLORS.get(method, (128, 128, 128))]),
                    static=True)  # fmt: skip

    # The modalities each configuration measures with (a composition: its parts), and
    # everything per frame computed at once over the padded arrays (logged with their masks).
    uses = {c: [p.modality for p in camera_configs.get(c).slots] for c in trajectories}
    frontends = {m: vision.Frontend(seq.rig, str(camera_configs.get(m).frontend), options)
                 for m in fronts}  # fmt: skip
    ellipsoids = {c: ellipsoid(covariances[c][:, :3, :3]) for c, trajs in trajectories.items()
                  if c in covariances and "ekf" in trajs}  # fmt: skip
    world_points = {(c, m): _world_points(fronts[m], _pose_source(trajs))
                    for c, trajs in trajectories.items() for m in uses[c]
                    if m in fronts and _pose_source(trajs) is not None}  # fmt: skip
    # Where each tracked point was at frame k: its triangulated point projected there.
    before = {m: np.asarray(camera.project(a.camera, a.points)) for m, a in fronts.items()}
    try:
        for k in range(n):
            rec.set_time("frame", sequence=k)
            rec.set_time("time", duration=float(times[k] - times[0]))
            for config, trajs in trajectories.items():
                for method, traj in trajs.items():
                    p = np.asarray(traj.positions)[k]
                    rec.log(f"world/{config}/{method}/position",
                            rr.Points3D([p], colors=[_COLORS.get(method, (128, 128, 128))],
                                        radii=[0.05]))  # fmt: skip
                if config in ellipsoids:
                    half, q = ellipsoids[config]
                    rec.log(f"world/{config}/ekf/covariance",
                            rr.Ellipsoids3D(centers=[np.asarray(trajs["ekf"].positions)[k]],
                                            half_sizes=[half[k]],
                                            quaternions=[rr.Quaternion(xyzw=_xyzw(q[k]))],
                                            colors=[_COLORS["ekf"]]))  # fmt: skip
                    counts["ellipsoids"] += 1
                for m in uses[config]:
                    if k == 0 or (config, m) not in world_points:
                        continue
                    mask = np.asarray(fronts[m].mask[k - 1], bool)
                    rec.log(f"world/{config}/points/{m}",
                            rr.Points3D(world_points[config, m][k - 1][mask], radii=[0.02]))
                    counts["points"] += int(mask.sum())
            for m, arrays in fronts.items():
                if images != "none":
                    fe = frontends[m]
                    left, right = fe.rectified(seq.frame(k, fe.cameras))
                    rec.log(f"frontend/{m}/left", _encoded(left, images))
                    rec.log(f"frontend/{m}/right", _encoded(right, images))
                    counts["images"] += 2
                if k == 0:
                    continue
                j = k - 1
                mask = np.asarray(arrays.mask[j], bool)
                mask_r = np.asarray(arrays.mask_right[j], bool)
                after = np.asarray(arrays.pixels[j])[mask]
                rec.log(f"frontend/{m}/left/tracked", rr.Points2D(after, radii=[1.5]))
                rec.log(f"frontend/{m}/left/tracks",
                        rr.LineStrips2D(np.stack([before[m][j][mask], after], 1)))  # fmt: skip
                rec.log(f"frontend/{m}/right/matched",
                        rr.Points2D(np.asarray(arrays.pixels_right[j])[mask_r], radii=[1.5]))
                counts["tracked"] += int(mask.sum())
        rec.flush()
    finally:
        rec.disconnect()
    return counts
