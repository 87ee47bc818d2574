"""The tracker double of :mod:`tests.app.app_doubles` that first makes a progress bar, as torch inductor does while it
compiles the matching kernels: tqdm's process lock is then a named semaphore of the worker (its default context is
the fork server's), which the worker must unlink at its exit (selected through ``runtime.worker_modules``)."""

from __future__ import annotations

from tqdm import tqdm

from tests.app.app_doubles import make_node
from tests.app.app_doubles import run_worker as _run_worker


def run_worker(spec) -> int:
    tqdm(total=1, disable=True).close()  # creates tqdm's lock (a multiprocessing RLock) in this process
    return _run_worker(spec)


__all__ = ["make_node", "run_worker"]
