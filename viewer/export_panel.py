"""The panel's "Export run" folder: writes the run being watched as a COLMAP model or a nerfstudio dataset next to
its outputs (``RUN_DIR/export-FORMAT``, or ``export-FORMAT-all`` for every frame), with ``export.export_run``.

A live run writes its outputs when it ends: until then the button answers that there is nothing to export yet.
"""

from __future__ import annotations

import threading
from pathlib import Path

import viser

from export import FORMATS
from export.errors import ExportError


def export_folder(run_dir: Path, *, format: str, frames: str) -> Path:
    """Where the panel writes an export of ``run_dir``: ``RUN_DIR/export-FORMAT`` (``-all`` for every frame)."""
    return Path(run_dir) / (f"export-{format}" + ("-all" if frames == "all" else ""))


def export_next_to_run(run_dir: Path | None, *, format: str, frames: str = "keyframes") -> tuple[bool, str]:
    """Export ``run_dir`` beside its outputs; ``(ok, message for the panel)``. Never raises for bad input."""
    if run_dir is None:
        return False, "this viewer shows no run folder: nothing to export"
    run_dir = Path(run_dir)
    if not (run_dir / "summary.json").exists():
        return False, f"the run's outputs are not written yet ({run_dir}): they are written when the run ends"
    from export.run_export import export_run  # lazy: torch and the frame sources load when an export is written

    try:
        result = export_run(run_dir, out=export_folder(run_dir, format=format, frames=frames), format=format,
                            frames=frames)  # type: ignore[arg-type]
    except ExportError as e:
        return False, str(e)
    return True, " ".join([result.message(), *result.notes])


class ExportPanel:
    """Format and frame choice, the button and its answer. Thread-safe (one export at a time)."""

    def __init__(self, server: viser.ViserServer, *, run_dir: Path | None) -> None:
        """Create the folder on ``server.gui``; the button is disabled without ``run_dir``."""
        self.run_dir = None if run_dir is None else Path(run_dir)
        self._busy = threading.Lock()
        gui = server.gui
        with gui.add_folder("Export run", order=5, expand_by_default=False):
            self.format = gui.add_dropdown("Format", options=FORMATS, initial_value="colmap")
            self.frames = gui.add_dropdown("Frames", options=("keyframes", "all"), initial_value="keyframes")
            self.button = gui.add_button("Write export", icon=viser.Icon.DEVICE_FLOPPY, disabled=run_dir is None,
                                         hint="Write the run as a COLMAP model or a nerfstudio dataset next to its "
                                              "outputs")
            self.status = gui.add_markdown("")
        self.button.on_click(lambda _event: self.write())

    def write(self) -> tuple[bool, str]:
        """Run the export chosen in the panel and show its answer (what the button does)."""
        if not self._busy.acquire(blocking=False):
            return False, "an export is already being written"
        try:
            self.button.disabled = True
            self.status.content = "writing the export..."
            ok, msg = export_next_to_run(self.run_dir, format=str(self.format.value), frames=str(self.frames.value))
            self.status.content = msg if ok else f"**not exported:** {msg}"
            return ok, msg
        finally:
            self.button.disabled = self.run_dir is None
            self._busy.release()
