"""Trajectory and reconstruction metrics, and the benchmark-suite runner."""
