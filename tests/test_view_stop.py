"""``ppod view`` stops within a bounded time after SIGINT/SIGTERM, even with its main thread stuck."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

# A main thread whose stop never starts: the signal's Python handler returns and the loop goes on,
# as when the KeyboardInterrupt cannot reach a thread waiting inside rclpy.
STUCK = """
import signal, sys, time
from ppod_ros.tools.view.app import bounded_stop
signal.signal(signal.SIGINT, lambda *a: None)
signal.signal(signal.SIGTERM, lambda *a: None)
bounded_stop(grace=0.5)
print("ready", flush=True)
while True:
    time.sleep(0.05)
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stuck_view_still_ends_after_the_grace_period(sig):
    proc = subprocess.Popen([sys.executable, "-c", STUCK], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        time.sleep(1.0)
        assert proc.poll() is None  # no signal, no exit
        t0 = time.monotonic()
        proc.send_signal(sig)
        code = proc.wait(timeout=20)
        waited = time.monotonic() - t0
        assert code == 0 and 0.4 <= waited < 15, waited
        assert "ppod view: not stopped 0.5 s after the signal" in proc.stdout.read()
    finally:
        proc.kill()
        proc.wait()
