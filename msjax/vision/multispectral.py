"""Cross-modal matching, four-way matching, and the per-configuration stereo VO front-end.

Cross-modal matching: visible and thermal images of the same edge often have inverted contrast
(a dark frame on a bright wall in visible, a warm object on a cool wall in LWIR), and corners
detected independently in the two bands rarely coincide. Two tools serve:
- For a rectified cross-modal pair (the "multispectral" stereo pair, the four-way link):
  `stereo.match_ncc(..., absolute=True)` correlates each visible corner's window along the
  thermal row with the absolute value of the zero-mean NCC, which matches inverted patches. On
  the synthetic rig (traj1-none-empty, frame 3) it keeps 91 of 300 visible corners, 83 of them
  within 1.5 px of the true disparity; the earlier descriptor matching of independently
  detected corners kept 1 (14 % of visible corners had a thermal corner within 2 px).
- For unrectified or registered images (TNO): polarity-invariant gradient histograms
  (orientations modulo pi, `features.describe(..., polarity_invariant=True)`) with a search
  radius and a RANSAC homography (`match_cross_modal`).

Four-way matching (thesis chapter 3; section 4.1 discusses how it skews results): a feature
counts only if it is found in all four images. Each visible stereo point X (triangulated in the
rectified visible-left camera) predicts its disparity in the rectified cross-modal pair and in
the rectified thermal pair; `link_fourway` accepts it when |NCC| finds the visible-left window
in the thermal-left image within `link_radius` pixels of the predicted disparity, and the
thermal-left window then correlates (signed NCC) with the thermal-right image within
`link_radius` of the thermal pair's predicted disparity: three images agree with one depth.

`Frontend(rig, config).process(frame_k, frame_k1)` turns two `msjax.data.Frame`s (the images of
frames k and k+1, by camera name) of a calibrated rig (`msjax.data.RigCalibration`, e.g.
`Sequence.rig`) into 3D-2D correspondences for the VO back-end
(`msjax.vio.stereo_vo.estimate_motion`). What it outputs per configuration (`CONFIGS`):
- "visible" / "thermal": the rectified stereo pair of that modality; 3D points triangulated at
  k in the rectified left camera; their left pixels at k+1 (KLT with forward-backward check);
  their right pixels at k+1 (KLT in the right images, checked against the epipolar band).
  Thermal images are normalised (`thermal.normalize`) before anything else.
- "multispectral": the cross-modal pair (visible_left, thermal_left) rectified to a common
  camera (`stereo.Rectifier`, the Fusiello construction for the synthetic rig), matched by
  `stereo.match_ncc` with |NCC|; the reference camera is the rectified visible_left, the
  "right" camera the rectified thermal_left; tracking as above in each.
- "fourway": the visible pair's output ("visible" above) restricted to the features that are
  also four-way matched: 3D from the visible pair, tracked in visible_left and visible_right;
  the cross-modal and thermal pairs only validate which features are kept.
The reference camera (`camera`, `baseline`, `body_from_camera`) is the rectified left camera of
the visible pair ("visible", "fourway"), of the thermal pair ("thermal") or of the cross-modal
pair ("multispectral").

Public names: `CONFIGS`, `FrontendStatus`, `FrontendOutput`, `CrossModalMatches`,
`match_cross_modal`, `FourWayLinks`, `link_fourway`, `Frontend`.

`CrossModalMatches`, `match_cross_modal`, `FourWayLinks` and `link_fourway` live in
`msjax.vision.cross_modal`, the front-end (`CONFIGS`, `FrontendStatus`, `FrontendOutput`,
`Frontend`) in `msjax.vision.frontend`; this module re-exports them.
"""

from msjax.vision.cross_modal import (
    CrossModalMatches,
    FourWayLinks,
    link_fourway,
    match_cross_modal,
)
from msjax.vision.frontend import (
    CONFIGS,
    Frontend,
    FrontendOptions,
    FrontendOutput,
    FrontendStatus,
)

__all__ = [
    "CONFIGS",
    "CrossModalMatches",
    "FourWayLinks",
    "Frontend",
    "FrontendOptions",
    "FrontendOutput",
    "FrontendStatus",
    "link_fourway",
    "match_cross_modal",
]
