"""Hand tracking: MediaPipe Hands in its own venv (``.venv-hands``), 3-D lifting with depth,
filtering over frames and grasp-moment detection. See docs/perception.md."""
