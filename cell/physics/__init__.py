"""The physics cell (MuJoCo): the LR Mate 200iD, the parallel gripper, the table and the part
as convex pieces; picks executed on it and judged by whether the part stays held (see
docs/physics.md)."""
