"""Grasp-planning cell controller: LfD grasp planning for a parallel gripper on a FANUC LR Mate 200iD."""

__version__ = "0.1.0"
