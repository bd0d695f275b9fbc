"""`python -m services.local`, the no-Docker quick start: it brings up Redis, a Ray head and the
API, prints working URLs and tokens, and stops everything it started on Ctrl-C."""
from __future__ import annotations

import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from services.local import free_port, start_redis

ROOT = Path(__file__).resolve().parents[2]


def _listening(port: int) -> bool:
    with socket.socket() as sock:
        sock.settimeout(0.5)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def _read_banner(proc: subprocess.Popen, timeout_s: float) -> str:
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    text, deadline = "", time.monotonic() + timeout_s
    while "Ctrl-C stops everything." not in text:
        assert proc.poll() is None, f"exited early ({proc.returncode}):\n{text}"
        try:
            text += lines.get(timeout=max(0.1, deadline - time.monotonic()))
        except queue.Empty:
            raise AssertionError(f"no banner within {timeout_s} s:\n{text}")
    return text


def _processes_with(entry: bytes, but_not: bytes) -> list[tuple[bytes, bytes]]:
    """(cmdline, environ) of this user's processes whose environment holds `entry`, except those
    whose command line holds `but_not` (here: the API and the launcher, which hold the API token)."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            environ, cmdline = (proc / "environ").read_bytes(), (proc / "cmdline").read_bytes()
        except OSError:  # not a process, gone, or not ours
            continue
        if entry in environ.split(b"\0") and but_not not in cmdline:
            found.append((cmdline, environ))
    return found


def test_local_stack_starts_serves_and_stops(tmp_path):
    api_port, dash_port, redis_port = free_port(), free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.local", "--data-dir", str(tmp_path / "data"), "--api-port", str(api_port),
         "--dashboard-port", str(dash_port), "--redis-port", str(redis_port), "--num-cpus", "1"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
        env={"PATH": "/usr/bin:/bin", "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0", "HOME": str(tmp_path),
             "QSGRPO_API_TOKEN": "exported-api-token"})
    try:
        banner = _read_banner(proc, timeout_s=120)
        token = re.search(r"^API token\s+(\S+)$", banner, re.M).group(1)
        ray_token = re.search(r"\(token: (\w+)\)", banner).group(1)
        assert token == "exported-api-token"  # the README: export it to keep one token across runs
        ray_processes = _processes_with(f"RAY_AUTH_TOKEN={ray_token}".encode(), but_not=b"services")
        assert ray_processes and not [c for c, env in ray_processes if b"QSGRPO_API_TOKEN=" in env], \
            "the Ray head (whose environment every driver and actor gets) holds the API token"
        assert f"http://127.0.0.1:{api_port}" in banner and f"http://127.0.0.1:{dash_port}" in banner
        assert "curl -s -X POST" in banner and '"preset": "tiny"' in banner
        base = f"http://127.0.0.1:{api_port}"
        assert httpx.get(f"{base}/healthz").json() == {"status": "ok", "redis": True}
        assert httpx.get(f"{base}/jobs").status_code == 401
        assert httpx.get(f"{base}/jobs", headers={"Authorization": f"Bearer {token}"}).json() == {"jobs": []}
        dashboard = f"http://127.0.0.1:{dash_port}/api/version"
        assert httpx.get(dashboard).status_code == 401  # Ray token auth is on
        assert httpx.get(dashboard, headers={"Authorization": f"Bearer {ray_token}"}).status_code == 200
        assert (tmp_path / "data" / "redis" / "appendonlydir").is_dir()  # AOF on
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:  # never leave the stack running for later tests
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
            raise
    assert code == 0
    assert not any(_listening(p) for p in (api_port, dash_port, redis_port))


def test_a_hangup_while_the_stack_starts_stops_what_it_started(tmp_path):
    """The stop signals were handled only once everything had started, and the children, in
    sessions of their own, see no terminal signal: a SIGHUP (a closed terminal) or SIGTERM while the
    Ray head started left Redis (and the starting head) running, and a second Ctrl-C during the stop
    cut it short. Here: SIGHUP once Redis answers, SIGINT right after; nothing may be left."""
    api_port, dash_port, redis_port, ray_port = free_port(), free_port(), free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.local", "--data-dir", str(tmp_path / "data"), "--api-port", str(api_port),
         "--dashboard-port", str(dash_port), "--redis-port", str(redis_port), "--ray-port", str(ray_port),
         "--num-cpus", "1"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
        env={"PATH": "/usr/bin:/bin", "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0", "HOME": str(tmp_path)})
    try:
        deadline = time.monotonic() + 60
        while not _listening(redis_port):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()
            time.sleep(0.05)
        assert not _listening(dash_port)  # the Ray head is still starting
        proc.send_signal(signal.SIGHUP)
        time.sleep(0.2)
        proc.send_signal(signal.SIGINT)  # ignored: the stop goes on to its end
        output, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1 and "stopped while starting" in output, output
    assert not any(_listening(p) for p in (redis_port, ray_port, dash_port, api_port))


def test_stop_all_shares_one_grace_period_then_kills_what_ignores_sigterm():
    from services.local import spawn, stop_all

    stubborn = [spawn(f"stubborn-{i}", ["sh", "-c", "trap '' TERM; sleep 100 & wait; sleep 100"], "-")
                for i in range(3)]
    time.sleep(0.3)  # let the shells install their traps
    started = time.monotonic()
    stop_all(stubborn, timeout_s=1.0)
    took = time.monotonic() - started
    assert all(not c.alive() for c in stubborn)
    assert all(c.proc.returncode == -signal.SIGKILL for c in stubborn)
    assert took < 3.0  # one shared second, not one per child


def test_the_local_redis_syncs_every_write_to_its_aof(tmp_path):
    import redis

    child = start_redis(tmp_path / "redis", free_port(), password="pw")
    try:
        client = redis.Redis.from_url(child.url)
        assert client.config_get("appendonly") == {"appendonly": "yes"}
        assert client.config_get("appendfsync") == {"appendfsync": "always"}  # as tests/reliability kill-tests
        client.close()
    finally:
        child.stop()


def test_the_ray_gcs_is_never_put_on_6379(tmp_path):
    from services.local import start_ray_head

    with pytest.raises(ValueError, match="6379"):
        start_ray_head(6379, 1, {}, tmp_path / "log")


def test_the_local_redis_binds_loopback(tmp_path):
    import redis

    child = start_redis(tmp_path / "redis", free_port(), password="pw")
    try:
        client = redis.Redis.from_url(child.url)
        assert client.config_get("bind") == {"bind": "127.0.0.1"}
        client.close()
    finally:
        child.stop()


def test_start_all_takes_the_environments_ray_token_a_generated_redis_password_and_the_data_dir(
        tmp_path, monkeypatch):
    """The processes themselves are stand-ins here (test_local_stack_starts_serves_and_stops runs
    them): what each is started with."""
    from services import local

    calls = {}

    def recorded(name, url):
        def start(*args, **kwargs):
            calls[name] = (args, kwargs)
            return local.Child(name, None, url)
        return start

    monkeypatch.setattr(local, "start_redis", recorded("redis", "redis://r"))
    monkeypatch.setattr(local, "start_ray_head", recorded("ray", "http://h"))
    monkeypatch.setattr(local, "start_api", recorded("api", "http://a"))
    monkeypatch.setenv("RAY_AUTH_TOKEN", "exported-ray-token")
    children, secret = local.start_all(local._parse(["--data-dir", str(tmp_path)]))
    assert secret["ray"] == "exported-ray-token" and calls["ray"][0][2]["RAY_AUTH_TOKEN"] == "exported-ray-token"
    assert secret["redis"] and calls["redis"][0][2] == secret["redis"]
    assert calls["api"][0][0]["QSGRPO_DATA_ROOT"] == str(tmp_path.resolve())


def test_stop_all_stops_newest_first_and_the_defaults_are_the_documented_ports():
    from services import local

    order = []

    class Recorded(local.Child):
        def terminate(self):
            order.append(self.name)

        def finish(self, deadline):
            pass

    local.stop_all([Recorded("redis", None, ""), Recorded("ray", None, ""), Recorded("api", None, "")])
    assert order == ["api", "ray", "redis"]
    args = local._parse([])
    assert (args.api_port, args.dashboard_port) == (8000, 8265)  # README's quick start


def test_free_ports_lie_between_rays_worker_ports_and_the_ephemeral_range_and_are_free():
    """services/local.py, FREE_PORT_LOW: a port a bind to port 0 hands out comes from the kernel's
    ephemeral range, where any other process's bind to port 0 (Ray's by the dozen) or outgoing
    connection can take it before the caller binds it; under two pytest workers an API so started met
    another process's gRPC server on its port."""
    from services.local import FREE_PORT_LOW, RESERVED_PORTS, ephemeral_port_low

    high = ephemeral_port_low()
    with socket.socket() as held:  # one taken: never handed out
        held.bind(("127.0.0.1", FREE_PORT_LOW))
        held.listen()
        ports = [free_port(avoid=RESERVED_PORTS | {FREE_PORT_LOW + 1}) for _ in range(200)]
    assert all(FREE_PORT_LOW <= p < high for p in ports), (high, sorted(ports)[:3], sorted(ports)[-3:])
    assert not {FREE_PORT_LOW, FREE_PORT_LOW + 1} & set(ports)
    assert len(set(ports)) > 150  # chosen at random, not one after another from one start
    for port in ports[:20]:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", port))  # free when handed out


def test_a_port_in_use_is_passed_over_for_the_next_choice(monkeypatch):
    """free_port binds each port it picks before it hands it out (with 200 random picks the test
    above meets its one held port too seldom to tell)."""
    import services.local as local

    with socket.socket() as held:
        held.bind(("127.0.0.1", free_port()))
        held.listen()
        taken, free = held.getsockname()[1], free_port()
        picks = iter([taken, free])
        monkeypatch.setattr(local._port_choice, "randrange", lambda low, high: next(picks))
        assert free_port() == free


def test_a_reply_that_is_not_http_is_not_ready_rather_than_an_error():
    from services.local import http_ok

    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]

        def answer_binary() -> None:  # a gRPC server's bytes, as the API's readiness probe once met
            conn, _ = server.accept()
            with conn:
                conn.recv(1024)
                conn.sendall(b"\x00\x00\x12\x04\x00\x00\x00\x00\x00\xfe\xff\x00\x03")

        thread = threading.Thread(target=answer_binary, daemon=True)
        thread.start()
        assert http_ok(f"http://127.0.0.1:{port}/healthz") is False
        thread.join(timeout=5)
