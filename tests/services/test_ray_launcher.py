"""RayJobLauncher.status against a Ray dashboard that hangs: "cannot tell" within its timeout, never
a held API thread. The hanging dashboard is a socket that accepts connections and never answers (a
stopped head or a partitioned network looks the same to a client); Ray's job SDK is the real one."""
from __future__ import annotations

import socket
import time

from services.launcher import RayJobLauncher


def test_a_hanging_dashboard_is_cannot_tell_in_time_and_stuck_calls_are_bounded():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(16)  # the kernel completes the handshakes; nothing ever reads or replies
        launcher = RayJobLauncher(f"http://127.0.0.1:{server.getsockname()[1]}", {}, status_timeout_s=0.5,
                                  status_calls=2)
        for n in (1, 2):
            started = time.monotonic()
            assert launcher.status(f"qsgrpo-hung-{n}") is None
            assert 0.5 <= time.monotonic() - started < 3.0
        started = time.monotonic()
        assert launcher.status("qsgrpo-hung-3") is None  # both earlier calls still wait: no third thread
        assert time.monotonic() - started < 0.2
