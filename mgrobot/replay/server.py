"""``--serve``: a Rerun web viewer and its gRPC proxy on this machine only (127.0.0.1).

rerun-sdk 0.46's ``serve_grpc``/``serve_web_viewer`` listen on every interface and offer no bind
address, so the proxy is the ``rerun`` binary the SDK ships, started with ``--serve-web --bind
127.0.0.1``: the recording connects to it like any ``--connect`` viewer, and the proxy keeps the data
for the browsers that open the page until it is stopped (Ctrl-C).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import tempfile
import time
import urllib.parse
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import rerun_cli

from mgdata.errors import DataError

__all__ = ["DEFAULT_URL", "HOST", "Served", "grpc_url", "require_listener", "serve"]

HOST = "127.0.0.1"
GRPC_PORT, WEB_PORT = 9876, 9090  # Rerun's own defaults, used when free
DEFAULT_URL = f"rerun+http://{HOST}:{GRPC_PORT}/proxy"
_START_S = 30.0


def grpc_url(port: int, host: str = HOST) -> str:
    return f"rerun+http://{host}:{port}/proxy"


def require_listener(url: str, timeout: float = 2.0) -> None:
    """A one-line DataError unless something listens at the gRPC ``url``: Rerun's own sink would
    buffer in silence and the run would end having shown nothing."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise DataError(f"--connect {url}: give a Rerun URL such as {DEFAULT_URL}")
    port = parts.port or (443 if parts.scheme == "rerun+https" else 80)
    try:
        socket.create_connection((parts.hostname, port), timeout=timeout).close()
    except OSError:
        raise DataError(f"--connect {url}: no Rerun viewer listens there (start one with `rerun`, "
                        f"or use --serve)") from None


def _free(port: int) -> int:
    """``port`` when nothing on this machine uses it, else one the system picks."""
    with socket.socket() as s:
        try:
            s.bind((HOST, port))
        except OSError:
            s.bind((HOST, 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class Served:
    """The running proxy: where the recording connects (``grpc``) and the page to open (``web``)."""

    grpc: str
    web: str
    process: subprocess.Popen

    def wait(self) -> int:
        """Block until the proxy ends (Ctrl-C and SIGTERM end it too: see ``serve``)."""
        return self.process.wait()


def _exit_on_term(signum, frame) -> None:
    raise SystemExit(128 + signum)


def _rerun_binary() -> str:
    return os.environ.get("RERUN_CLI_PATH") or os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")


@contextmanager
def serve(memory_limit: str = "25%") -> Iterator[Served]:
    """Start the web viewer and proxy on 127.0.0.1, yield once it accepts connections, stop it after.

    For as long as the proxy lives, a SIGTERM raises SystemExit (143) as Ctrl-C raises
    KeyboardInterrupt, so that the proxy is stopped on the way out rather than left serving. The
    handler is in place before the URL is printed: whoever reads it may stop us at once."""
    previous = signal.signal(signal.SIGTERM, _exit_on_term)
    try:
        with _proxy(memory_limit) as served:
            yield served
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextmanager
def _proxy(memory_limit: str) -> Iterator[Served]:
    grpc_port = _free(GRPC_PORT)
    web_port = _free(WEB_PORT if WEB_PORT != grpc_port else 0)
    argv = [_rerun_binary(), "--serve-web", "--bind", HOST, "--port", str(grpc_port),
            "--web-viewer-port", str(web_port), "--server-memory-limit", memory_limit]
    with tempfile.TemporaryFile() as log:  # a file, not a pipe: a chatty proxy never blocks on it
        try:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log,
                                    env={**os.environ, "RUST_LOG": "warn"})
        except OSError as e:
            raise DataError(f"--serve: cannot start the Rerun web viewer ({e.strerror}: {argv[0]})") from None
        try:
            _await(proc, log, grpc_port, web_port)
            url = grpc_url(grpc_port)
            yield Served(url, f"http://{HOST}:{web_port}/?url={urllib.parse.quote(url, safe='')}", proc)
        finally:
            _stop(proc)


def _await(proc: subprocess.Popen, log, *ports: int) -> None:
    deadline = time.monotonic() + _START_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            log.seek(0)
            err = (log.read().decode(errors="replace").strip().splitlines() or ["no message"])[-1]
            raise DataError(f"--serve: the Rerun web viewer stopped at start ({err[:160]})")
        try:
            for port in ports:
                socket.create_connection((HOST, port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.2)
    raise DataError(f"--serve: the Rerun web viewer did not start within {_START_S:.0f} s")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
