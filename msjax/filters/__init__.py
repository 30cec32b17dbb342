"""Filters layer: navigation state and retraction, IMU model and simulation, strapdown INS.

Imports only `msjax.geometry` (STYLE.md "Layout").
"""

from msjax.filters import imu, ins, state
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
    "ADIS16448",
    "ERROR_DIM",
    "GRAVITY",
    "METHODS",
    "MTI_G_710",
    "STATE_DIM",
    "ImuMeasurements",
    "ImuNoise",
    "InsInfo",
    "Kinematics",
    "NominalState",
    "boxminus",
    "boxplus",
    "from_datasheet",
    "from_pose",
    "from_vector",
    "ideal_measurements",
    "imu",
    "ins",
    "integrate",
    "integrate_with_info",
    "make_state",
    "simulate_measurements",
    "state",
    "to_vector",
]
