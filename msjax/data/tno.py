"""TNO Image Fusion Dataset sequences (Toet, figshare 1008029): registered visible + LWIR frames.

Layout read: `<root>/visual/<NNNN>v.png` and `<root>/thermal/<NNNN>i.png` (FEL
"Nato_camp_sequence" as stored in `shared/data/tno_vis_lwir`: 32 pairs, 360x270 uint8), paired
by their frame number `NNNN`. The data set has no timestamps, intrinsics, IMU or poses, so:
- time is the frame index (0, 1, ...) in seconds;
- both cameras get a NOMINAL pinhole camera `fx = fy = width`, `cx = width / 2`,
  `cy = height / 2` (about a 53° horizontal field of view), flagged in the metadata
  (`"nominal_camera": True`); no metric result should be drawn from it;
- both `body_from_camera` are the identity (the pairs are pixel-registered), and the sequence has
  no stereo pair (zero baseline); `metadata["registered_pairs"]` names the cross-modal pair.

Public names: `read_pairs`.
"""

import os
import re

import numpy as np

from msjax.data._text import DataFormatError, PathLike, numpy_pose
from msjax.data.sequence import CameraStream, LazyImages, Sequence, read_image
from msjax.geometry.camera import PinholeCamera


def _frames(folder: str, suffix: str) -> dict[int, str]:
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"no such folder: {folder}")
    out: dict[int, str] = {}
    for name in os.listdir(folder):
        m = re.fullmatch(r"(\d+)" + suffix + r"\.png", name)
        if m:
            number = int(m.group(1))
            if number in out:
                other = os.path.basename(out[number])
                raise DataFormatError(f"{folder}: {name} and {other} are both frame {number}")
            out[number] = os.path.join(folder, name)
    if not out:
        raise DataFormatError(f"{folder}: no <number>{suffix}.png images")
    return out




def read_pairs(root: PathLike, *, name: str | None = None) -> Sequence:
    """Read a TNO visible/thermal sequence folder as a `Sequence` of two cameras.

    Args:
        root: folder with `visual/` and `thermal/` (see the module note for the layout).
        name: sequence name, default the folder's name.

    Returns:
        `Sequence` with cameras "visible" and "thermal" (lazily loaded images, as stored),
        nominal intrinsics (module note), timestamps = frame index, no IMU or ground truth.

    Raises:
        FileNotFoundError: `visual/` or `thermal/` is missing.
        DataFormatError: a folder without images, two files with one frame number, frame
            numbers of the two folders differ, a first image that cannot be decoded, or the
            first images of the two cameras differ in size. Later frames are read lazily: one
            that cannot be decoded or differs from frame 0 in shape or dtype raises
            `DataFormatError` naming the file and frame when it is read.
    """
    root = os.fspath(root)
    vis = _frames(os.path.join(root, "visual"), "v")
    thr = _frames(os.path.join(root, "thermal"), "i")
    if sorted(vis) != sorted(thr):
        only = sorted(set(vis) ^ set(thr))
        raise DataFormatError(f"{root}: frames without a partner in the other modality: {only}")
    numbers = sorted(vis)
    shape = read_image(vis[numbers[0]], frame=0).shape[:2]
    if read_image(thr[numbers[0]], frame=0).shape[:2] != shape:
        raise DataFormatError(f"{root}: visual and thermal images differ in size")
    h, w = shape
    camera = PinholeCamera(float(w), float(w), w / 2.0, h / 2.0)
    t = np.arange(len(numbers), dtype=np.float64)
    identity = numpy_pose(np.eye(3), np.zeros(3))
    cameras = {}
    for cam, files in (("visible", vis), ("thermal", thr)):
        paths = [files[n] for n in numbers]
        cameras[cam] = CameraStream(
            name=cam,
            modality=cam,
            camera=camera,
            resolution=(w, h),
            body_from_camera=identity,
            timestamps=t,
            images=LazyImages.from_files(paths),
        )
    return Sequence(
        name=name or os.path.basename(os.path.normpath(root)),
        cameras=cameras,
        metadata={
            "source": "tno",
            "root": os.path.abspath(root),
            "frame_numbers": numbers,
            "time_source": "frame index",
            "nominal_camera": True,
            "registered_pairs": ("visible", "thermal"),
        },
    )
