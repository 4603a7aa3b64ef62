"""Grasp planning: skills from a demonstration, ISF and LfD-ISF (paper §3)."""
