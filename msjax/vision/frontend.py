"""The per-configuration stereo VO front-end: `Frontend`, its `CONFIGS`, `FrontendStatus` and
`FrontendOutput`, and the rectified pairs it caches per frame.

What each configuration outputs is described in the module note of `msjax.vision.multispectral`,
which re-exports these names; "module note" below means that one.
"""

import dataclasses
from collections.abc import Mapping
from typing import Any, NamedTuple

import cv2
import numpy as np

from msjax.data.calibration import Frame, RigCalibration
from msjax.errors import check_fields
from msjax.geometry import se3
from msjax.status import Code, Status
from msjax.vision import features as ft
from msjax.vision import stereo, thermal, tracking
from msjax.vision.cross_modal import link_fourway

CONFIGS = ("visible", "thermal", "multispectral", "fourway")


class FrontendStatus(Status):
    """Outcome of one front-end frame pair; anything but ok comes with an all-False mask."""

    ok = Code(0, "")
    no_features = Code(1, "No corner was detected in the reference (left) image at k.")
    no_stereo_matches = Code(2, "No stereo match was triangulated at k.")
    tracking_failed = Code(3, "No triangulated point was tracked into frame k+1.")
    blank_image = Code(4, "An image at k or k+1 is blank (saturated, dropped or uniform).")
    no_cross_modal_matches = Code(5, "No point was linked across the visible and thermal pairs.")


@dataclasses.dataclass(frozen=True)
class FrontendOptions:
    """The options of a `Frontend`, validated (frozen, hashable).

    Attributes:
        capacity: N, corners per image and rows of the output.
        grid, quality, min_distance: `features.detect` options.
        thermal_quality: GFTT quality level for thermal images. Weak thermal corners sit
            on sensor noise and fixed pattern, which track as static points and bias the
            motion. Thermal EKF ATE (m, 4 s) on traj1/2/3-none-empty and
            traj1-thermal-objects: 0.013 / 0.153 / 0.067 / 0.035 at 0.001 without
            destriping, 0.011 / 0.009 / 0.015 / 0.027 at 0.02 with it.
        band, ratio: `stereo.match` options.
        window, levels, fb_threshold: `tracking.track` options.
        min_depth, max_depth: `stereo.triangulate` limits, metres.
        thermal_method: `thermal.normalize` method.
        link_radius: `link_fourway`'s disparity search radius, pixels.
        ncc_window, ncc_score: `stereo.match_ncc` window and least |NCC| of cross-modal
            matches ("multispectral" pair and the "fourway" link).
        destripe: remove column fixed-pattern noise from thermal images before
            normalising them (`thermal.destripe`).
        stereo_matcher: how a same-band pair is matched: "descriptor" (the thesis's:
            corners detected in both images, 128-d descriptors matched in the epipolar
            band, then refined by KLT) or "ncc" (each left corner correlated along its row
            of the right image, `stereo.match_ncc` with `stereo_window` and `ncc_score`).
            On the real KITTI clip the descriptor matcher pairs a third of the left
            corners (corners detected independently in two real images rarely coincide)
            and its KLT refinement underestimates small disparities by ~1 % (a 21- or
            11-pixel window straddles depth edges); "ncc" pairs about half, within 0.3 %
            of StereoSGBM's disparity (README, "Real images").
        stereo_window: odd window width of the "ncc" stereo matcher, pixels.
        track_right: also track the right image's points into frame k+1 for stereo BA
            (`pixels_right`); False: `mask_right` is all False and BA uses the left
            pixels at k+1 only (the depth then comes from frame k's stereo alone, whose
            uncertainty `stereo_vo.estimate_motion(disparity_sigma=...)` can weigh).
    """

    capacity: int = 300
    grid: tuple[int, int] | list[int] = (8, 6)  # stored as a tuple
    quality: float = 0.01
    thermal_quality: float = 0.02
    min_distance: float = 8.0
    band: float = 1.5
    ratio: float = 0.8
    window: int = 21
    levels: int = 3
    fb_threshold: float = 1.0
    min_depth: float = 0.1
    max_depth: float = 50.0
    thermal_method: str = "agc"
    link_radius: float = 4.0
    ncc_window: int = 15
    ncc_score: float = 0.7
    destripe: bool = True
    stereo_matcher: str = "descriptor"
    stereo_window: int = 7
    track_right: bool = True

    def __post_init__(self) -> None:
        # The normalisations `Frontend` applied to its keyword arguments.
        for name, kind in (("capacity", int), ("ncc_window", int), ("stereo_window", int),
                           ("ncc_score", float), ("destripe", bool), ("track_right", bool)):
            object.__setattr__(self, name, kind(getattr(self, name)))
        object.__setattr__(self, "grid", tuple(self.grid))
        if self.capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {self.capacity}")
        if self.stereo_matcher not in ("descriptor", "ncc"):
            raise ValueError(
                f"stereo_matcher must be 'descriptor' or 'ncc', got {self.stereo_matcher!r}"
            )
        if self.thermal_method not in ("agc", "clahe"):
            raise ValueError(
                f"thermal_method must be 'agc' or 'clahe', got {self.thermal_method!r}"
            )
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError(
                f"need 0 < min_depth < max_depth, got {self.min_depth} and {self.max_depth}"
            )

    @classmethod
    def of(cls, options: "FrontendOptions | Mapping[str, Any] | None") -> "FrontendOptions":
        """`options` itself, the defaults for None, or the options of a mapping of fields."""
        if options is None:
            return cls()
        if isinstance(options, FrontendOptions):
            return options
        check_fields(cls, options, "front-end option")
        return cls(**options)

    def replace(self, **changes: Any) -> "FrontendOptions":
        """A copy with `changes` (validated; unknown names raise `ValueError`)."""
        check_fields(type(self), changes, "front-end option")
        return dataclasses.replace(self, **changes)


class FrontendOutput(NamedTuple):
    """3D-2D correspondences of one frame pair (k, k+1), padded to capacity N.

    Attributes:
        points: (N, 3) float64, metres, in the rectified reference (left) camera at k.
        pixels: (N, 2) float64, the same points in the rectified reference camera at k+1.
        pixels_right: (N, 2) float64, in the rectified right camera at k+1 (stereo BA).
        mask: (N,) bool: points and pixels valid.
        mask_right: (N,) bool: pixels_right valid too (implies mask).
        status: a `FrontendStatus` code (int).
        counts: features, stereo_matches, triangulated, tracked, tracked_right, valid (and
            cross_modal for "fourway").
    """

    points: np.ndarray
    pixels: np.ndarray
    pixels_right: np.ndarray
    mask: np.ndarray
    mask_right: np.ndarray
    status: int
    counts: dict[str, int]


def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return img


class _Pair:
    """One rectified stereo pair of the front-end and its per-frame cache (by `Frame.index`)."""

    def __init__(self, rig: RigCalibration, left: str, right: str, polarity: bool, options,
                 pool=None):
        self.left_name, self.right_name = left, right
        self.pool = pool  # a thread for the right image's corners (Frontend(threads=2))
        self.left_calib, self.right_calib = rig.cameras[left], rig.cameras[right]
        self.rect = stereo.Rectifier(self.left_calib, self.right_calib)
        self.polarity = polarity
        self.opt = options
        self.cache: dict[int, dict] = {}

    def _image(self, image: np.ndarray, thermal_camera: bool, side: int) -> tuple[np.ndarray, bool]:
        img = _gray(image)
        if thermal_camera or img.dtype != np.uint8:
            if self.opt["destripe"]:
                img = thermal.destripe(img)
            img = thermal.normalize(img, method=self.opt["thermal_method"])
        blank = thermal.is_blank(img)
        rect = self.rect.rectify_left(img) if side == 0 else self.rect.rectify_right(img)
        return rect, blank

    def frame(self, frame: Frame, *, features: bool) -> dict:
        k = int(frame.index)
        f = self.cache.get(k)
        if f is None:
            left, blank_l = self._image(
                frame.images[self.left_name], self.left_calib.modality == "thermal", 0
            )
            right, blank_r = self._image(
                frame.images[self.right_name], self.right_calib.modality == "thermal", 1
            )
            f = {"left": left, "right": right, "blank": blank_l or blank_r}
            self.cache[k] = f
            for old in [i for i in self.cache if i < k - 1 or i > k + 1]:
                del self.cache[old]
        if features and "matches" not in f:
            self._stereo(f)
        return f

    def _stereo(self, f: dict) -> None:
        o = self.opt
        n = o["capacity"]
        if f["blank"]:
            empty = ft.Features(np.zeros((n, 2)), np.zeros((n, 128), np.float32), np.zeros(n, bool))
            fl, fr = empty, None
        else:
            region_l = None if self.rect.identity else self.rect.valid_left
            region_r = None if self.rect.identity else self.rect.valid_right
            q_l, q_r = (o["thermal_quality"] if s.modality == "thermal" else o["quality"]
                        for s in (self.left_calib, self.right_calib))  # fmt: skip
            kw = dict(grid=o["grid"], min_distance=o["min_distance"],
                      polarity_invariant=self.polarity)  # fmt: skip
            # Twice the corners on the right: corners are detected independently in the two
            # images, and a denser right set more often holds the left corner's partner (on
            # the synthetic visible pairs 2x raises the correct matches by a quarter).
            want_right = not self.polarity and o["stereo_matcher"] == "descriptor"
            kw_r = dict(capacity=2 * n, quality=q_r, region=region_r, **kw)
            pending = (self.pool.submit(ft.extract, f["right"], **kw_r)
                       if want_right and self.pool is not None else None)  # fmt: skip
            fl = ft.extract(f["left"], capacity=n, quality=q_l, region=region_l, **kw)
            fr = None
            if want_right:
                fr = pending.result() if pending is not None else ft.extract(f["right"], **kw_r)
        fx, base = float(np.asarray(self.rect.camera.fx)), self.rect.baseline
        if self.polarity:
            # Cross-modal: correlate along the row instead of matching right corners (module
            # note of `stereo`), over the disparities of the depth limits.
            m, _ = stereo.match_ncc(
                f["left"], f["right"], fl.points, fl.mask, window=o["ncc_window"],
                min_disparity=fx * base / o["max_depth"], max_disparity=fx * base / o["min_depth"],
                min_score=o["ncc_score"], absolute=True,
            )  # fmt: skip
        elif o["stereo_matcher"] == "ncc" and not f["blank"]:
            # Row correlation of each left corner (no right corners): every textured corner
            # gets a candidate, with a parabolic sub-pixel disparity.
            m, _ = stereo.match_ncc(
                f["left"], f["right"], fl.points, fl.mask, window=o["stereo_window"],
                min_disparity=fx * base / o["max_depth"], max_disparity=fx * base / o["min_depth"],
                min_score=o["ncc_score"],
            )  # fmt: skip
        elif fr is None:
            m = stereo.StereoMatches(np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n, bool))
        else:
            m = stereo.match(fl, fr, band=o["band"], ratio=o["ratio"])
            m = stereo.refine(f["left"], f["right"], m, band=o["band"])
        pts, ok = stereo.triangulate(
            m, self.rect.camera, self.rect.baseline, min_depth=o["min_depth"],
            max_depth=o["max_depth"],
        )  # fmt: skip
        f.update(features=fl, matches=m, points=pts, points_mask=ok)


class Frontend:
    """Stereo VO front-end of one camera configuration on a calibrated rig (module note).

    Attributes:
        config: one of `CONFIGS`.
        camera: the rectified reference camera (`PinholeCamera` of floats).
        baseline: metres, of the reference pair.
        body_from_camera: `T_bc` of the rectified reference camera.
        capacity: N.
        cameras: the names of the cameras whose images `process` reads from each `Frame`.
    """

    def __init__(
        self,
        rig: RigCalibration,
        config: str,
        options: "FrontendOptions | None" = None,
        *,
        threads: int = 1,
        **overrides: Any,
    ):
        """Build rectification maps and options.

        Args:
            rig: the cameras' calibration (`Sequence.rig`), with the stereo pairs the
                configuration needs ("visible", "thermal",
                "multispectral"; "fourway" needs "visible" and "thermal").
            config: one of `CONFIGS` (the front-end mode of a `msjax.vio.configs` entry).
            options: the `FrontendOptions` (None: the defaults).
            threads: 2 extracts the right image's corners on a second thread while the left
                image's are extracted (OpenCV and numpy release the GIL: the visible front-end
                at 640x480 on 2 cores took 26.9 ms at p50 against 48.0 with one thread,
                `benchmarks/online.py`), for latency (`vio.Estimator`); the output is the same.
                1 (default) where frames already run in parallel
                (`vio.vo_runner.frontend_outputs`).
            **overrides: fields of `FrontendOptions` replacing those of `options`
                (`Frontend(seq, "visible", capacity=500)`).
        """
        if not isinstance(rig, RigCalibration):
            raise ValueError(
                f"rig must be a msjax.data.RigCalibration (Sequence.rig), got {type(rig).__name__}"
            )
        if config not in CONFIGS:
            raise ValueError(f"config must be one of {CONFIGS}, got {config!r}")
        needs = {
            "visible": ("visible",), "thermal": ("thermal",),
            "multispectral": ("multispectral",), "fourway": ("visible", "thermal"),
        }[config]  # fmt: skip
        for pair in needs:
            if pair not in rig.stereo_pairs:
                raise ValueError(
                    f"config {config!r} needs stereo pair {pair!r}; the rig "
                    f"has {sorted(rig.stereo_pairs)}"
                )
        opts = FrontendOptions.of(options)
        if overrides:
            opts = opts.replace(**overrides)
        self.options = opts
        self.config = config
        self.capacity = opts.capacity
        self.rig = rig
        self._opt: dict[str, Any] = dataclasses.asdict(opts)
        self._link: dict[str, Any] = dict(
            link_radius=opts.link_radius, window=opts.ncc_window, min_score=opts.ncc_score
        )
        main = "visible" if config == "fourway" else config
        left, right = rig.stereo_pairs[main]
        if threads not in (1, 2):
            raise ValueError(f"threads must be 1 or 2, got {threads}")
        pool = None
        if threads == 2:
            from concurrent.futures import ThreadPoolExecutor

            pool = ThreadPoolExecutor(1, thread_name_prefix="msjax-frontend")
        self._main = _Pair(rig, left, right, config == "multispectral", self._opt, pool)
        self._thermal: _Pair | None = None
        self._cross: _Pair | None = None
        if config == "fourway":
            tl, tr = rig.stereo_pairs["thermal"]
            self._thermal = _Pair(rig, tl, tr, False, self._opt, pool)
            self._cross = _Pair(rig, left, tl, True, self._opt)
            rv, rt, rc = self._main.rect, self._thermal.rect, self._cross.rect
            # All three rectifications rotate the original cameras about their centres.
            r_cv = rc.rect_from_left @ rv.rect_from_left.T
            r_tc = rt.rect_from_left @ rc.rect_from_right.T
            # rectified thermal-left from rectified visible-left, through the body frame.
            bv, bt = rv.body_from_rectified_left, rt.body_from_rectified_left
            r_bv, t_bv = np.asarray(bv.rotation), np.asarray(bv.translation)
            r_bt, t_bt = np.asarray(bt.rotation), np.asarray(bt.translation)
            t_from_v = se3.Pose(r_bt.T @ r_bv, r_bt.T @ (t_bv - t_bt))
            self._rigs = ((r_cv, rc.camera, rc.baseline),
                          (t_from_v, r_tc, rt.camera, rt.baseline))  # fmt: skip
        self.camera = self._main.rect.camera
        self.baseline = self._main.rect.baseline
        self.body_from_camera = self._main.rect.body_from_rectified_left
        pairs = [p for p in (self._main, self._thermal) if p is not None]
        self.cameras = tuple(n for p in pairs for n in (p.left_name, p.right_name))

    def _empty(self, status: Code, counts: dict[str, int]) -> FrontendOutput:
        n = self.capacity
        z2, z3, f = np.zeros((n, 2)), np.zeros((n, 3)), np.zeros(n, bool)
        return FrontendOutput(z3, z2, z2.copy(), f, f.copy(), int(status), counts)

    @staticmethod
    def _check_frame(frame: Frame, names) -> None:
        if not isinstance(frame, Frame):
            raise ValueError(f"frames must be msjax.data.Frame, got {type(frame).__name__}")
        missing = [n for n in names if n not in frame.images]
        if missing:
            raise ValueError(f"frame {frame.index} has no image of camera(s) {missing}")

    def rectified(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        """The reference pair's left and right images of `frame` as the front-end works on
        them: grey, thermal destriped and normalised to uint8, rectified (the pixels of
        `FrontendOutput` are in these images)."""
        self._check_frame(frame, (self._main.left_name, self._main.right_name))
        f = self._main.frame(frame, features=False)
        return f["left"], f["right"]

    def process(self, first: Frame, second: Frame) -> FrontendOutput:
        """Correspondences from frame `first` to frame `second` (`FrontendOutput`; never
        raises on content).

        Each `Frame` holds the images of `cameras` (more are ignored). The work on `second`
        (normalised, rectified images) is kept by its index and reused when the next call's
        `first` has that index, so a stream is processed as `process(f[k], f[k + 1])` for
        k = 0, 1, ...
        """
        for frame in (first, second):
            self._check_frame(frame, self.cameras)
        if int(first.index) == int(second.index):
            raise ValueError(f"the two frames have the same index {first.index}")
        o = self._opt
        f0 = self._main.frame(first, features=True)
        f1 = self._main.frame(second, features=False)
        counts = {"features": f0["features"].num_valid, "stereo_matches": f0["matches"].num_valid,
                  "triangulated": int(np.count_nonzero(f0["points_mask"]))}  # fmt: skip
        if f0["blank"] or f1["blank"]:
            return self._empty(FrontendStatus.blank_image, counts)
        if counts["features"] == 0:
            return self._empty(FrontendStatus.no_features, counts)
        if counts["triangulated"] == 0:
            return self._empty(FrontendStatus.no_stereo_matches, counts)
        keep = f0["points_mask"].copy()
        if self._thermal is not None and self._cross is not None:
            t0 = self._thermal.frame(first, features=False)
            t1 = self._thermal.frame(second, features=False)
            if t0["blank"] or t1["blank"]:
                return self._empty(FrontendStatus.blank_image, counts)
            c0 = self._cross.frame(first, features=False)
            links = link_fourway(
                f0["points"], keep, (c0["left"], c0["right"]), self._rigs[0],
                (t0["left"], t0["right"]), self._rigs[1], **self._link,
            )  # fmt: skip
            keep &= links.mask
            counts["cross_modal"] = int(np.count_nonzero(keep))
            if counts["cross_modal"] == 0:
                return self._empty(FrontendStatus.no_cross_modal_matches, counts)
        m = f0["matches"]
        pix, ok = tracking.track(
            f0["left"], f1["left"], m.left, keep, window=o["window"],
            levels=o["levels"], fb_threshold=o["fb_threshold"],
        )  # fmt: skip
        counts["tracked"] = int(np.count_nonzero(ok))
        if counts["tracked"] == 0:
            return self._empty(FrontendStatus.tracking_failed, counts)
        if o["track_right"]:
            pix_r, ok_r = tracking.track(
                f0["right"], f1["right"], m.right, ok, window=o["window"],
                levels=o["levels"], fb_threshold=o["fb_threshold"],
            )  # fmt: skip
            # The right track must stay on the epipolar line of the left track, in front.
            ok_r &= np.abs(pix_r[:, 1] - pix[:, 1]) < o["band"]
            ok_r &= pix[:, 0] - pix_r[:, 0] > 0.0
        else:
            pix_r, ok_r = np.zeros_like(pix), np.zeros_like(ok)
        counts["tracked_right"] = int(np.count_nonzero(ok_r))
        counts["valid"] = counts["tracked"]
        pts = np.where(ok[:, None], f0["points"], 0.0)
        return FrontendOutput(
            pts, np.where(ok[:, None], pix, 0.0), np.where(ok_r[:, None], pix_r, 0.0),
            ok, ok_r, int(FrontendStatus.ok), counts,
        )  # fmt: skip
