"""Run logging: MCAP for Foxglove (:mod:`glc_torchrl.logging.mcap_log`)."""

from glc_torchrl.logging.mcap_log import TOPICS, McapLogError, McapRunLogger

__all__ = ["McapLogError", "McapRunLogger", "TOPICS"]
