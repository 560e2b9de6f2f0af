"""Controllers as TensorDictModules with fixed in_keys / out_keys.

Lateral controllers write ``steer_cmd_rad``; longitudinal ones write ``throttle`` and ``brake``;
:func:`compose` chains a lateral and a longitudinal one with ``TensorDictSequential``.
"""

from glc_torchrl.controllers.mpc import MPCController, make_mpc
from glc_torchrl.controllers.pid import PIDSpeedController, make_pid
from glc_torchrl.controllers.stanley import StanleyController, make_stanley
from glc_torchrl.controllers.timing import TimedModule, compose

__all__ = ["MPCController", "PIDSpeedController", "StanleyController", "TimedModule", "compose", "make_mpc",
           "make_pid", "make_stanley"]
