"""Signal dispositions of the multiprocessing fork server; imported only there (``app.runtime`` preloads it).

The fork server is the process that forks every worker, and the app learns a worker's exit code through it. When
``timeout``, a service manager or ``kill -TERM -PGID`` sends SIGTERM to the whole process group, a fork server that
died would make the app read exit code 255 for every live worker and report a "dead" worker instead of stopping
cleanly. So the fork server ignores SIGTERM (it still exits when the app does: it watches the app's pipe). Workers
inherit the disposition until ``app.lifecycle.worker_main`` installs their own SIGTERM handling.
"""

from __future__ import annotations

import signal

signal.signal(signal.SIGTERM, signal.SIG_IGN)
