"""Geometric models of the gripper and the objects it grasps."""

from .gripper import GripperConfig, ParallelGripper, load_gripper
from .object import ObjectModel, ObjectSamplingConfig

__all__ = ["GripperConfig", "ParallelGripper", "load_gripper", "ObjectModel", "ObjectSamplingConfig"]
