"""TUM trajectory files: they live in ``frontend.sources.tum_io`` (frame sources read ground truth with them and must
not import ``evaluation``); re-exported here for the evaluation tools."""

from frontend.sources.tum_io import (
    TrajectoryFileError,
    matrices_to_poses,
    poses_to_matrices,
    read_tum,
    read_tum_matrices,
    write_tum,
)

__all__ = ["TrajectoryFileError", "matrices_to_poses", "poses_to_matrices", "read_tum", "read_tum_matrices",
           "write_tum"]
