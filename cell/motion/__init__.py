"""Robot motion: LR Mate 200iD kinematics and Ruckig trajectories."""
