"""Test helpers: an exactly known multispectral scene rendered by image warping (no JAX).

`plane_sequence` builds a `Sequence` with the synthetic rig's four cameras (`synthetic.rig`)
looking at one fronto-parallel textured plane at depth `depth` metres in front of visible_left,
while the rig translates by `step` metres per frame (in the visible_left camera frame). All
cameras share one orientation, so each image is the texture sampled through the exact ray-plane
intersection (`cv2.remap`): ground truth is exact (depth, motion, correspondences), rendering
takes about a millisecond per image. The thermal images show the same texture with inverted
polarity and lower contrast, as 16-bit counts, so cross-modal matching has a true answer.
"""

import dataclasses

import cv2
import numpy as np

from msjax.data import synthetic
from msjax.data.sequence import CameraStream, LazyImages, Sequence
from msjax.geometry.camera import PinholeCamera

TEXTURE_EXTENT = 6.0  # metres: the texture covers [-6, 6] x [-6, 6] on the plane
TEXTURE_PX_PER_M = 200.0


def texture(seed: int = 0) -> np.ndarray:
    """A uint8 texture of random grey blocks (10 cm) with slightly blurred edges: many corners."""
    rng = np.random.default_rng(seed)
    n = int(2 * TEXTURE_EXTENT * TEXTURE_PX_PER_M)
    blocks = rng.integers(20, 236, size=(n // 20, n // 20)).astype(np.uint8)
    tex = cv2.resize(blocks, (n, n), interpolation=cv2.INTER_NEAREST)
    return cv2.GaussianBlur(tex, (0, 0), 1.5)


def centres() -> dict[str, np.ndarray]:
    """Optical centres of the four cameras in the visible_left camera frame, metres."""
    rig = synthetic.rig((640, 480))
    r = np.asarray(rig["visible_left"][3].rotation, np.float64)
    t0 = np.asarray(rig["visible_left"][3].translation, np.float64)
    return {n: r.T @ (np.asarray(c[3].translation, np.float64) - t0) for n, c in rig.items()}


def render(tex, camera: PinholeCamera, size, centre, depth: float) -> np.ndarray:
    """Image of the plane Z = depth (visible_left frame) from a camera at `centre` (uint8)."""
    w, h = size
    fx, fy, cx, cy = (float(v) for v in camera)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    s = depth - centre[2]
    x = centre[0] + s * (u - cx) / fx
    y = centre[1] + s * (v - cy) / fy
    mx = ((x + TEXTURE_EXTENT) * TEXTURE_PX_PER_M).astype(np.float32)
    my = ((y + TEXTURE_EXTENT) * TEXTURE_PX_PER_M).astype(np.float32)
    return cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def to_counts(image8: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Thermal counts of a visible image: inverted polarity, 1/2 contrast, 3-count noise."""
    counts = 8000.0 + 2.0 * (255.0 - image8.astype(np.float64)) + rng.normal(0, 3.0, image8.shape)
    return np.clip(counts, 0, 65535).astype(np.uint16)


def plane_sequence(
    *,
    frames: int = 3,
    depth: float = 3.0,
    step=(0.02, 0.0, 0.03),
    resolution=(640, 480),
    override=None,
    seed: int = 0,
) -> Sequence:
    """The plane scene as a `Sequence` (module note).

    Args:
        frames: number of frames.
        depth: plane depth in front of visible_left at frame 0, metres.
        step: rig translation per frame in the visible_left camera frame, metres.
        resolution: visible (width, height).
        override: optional `f(camera_name, k, image) -> image` to corrupt images.
        seed: texture seed.
    """
    tex = texture(seed)
    rig = synthetic.rig(resolution)
    c = centres()
    cams = {}
    t = np.arange(frames) * 0.05
    for name, (modality, cam, size, t_bc) in rig.items():

        def load(k, name=name, modality=modality, cam=cam, size=size):
            centre = c[name] + k * np.asarray(step, np.float64)
            img = render(tex, cam, size, centre, depth)
            if modality == "thermal":
                img = to_counts(img, np.random.default_rng([seed, k, len(name)]))
            return img if override is None else override(name, k, img)

        cams[name] = CameraStream(name, modality, cam, tuple(size), t_bc, t,
                                  LazyImages(load, frames))  # fmt: skip
    return Sequence(
        "plane", cams, stereo_pairs={
            "visible": ("visible_left", "visible_right"),
            "thermal": ("thermal_left", "thermal_right"),
            "multispectral": ("visible_left", "thermal_left"),
        },
    )  # fmt: skip


def replace_images(sequence: Sequence, camera: str, load) -> Sequence:
    """A copy of `sequence` whose `camera` images are `load(k)`."""
    cams = dict(sequence.cameras)
    s = cams[camera]
    cams[camera] = dataclasses.replace(s, images=LazyImages(load, len(s.images)))
    return dataclasses.replace(sequence, cameras=cams)
