"""Procedural indoor scenes with exact ground truth for training and testing."""
