"""`msjax run --bag PATH --calib camchain.yaml [--imu imu.yaml] [--topics NAME=TOPIC ...]`.

The bag's cameras come from the Kalibr camchain (intrinsics, distortion, `T_cam_imu`, the
cameras' `rostopic` and `timeshift_cam_imu`), the IMU's topic and noise from the Kalibr IMU file
(`data.kalibr`). `--topics cam0=/left,imu=/imu` replaces the files' topics, for a bag recorded
under other names. A camchain camera whose file topic the bag lacks is left out with a line
saying so (a camchain of four cameras, a bag of two). Without an IMU topic (no `--imu`, no
`imu=`) the run is VO only. The filter's parameters are `--params FILE`, else the IMU file's
noise densities with the initial uncertainty of a self-initialised start
(`vio.selfinit.INITIAL_SIGMA`). A bag has no ground truth: the filter initialises itself and
nothing is scored (`msjax eval` scores the written
trajectories afterwards against a reference).

Frames that do not lie on IMU samples get an interpolated IMU sample at their time
(`data.sequence.imu_at_frames`); the counts are printed and in the summary's `input` entry,
with the bag's own time-policy counts per topic (`data.rosbag`).
"""

import argparse
import os
from typing import Any

from msjax.errors import InputError


def topic_overrides(values: list[str] | None) -> dict[str, str]:
    """`--topics` values (repeatable, comma-separated `NAME=TOPIC`) as a dict."""
    out: dict[str, str] = {}
    for value in values or ():
        for item in value.split(","):
            if not item.strip():
                continue
            name, sep, topic = item.partition("=")
            if not sep or not name.strip() or not topic.strip():
                raise InputError(f"--topics {item!r}: expected NAME=TOPIC, e.g. cam0=/left/image "
                                 "or imu=/imu")  # fmt: skip
            out[name.strip()] = topic.strip()
    return out


def read(args: argparse.Namespace) -> tuple[Any, Any]:
    """The bag's `Sequence` and the filter's parameters (None when given by `--params` or when
    there is no IMU: the caller's)."""
    from msjax.data import kalibr, rosbag
    from msjax.data.sequence import imu_at_frames
    from msjax.vio import params as vio_params
    from msjax.vio import selfinit

    if not os.path.exists(args.bag):
        raise InputError(f"--bag {args.bag}: no such file or folder")
    if args.calib is None:
        raise InputError(f"--bag {args.bag}: needs --calib camchain.yaml (Kalibr) for its "
                         "cameras")  # fmt: skip
    for flag, path in (("--calib", args.calib), ("--imu", args.imu)):
        if path is not None and not os.path.isfile(path):
            raise InputError(f"{flag} {path}: no such file")
    chain = kalibr.read_camchain(args.calib)
    imu_file = None if args.imu is None else kalibr.read_imu(args.imu)
    overrides = topic_overrides(args.topics)
    unknown = sorted(set(overrides) - set(chain.rig.cameras) - {"imu"})
    if unknown:
        raise InputError(f"--topics {unknown[0]}=...: {args.calib} has no camera {unknown[0]!r}; "
                         f"its cameras: {', '.join(chain.rig.cameras)} (and imu)")  # fmt: skip
    cameras = {cam: overrides.get(cam, topic) for cam, topic in chain.rostopic.items()}
    imu_topic = overrides.get("imu", None if imu_file is None else imu_file.rostopic)
    # A camera of the camchain whose topic (from the file, not named by --topics) the bag does
    # not hold is left out, and said so; one named by --topics must be there.
    present = rosbag.topics(args.bag)
    absent = {c: t for c, t in cameras.items() if t not in present and c not in overrides}
    if absent and len(absent) < len(cameras):
        left_out = ", ".join(f"{c} ({t})" for c, t in absent.items())
        print(f"cameras of {args.calib} without their topic in the bag (left out): {left_out}")
        cameras = {c: t for c, t in cameras.items() if c not in absent}
    seq = rosbag.read(args.bag, chain.rig, camera_topics=cameras, imu_topic=imu_topic,
                      time_shift=chain.timeshift)  # fmt: skip
    params = None
    if seq.imu is not None:
        try:  # every camera of a bag's frame has the first camera's time (`rosbag.read`)
            seq = imu_at_frames(seq, next(iter(seq.cameras)))
        except ValueError as e:
            raise InputError(f"--bag {args.bag}: {e}") from None
        if args.params is None:
            if imu_file is None:
                raise InputError(f"--bag {args.bag}: the filter needs the IMU's noise: give "
                                 "--imu imu.yaml (Kalibr) or --params FILE")  # fmt: skip
            params = vio_params.make(imu_file.noise, selfinit.INITIAL_SIGMA)
    return seq, params


def describe(report: dict[str, Any]) -> str:
    """One line per topic of what reading the bag did (`data.rosbag`'s time policy)."""
    lines = []
    for topic, r in report["bag"].items():
        line = (f"bag {topic}: {r['messages']} messages, {r['out_of_order']} out of order "
                f"(sorted), {r['duplicates']} duplicate stamps (dropped)")  # fmt: skip
        if topic != report.get("imu_topic"):
            line += f", {r['unmatched']} without a frame of every camera (dropped)"
        lines.append(line)
    at = report.get("imu_at_frames")
    if at:
        lines.append(f"IMU samples interpolated at frame times: {at['inserted']}; frames outside "
                     f"the IMU's span (dropped): {at['frames_dropped']}")  # fmt: skip
    return "\n".join(lines)
