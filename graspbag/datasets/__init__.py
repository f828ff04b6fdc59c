"""Grasp datasets: Cornell files and their conventions."""
