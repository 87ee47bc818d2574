"""Exporting a finished run for downstream 3D tools: COLMAP models and nerfstudio datasets (``online3r-export``).

One module per concept: reading a run folder (:mod:`export.run_folder`), the exported cameras and images
(:mod:`export.views`), the focal estimated from pointmaps when a run had no intrinsics (:mod:`export.focal`), the
exported points and their tracks (:mod:`export.points`), the two writers (:mod:`export.colmap`,
:mod:`export.nerfstudio`), the whole export (:mod:`export.run_export`) and the CLI (:mod:`export.cli`).
See ``docs/export.md``.
"""

FORMATS = ("colmap", "nerfstudio")
"""The export formats (here, so that the viewer's panel lists them without importing the export's dependencies)."""
