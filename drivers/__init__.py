"""Hardware backends: robot drivers, cameras, hand trackers."""
