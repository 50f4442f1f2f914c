"""Vehicle dynamics: lean-steer (S1), the Whipple benchmark (Meijaard 2007), the segway (S0).

Pure functions of state, input and parameters; see each module's docstring for the
equations, their sources, signs and what is kept.
"""

from __future__ import annotations

from core.models.leansteer import (
    LeanSteerParams,
    leansteer_closed_loop_matrix,
    leansteer_derivative,
    leansteer_imu,
    leansteer_linearization,
    leansteer_rates,
    roll_coefficients,
    trail_speed,
)
from core.models.segway import (
    SegwayParams,
    s0_printed_linearization,
    segway_derivative,
    segway_energy,
    segway_full_derivative,
    segway_imu,
    segway_linearization,
    yaw_acceleration,
)
from core.models.whipple import (
    WhippleMatrices,
    WhippleParams,
    whipple_characteristic_polynomial,
    whipple_eigenvalues,
    whipple_input_matrix,
    whipple_matrices,
    whipple_state_matrix,
)

__all__ = [
    "LeanSteerParams",
    "SegwayParams",
    "WhippleMatrices",
    "WhippleParams",
    "leansteer_closed_loop_matrix",
    "leansteer_derivative",
    "leansteer_imu",
    "leansteer_linearization",
    "leansteer_rates",
    "roll_coefficients",
    "s0_printed_linearization",
    "segway_derivative",
    "segway_energy",
    "segway_full_derivative",
    "segway_imu",
    "segway_linearization",
    "trail_speed",
    "whipple_characteristic_polynomial",
    "whipple_eigenvalues",
    "whipple_input_matrix",
    "whipple_matrices",
    "whipple_state_matrix",
    "yaw_acceleration",
]
