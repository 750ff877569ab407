"""Helpers of the tests of the shipped commands (test_shipped_*.py): real processes, no fixed sleeps."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from test_service_support import free_port, wait_until  # noqa: F401 (the shipped tests import them from here)

ROOT = Path(__file__).resolve().parents[1]


def oilpipe(*args: str, timeout: float = 120, cwd: Path | str | None = None, env: dict | None = None
            ) -> subprocess.CompletedProcess:
    """``oilpipe ARGS`` (as ``python -m oilpipe.cli``), captured."""
    return subprocess.run([sys.executable, "-m", "oilpipe.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd or ROOT, env=env)


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    """The process failed with exit code 2 and one line on stderr, no traceback; that line."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return lines[0]


class Proc:
    """A child process in its own session; stdout piped (JSON lines), stderr to a file."""

    def __init__(self, argv: list[str], cwd: Path | str | None = None, env: dict | None = None):
        self.argv = argv
        self.err = tempfile.TemporaryFile()
        self.popen = subprocess.Popen(argv, cwd=cwd or ROOT, env=env, stdout=subprocess.PIPE, stderr=self.err,
                                      text=True, start_new_session=True)
        self.lines: list[str] = []

    def read_line(self, timeout_s: float = 60.0) -> str:
        ready, _, _ = select.select([self.popen.stdout], [], [], timeout_s)
        line = self.popen.stdout.readline() if ready else ""  # type: ignore[union-attr]
        if not line:
            raise AssertionError(f"{self.argv[:4]}: no output line; stderr:\n{self.stderr()[-3000:]}")
        self.lines.append(line)
        return line

    def json_event(self, event: str, timeout_s: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.read_line(max(deadline - time.monotonic(), 0.01))
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and rec.get("event") == event:
                return rec
        raise AssertionError(f"{self.argv[:4]}: no {event!r} record")

    def stderr(self) -> str:
        self.err.seek(0)
        return self.err.read().decode(errors="replace")

    @property
    def alive(self) -> bool:
        return self.popen.poll() is None

    def signal(self, sig: int) -> None:
        self.popen.send_signal(sig)

    def wait(self, timeout_s: float = 30.0) -> int:
        return self.popen.wait(timeout_s)

    def close(self) -> None:
        if self.popen.poll() is None:
            with_group = os.getpgid(self.popen.pid) == self.popen.pid
            try:
                if with_group:
                    os.killpg(self.popen.pid, signal.SIGCONT)
                    os.killpg(self.popen.pid, signal.SIGTERM)
                else:
                    self.popen.terminate()
                self.popen.wait(10)
            except (subprocess.TimeoutExpired, ProcessLookupError):
                self.popen.kill()
                self.popen.wait(10)
        self.err.close()


def pid_alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass  # a line being written
    return out


STEADY = """
name = "steady"
description = "steady operation at 0.55 m3/s"
duration_s = {duration}
cycle_s = 2.0
start_from_rest = false
setpoint = [{{ t_s = 0.0, flow_m3_s = 0.55 }}]
viscosity = [{{ t_s = 0.0, m2_s = 4.0e-6 }}]
[noise]
flow_sigma_m3_s = 0.0
pressure_sigma_bar = 0.0
seed = 3
"""


def steady_scenario(path: Path, duration_s: float = 86400.0) -> Path:
    path.write_text(STEADY.format(duration=duration_s))
    return path
