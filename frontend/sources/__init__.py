"""Frame sources (ingestion): one interface over video files, image folders, live cameras and the benchmarks.

``open_source(path, ...)`` detects the format and returns a :class:`FrameSource`; iterate it for
:class:`FrameRecord` objects (index, timestamp, RGB uint8, and where the source has them depth, ground-truth pose
and intrinsics). Bad input raises :class:`SourceError`.
"""

from frontend.sources.base import FORMATS, FrameRecord, FrameSource, SourceError, SourceOptions, open_source

__all__ = ["FORMATS", "FrameRecord", "FrameSource", "SourceError", "SourceOptions", "open_source"]
