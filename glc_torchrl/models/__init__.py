"""Vehicle models shared by plants, the GVM and the MPC (see ``bicycle``)."""
from glc_torchrl.models.bicycle import (  # noqa: F401
    euler_step,
    kinematic_bicycle_derivative,
    kinematic_bicycle_rhs,
    rk4_step,
    throttle_to_accel,
)
