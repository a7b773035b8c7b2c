"""Robot model: constant parameters, compiled dynamics kernels, and the numpy-facing model."""

from rehabgp.robot.model import KneeRobot
from rehabgp.robot.params import RobotParams

__all__ = ["KneeRobot", "RobotParams"]
