"""rehabgp: identification and control of rehabilitation robots with unknown dynamics."""

from rehabgp.robot import KneeRobot, RobotParams

__version__ = "0.1.0"

__all__ = ["KneeRobot", "RobotParams", "__version__"]
