"""The ``rerun`` command line: the viewers the monitor can stream to, as child processes, and
``rerun rrd optimize`` for a finished recording.

``rr.serve_grpc`` and ``rr.serve_web_viewer`` listen on 0.0.0.0 with no bind option (Rerun
0.41), so the monitor never calls them: it runs the ``rerun`` CLI with ``--bind 127.0.0.1``
instead (the address is an argument, loopback by default).

    WebViewer     rerun --serve-web --bind 127.0.0.1 --port P --web-viewer-port W [files]
                  a gRPC proxy (buffering the stream for late viewers, up to memory_limit) and
                  the web viewer over HTTP; ``url`` opens it on that stream.
    NativeViewer  rerun --bind 127.0.0.1 --port P   (needs a display)
    optimize_rrd  rerun rrd optimize: compacts the many small chunks of a live recording (about
                  a third of the size, faster to open)

The children run the binary itself (the ``rerun`` script in the venv is a Python wrapper whose
child outlives it when it is signalled), die with the monitor (PR_SET_PDEATHSIG) and are stopped
by ``close()`` (SIGTERM, then SIGKILL).
"""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Self
from urllib.parse import quote

LOOPBACK = "127.0.0.1"
PR_SET_PDEATHSIG = 1
URL_FILE = "viewer-url.txt"  # in the run folder: the web viewer's URL, for whoever started it


def write_url(out: str | Path, url: str) -> Path:
    """Write the web viewer's URL into the run folder (``URL_FILE``), whole or not at all."""
    path = Path(out) / URL_FILE
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(url + "\n")
    tmp.replace(path)
    return path


def read_url(out: str | Path) -> str | None:
    """The web viewer's URL a monitor wrote into the run folder, or None."""
    try:
        return (Path(out) / URL_FILE).read_text().strip() or None
    except OSError:
        return None


def rerun_binary() -> str:
    """The rerun executable: $RERUN_CLI_PATH, the one inside the rerun_cli package, or PATH."""
    env = os.environ.get("RERUN_CLI_PATH")
    if env:
        return env
    try:
        import rerun_cli  # noqa: PLC0415 (optional: the binary may come from PATH instead)

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("no rerun executable (install rerun-sdk)")
    return found


def free_port(host: str = LOOPBACK) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def has_display() -> bool:
    """True where a native window can open (an X or Wayland display is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _die_with_parent() -> None:  # runs in the child before exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def _wait_listening(proc: subprocess.Popen, host: str, ports: list[int], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    pending = list(ports)
    while pending:
        if proc.poll() is not None:
            raise RuntimeError(f"rerun exited with status {proc.returncode} before listening")
        port = pending[0]
        try:
            with socket.create_connection((host, port), timeout=0.2):
                pending.pop(0)
                continue
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(f"rerun did not listen on {host}:{port} within {timeout:g} s")
        time.sleep(0.05)


class _Child:
    """A rerun child whose gRPC server listens on ``bind``:``grpc_port`` (set before __init__),
    started and waited for until every port of ``ports`` listens."""

    bind: str
    grpc_port: int

    def __init__(
        self, argv: list[str], log_path: Path | None, ports: list[int], timeout: float
    ) -> None:
        self._log = open(log_path, "ab") if log_path is not None else subprocess.DEVNULL  # noqa: SIM115
        self.proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent,
        )
        try:
            _wait_listening(self.proc, self.bind, ports, timeout)
        except RuntimeError:
            self.close()
            raise

    @property
    def pid(self) -> int:
        return self.proc.pid

    def close(self, timeout: float = 5.0) -> None:
        """SIGTERM, then SIGKILL after timeout. Idempotent."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        if self._log is not subprocess.DEVNULL:
            self._log.close()
            self._log = subprocess.DEVNULL

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{self.bind}:{self.grpc_port}/proxy"

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class WebViewer(_Child):
    """``rerun --serve-web`` on ``bind`` (127.0.0.1): SDKs stream to ``grpc_url``, a browser
    opens ``url``. ``recordings``: .rrd files the server loads and serves as well."""

    def __init__(
        self,
        *,
        bind: str = LOOPBACK,
        grpc_port: int | None = None,
        web_port: int | None = None,
        memory_limit: str = "1GiB",
        recordings: tuple[str | Path, ...] = (),
        log_path: Path | None = None,
        timeout: float = 30.0,
    ) -> None:
        self.bind = bind
        self.grpc_port = grpc_port or free_port(bind)
        self.web_port = web_port or free_port(bind)
        argv = [
            rerun_binary(),
            "--serve-web",
            "--bind",
            bind,
            "--port",
            str(self.grpc_port),
            "--web-viewer-port",
            str(self.web_port),
            "--server-memory-limit",
            memory_limit,
            *(str(r) for r in recordings),
        ]
        super().__init__(argv, log_path, [self.grpc_port, self.web_port], timeout)

    @property
    def url(self) -> str:
        """The web viewer, opened on this server's stream."""
        return f"http://{self.bind}:{self.web_port}/?url={quote(self.grpc_url, safe='')}"


class NativeViewer(_Child):
    """The native viewer (a window: needs a display), its gRPC server on ``bind``."""

    def __init__(
        self,
        *,
        bind: str = LOOPBACK,
        grpc_port: int | None = None,
        memory_limit: str = "2GiB",
        log_path: Path | None = None,
        timeout: float = 30.0,
    ) -> None:
        self.bind = bind
        self.grpc_port = grpc_port or free_port(bind)
        argv = [
            rerun_binary(),
            "--bind",
            bind,
            "--port",
            str(self.grpc_port),
            "--memory-limit",
            memory_limit,
            "--expect-data-soon",
        ]
        super().__init__(argv, log_path, [self.grpc_port], timeout)


def optimize_rrd(path: str | Path, timeout: float = 120.0) -> bool:
    """Compact a finished .rrd in place (``rerun rrd optimize``; recording and blueprint are
    kept). False, and the file untouched, if it failed or took longer than timeout."""
    path = Path(path)
    tmp = path.with_name(f".tmp-{path.name}")  # a run folder's marker skips .tmp- files
    try:
        done = subprocess.run(
            [rerun_binary(), "rrd", "optimize", str(path), "-o", str(tmp)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            timeout=timeout,
            preexec_fn=_die_with_parent,
        )
        ok = done.returncode == 0 and tmp.exists() and tmp.stat().st_size > 0
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    if ok:
        tmp.replace(path)
    else:
        tmp.unlink(missing_ok=True)
    return ok
