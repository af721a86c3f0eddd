"""A real server process on 127.0.0.1: a free port, starting ``flair-rec serve``, and waiting
until it answers."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import httpx


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(bundle, *options) -> subprocess.Popen:
    """``flair-rec serve BUNDLE OPTIONS`` in a child process, as the console script runs it
    (its output piped, as text)."""
    return subprocess.Popen(
        [sys.executable, "-c", "from flair_rec.cli.main import main; main()", "serve",
         str(bundle), *map(str, options)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)


def wait_healthy(base: str, process: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise AssertionError(f"server exited: {process.stderr.read()}")
        try:
            if httpx.get(f"{base}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            time.sleep(0.1)
    raise AssertionError("server did not become healthy")
