"""ROS bags (ROS 1 `.bag`, ROS 2 sqlite3 and MCAP) to and from a `Sequence`, through `rosbags`.

`rosbags` is pure Python: no ROS install. `write(path, sequence, fmt=...)` writes each camera's
frames as `sensor_msgs/Image` (`mono8` for uint8, `mono16` for uint16 thermal frames) and the IMU
as `sensor_msgs/Imu` (orientation unknown: `orientation_covariance[0] = -1`), with header stamps
the sample times and the bag's times equal to them. `read(path, rig, camera_topics=...,
imu_topic=...)` reads such topics back into a `Sequence` with the rig's calibration (e.g. from
`data.kalibr.read_camchain`, whose `rostopic` fields name the topics) and no ground truth.

Images read: `sensor_msgs/Image` in `mono8`, `mono16`, `8UC1`, `16UC1`, `bgr8`, `rgb8`, `bgra8`,
`rgba8` (colour becomes grey, as the front-end takes it) and `sensor_msgs/CompressedImage`
(decoded by OpenCV at its stored depth). A frame whose size differs from the calibration's, or
another encoding, is refused with the topic named (`InputError`).

Time policy (DESIGN.md §15: nothing silently lost; `Sequence.metadata["bag"]` holds the counts):
- A message's time is its header stamp, not the time the bag recorded it; a camera's stamps
  are moved into the IMU's clock by `time_shift` (Kalibr's `timeshift_cam_imu`).
- Each topic's messages are sorted by stamp; the messages that arrived out of order are counted
  (`out_of_order`). Of messages with equal stamps the first in the bag is kept and the others are
  dropped and counted (`duplicates`).
- Camera frames are kept where every camera has a frame within `sync_tolerance` (default 1 ms)
  of the first camera's; the others are dropped and counted (`unmatched`). The frame times are
  the first camera's.
- IMU samples with a non-finite value are kept (the INS holds over them and counts them).
"""

import dataclasses
import os
import pathlib
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from msjax.data.calibration import RigCalibration
from msjax.data.sequence import CameraStream, ImuData, LazyImages, Sequence
from msjax.errors import InputError

FORMATS = ("rosbag2", "mcap", "rosbag1")
"""`write` formats: ROS 2 with sqlite3 storage, ROS 2 with MCAP storage, ROS 1."""

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
IMU = "sensor_msgs/msg/Imu"


@dataclasses.dataclass(frozen=True)
class TopicReport:
    """What `read` did with one topic's messages (module note)."""

    messages: int
    out_of_order: int
    duplicates: int
    unmatched: int = 0


def _typestore(ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _stamp(types: Any, t: float, frame_id: str, ros1: bool) -> Any:
    ns = int(round(t * 1e9))
    stamp = types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    header = types["std_msgs/msg/Header"]
    if ros1:
        return header(seq=0, stamp=stamp, frame_id=frame_id)
    return header(stamp=stamp, frame_id=frame_id)


def write(
    path: str | os.PathLike,
    sequence: Sequence,
    *,
    fmt: str = "rosbag2",
    camera_topics: Mapping[str, str] | None = None,
    imu_topic: str = "/imu0",
) -> dict[str, str]:
    """Write `sequence`'s cameras and IMU as a bag at `path` (which must not exist).

    Returns the topic of each camera (default `/<camera>/image_raw`) and `"imu"`.
    """
    if fmt not in FORMATS:
        raise InputError(f"bag format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    path = pathlib.Path(path)
    if path.exists():
        raise InputError(f"{path} exists; a bag is never written over anything")
    ros1 = fmt == "rosbag1"
    store = _typestore(ros1)
    types = store.types
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        writer: Any = Writer1(path)
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    topics = {name: (camera_topics or {}).get(name, f"/{name}/image_raw")
              for name in sequence.cameras}  # fmt: skip
    records: list[tuple[int, Any, bytes]] = []
    with writer:
        for name, stream in sequence.cameras.items():
            conn = writer.add_connection(topics[name], IMAGE, typestore=store)
            for t, image in zip(stream.timestamps, stream.images, strict=True):
                img = np.ascontiguousarray(image)
                encoding = {np.dtype(np.uint8): "mono8", np.dtype(np.uint16): "mono16"}.get(
                    img.dtype)
                if encoding is None or img.ndim != 2:
                    raise InputError(f"camera {name}: frames must be 2-D uint8 or uint16")
                msg = types[IMAGE](
                    header=_stamp(types, float(t), name, ros1), height=img.shape[0],
                    width=img.shape[1], encoding=encoding, is_bigendian=0,
                    step=img.shape[1] * img.itemsize,
                    data=np.frombuffer(img.astype(img.dtype.newbyteorder("<")).tobytes(),
                                       np.uint8),
                )  # fmt: skip
                records.append((int(round(float(t) * 1e9)), conn, serialize(msg, IMAGE)))
        if sequence.imu is not None:
            conn = writer.add_connection(imu_topic, IMU, typestore=store)
            vec = types["geometry_msgs/msg/Vector3"]
            quat = types["geometry_msgs/msg/Quaternion"]
            cov = np.zeros(9)
            unknown = cov.copy()
            unknown[0] = -1.0
            imu_data = sequence.imu
            for t, w, a in zip(*(np.asarray(x, np.float64) for x in imu_data), strict=True):
                msg = types[IMU](
                    header=_stamp(types, float(t), "imu", ros1),
                    orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=unknown,
                    angular_velocity=vec(x=w[0], y=w[1], z=w[2]), angular_velocity_covariance=cov,
                    linear_acceleration=vec(x=a[0], y=a[1], z=a[2]),
                    linear_acceleration_covariance=cov,
                )  # fmt: skip
                records.append((int(round(float(t) * 1e9)), conn, serialize(msg, IMU)))
        for stamp, conn, data in sorted(records, key=lambda r: r[0]):
            writer.write(conn, stamp, data)
    return {**topics, "imu": imu_topic}


def _grey(image: np.ndarray, encoding: str, topic: str) -> np.ndarray:
    if image.ndim == 2:
        return image
    codes = {"bgr8": cv2.COLOR_BGR2GRAY, "rgb8": cv2.COLOR_RGB2GRAY,
             "bgra8": cv2.COLOR_BGRA2GRAY, "rgba8": cv2.COLOR_RGBA2GRAY}  # fmt: skip
    if encoding not in codes:
        raise InputError(f"{topic}: a {image.shape[2]}-channel image of encoding {encoding!r}")
    return cv2.cvtColor(image, codes[encoding])


def _image(msg: Any, msgtype: str, topic: str) -> np.ndarray:
    data = np.asarray(msg.data, np.uint8)
    if msgtype == COMPRESSED:
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"{topic}: a CompressedImage ({msg.format!r}) that does not decode")
        return _grey(img, "bgra8" if img.ndim == 3 and img.shape[2] == 4 else "bgr8", topic)
    channels = {"mono8": (np.uint8, 1), "8UC1": (np.uint8, 1), "mono16": (np.uint16, 1),
                "16UC1": (np.uint16, 1), "bgr8": (np.uint8, 3), "rgb8": (np.uint8, 3),
                "bgra8": (np.uint8, 4), "rgba8": (np.uint8, 4)}  # fmt: skip
    if msg.encoding not in channels:
        raise InputError(f"{topic}: image encoding {msg.encoding!r} is not one of "
                         f"{', '.join(channels)}")  # fmt: skip
    dtype, c = channels[msg.encoding]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = msg.width * c * dt.itemsize
    if msg.step < row or data.size < msg.step * msg.height:
        raise InputError(f"{topic}: image data too short for {msg.width}x{msg.height} "
                         f"{msg.encoding}")  # fmt: skip
    rows = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    img = np.ascontiguousarray(rows).view(dt).reshape(msg.height, msg.width, c)
    img = img.astype(dtype)
    return _grey(img[:, :, 0] if c == 1 else img, msg.encoding, topic)


def _sorted(stamps: list[float]) -> tuple[np.ndarray, TopicReport]:
    """Indices that sort by stamp and keep the first of equal stamps, and the counts."""
    t = np.asarray(stamps, np.float64)
    order = np.argsort(t, kind="stable")
    out_of_order = int(np.sum(np.diff(t) < 0)) if t.size else 0
    keep = np.ones(order.size, bool)
    keep[1:] = np.diff(t[order]) > 0
    return order[keep], TopicReport(int(t.size), out_of_order, int(np.sum(~keep)))


def topics(path: str | os.PathLike) -> dict[str, str]:
    """The topics of a bag and their message types (e.g. `sensor_msgs/msg/Image`).

    Raises:
        InputError: not a readable bag.
    """
    from rosbags.highlevel import AnyReader

    try:
        with AnyReader([pathlib.Path(path)], default_typestore=_typestore(False)) as reader:
            return {c.topic: c.msgtype for c in reader.connections}
    except Exception as e:  # rosbags raises its own error types per format
        raise InputError(f"{path}: not a readable ROS bag ({e})") from None


def read(
    path: str | os.PathLike,
    rig: RigCalibration,
    *,
    camera_topics: Mapping[str, str],
    imu_topic: str | None = "/imu0",
    name: str | None = None,
    sync_tolerance: float = 1e-3,
    time_shift: Mapping[str, float] | None = None,
) -> Sequence:
    """Read the cameras and IMU of a bag into a `Sequence` (module note: the time policy).

    Args:
        path: a ROS 1 `.bag` file or a ROS 2 bag folder (sqlite3 or MCAP).
        rig: the cameras' calibration, by camera name (its stereo pairs carry over).
        camera_topics: the image topic of each camera of `rig` to read (at least one).
        imu_topic: the `sensor_msgs/Imu` topic, or None for no IMU.
        name: the sequence's name (default the bag's file name).
        sync_tolerance: the largest stamp difference (s) between the cameras of one frame.
        time_shift: seconds added to each named camera's stamps, into the IMU's clock
            (Kalibr's `timeshift_cam_imu`: `t_imu = t_cam + shift`; `Camchain.timeshift`).

    Raises:
        InputError: an unreadable bag, a topic that is absent or of another type, a frame of
            another size than the calibration's, an unknown encoding, no matched frames.
    """
    from rosbags.highlevel import AnyReader

    path = pathlib.Path(path)
    for cam in camera_topics:
        if cam not in rig.cameras:
            raise InputError(f"camera {cam!r} is not in the rig: {sorted(rig.cameras)}")
    if not camera_topics:
        raise InputError("camera_topics must name at least one camera")
    wanted = {topic: cam for cam, topic in camera_topics.items()}
    shifts = {cam: float(v) for cam, v in (time_shift or {}).items()}
    frames: dict[str, list[tuple[float, np.ndarray]]] = {cam: [] for cam in camera_topics}
    samples: list[tuple[float, np.ndarray, np.ndarray]] = []
    try:
        reader = AnyReader([path], default_typestore=_typestore(False))
        reader.open()
    except Exception as e:  # rosbags raises its own error types per format
        raise InputError(f"{path}: not a readable ROS bag ({e})") from None
    try:
        present = {c.topic: c.msgtype for c in reader.connections}
        for topic in [*wanted, *([imu_topic] if imu_topic else [])]:
            if topic not in present:
                raise InputError(f"{path}: no topic {topic!r}; it has {sorted(present)}")
            ok = (IMU,) if topic == imu_topic else (IMAGE, COMPRESSED)
            if present[topic] not in ok:
                raise InputError(f"{path}: {topic} is {present[topic]}, not {' or '.join(ok)}")
        conns = [c for c in reader.connections if c.topic in wanted or c.topic == imu_topic]
        for conn, _, raw in reader.messages(connections=conns):
            msg: Any = reader.deserialize(raw, conn.msgtype)
            t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            if conn.topic == imu_topic:
                w, a = msg.angular_velocity, msg.linear_acceleration
                samples.append((t, np.array([w.x, w.y, w.z]), np.array([a.x, a.y, a.z])))
                continue
            cam = wanted[conn.topic]
            t += shifts.get(cam, 0.0)
            img = _image(msg, conn.msgtype, conn.topic)
            want = tuple(rig.cameras[cam].resolution)
            if (img.shape[1], img.shape[0]) != want:
                raise InputError(f"{path}: {conn.topic}: a {img.shape[1]}x{img.shape[0]} frame, "
                                 f"the calibration of {cam} says {want[0]}x{want[1]}")  # fmt: skip
            frames[cam].append((t, img))
    finally:
        reader.close()
    report: dict[str, TopicReport] = {}
    kept: dict[str, tuple[np.ndarray, list[np.ndarray]]] = {}
    for cam, items in frames.items():
        order, rep = _sorted([t for t, _ in items])
        report[camera_topics[cam]] = rep
        kept[cam] = (np.array([items[i][0] for i in order]), [items[i][1] for i in order])
    first = next(iter(camera_topics))
    ref_t = kept[first][0]
    picks = {}
    matched = np.ones(ref_t.size, bool)
    for cam, (t, _) in kept.items():
        if t.size == 0:
            matched[:] = False
            picks[cam] = np.zeros(ref_t.size, int)
            continue
        j = np.searchsorted(t, ref_t)
        lo, hi = np.clip(j - 1, 0, t.size - 1), np.clip(j, 0, t.size - 1)
        best = np.where(np.abs(t[lo] - ref_t) <= np.abs(t[hi] - ref_t), lo, hi)
        matched &= np.abs(t[best] - ref_t) <= sync_tolerance
        picks[cam] = best
    if not matched.any():
        raise InputError(f"{path}: no frame has every camera within {sync_tolerance} s")
    cameras = {}
    for cam, (t, images) in kept.items():
        idx = picks[cam][matched]
        rep = report[camera_topics[cam]]
        report[camera_topics[cam]] = dataclasses.replace(rep, unmatched=int(t.size - idx.size))
        calib = rig.cameras[cam]
        chosen = [images[i] for i in idx]
        cameras[cam] = CameraStream(
            cam, calib.modality, calib.camera, calib.resolution, calib.body_from_camera,
            ref_t[matched].copy(), LazyImages(chosen.__getitem__, len(chosen)),
            np.asarray(calib.distortion),
        )  # fmt: skip
    imu_data = None
    if imu_topic is not None:
        order, report[imu_topic] = _sorted([s[0] for s in samples])
        if order.size < 2:
            raise InputError(f"{path}: {imu_topic} has fewer than 2 samples")
        imu_data = ImuData(np.array([samples[i][0] for i in order]),
                           np.stack([samples[i][1] for i in order]),
                           np.stack([samples[i][2] for i in order]))  # fmt: skip
    pairs = {k: v for k, v in rig.stereo_pairs.items() if v[0] in cameras and v[1] in cameras}
    meta = {"source": "rosbag", "bag": {k: dataclasses.asdict(v) for k, v in report.items()},
            "path": str(path), "imu_topic": imu_topic}  # fmt: skip
    return Sequence(name or path.stem, cameras, imu_data, None, pairs, meta)
