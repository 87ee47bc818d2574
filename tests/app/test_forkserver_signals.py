"""The fork server survives SIGTERM, so the app keeps reading its workers' real exit codes (not 255)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from tests.app.helpers import REPO

_SCRIPT = textwrap.dedent("""
    import multiprocessing.forkserver as fs, os, signal, sys, time
    from app.runtime import _context

    def child():
        time.sleep(1.5)
        sys.exit(7)

    if __name__ == "__main__":
        ctx = _context([])
        p = ctx.Process(target=child)
        p.start()
        time.sleep(0.3)
        os.kill(fs._forkserver._forkserver_pid, signal.SIGTERM)  # as a SIGTERM to the whole process group would
        p.join(20)
        print("exitcode", p.exitcode)
""")


def test_fork_server_ignores_sigterm_and_reports_the_worker_exit_code(tmp_path):
    script = tmp_path / "probe.py"
    script.write_text(_SCRIPT)
    r = subprocess.run([sys.executable, str(script)], cwd=REPO, capture_output=True, text=True, timeout=120,
                       env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert "exitcode 7" in r.stdout, r.stdout + r.stderr
