"""agrumi: task samples and 6-DoF trajectories from one continuous hand-held-gripper demonstration."""

__version__ = "0.1.0"
