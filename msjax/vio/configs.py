"""Camera configurations (DESIGN.md §7) as objects: what a configuration needs and how it measures.

A `CameraConfig` owns the stereo pairs it needs of a sequence, the pair whose left camera's
timestamps are its frames (its reference camera), the `vision.Frontend` mode that makes its
correspondences, and the modality whose VO noise scale applies (`msjax.vio.params`). A
composition (`union`) has no front-end of its own: its `parts` each give one measurement slot of
the same frame interval to the EKF. The names exist only at the edges (the command line, the
JSON keys); `get` turns a name into its configuration.

- `VISIBLE`, `THERMAL`: one band's stereo pair.
- `MULTISPECTRAL`: the cross-modal pair (visible left + thermal left).
- `FOURWAY`: the visible pair's points kept where the thermal pair confirms them.
- `UNION = union(VISIBLE, THERMAL)`: both bands' VO, two EKF slots.
"""

import dataclasses
from typing import Any

from msjax.errors import InputError


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """One camera configuration.

    Attributes:
        name: its name (the command line's `--config`, the JSON key).
        pairs: the stereo pairs of `Sequence.stereo_pairs` it needs.
        reference_pair: the pair whose left camera's timestamps are the frames.
        frontend: the `vision.Frontend` mode that makes its correspondences (None for a
            composition).
        parts: a composition's configurations, one EKF measurement slot each (empty otherwise).
    """

    name: str
    pairs: tuple[str, ...]
    reference_pair: str
    frontend: str | None = None
    parts: tuple["CameraConfig", ...] = ()

    def __post_init__(self) -> None:
        if self.reference_pair not in self.pairs:
            raise ValueError(f"{self.name}: reference pair {self.reference_pair!r} not in pairs")
        if (self.frontend is None) == (not self.parts):
            raise ValueError(f"{self.name}: exactly one of a front-end and parts")

    @property
    def slots(self) -> tuple["CameraConfig", ...]:
        """The configurations whose VO feeds one EKF slot each (itself, or its parts)."""
        return self.parts or (self,)

    @property
    def modality(self) -> str:
        """The VO noise modality of a measuring configuration (`VioParams.vo_scale`)."""
        if self.parts:
            raise ValueError(f"{self.name} is a composition: each of its parts has a modality")
        return self.name

    def available(self, seq: Any) -> bool:
        """Whether `seq` has the stereo pairs this configuration needs."""
        return set(self.pairs) <= set(seq.stereo_pairs)

    def reference_camera(self, seq: Any) -> str:
        """The reference (left) camera of this configuration in `seq`: its timestamps are the
        frames.

        Raises:
            ValueError: `seq` has no such stereo pair.
        """
        pair = self.reference_pair
        if pair not in seq.stereo_pairs:
            have = sorted(seq.stereo_pairs)
            raise ValueError(f"sequence {seq.name!r} has no {pair!r} stereo pair (has {have})")
        return seq.stereo_pairs[pair][0]


def union(*parts: CameraConfig, name: str = "union") -> CameraConfig:
    """The composition of measuring configurations: each part's VO is one EKF slot of the same
    frame interval (each gated on its own); the frames are the first part's."""
    if len(parts) < 2 or any(p.parts for p in parts):
        raise ValueError("union needs two or more measuring (non-composite) configurations")
    pairs = tuple(dict.fromkeys(pair for p in parts for pair in p.pairs))
    return CameraConfig(name, pairs, parts[0].reference_pair, parts=tuple(parts))


VISIBLE = CameraConfig("visible", ("visible",), "visible", frontend="visible")
THERMAL = CameraConfig("thermal", ("thermal",), "thermal", frontend="thermal")
MULTISPECTRAL = CameraConfig(
    "multispectral", ("multispectral",), "multispectral", frontend="multispectral"
)
FOURWAY = CameraConfig("fourway", ("visible", "thermal"), "visible", frontend="fourway")
UNION = union(VISIBLE, THERMAL)

CONFIGS: dict[str, CameraConfig] = {c.name: c for c in (VISIBLE, THERMAL, MULTISPECTRAL, FOURWAY,
                                                        UNION)}  # fmt: skip
"""The thesis's configurations by name, in the order of every table."""

MODALITIES = tuple(name for name, c in CONFIGS.items() if not c.parts)
"""The measuring configurations, each with its own VO noise scale."""


def get(config: "str | CameraConfig") -> CameraConfig:
    """The configuration of a name (or the configuration itself).

    Raises:
        InputError: an unknown name, listing the valid ones.
    """
    if isinstance(config, CameraConfig):
        return config
    if config not in CONFIGS:
        raise InputError(f"unknown configuration {config!r}; valid: {', '.join(CONFIGS)}")
    return CONFIGS[config]


def available(seq: Any) -> tuple[CameraConfig, ...]:
    """The configurations a sequence's cameras support (e.g. only `VISIBLE` for EuRoC)."""
    return tuple(c for c in CONFIGS.values() if c.available(seq))


__all__ = [
    "CONFIGS", "FOURWAY", "MODALITIES", "MULTISPECTRAL", "THERMAL", "UNION", "VISIBLE",
    "CameraConfig", "available", "get", "union",
]  # fmt: skip
