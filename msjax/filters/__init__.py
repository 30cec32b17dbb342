"""Filters layer: navigation state and retraction, IMU model and simulation, strapdown INS, ESKF
and its RTS smoother.

Imports only `msjax.geometry` (STYLE.md "Layout").
"""

from msjax.filters import (
    eskf,
    gate,
    imu,
    increments,
    initialization,
    ins,
    measurements,
    preintegration,
    prefix,
    smoother,
    state,
)
from msjax.filters.eskf import (
    FilterState,
    NoiseParams,
    RunInputs,
    RunOutputs,
    UpdateInfo,
    make_inputs,
)
from msjax.filters.imu import (
    ADIS16448,
    MTI_G_710,
    ImuMeasurements,
    ImuNoise,
    Kinematics,
    from_datasheet,
    ideal_measurements,
    simulate_measurements,
)
from msjax.filters.ins import METHODS, InsInfo, integrate, integrate_with_info
from msjax.filters.measurements import (
    AbsolutePose,
    MeasurementModel,
    Position,
    RelativePose,
    Velocity,
    ZeroVelocity,
    static_initialization,
)
from msjax.filters.preintegration import Preintegrated, bias_corrected, preintegrate
from msjax.filters.state import (
    ERROR_DIM,
    GRAVITY,
    STATE_DIM,
    NominalState,
    boxminus,
    boxplus,
    from_pose,
    from_vector,
    make_state,
    to_vector,
)

__all__ = [
    "Preintegrated",
    "bias_corrected",
    "preintegrate",
    "preintegration",
    "smoother",
    "ADIS16448",
    "ERROR_DIM",
    "GRAVITY",
    "METHODS",
    "MTI_G_710",
    "STATE_DIM",
    "AbsolutePose",
    "FilterState",
    "ImuMeasurements",
    "ImuNoise",
    "InsInfo",
    "Kinematics",
    "MeasurementModel",
    "NoiseParams",
    "NominalState",
    "Position",
    "RelativePose",
    "RunInputs",
    "RunOutputs",
    "UpdateInfo",
    "make_inputs",
    "Velocity",
    "ZeroVelocity",
    "boxminus",
    "boxplus",
    "eskf",
    "gate",
    "from_datasheet",
    "from_pose",
    "from_vector",
    "ideal_measurements",
    "imu",
    "ins",
    "integrate",
    "integrate_with_info",
    "make_state",
    "measurements",
    "simulate_measurements",
    "state",
    "static_initialization",
    "to_vector",
]
