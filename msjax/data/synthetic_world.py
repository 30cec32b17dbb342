"""The renderer and on-disk cache behind one synthetic sequence (`World`), and its frame labels.

A `World` holds the scene, the rig, the ground-truth body poses at the frame times, the
interference windows and the thermal FFC freezes of one sequence (`msjax.data.synthetic`
describes them); it renders all four cameras of a frame in one jitted call
(`msjax.data.render`) and computes a frame's ground-truth labels (`FrameLabels`).

Cache: `$MSJAX_CACHE`, else `~/.cache/msjax`, folder `synthetic/<name>-<key>/<camera>/NNNNNN.png`
where the key hashes (name, seed, resolution, duration, rates, motion blur, `CODE_VERSION`).
`MSJAX_CACHE=off` or `cache=False` disables it. `render_all(seq)` fills it with a progress bar.
Entries are written atomically (`msjax.files.atomic_path`); a corrupt one (unreadable PNG, wrong
size) is reported once as a `msjax.files.CacheWarning`, deleted and rendered again.

Public names: `World`, `Spec`, `FrameLabels`, `cache_root`, `to_uint8`, `gftt`, `CODE_VERSION`.
"""

import dataclasses
import hashlib
import json
import os
import pathlib
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from msjax import files
from msjax.data import render as rnd
from msjax.data import scene as scn
from msjax.data import trajectories as trj
from msjax.data.synthetic_grid import CAMERAS, parse_name, rig
from msjax.geometry import quaternion, se3
from msjax.geometry.camera import PinholeCamera

CODE_VERSION = "2"  # bump when rendered images change (cache key)


def cache_root() -> pathlib.Path | None:
    """The cache folder (`$MSJAX_CACHE` or `~/.cache/msjax`), or None if `MSJAX_CACHE=off`."""
    env = os.environ.get("MSJAX_CACHE")
    if env is not None and env.strip().lower() in ("off", "0", "none", ""):
        return None
    return pathlib.Path(env) if env else pathlib.Path.home() / ".cache" / "msjax"


class FrameLabels(NamedTuple):
    """Ground-truth labels of one camera frame (numpy arrays).

    Attributes:
        depth: (H, W) float32 depth Z along the camera's optical axis, metres.
        surface: (H, W) int32 surface id (`msjax.data.scene`).
        flow: (H, W, 2) float32 optical flow `(du, dv)` pixels to the next frame of the camera.
        flow_valid: (H, W) bool: the point lands inside the next image and is not occluded there
            (False everywhere for the last frame).
        image: (H, W) the clean render (uint8 visible, uint16 thermal).
        edges: (H, W) bool Canny edges of the clean render (8-bit; thermal percentile-stretched).
        keypoints: (K, 2) float32 GFTT corners `(u, v)` of the clean render.
        keypoint_map: (H, W) bool, True at the rounded keypoints.
    """

    depth: np.ndarray
    surface: np.ndarray
    flow: np.ndarray
    flow_valid: np.ndarray
    image: np.ndarray
    edges: np.ndarray
    keypoints: np.ndarray
    keypoint_map: np.ndarray


def to_uint8(image: np.ndarray, *, low: float = 1.0, high: float = 99.0) -> np.ndarray:
    """8-bit view of an image: uint8 unchanged; others stretched between two percentiles."""
    img = np.asarray(image)
    if img.dtype == np.uint8:
        return img
    lo, hi = np.percentile(img, [low, high])
    scale = 255.0 / max(float(hi - lo), 1.0)
    return np.clip((img.astype(np.float64) - lo) * scale, 0, 255).astype(np.uint8)


def gftt(image: np.ndarray, *, max_corners: int | None = None) -> np.ndarray:
    """(K, 2) float32 GFTT corners (OpenCV, quality 0.01) of an image (8-bit view)."""
    img = to_uint8(image)
    n = max_corners or max(50, img.size // 600)
    md = max(3.0, img.shape[1] / 100.0)
    pts = cv2.goodFeaturesToTrack(img, maxCorners=n, qualityLevel=0.01, minDistance=md)
    return np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Spec:
    """What the images of one synthetic sequence depend on (hashed into the cache key)."""

    name: str
    seed: int
    resolution: tuple[int, int]
    duration: float
    camera_rate: float
    imu_rate: float
    motion_blur: int
    static_start: float = 0.0


def _window(rng: np.random.Generator, duration: float) -> tuple[float, float]:
    length = rng.uniform(0.3, 0.4) * duration
    start = rng.uniform(0.1 * duration, 0.9 * duration - length)
    return float(start), float(start + length)


@jax.jit
def _label_rays(scene, cam, pose0, pose1, pixels):
    hit = rnd.raycast(scene, cam, pose0, pixels)
    x1 = (hit.point - pose1.translation[None, :]) @ pose1.rotation  # R1ᵀ (X - t1)
    z1 = x1[:, 2]
    ok_z = z1 > 1e-3
    zs = jnp.where(ok_z, z1, 1.0)
    fx, fy, cx, cy = cam
    uv1 = jnp.stack([fx * x1[:, 0] / zs + cx, fy * x1[:, 1] / zs + cy], -1)
    recast = rnd.raycast(scene, cam, pose1, uv1)
    unoccluded = jnp.abs(recast.t - z1) < 1e-3 * jnp.abs(z1) + 1e-3
    return hit.t, hit.surface, uv1 - pixels, ok_z & unoccluded


class World:
    """Everything needed to render one synthetic sequence (built by `sequence`)."""

    def __init__(self, spec: Spec, cache: bool):
        self.spec = spec
        traj, cls, round_ = parse_name(spec.name)
        self.traj, self.cls = traj, cls
        self.scene = scn.build_scene(spec.seed, objects=round_ == "objects")
        self.rig = rig(spec.resolution)
        n = int(round(spec.duration * spec.camera_rate))
        if n < 2:
            raise ValueError(f"{spec.name}: duration {spec.duration} s gives fewer than 2 frames")
        self.frame_ns = np.round(np.arange(n) * (1e9 / spec.camera_rate)).astype(np.int64)
        self.frame_t = self.frame_ns / 1e9
        kin = trj.kinematics(traj, self.frame_t, static_start=spec.static_start)
        self.body_poses = se3.Pose(quaternion.to_matrix(kin.quaternions), kin.positions)
        t_idx = int(traj[-1])
        self.windows: dict[str, tuple[float, float]] = {}
        for m, mod in enumerate(("visible", "thermal")):
            if cls in (mod, "both"):
                rng = np.random.default_rng([spec.seed, t_idx, m, 3])
                self.windows[mod] = _window(rng, spec.duration)
        self.ffc: dict[str, np.ndarray] = {}
        self.source = {}
        for c, cam in enumerate(("thermal_left", "thermal_right")):
            rng = np.random.default_rng([spec.seed, t_idx, c, 5])
            frozen = np.zeros(n, bool)
            t = rng.uniform(5.0, 15.0)
            run = max(2, round(0.25 * spec.camera_rate))
            while t < spec.duration:
                i = int(t * spec.camera_rate)
                frozen[i : i + run] = True
                t += rng.uniform(12.0, 18.0)
            frozen[0] = False
            src = np.arange(n)
            for i in range(1, n):
                if frozen[i]:
                    src[i] = src[i - 1]
            self.ffc[cam], self.source[cam] = np.flatnonzero(frozen), src
        self.flicker_phase = float(np.random.default_rng([spec.seed, t_idx, 9]).uniform(0, 6.28))
        root = cache_root() if cache else None
        self.cache_dir = None if root is None else root / "synthetic" / f"{spec.name}-{self.key()}"
        self._last: tuple[int, dict[str, np.ndarray]] | None = None
        self.base_key = jax.random.key(spec.seed)

    def key(self) -> str:
        """Hash of everything the images depend on (the cache key)."""
        fields = dataclasses.asdict(self.spec)
        if not fields["static_start"]:  # the keys of sequences made before the option
            del fields["static_start"]
        blob = json.dumps([fields, CODE_VERSION], sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def in_window(self, modality: str, t: float) -> bool:
        """Whether the interference of `modality` is on at time t (s)."""
        w = self.windows.get(modality)
        return w is not None and w[0] <= t < w[1]

    def camera_poses(self, index: int) -> dict[str, se3.Pose]:
        """`T_wc` of each camera at frame `index`."""
        body = se3.Pose(self.body_poses.rotation[index], self.body_poses.translation[index])
        return {name: se3.compose(body, c[3]) for name, c in self.rig.items()}

    def frame_params(self, index: int, *, clean: bool = False) -> rnd.FrameParams:
        """Interference and noise switches of frame `index` (`clean`: label render)."""
        if clean:
            return rnd.clean_params(jnp.result_type(float))
        t = float(self.frame_t[index])
        r = np.asarray(self.body_poses.rotation[index])
        p = np.asarray(self.body_poses.translation[index])
        lo, hi = np.array(scn.ROOM_LO) + 0.2, np.array(scn.ROOM_HI) - 0.2
        glare_pos = np.clip(p + r @ [1.5, 0.35 * np.sin(0.5 * t), 0.55 + 0.1 * np.sin(0.3 * t)],
                            lo, hi)  # fmt: skip
        heat_pos = np.clip(p + r @ [1.3, -0.3 * np.sin(0.4 * t + 1.0), 0.2], lo, hi)
        vis, th = self.in_window("visible", t), self.in_window("thermal", t)
        flicker = 1.0 + (0.25 * np.sin(2 * np.pi * 7.3 * t + self.flicker_phase) if vis else 0.0)
        return rnd.FrameParams(
            *(jnp.asarray(np.asarray(x, np.float64)) for x in (1.0, flicker, float(vis), glare_pos,
                                                     float(th), heat_pos))
        )  # fmt: skip

    def _render(self, index: int, *, clean: bool = False) -> dict[str, np.ndarray]:
        names = list(self.rig)
        cams = PinholeCamera(
            *(jnp.asarray([self.rig[n][1][k] for n in names], jnp.float32) for k in range(4))
        )
        n_sub = self.spec.motion_blur
        if n_sub > 1:
            dt_exp = 0.5 / self.spec.camera_rate  # shutter open half the frame period
            ts = self.frame_t[index] - dt_exp * np.linspace(0.0, 1.0, n_sub)
            kin = trj.kinematics(self.traj, ts, static_start=self.spec.static_start)
            bodies = se3.Pose(quaternion.to_matrix(kin.quaternions), kin.positions)
        else:
            bodies = se3.Pose(self.body_poses.rotation[index][None],
                              self.body_poses.translation[index][None])  # fmt: skip
        poses = [se3.compose(bodies, se3.Pose(
            jnp.broadcast_to(self.rig[n][3].rotation, (n_sub, 3, 3)),
            jnp.broadcast_to(self.rig[n][3].translation, (n_sub, 3)))) for n in names]  # fmt: skip
        stacked = se3.Pose(jnp.stack([p.rotation for p in poses]).astype(jnp.float32),
                           jnp.stack([p.translation for p in poses]).astype(jnp.float32))
        configs = tuple(
            rnd.CameraConfig(self.rig[n][2][0], self.rig[n][2][1], self.rig[n][0] == "thermal")
            for n in names
        )
        key = jax.random.fold_in(self.base_key, index)
        fpn_key = jax.random.fold_in(self.base_key, -1 & 0x7FFFFFFF)
        imgs = rnd.render_frame(self.scene, cams, stacked, self.frame_params(index, clean=clean),
                                key, fpn_key, configs=configs)  # fmt: skip
        return {n: np.asarray(im) for n, im in zip(names, imgs, strict=True)}

    def _path(self, camera: str, index: int) -> pathlib.Path:
        assert self.cache_dir is not None
        return self.cache_dir / camera / f"{index:06d}.png"

    def _read_cached(self, camera: str, path: pathlib.Path) -> np.ndarray | None:
        """The cached image at `path`, or None when it is missing or corrupt (a corrupt entry:
        unreadable or of the wrong size, is said once, `files.warn_corrupt`, and deleted, so
        the caller renders and rewrites it)."""
        if not path.exists():
            return None
        im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        w, h = self.rig[camera][2]
        if im is not None and im.shape[:2] == (h, w):
            return im
        problem = "unreadable PNG" if im is None else f"shape {im.shape}, expected {(h, w)}"
        files.warn_corrupt(path, problem)
        path.unlink(missing_ok=True)
        return None

    def frame(self, index: int) -> dict[str, np.ndarray]:
        """The four sensor images of frame `index` as rendered (before FFC freezes)."""
        last = self._last
        if last is not None and last[0] == index:
            return last[1]
        imgs: dict[str, np.ndarray] | None = None
        if self.cache_dir is not None:
            read = {c: self._read_cached(c, self._path(c, index)) for c in CAMERAS}
            if all(im is not None for im in read.values()):
                imgs = read  # type: ignore[assignment]
        if imgs is None:
            imgs = self._render(index)
            if self.cache_dir is not None:
                for c, im in imgs.items():
                    # Temporary name unique per process and thread (two threads may render
                    # the same frame), renamed into place: no half-written entry.
                    with files.atomic_path(self._path(c, index)) as tmp:
                        if not cv2.imwrite(str(tmp), im):
                            raise OSError(f"cannot write cache file {tmp}")
        self._last = (index, imgs)
        return imgs

    def image(self, camera: str, index: int) -> np.ndarray:
        """The image of `camera` at frame `index`, with the thermal FFC freezes applied."""
        src = int(self.source[camera][index] if camera in self.source else index)
        last = self._last  # one read: front-end threads share this world
        if last is not None and last[0] == src:
            return last[1][camera]
        if self.cache_dir is not None:
            # A cached frame: decode only this camera's PNG (a front-end reads one or two of
            # the four per configuration).
            im = self._read_cached(camera, self._path(camera, src))
            if im is not None:
                return im
        return self.frame(src)[camera]

    def labels(self, camera: str, index: int) -> FrameLabels:
        """Ground-truth labels of `camera` at frame `index` (see `FrameLabels`)."""
        modality, cam, (w, h), _ = self.rig[camera]
        n = len(self.frame_t)
        pose0 = self.camera_poses(index)[camera]
        pose1 = self.camera_poses(min(index + 1, n - 1))[camera]
        pixels = rnd.pixel_grid(w, h, jnp.result_type(float))
        cam64 = PinholeCamera(*(jnp.asarray(v, pixels.dtype) for v in cam))
        depth, surf, flow, valid = _label_rays(self.scene, cam64, pose0, pose1, pixels)
        flow = np.asarray(flow, np.float32).reshape(h, w, 2)
        inside = np.all((flow + np.asarray(pixels).reshape(h, w, 2) > -0.5)
                        & (flow + np.asarray(pixels).reshape(h, w, 2) < np.array([w, h]) - 0.5),
                        axis=-1)  # fmt: skip
        valid = np.asarray(valid).reshape(h, w) & inside & (index + 1 < n)
        clean = self._render(index, clean=True)[camera]
        img8 = to_uint8(clean)
        edges = cv2.Canny(img8, 50, 150) > 0
        kps = gftt(clean)
        kmap = np.zeros((h, w), bool)
        ij = np.clip(np.round(kps).astype(int), 0, [w - 1, h - 1])
        kmap[ij[:, 1], ij[:, 0]] = True
        return FrameLabels(
            np.asarray(depth, np.float32).reshape(h, w), np.asarray(surf).reshape(h, w),
            flow, valid, clean, edges, kps, kmap,
        )  # fmt: skip
