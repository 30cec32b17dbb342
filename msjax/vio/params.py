"""The EKF route's parameters as one pytree, `VioParams`, with defaults per sensor (DESIGN.md §12).

Every number of the filter route that a user tunes is a leaf of one `eqx.Module`, positives as
natural logs (so a gradient step can never make them negative):

- `imu_noise`: the IMU's four noise densities as logs, the `eskf.NoiseParams` that
  `msjax.filters.tuning.fit` fits and returns (so a fit goes straight back in:
  `params.replace(imu_noise=fitted)`);
- `log_initial_sigma`: the six initial error standard deviations (p m, v m/s, θ rad, a_b m/s²,
  w_b rad/s, g m/s², each for its three axes; `-inf` is a state known exactly, e.g. gravity);
- `log_vo_variance_scale`: one factor per VO modality (`MODALITIES`) multiplying the BA
  covariance of that modality's measurements (factor 1: the bundle-adjustment Hessian as the
  measurement covariance, the thesis's model);
- `gate_probability`: the chi-square gate of every VO measurement (6 degrees of freedom), also
  the agreement test of `union`'s two VO motions;
- `vo_noise`: None (the BA covariance as above) or a learned measurement-noise model,
  `msjax.vio.noise.HeteroscedasticNoise`, correcting each pair's covariance from its features.

`make` and `replace` take natural units (`initial_sigma=`, `vo_variance_scale=`) and store the
logs; `initial_sigma()` and `vo_scale(modality)` give them back. `pipeline.run_sequence(seq,
params=...)`, `pipeline.run_filter(..., params=...)` and `msjax run --params FILE` take a
`VioParams`; `save` and `load` write and read it in the checkpoint format of
`msjax.nets.checkpoint` (equinox leaves behind a checked header, no pickle).
`VioParams.default(seq)` (`for_sequence`) builds the defaults from the presets of the sequence's
IMU (`PRESETS`, by `sequence.metadata["source"]`); a sequence from a source without a preset
needs its parameters given (`ValueError` naming what to pass).

    from msjax.vio import params as vp
    p = vp.VioParams.default(seq)                           # the preset of seq's IMU
    p = p.replace(vo_variance_scale=2.0 * p.vo_variance_scale())
    vp.save("my.params", p); p = vp.load("my.params")
    pipeline.run_sequence(seq, params=p)
"""

import dataclasses
import os
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from msjax.filters import eskf, imu
from msjax.vio import configs, noise

MODALITIES = configs.MODALITIES
"""The VO sources with their own noise scale (`union` uses the visible and thermal ones)."""

GATE_PROBABILITY = 0.999
"""The default chi-square gate probability."""

CHECKPOINT_NAME = "vio_params"
"""The `model` key of a parameter file (`msjax.nets.checkpoint`), checked by `load`."""


class Preset(NamedTuple):
    """Defaults of one sensor suite: IMU noise densities and initial standard deviations."""

    noise: imu.ImuNoise
    initial_sigma: tuple[float, float, float, float, float, float]


PRESETS: dict[str, Preset] = {
    # Synthetic: the start is the ground truth; biases are drawn N(0, 0.02) (accelerometer)
    # and N(0, 1e-3) (gyro) (`synthetic.sequence`). The gyro bias prior is that distribution;
    # the accelerometer's is two standard deviations (README, "EKF initial uncertainty").
    "msjax.data.synthetic": Preset(imu.MTI_G_710, (1e-3, 0.05, 1e-3, 0.04, 1e-3, 0.0)),
    # EuRoC: ADIS16448 gyro biases of up to ~0.08 rad/s (V1_02 ground truth).
    "euroc": Preset(imu.ADIS16448, (1e-3, 0.05, 1e-3, 0.1, 0.1, 0.0)),
}
"""Defaults by `sequence.metadata["source"]` (the IMU each source's recordings carry)."""


def _float(x: Any) -> Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


def _concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


class VioParams(eqx.Module):
    """The EKF route's parameters (module note); build with `make` or `VioParams.default`.

    Attributes:
        imu_noise: `eskf.NoiseParams`, log densities (ln m/s²/√Hz, ln rad/s/√Hz,
            ln m/s³/√Hz, ln rad/s²/√Hz).
        log_initial_sigma: (6,) logs of the initial error standard deviations (p, v, θ, a_b,
            w_b, g); `-inf` for an exactly known state.
        log_vo_variance_scale: (4,) logs of the BA-covariance factor per modality of
            `MODALITIES`.
        gate_probability: () chi-square gate probability in (0, 1).
        vo_noise: None or a `noise.HeteroscedasticNoise` applied to every VO covariance
            (after which the modality's scale applies).
    """

    imu_noise: eskf.NoiseParams
    log_initial_sigma: Float[Array, " 6"]
    log_vo_variance_scale: Float[Array, " 4"]
    gate_probability: Float[Array, ""]
    vo_noise: noise.HeteroscedasticNoise | None = None

    def __check_init__(self):
        shapes = {"log_initial_sigma": (6,), "log_vo_variance_scale": (len(MODALITIES),),
                  "gate_probability": ()}  # fmt: skip
        for name, shape in shapes.items():
            got = jnp.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"VioParams.{name} must have shape {shape}, got {got}")
        if any(jnp.shape(x) != () for x in self.imu_noise):
            raise ValueError("VioParams.imu_noise must hold four scalars")
        leaves = (*self.imu_noise, self.log_initial_sigma, self.log_vo_variance_scale,
                  self.gate_probability)  # fmt: skip
        if not all(_concrete(x) for x in leaves):
            return  # traced (inside jit / grad): the values are checked where they are made
        if not all(bool(jnp.all(jnp.isfinite(_float(x)))) for x in self.imu_noise):
            raise ValueError("VioParams.imu_noise: the log densities must be finite")
        sig = np.asarray(self.log_initial_sigma)
        if np.any(np.isnan(sig) | (sig == np.inf)):
            raise ValueError(
                f"VioParams: the initial sigmas must be finite and >= 0, got {np.exp(sig)}"
            )
        scale = np.asarray(self.log_vo_variance_scale)
        if not np.all(np.isfinite(scale)):
            raise ValueError(
                f"VioParams: the VO variance scales must be finite and > 0, got {np.exp(scale)}"
            )
        gp = float(np.asarray(self.gate_probability))
        if not 0.0 < gp < 1.0:
            raise ValueError(f"VioParams.gate_probability must be in (0, 1), got {gp}")

    @classmethod
    def default(cls, sequence: Any) -> "VioParams":
        """The defaults of a sequence's sensors (`for_sequence`)."""
        return for_sequence(sequence)

    def noise(self) -> imu.ImuNoise:
        """The IMU noise densities (SI, `exp` of the logs)."""
        return self.imu_noise.to_imu_noise()

    def initial_sigma(self) -> Array:
        """(6,) the initial error standard deviations (p, v, θ, a_b, w_b, g)."""
        return jnp.exp(self.log_initial_sigma)

    def vo_variance_scale(self) -> Array:
        """(4,) the BA-covariance factors of `MODALITIES`."""
        return jnp.exp(self.log_vo_variance_scale)

    def vo_scale(self, modality: str) -> Array:
        """The BA-covariance factor of one modality of `MODALITIES`."""
        if modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
        return jnp.exp(self.log_vo_variance_scale[MODALITIES.index(modality)])

    def replace(self, **changes: Any) -> "VioParams":
        """A copy with some fields changed: `imu_noise` (an `imu.ImuNoise` of densities or
        `eskf.NoiseParams` of logs), `initial_sigma` / `vo_variance_scale` in natural units
        (a dict by modality, missing ones unchanged, or all four), `gate_probability`, or
        the log fields themselves."""
        noise = changes.get("imu_noise")
        if noise is not None:
            changes["imu_noise"] = _logs(noise)
        if "initial_sigma" in changes:
            changes["log_initial_sigma"] = _log_positive(changes.pop("initial_sigma"),
                                                         "initial_sigma", zero_ok=True)  # fmt: skip
        if "vo_variance_scale" in changes:
            changes["log_vo_variance_scale"] = _log_scale(
                changes.pop("vo_variance_scale"), self.vo_variance_scale()
            )
        for name in ("log_initial_sigma", "log_vo_variance_scale", "gate_probability"):
            if name in changes:
                changes[name] = _float(changes[name])
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """JSON-able values in natural units: densities (SI), sigmas, scales by modality, gate."""
        return {
            "imu_noise": {k: float(v) for k, v in self.noise()._asdict().items()},
            "initial_sigma": [float(v) for v in np.asarray(self.initial_sigma())],
            "vo_variance_scale": {
                m: float(v)
                for m, v in zip(MODALITIES, np.asarray(self.vo_variance_scale()), strict=True)
            },
            "gate_probability": float(np.asarray(self.gate_probability)),
            "vo_noise": None if self.vo_noise is None else {
                "model": "heteroscedastic", **self.vo_noise.config()
            },
        }


def _logs(noise: imu.ImuNoise | eskf.NoiseParams) -> eskf.NoiseParams:
    if isinstance(noise, imu.ImuNoise):
        return eskf.NoiseParams.from_imu_noise(noise)
    return eskf.NoiseParams(*(_float(x) for x in noise))


def _log_positive(values: Any, what: str, *, zero_ok: bool) -> Array:
    v = np.asarray(values, np.float64) if _concrete(values) else None
    if v is not None and not (np.all(np.isfinite(v)) and np.all(v >= 0 if zero_ok else v > 0)):
        bound = ">= 0" if zero_ok else "> 0"
        raise ValueError(f"VioParams: {what} must be finite and {bound}, got {v}")
    return jnp.log(_float(values))


def _log_scale(values: Any, current: Any) -> Array:
    if isinstance(values, dict):
        unknown = sorted(set(values) - set(MODALITIES))
        if unknown:
            raise ValueError(f"vo_variance_scale: unknown modalities {unknown}; valid {MODALITIES}")
        cur = np.asarray(current, np.float64)
        values = [values.get(m, cur[i]) for i, m in enumerate(MODALITIES)]
    scale = jnp.broadcast_to(_float(values), (len(MODALITIES),))
    return _log_positive(scale, "vo_variance_scale", zero_ok=False)


def make(
    noise: imu.ImuNoise | eskf.NoiseParams,
    initial_sigma: ArrayLike | tuple[float, ...],
    *,
    vo_variance_scale: ArrayLike | tuple[float, ...] | dict[str, float] = 1.0,
    gate_probability: float | ArrayLike = GATE_PROBABILITY,
) -> VioParams:
    """`VioParams` in natural units: IMU noise (densities `imu.ImuNoise`, or logs
    `eskf.NoiseParams`), six initial standard deviations (>= 0), the VO covariance factor (> 0;
    a scalar for every modality, a (4,) array or a dict by modality, missing ones 1) and the
    gate probability."""
    return VioParams(
        _logs(noise),
        _log_positive(initial_sigma, "initial_sigma", zero_ok=True),
        _log_scale(vo_variance_scale, np.ones(len(MODALITIES))),
        _float(gate_probability),
    )


def for_sequence(sequence: Any) -> VioParams:
    """The defaults of a sequence's sensors (`PRESETS` by `sequence.metadata["source"]`).

    Raises:
        ValueError: the source has no preset; the message says what to pass instead.
    """
    return for_source(str(sequence.metadata.get("source", "")), sequence.name)


def for_source(source: str, name: str = "") -> VioParams:
    """The defaults of a data source (`PRESETS`); `name` (the sequence's) for the message.

    Raises:
        ValueError: the source has no preset; the message says what to pass instead.
    """
    if source not in PRESETS:
        raise ValueError(
            f"sequence {name!r}: data source {source!r} has no IMU noise preset "
            f"(presets: {', '.join(sorted(PRESETS))}); give the filter's parameters: "
            "run_sequence(..., params=msjax.vio.params.make(imu.ImuNoise(...), initial_sigma)) "
            "or msjax run --params FILE"
        )
    preset = PRESETS[source]
    return make(preset.noise, preset.initial_sigma)


def _like(vo_noise: dict[str, Any] | None = None) -> VioParams:
    # Any valid instance: `load` needs the tree's structure, shapes and dtypes.
    p = make(imu.MTI_G_710, (1.0,) * 6)
    return p if vo_noise is None else p.replace(vo_noise=noise.like(vo_noise))


def save(path: str | os.PathLike, params: VioParams) -> Any:
    """Write `params` to `path` atomically (checkpoint format; the values also as JSON in the
    header's `meta`, for reading). Returns the path written."""
    from msjax.nets import checkpoint  # the file format only; nets needs nothing of vio

    if not isinstance(params, VioParams):
        raise TypeError(f"params must be a VioParams, got {type(params).__name__}")
    return checkpoint.save(path, params, None, None, 0, {"values": params.as_dict()},
                           name=CHECKPOINT_NAME)  # fmt: skip


def load(path: str | os.PathLike) -> VioParams:
    """Read a file written by `save`.

    Raises:
        ValueError: missing, corrupt or not a parameter file (named in the message), or values
            out of range.
    """
    from msjax.nets import checkpoint

    header = checkpoint.read_header(path)
    values = (header.get("meta") or {}).get("values") or {}
    vo_noise = values.get("vo_noise") if isinstance(values, dict) else None
    try:
        like = _like(vo_noise)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(
            f"parameter file {path}: unreadable vo_noise description {vo_noise!r}"
        ) from e
    loaded = checkpoint.load(path, like, None, None, name=CHECKPOINT_NAME)
    p = loaded.model
    # Rebuilt through the constructor, so values out of range are refused here too.
    return VioParams(p.imu_noise, p.log_initial_sigma, p.log_vo_variance_scale,
                     p.gate_probability, p.vo_noise)  # fmt: skip
