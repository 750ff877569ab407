"""What every ``oilpipe`` command shares: one-line errors, output directories, SIGTERM as SIGINT."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
from pathlib import Path

from oilline.config import ConfigError, one_line

__all__ = ["OneLineParser", "check_out_dir", "interruptible", "signalled", "terminate_like_interrupt",
           "terminated_by", "one_line"]

_terminated: list[int] = []
_interrupted: list[int] = []


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (``PROG: error: ...``), exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def check_out_dir(path: Path | str, option: str = "--out") -> Path:
    """Create the output directory (and parents) and prove it writable, before any long work.

    Raises :class:`ConfigError` with one line naming the directory and the reason.
    """
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ConfigError(f"{option} {out}: exists and is not a directory") from None
    except OSError as exc:
        raise ConfigError(f"{option} {out}: cannot create it ({exc.strerror or exc})") from None
    if not out.is_dir():
        raise ConfigError(f"{option} {out}: exists and is not a directory")
    try:
        with tempfile.NamedTemporaryFile(dir=out, prefix=".oilpipe-write-check-"):
            pass
    except OSError as exc:
        raise ConfigError(f"{option} {out}: cannot write there ({exc.strerror or exc})") from None
    return out


def _on_sigterm(signum, frame) -> None:
    if _terminated:  # a second one while we clean up: the cleanup goes on
        return
    _terminated.append(signum)
    raise KeyboardInterrupt


def _on_sigint(signum, frame) -> None:
    if _interrupted:  # a second one while we clean up: the cleanup goes on
        return
    _interrupted.append(signum)
    raise KeyboardInterrupt


def terminate_like_interrupt() -> None:
    """SIGTERM raises KeyboardInterrupt in the main thread, as SIGINT does: ``finally`` blocks run.

    SIGINT gets a handler of ours too, not Python's default one: ``asyncio.run`` replaces only the
    default one, by a handler that cancels its main task, and a cancellation that a library's
    ``wait_for`` swallows (more likely on a loaded machine) would leave ``oilpipe hil``'s operator
    client running. KeyboardInterrupt raised in the loop ends it whatever a task does. Commands with
    an event loop of their own (plant, controller) replace both with their loop's handler while they
    run; each handles both signals alike.
    """
    if os.name == "posix":
        signal.signal(signal.SIGTERM, _on_sigterm)
        signal.signal(signal.SIGINT, _on_sigint)


def signalled() -> bool:
    """A SIGINT or SIGTERM has come (whether or not its KeyboardInterrupt got through)."""
    return bool(_terminated or _interrupted)


def interruptible(progress):
    """``progress`` (or none) for a long pure computation, which also raises KeyboardInterrupt once a
    signal has come: a signal handler's exception raised while Python runs a ``__del__`` or a callback
    is printed and dropped ("Exception ignored"), and the run would go on to its end. Checked every cycle,
    so the command stops within one cycle whatever swallowed the first one."""

    def check(done: int, total: int) -> None:
        if signalled():
            raise KeyboardInterrupt
        if progress is not None:
            progress(done, total)

    return check


def terminated_by() -> int | None:
    """The signal that ended the command (SIGTERM), or None (SIGINT or none)."""
    return _terminated[0] if _terminated else None


def print_error(prog: str, message: str) -> None:
    print(f"{prog}: {one_line(message)}", file=sys.stderr, flush=True)
