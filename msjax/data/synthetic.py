"""The synthetic multispectral data set: 32 named sequences, rendered lazily and cached on disk.

Reproduces the thesis's in-house data set (section 2.4.2, Table 1; DESIGN.md §8): 4 preset
trajectories (`msjax.data.trajectories`) x 4 interference classes (`none`, `visible`,
`thermal`, `both`) x 2 rounds (`empty`, `objects`: tables and chairs added), named
`traj{1-4}-{class}-{round}` (`GRID`). A `sequence(name)` is built without rendering anything:
its `LazyImages` render a frame (all four cameras in one jitted call, `msjax.data.render`) the
first time it is asked for, write the four images to the cache, and read them from there after.

Rig: a visible and a thermal stereo pair on the body (= IMU frame), `CAMERAS` and `rig()`,
described in `msjax.data.synthetic_grid`. Timestamps are integer
nanoseconds (`metadata["frame_ns"]`, `metadata["imu_ns"]`), exposed in seconds as `ns / 1e9`.

Interference: one contiguous window per affected modality, 30-40 % of the duration, placed
from the seed and the trajectory (so `trajN-visible-*` and `trajN-both-*` share their visible
window); `metadata["interference"]` holds `{modality: (t_start, t_end)}` in seconds and
`metadata["interference_frames"]` the frame index ranges `[start, stop)`. The light generator
and the heat source are carried by a person walking in front of the robot (a fixed offset in
the body frame, swaying slowly), so they stay in view during the window unless occluded.
Thermal flat-field corrections freeze each thermal camera for a few frames about every 15 s
(`metadata["ffc_frames"][camera]`: frame indices whose image repeats the previous one).

Labels per frame (`frame_labels`): depth Z, surface ids, optical flow to the next frame of the
same camera (from depth and ground-truth poses) with its validity mask, and edge / keypoint
maps from Canny / GFTT on the noise-free, interference-free render.

Cache: `$MSJAX_CACHE`, else `~/.cache/msjax` (`cache_root()`); `MSJAX_CACHE=off` or `cache=False`
disables it. `render_all(seq)` fills it with a progress bar. Its layout and key:
`msjax.data.synthetic_world`.

The grid of names and the rig are in `msjax.data.synthetic_grid`, the renderer, cache and
labels in `msjax.data.synthetic_world`; this module builds sequences from them and re-exports
their public names.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from msjax.data import trajectories as trj
from msjax.data.sequence import (
    CameraStream,
    GroundTruth,
    ImuData,
    LazyImages,
    Sequence,
    Trajectory,
)
from msjax.data.synthetic_grid import (
    CAMERAS,
    DEFAULT_RESOLUTION,
    GRID,
    INTERFERENCE,
    ROUNDS,
    THERMAL_DEFAULT,
    parse_name,
    rig,
)
from msjax.data.synthetic_world import (
    CODE_VERSION,
    FrameLabels,
    Spec,
    World,
    cache_root,
    gftt,
    to_uint8,
)
from msjax.filters import imu as imu_model

__all__ = [
    "CAMERAS",
    "CODE_VERSION",
    "DEFAULT_RESOLUTION",
    "GRID",
    "INTERFERENCE",
    "ROUNDS",
    "THERMAL_DEFAULT",
    "FrameLabels",
    "World",
    "cache_root",
    "frame_labels",
    "gftt",
    "parse_name",
    "render_all",
    "rig",
    "sequence",
    "to_uint8",
]


def sequence(
    name: str,
    *,
    seed: int = 0,
    duration: float | None = None,
    resolution: tuple[int, int] | None = None,
    camera_rate: float = 20.0,
    imu_rate: float = 200.0,
    motion_blur: int = 1,
    cache: bool = True,
    static_start: float = 0.0,
) -> Sequence:
    """The synthetic sequence `name` (one of `GRID`), with lazily rendered images.

    Args:
        name: e.g. "traj2-thermal-objects".
        seed: scene textures and layout, image and IMU noise, interference and FFC placement.
        duration: seconds (None: the preset's 60-120 s).
        resolution: visible (width, height) (None: 640x480); thermal scales with it.
        camera_rate: frames per second of all four (synchronised) cameras.
        imu_rate: IMU samples per second (MTi-G-710 noise, `msjax.filters.imu`).
        motion_blur: sub-frame renders averaged per image (1: off).
        cache: write/read rendered frames under `cache_root()`.
        static_start: seconds the body stands still at the trajectory's start pose before it
            eases into the motion (`trajectories.kinematics`; for tests of starting at rest;
            the sequence's duration includes them).

    Returns:
        `Sequence` with cameras `CAMERAS`, IMU, exact ground truth of the IMU body at the IMU
        timestamps, stereo pairs "visible", "thermal", "multispectral", and metadata (the
        `World` under "world", interference windows, FFC frames, integer-ns timestamps).
    """
    traj, cls, _ = parse_name(name)
    dur = trj.default_duration(traj) if duration is None else float(duration)
    res = DEFAULT_RESOLUTION if resolution is None else (int(resolution[0]), int(resolution[1]))
    if not static_start >= 0:
        raise ValueError(f"{name}: static_start must be >= 0 seconds, got {static_start}")
    if camera_rate <= 0 or imu_rate <= 0 or dur <= 0 or motion_blur < 1:
        raise ValueError(
            f"{name}: rates, duration and motion_blur must be positive, got camera_rate="
            f"{camera_rate}, imu_rate={imu_rate}, duration={dur}, motion_blur={motion_blur}"
        )
    spec = Spec(name, int(seed), res, dur, float(camera_rate), float(imu_rate), motion_blur,
                float(static_start))
    world = World(spec, cache)
    ts = world.frame_t
    cameras = {}
    for cname, (modality, cam, wh, t_bc) in world.rig.items():
        cameras[cname] = CameraStream(
            cname, modality, cam, wh, t_bc, ts,
            LazyImages(functools.partial(world.image, cname), len(ts)),
        )  # fmt: skip
    n_imu = int(round(dur * imu_rate)) + 1
    imu_ns = np.round(np.arange(n_imu) * (1e9 / imu_rate)).astype(np.int64)
    kin = trj.kinematics(traj, imu_ns / 1e9, static_start=spec.static_start)
    rng = np.random.default_rng([spec.seed, 17])
    meas = imu_model.simulate_measurements(
        jax.random.fold_in(jax.random.key(spec.seed), 1 << 20), kin, imu_model.MTI_G_710,
        initial_accel_bias=rng.normal(0.0, 0.02, 3), initial_gyro_bias=rng.normal(0.0, 1e-3, 3),
    )  # fmt: skip
    t_imu = imu_ns / 1e9
    gt = GroundTruth(
        Trajectory(t_imu, np.asarray(kin.positions), np.asarray(kin.quaternions)),
        jnp.asarray(kin.velocities), jnp.asarray(meas.gyro_bias), jnp.asarray(meas.accel_bias),
    )  # fmt: skip
    frames = {
        m: (int(np.searchsorted(ts, a)), int(np.searchsorted(ts, b)))
        for m, (a, b) in world.windows.items()
    }
    return Sequence(
        name,
        cameras,
        ImuData(t_imu, np.asarray(meas.gyro), np.asarray(meas.accel)),
        gt,
        {
            "visible": ("visible_left", "visible_right"),
            "thermal": ("thermal_left", "thermal_right"),
            "multispectral": ("visible_left", "thermal_left"),
        },
        {
            "source": "msjax.data.synthetic",
            "seed": spec.seed,
            "static_start": spec.static_start,
            "interference_class": cls,
            "interference": dict(world.windows),
            "interference_frames": frames,
            "ffc_frames": {c: f.tolist() for c, f in world.ffc.items()},
            "frame_ns": world.frame_ns,
            "imu_ns": imu_ns,
            "kinematics": kin,
            "world": world,
        },
    )


def _world(seq: Sequence | str) -> World:
    if isinstance(seq, str):
        seq = sequence(seq, cache=False)
    w = seq.metadata.get("world")
    if not isinstance(w, World):
        raise ValueError(f"sequence {seq.name!r} is not a synthetic sequence")
    return w


def frame_labels(seq: Sequence | str, camera: str, index: int) -> FrameLabels:
    """Ground-truth depth, flow, edge and keypoint labels of `camera` at frame `index`.

    Flow is `pi(T_c1w X) - x` for the surface point X seen at each pixel (depth + GT poses);
    valid where it lands in the next image and the next frame's ray cast there sees X.
    """
    w = _world(seq)
    if camera not in w.rig:
        raise ValueError(f"unknown camera {camera!r}; valid: {list(w.rig)}")
    n = len(w.frame_t)
    if not 0 <= index < n:
        raise IndexError(f"frame {index} out of range for {n} frames")
    return w.labels(camera, int(index))


def render_all(seq: Sequence, *, progress: bool = True) -> None:
    """Render every frame of a synthetic sequence into the cache (tqdm progress bar)."""
    w = _world(seq)
    if w.cache_dir is None:
        raise ValueError(f"{seq.name}: caching is off (cache=False or MSJAX_CACHE=off)")
    from tqdm import tqdm

    for i in tqdm(range(len(w.frame_t)), desc=seq.name, disable=not progress, unit="frame"):
        w.frame(i)
