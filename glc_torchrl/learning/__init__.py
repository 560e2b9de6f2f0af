"""Online learning of the GVM and the GLC: E learners over stacked weights (``OnlineGLCLearner``)."""
from glc_torchrl.learning.online_learner import CHECKPOINT_FORMAT, NETS, OnlineGLCLearner, compiler_available
from glc_torchrl.learning.stacked_adam import StackedAdam
from glc_torchrl.learning.stacked_weights import FlatLayout

__all__ = ["OnlineGLCLearner", "StackedAdam", "FlatLayout", "NETS", "CHECKPOINT_FORMAT", "compiler_available"]
