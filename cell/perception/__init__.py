"""Perception: object localisation in RGB-D frames and teaching from the camera (paper §4.2)."""
