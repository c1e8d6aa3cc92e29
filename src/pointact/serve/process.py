"""Run a policy server in a child process and wait until it listens (for tests, benchmarks, scripts)."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

logger = logging.getLogger(__name__)


class ServerProcess:
    """``with ServerProcess(["pointact", "serve", ckpt, "--port", "0"]) as srv: srv.port``.

    The command must accept ``--ready-file PATH`` (``pointact serve`` does; it is appended here)
    and write ``{"host", "port", "pid"}`` there once listening. Output goes to ``log_path``.
    ``stop()`` sends SIGTERM and waits; the child is killed if it does not exit in time.
    """

    def __init__(
        self,
        argv: list[str],
        ready_timeout_s: float = 120.0,
        log_path: str | os.PathLike | None = None,
        env: dict[str, str] | None = None,
        cwd: str | os.PathLike | None = None,
    ) -> None:
        if not argv:
            raise ValueError("argv must name the server command, e.g. [sys.executable, '-m', 'pointact.cli.main', 'serve', CKPT]")
        self._tmp = tempfile.TemporaryDirectory(prefix="pointact-serve-")
        self.ready_file = Path(self._tmp.name) / "ready.json"
        self.log_path = Path(log_path) if log_path is not None else Path(self._tmp.name) / "server.log"
        self.argv = [*argv, "--ready-file", str(self.ready_file)]
        self.ready_timeout_s = ready_timeout_s
        self._env = {**os.environ, **(env or {})}
        self._cwd = cwd
        self.proc: subprocess.Popen | None = None
        self.port: int | None = None
        self.host: str | None = None
        self.returncode: int | None = None

    def start(self, wait: bool = True) -> ServerProcess:
        """Launch the child; with ``wait`` (default) block until it listens (see :meth:`wait_ready`)."""
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            self.argv, stdout=self._log, stderr=subprocess.STDOUT, env=self._env, cwd=self._cwd
        )
        self._started_at = time.monotonic()
        return self.wait_ready() if wait else self

    def wait_ready(self) -> ServerProcess:
        """Block until the ready file appears (``ready_timeout_s`` from the launch); sets ``port``."""
        if self.proc is None:
            raise RuntimeError("call start() first")
        if self.port is not None:
            return self
        deadline = self._started_at + self.ready_timeout_s
        while not self.ready_file.exists():
            if self.proc.poll() is not None:
                self.stop()
                raise RuntimeError(f"server exited with code {self.proc.returncode} before listening:\n{self.log()}")
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"server not ready after {self.ready_timeout_s} s:\n{self.log()}")
            time.sleep(0.05)
        info = json.loads(self.ready_file.read_text())
        self.host, self.port = info["host"], int(info["port"])
        return self

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> int:
        """Signal the server, wait for it; returns its exit code (killed: negative)."""
        if self.proc is not None and self.returncode is None:
            if self.proc.poll() is None:
                self.proc.send_signal(sig)
                try:
                    self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    logger.warning("server pid %d ignored signal %d for %.0f s; killing it", self.proc.pid, sig, timeout_s)
                    self.proc.kill()
                    self.proc.wait()
            self.returncode = self.proc.returncode
            self._log.close()
        return self.returncode if self.returncode is not None else 0

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
        self._tmp.cleanup()


def python_module_argv(module: str, *args: str) -> list[str]:
    """``[sys.executable, "-m", module, *args]``."""
    return [sys.executable, "-m", module, *args]
