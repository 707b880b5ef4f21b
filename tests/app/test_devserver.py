"""app/devserver.py without a real app: its failure paths (the happy path runs in
test_client_e2e.py and test_deploy.py)."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app import devserver


def test_free_port_is_bindable() -> None:
    port = devserver.free_port()
    assert 1024 <= port <= 65535
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))  # raises OSError when the port is taken
        assert s.getsockname() == ("127.0.0.1", port)


def test_wait_ready_reports_a_server_that_exited(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    proc.wait(10)
    with pytest.raises(devserver.ServerNotReady, match=r"exited with status 3.*x\.log"):
        devserver.wait_ready(f"http://127.0.0.1:{devserver.free_port()}", proc, 5,
                             tmp_path / "x.log")


def test_wait_ready_gives_up_after_its_timeout() -> None:
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        t0 = time.monotonic()
        with pytest.raises(devserver.ServerNotReady, match="not ready within 1 s"):
            devserver.wait_ready(f"http://127.0.0.1:{devserver.free_port()}", proc, 1)
        assert time.monotonic() - t0 < 10
    finally:
        proc.kill()
        proc.wait()


def test_stop_kills_a_process_that_ignores_the_signal() -> None:
    code = ("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
            "print(1, flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    assert proc.stdout is not None
    assert proc.stdout.readline()  # the handler is in place
    devserver.stop(proc, timeout=0.5)
    proc.stdout.close()
    assert proc.returncode == -9
