"""The control process's episodes on a plant (the simulation, or the robot's buses): the
session that owns plant, policy and view (`session`), one episode's life (`episode`), the
hold between episodes (`hold`) and the server's command loop (`serving`)."""

from control.session.config import PolicyLoadError, RobotInSafe, SimRunConfig
from control.session.session import ControlSession

__all__ = ["ControlSession", "PolicyLoadError", "RobotInSafe", "SimRunConfig"]
