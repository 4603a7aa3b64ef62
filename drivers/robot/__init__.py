"""Robot driver backends behind one RobotDriver interface."""
