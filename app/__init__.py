"""The Online3R application: CLI, run configuration, process orchestration and outputs."""
