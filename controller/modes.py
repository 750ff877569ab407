"""Operation modes (MTP-style, ISA-88-like states) and every transition between them.

The machine only decides; the core acts. Each transition is recorded with
time, cause and who asked, so the service can log and publish it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

__all__ = ["Mode", "Transition", "ModeMachine", "OPERATOR_COMMANDS"]


class Mode(StrEnum):
    STOPPED = "Stopped"
    STARTING = "Starting"
    AUTO = "Auto"
    FALLBACK = "Fallback"
    MANUAL = "Manual"
    STOPPING = "Stopping"


OPERATOR_COMMANDS = ("start", "stop", "auto", "manual", "fallback")

# Operator command -> states it is allowed from, and the state it leads to.
_ALLOWED: dict[str, tuple[frozenset[Mode], Mode]] = {
    "start": (frozenset({Mode.STOPPED}), Mode.STARTING),
    "stop": (frozenset({Mode.STARTING, Mode.AUTO, Mode.FALLBACK, Mode.MANUAL}), Mode.STOPPING),
    "auto": (frozenset({Mode.FALLBACK, Mode.MANUAL}), Mode.AUTO),
    "manual": (frozenset({Mode.AUTO, Mode.FALLBACK}), Mode.MANUAL),
    "fallback": (frozenset({Mode.AUTO, Mode.MANUAL}), Mode.FALLBACK),
}


@dataclass(frozen=True)
class Transition:
    t_s: float
    source: Mode
    target: Mode
    reason: str
    by: str
    """``operator:<user>``, ``controller`` or ``sequence``."""


@dataclass
class ModeMachine:
    mode: Mode = Mode.STOPPED
    reason: str = ""
    fallback_kind: str = ""
    """``pid`` or ``hold`` while in Fallback."""
    fallback_by_operator: bool = False
    since_s: float = 0.0
    history: list[Transition] = field(default_factory=list)

    def _go(self, target: Mode, t_s: float, reason: str, by: str) -> Transition:
        tr = Transition(t_s, self.mode, target, reason, by)
        self.history.append(tr)
        self.mode, self.reason, self.since_s = target, reason, t_s
        if target != Mode.FALLBACK:
            self.fallback_kind, self.fallback_by_operator = "", False
        return tr

    def allowed(self, command: str) -> bool:
        if command not in _ALLOWED:
            return False
        return self.mode in _ALLOWED[command][0]

    def request(self, command: str, t_s: float, user: str = "operator") -> Transition:
        """An operator command; raises ``PermissionError`` when the current state does not allow it."""
        if command not in _ALLOWED:
            raise ValueError(f"unknown command {command!r}; commands are {', '.join(OPERATOR_COMMANDS)}")
        sources, target = _ALLOWED[command]
        if self.mode not in sources:
            raise PermissionError(f"'{command}' is not allowed in state {self.mode}")
        tr = self._go(target, t_s, f"operator {command}", f"operator:{user}")
        if target == Mode.FALLBACK:
            self.fallback_kind, self.fallback_by_operator = "pid", True
        return tr

    def fall_back(self, kind: str, reason: str, t_s: float) -> Transition | None:
        """Automatic fallback (``pid`` or ``hold``); from Auto, or between kinds while in Fallback."""
        if self.mode == Mode.AUTO or (self.mode == Mode.FALLBACK and kind != self.fallback_kind):
            tr = self._go(Mode.FALLBACK, t_s, reason, "controller")
            self.fallback_kind, self.fallback_by_operator = kind, False
            return tr
        return None

    def protective_stop(self, reason: str, t_s: float) -> Transition | None:
        """The controller itself starts a controlled stop (a station tripped): from any running state."""
        if self.mode in (Mode.STARTING, Mode.AUTO, Mode.FALLBACK, Mode.MANUAL):
            return self._go(Mode.STOPPING, t_s, reason, "controller")
        return None

    def sequence_done(self, t_s: float, fallback_reason: str | None = None) -> Transition | None:
        """The start-up or the stop has ended; a start-up onto a line-up the operating controller cannot
        drive ends in the PID fallback (``fallback_reason``), not in Auto."""
        if self.mode == Mode.STARTING:
            if fallback_reason:
                tr = self._go(Mode.FALLBACK, t_s, f"start-up complete: {fallback_reason}", "sequence")
                self.fallback_kind, self.fallback_by_operator = "pid", False
                return tr
            return self._go(Mode.AUTO, t_s, "start-up complete", "sequence")
        if self.mode == Mode.STOPPING:
            return self._go(Mode.STOPPED, t_s, "stop complete", "sequence")
        return None

    def recover(self, t_s: float) -> Transition | None:
        """Automatic return to Auto after an automatic fallback has cleared."""
        if self.mode == Mode.FALLBACK and not self.fallback_by_operator:
            return self._go(Mode.AUTO, t_s, f"recovered from: {self.reason}", "controller")
        return None

    def force(self, target: Mode, t_s: float, reason: str) -> Transition:
        """Set a state without the operator rules: warm restart or initial state of a study."""
        return self._go(target, t_s, reason, "controller")
