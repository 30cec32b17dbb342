"""Training data for the networks: consecutive frame pairs of the synthetic world, and TNO pairs.

`pairs(names)` turns synthetic sequences (`msjax.data.synthetic`, DESIGN.md §8) into one `Pairs`
batch of every consecutive frame pair `(k, k+1)` of the left visible and left thermal cameras,
with the IMU samples between the two frames, the ground-truth relative body pose, and the
per-frame labels of `synthetic.frame_labels` (optical flow, Canny edges, GFTT keypoints).

Conventions (the contract of thesis chapters 4-5, DESIGN.md §11):
- images are channel-first float32 in [0, 1] at the visible `resolution` (width, height); the
  thermal camera renders at its own, smaller resolution (`synthetic.rig` scales it with the
  visible one), is AGC-normalised to 8 bits (`msjax.vision.thermal.normalize`, percentiles
  1-99) and resized to the visible size (bilinear);
- pose targets are `[t (m), so3.log(R) (rad)]` of `T_{b_k b_{k+1}} = T_wb_k^{-1} T_wb_{k+1}`,
  with the ground truth taken at the frame times by `msjax.vio.pipeline.prepare` (the same
  body poses the classical pipeline evaluates against);
- the IMU window of pair k is the samples with `t_k <= t < t_{k+1}` (IMU rows
  `imu_index[k] : imu_index[k+1]`), `[gyro (rad/s), accel (m/s^2)]`; every window has the same
  length m (frames lie on IMU samples; 20 fps and 200 Hz give m = 10);
- thermal labels live at the thermal resolution and are brought to the visible size: flow by
  bilinear interpolation with `(du, dv)` scaled by the width and height ratios, valid only where
  all four interpolated samples are valid; edges by nearest-neighbour resizing (a thermal edge
  becomes as wide as one thermal pixel); keypoints by mapping their sub-pixel coordinates
  (pixel centres aligned) and rounding.

Cache: each sequence's frames and labels go to one uncompressed `.npz` under
`synthetic.cache_root()/nets/`, keyed by the sequence arguments, `synthetic.CODE_VERSION` and
this module's `FORMAT_VERSION`, built with float64 enabled (so independent of the caller's
`jax_enable_x64`); a warm `pairs` call reads the files without building the world.
`stride` only selects pairs, so it does not enter the key. Entries are written atomically;
a corrupt one (truncated, garbage, unreadable) is reported once as a
`msjax.files.CacheWarning`, deleted and rebuilt.

Public names: `Pairs`, `pairs`, `split`, `batches`, `downsample`, `random_pairs`, `tno_pairs`,
`FORMAT_VERSION`.
"""

import hashlib
import json
import os
import pathlib
from collections.abc import Iterator, Sequence
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from msjax import files
from msjax.data import synthetic
from msjax.geometry import se3, so3
from msjax.nets.pairs import Pairs
from msjax.vision import thermal as thermal_norm

FORMAT_VERSION = "1"  # bump when the cached arrays change meaning (cache key)
_VISIBLE, _THERMAL = "visible_left", "thermal_left"


# --------------------------------------------------------------------------- one sequence


def _resize(image: np.ndarray, wh: tuple[int, int], interpolation: int) -> np.ndarray:
    if image.shape[1] == wh[0] and image.shape[0] == wh[1]:
        return image
    return cv2.resize(image, wh, interpolation=interpolation)


def _thermal_labels(lab: synthetic.FrameLabels, wh: tuple[int, int]):
    """Flow, valid, edges and keypoint map of a thermal label brought to size wh."""
    w, h = wh
    th, tw = lab.flow_valid.shape
    sx, sy = w / tw, h / th
    flow = _resize(lab.flow, wh, cv2.INTER_LINEAR) * np.array([sx, sy], np.float32)
    # Bilinear weights are exactly 1 only where every contributing sample is valid; 1 - 1e-6
    # accepts the float32 rounding of a sum of four weights.
    valid = _resize(lab.flow_valid.astype(np.float32), wh, cv2.INTER_LINEAR) > 1.0 - 1e-6
    edges = _resize(lab.edges.astype(np.uint8), wh, cv2.INTER_NEAREST) > 0
    kmap = np.zeros((h, w), bool)
    if lab.keypoints.shape[0]:
        # Pixel centres aligned: u' + 0.5 = (u + 0.5) * sx.
        uv = (lab.keypoints + 0.5) * np.array([sx, sy], np.float32) - 0.5
        ij = np.clip(np.round(uv).astype(int), 0, [w - 1, h - 1])
        kmap[ij[:, 1], ij[:, 0]] = True
    return flow, valid, edges, kmap


def _build(name: str, seed: int, duration: float, resolution: tuple[int, int],
           cache: bool) -> dict[str, np.ndarray]:  # fmt: skip
    """Frames (N) and pair labels (N - 1) of one synthetic sequence, as numpy arrays."""
    from msjax.vio import pipeline  # the vio layer is heavy; only the cold path needs it

    seq = synthetic.sequence(name, seed=seed, duration=duration, resolution=resolution,
                             cache=cache)  # fmt: skip
    fr = pipeline.prepare(seq, _VISIBLE)
    n = fr.times.shape[0]
    idx = fr.imu_index
    counts = np.diff(idx)
    if np.any(counts != counts[0]):
        raise ValueError(f"{name}: IMU windows between frames differ in length: {set(counts)}")
    m = int(counts[0])
    gyro = np.asarray(seq.imu.gyro, np.float64)  # type: ignore[union-attr]
    accel = np.asarray(seq.imu.accel, np.float64)  # type: ignore[union-attr]
    rows = idx[:-1, None] + np.arange(m)[None, :]
    imu = np.concatenate([gyro[rows], accel[rows]], -1).astype(np.float32)
    if fr.groundtruth is None:
        raise ValueError(f"{name}: the training windows need ground truth")
    body = fr.groundtruth.poses()
    a = se3.Pose(body.rotation[:-1], body.translation[:-1])
    b = se3.Pose(body.rotation[1:], body.translation[1:])
    rel = se3.compose(se3.inverse(a), b)
    pose = np.concatenate([np.asarray(rel.translation), np.asarray(so3.log(rel.rotation))], -1)

    wh = (int(resolution[0]), int(resolution[1]))
    vis_cam, thr_cam = seq.cameras[_VISIBLE], seq.cameras[_THERMAL]
    visible = np.stack([vis_cam.images[k] for k in range(n)])
    thermal = np.stack([
        _resize(thermal_norm.normalize(thr_cam.images[k]), wh, cv2.INTER_LINEAR)
        for k in range(n)
    ])  # fmt: skip
    out: dict[str, list[np.ndarray]] = {k: [] for k in (
        "flow_visible", "flow_valid_visible", "flow_thermal", "flow_valid_thermal",
        "edges_visible", "edges_thermal", "keypoints_visible", "keypoints_thermal")}  # fmt: skip
    for k in range(n - 1):
        lv = synthetic.frame_labels(seq, _VISIBLE, k)
        out["flow_visible"].append(lv.flow)
        out["flow_valid_visible"].append(lv.flow_valid)
        out["edges_visible"].append(lv.edges)
        out["keypoints_visible"].append(lv.keypoint_map)
        flow, valid, edges, kmap = _thermal_labels(synthetic.frame_labels(seq, _THERMAL, k), wh)
        out["flow_thermal"].append(flow)
        out["flow_valid_thermal"].append(valid)
        out["edges_thermal"].append(edges)
        out["keypoints_thermal"].append(kmap)
    arrays = {k: np.stack(v) for k, v in out.items()}
    for f in ("flow_visible", "flow_thermal"):
        arrays[f] = np.moveaxis(arrays[f], -1, 1).astype(np.float32)  # (n, h, w, 2) -> (n, 2, h, w)
    arrays.update(visible=visible.astype(np.uint8), thermal=thermal.astype(np.uint8), imu=imu,
                  pose=pose.astype(np.float32))  # fmt: skip
    return arrays


def _cache_path(name: str, seed: int, duration: float,
                resolution: tuple[int, int]) -> pathlib.Path | None:  # fmt: skip
    root = synthetic.cache_root()
    if root is None:
        return None
    blob = json.dumps([name, seed, duration, list(resolution), synthetic.CODE_VERSION,
                       FORMAT_VERSION])  # fmt: skip
    key = hashlib.sha256(blob.encode()).hexdigest()[:16]
    return root / "nets" / f"pairs-{name}-{key}.npz"


def _load_or_build(name: str, seed: int, duration: float, resolution: tuple[int, int],
                   cache: bool) -> dict[str, np.ndarray]:  # fmt: skip
    path = _cache_path(name, seed, duration, resolution) if cache else None
    if path is not None and path.exists():
        try:
            # allow_pickle=False: a cache file is data, never code (DESIGN §15).
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
            if not arrays:
                raise ValueError("no arrays")
            return arrays
        except Exception as e:  # truncated, garbage, CRC error (zipfile.BadZipFile), ...
            # A corrupt entry is said once, deleted and rebuilt: it never breaks later runs.
            files.warn_corrupt(path, f"{type(e).__name__}: {e}")
            path.unlink(missing_ok=True)
    # The world (trajectory, IMU, poses) is evaluated in float64 whatever the caller's setting,
    # as in the tests and the CLI, so the data and its cache do not depend on jax_enable_x64.
    with jax.enable_x64(True):
        arrays = _build(name, seed, duration, resolution, cache)
    if path is not None:
        payload: dict[str, Any] = arrays
        with files.atomic_path(path) as tmp:  # the temporary name keeps the .npz suffix
            np.savez(tmp, **payload)
    return arrays


def _assemble(a: dict[str, np.ndarray], stride: int) -> Pairs:
    n = a["pose"].shape[0]
    k = np.arange(0, n, stride)
    frames = np.stack([k, k + 1], 1)  # (n_pairs, 2) frame indices of each pair
    scale = np.float32(1.0 / 255.0)
    return Pairs(
        visible=a["visible"][frames].astype(np.float32) * scale,
        thermal=a["thermal"][frames].astype(np.float32) * scale,
        imu=a["imu"][k], pose=a["pose"][k],
        flow_visible=a["flow_visible"][k], flow_valid_visible=a["flow_valid_visible"][k],
        flow_thermal=a["flow_thermal"][k], flow_valid_thermal=a["flow_valid_thermal"][k],
        edges_visible=a["edges_visible"][k], edges_thermal=a["edges_thermal"][k],
        keypoints_visible=a["keypoints_visible"][k], keypoints_thermal=a["keypoints_thermal"][k],
    )  # fmt: skip


# --------------------------------------------------------------------------- public API


def concatenate(parts: Sequence[Pairs]) -> Pairs:
    """The pairs of `parts` one after the other (numpy arrays)."""
    if not parts:
        raise ValueError("concatenate needs at least one Pairs")
    if len(parts) == 1:
        return parts[0]
    return Pairs(*(np.concatenate(xs, 0) for xs in zip(*parts, strict=True)))


def pairs(
    names: Sequence[str],
    *,
    seed: int = 0,
    duration: float = 2.0,
    resolution: tuple[int, int] = (96, 72),
    stride: int = 1,
    cache: bool = True,
) -> Pairs:
    """Every consecutive frame pair of synthetic sequences, with IMU, poses and labels (numpy).

    Args:
        names: synthetic sequence names (`synthetic.GRID`, e.g. "traj1-none-empty"); their
            pairs are concatenated in this order, each in time order.
        seed: world seed of every sequence (`synthetic.sequence`).
        duration: seconds of each sequence (20 fps: `20 duration - 1` pairs).
        resolution: visible (width, height) of the images and labels.
        stride: keep the pairs starting at frames 0, stride, 2 stride, ... (each pair is still
            (k, k+1): the flow labels are to the next frame).
        cache: read / write the assembled arrays under `synthetic.cache_root()/nets`
            (module note) and the rendered frames in the synthetic cache.

    Returns:
        `Pairs` of numpy arrays (float32 / bool), deterministic in the arguments.

    Raises:
        ValueError: an unknown name, no names, a bad stride or resolution (naming it).
    """
    if isinstance(names, str):
        raise ValueError(f"names must be a sequence of names, got the string {names!r}")
    names = list(names)
    if not names:
        raise ValueError("names must name at least one synthetic sequence")
    for name in names:
        synthetic.parse_name(name)
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride}")
    if len(resolution) != 2 or min(resolution) < 8:
        raise ValueError(f"resolution must be (width, height) >= 8, got {resolution}")
    if duration <= 0:
        raise ValueError(f"duration must be positive, got {duration}")
    res = (int(resolution[0]), int(resolution[1]))
    return concatenate([
        _assemble(_load_or_build(n, int(seed), float(duration), res, cache), int(stride))
        for n in names
    ])  # fmt: skip


def split(p: Pairs, fraction: float = 0.8) -> tuple[Pairs, Pairs]:
    """Split pairs by time (no shuffling): the first `fraction` and the rest.

    Args:
        p: pairs in time order (as `pairs` returns them; with several sequences the split
            falls inside the concatenation, so the later sequences end up held out).
        fraction: share of the pairs in the first part, 0 < fraction < 1.

    Returns:
        (first, rest), both non-empty.

    Raises:
        ValueError: fraction outside (0, 1), or a part that would be empty.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    n = p.num_pairs
    cut = int(round(fraction * n))
    if cut < 1 or cut > n - 1:
        raise ValueError(f"fraction {fraction} of {n} pairs leaves an empty part")
    fields: tuple[Any, ...] = tuple(p)
    return Pairs(*(x[:cut] for x in fields)), Pairs(*(x[cut:] for x in fields))


def batches(p: Pairs, batch_size: int, *, key: PRNGKeyArray) -> Iterator[Pairs]:
    """Shuffled mini-batches, epoch after epoch, forever (the last incomplete batch dropped).

    Args:
        p: the data set (numpy or JAX arrays).
        batch_size: pairs per batch, 1 <= batch_size <= p.num_pairs; every batch has it, so a
            jitted step compiles once.
        key: epoch e is shuffled by `jax.random.permutation(fold_in(key, e), n)`.

    Yields:
        `Pairs` of the same array types as `p`, leading dimension batch_size.
    """
    n = p.num_pairs
    if int(batch_size) != batch_size or not 1 <= batch_size <= n:
        raise ValueError(f"batch_size must be an integer in [1, {n}], got {batch_size}")
    fields: tuple[Any, ...] = tuple(p)
    epoch = 0
    while True:
        perm = np.asarray(jax.random.permutation(jax.random.fold_in(key, epoch), n))
        for start in range(0, n - batch_size + 1, batch_size):
            sel = perm[start : start + batch_size]
            yield Pairs(*(x[sel] for x in fields))
        epoch += 1


def downsample(p: Pairs, factor: int) -> Pairs:
    """Pairs at 1/factor of the resolution, by factor x factor blocks (numpy).

    Images average their blocks; flows average theirs and divide by `factor` (pixels of the
    smaller image); a flow is valid where its whole block is; an edge or keypoint label is set
    where any pixel of its block is. IMU and poses are unchanged. Cheaper than rendering the
    world again at the small size (and exact for the images of a box-filter camera).

    Args:
        p: pairs whose height and width are multiples of `factor`.
        factor: integer >= 1.
    """
    h, w = np.shape(p.visible)[-2:]
    if int(factor) != factor or factor < 1 or h % factor or w % factor:
        raise ValueError(f"factor must be a positive integer dividing {w}x{h}, got {factor}")
    f = int(factor)

    def blocks(x):
        x = np.asarray(x)
        return x.reshape(*x.shape[:-2], h // f, f, w // f, f)

    def mean(x):
        return blocks(x).mean(axis=(-3, -1), dtype=np.float32)

    return Pairs(
        visible=mean(p.visible), thermal=mean(p.thermal),
        imu=np.asarray(p.imu), pose=np.asarray(p.pose),
        flow_visible=mean(p.flow_visible) / np.float32(f),
        flow_valid_visible=blocks(p.flow_valid_visible).all(axis=(-3, -1)),
        flow_thermal=mean(p.flow_thermal) / np.float32(f),
        flow_valid_thermal=blocks(p.flow_valid_thermal).all(axis=(-3, -1)),
        edges_visible=blocks(p.edges_visible).any(axis=(-3, -1)),
        edges_thermal=blocks(p.edges_thermal).any(axis=(-3, -1)),
        keypoints_visible=blocks(p.keypoints_visible).any(axis=(-3, -1)),
        keypoints_thermal=blocks(p.keypoints_thermal).any(axis=(-3, -1)),
    )  # fmt: skip


def random_pairs(n: int, *, key: PRNGKeyArray, resolution: tuple[int, int] = (96, 72),
                 m: int = 10) -> Pairs:  # fmt: skip
    """Random `Pairs` of the right shapes and dtypes (numpy arrays), for shape-only tests.

    Images uniform in [0, 1], flows N(0, 1) px, IMU N(0, 1), poses N(0, 0.1), masks Bernoulli
    (valid 0.9, edges and keypoints 0.1). Drawn by numpy from the key's bits: a dozen JAX
    random ops would cost seconds of compilation for test data.

    Args:
        n: number of pairs; key: PRNG key (deterministic in it); resolution: (width, height);
        m: IMU samples per pair.
    """
    if n < 1 or m < 1:
        raise ValueError(f"n and m must be positive, got n={n}, m={m}")
    w, h = int(resolution[0]), int(resolution[1])
    bits = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    rng = np.random.default_rng(np.asarray(bits, np.uint32).ravel().tolist())
    f32 = np.float32

    def img():
        return rng.uniform(0.0, 1.0, (n, 2, h, w)).astype(f32)

    def flow():
        return rng.normal(0.0, 1.0, (n, 2, h, w)).astype(f32)

    def mask(p):
        return rng.uniform(0.0, 1.0, (n, h, w)) < p

    return Pairs(
        visible=img(), thermal=img(),
        imu=rng.normal(0.0, 1.0, (n, m, 6)).astype(f32),
        pose=rng.normal(0.0, 0.1, (n, 6)).astype(f32),
        flow_visible=flow(), flow_valid_visible=mask(0.9),
        flow_thermal=flow(), flow_valid_thermal=mask(0.9),
        edges_visible=mask(0.1), edges_thermal=mask(0.1),
        keypoints_visible=mask(0.1), keypoints_thermal=mask(0.1),
    )  # fmt: skip


def tno_pairs(
    root: str | os.PathLike,
    *,
    resolution: tuple[int, int] = (128, 96),
) -> tuple[np.ndarray, np.ndarray]:
    """Registered visible and LWIR images of a TNO folder, resized, float32 in [0, 1].

    Args:
        root: a TNO sequence folder (`msjax.data.tno.read_pairs`: `visual/`, `thermal/`).
        resolution: output (width, height); area interpolation when shrinking.

    Returns:
        (visible, lwir), each (n, h, w) float32 in [0, 1]. 8-bit images are divided by 255 as
        stored (they are display images already); 16-bit thermal is AGC-normalised first
        (`msjax.vision.thermal.normalize`); colour images are converted to grey.
    """
    from msjax.data import tno

    seq = tno.read_pairs(root)
    wh = (int(resolution[0]), int(resolution[1]))
    if min(wh) < 8:
        raise ValueError(f"resolution must be (width, height) >= 8, got {resolution}")

    def prep(im: np.ndarray) -> np.ndarray:
        if im.ndim == 3:
            im = cv2.cvtColor(im, cv2.COLOR_BGR2GRAY if im.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        if im.dtype != np.uint8:
            im = thermal_norm.normalize(im)
        return _resize(im, wh, cv2.INTER_AREA).astype(np.float32) / np.float32(255.0)

    vis = np.stack([prep(im) for im in seq.cameras["visible"].images])
    lwir = np.stack([prep(im) for im in seq.cameras["thermal"].images])
    return vis, lwir
