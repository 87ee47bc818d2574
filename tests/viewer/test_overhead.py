import os
import time

from viewer.overhead import cpu_seconds


def test_cpu_seconds_counts_this_process_and_its_group():
    before = cpu_seconds(pid=os.getpid())
    t = time.process_time()
    while time.process_time() - t < 0.3:
        pass
    after = cpu_seconds(pid=os.getpid())
    assert after - before >= 0.2
    assert cpu_seconds(pgid=os.getpgid(0)) >= after - 0.02
    assert cpu_seconds(pid=-5) == 0.0
