"""Robot mass-point models (YAML descriptions shipped as package data).

Example:
    >>> from terrainstudio.robots import load_robot, list_robots
    >>> "tracked_flippers" in list_robots()
    True
    >>> robot = load_robot("tracked_flippers", mode="front_obstacle")
    >>> robot.points.shape[1]
    3
"""

from .loader import RobotDescriptionError, build_robot, list_robots, load_robot, robot_description_path
from .model import Joint, RobotModel, axis_angle_matrices

__all__ = [
    "RobotModel",
    "Joint",
    "load_robot",
    "list_robots",
    "build_robot",
    "robot_description_path",
    "RobotDescriptionError",
    "axis_angle_matrices",
]
