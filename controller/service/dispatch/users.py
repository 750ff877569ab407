"""Dispatch users: names, roles and scrypt password hashes in a TOML file, and the tool that writes it.

The file (``security.users_file`` of ``config/dispatch.toml``)::

    [[users]]
    name = "alice"
    role = "operator"
    password = "scrypt$16384$8$1$<salt, base64>$<hash, base64>"

There is no default user and no default password: a server whose file is
missing or empty lets nobody in (anonymous viewers only when configured).
Create users with::

    python -m controller.service.dispatch.users add alice --role operator
    python -m controller.service.dispatch.users list
    python -m controller.service.dispatch.users remove alice

Roles, each including the one before: ``viewer`` (read, browse, history,
subscriptions), ``operator`` (setpoint, mode, manual speeds, start, stop,
acknowledge), ``engineer`` (tuning values).
"""

from __future__ import annotations

import argparse
import base64
import functools
import getpass
import hashlib
import hmac
import logging
import os
import re
import secrets
import sys
import time
import tomllib
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

__all__ = [
    "ROLES",
    "Role",
    "UserRecord",
    "UserStore",
    "hash_password",
    "verify_password",
    "read_users",
    "write_users",
    "add_arguments",
    "run",
    "main",
]

log = logging.getLogger(__name__)

Role = Literal["viewer", "operator", "engineer"]
ROLES: tuple[Role, ...] = ("viewer", "operator", "engineer")
NAME_RE = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")
MIN_PASSWORD_LEN = 10

# scrypt cost: n = 2^14, r = 8 -> 16 MiB and some 40 ms per hash on this machine.
_SCRYPT_N, _SCRYPT_R, _SCRYPT_P, _DKLEN = 2**14, 8, 1, 32


def _b64(b: bytes) -> str:
    return base64.b64encode(b).decode("ascii")


def hash_password(password: str, salt: bytes | None = None) -> str:
    """``scrypt$n$r$p$salt$hash`` of a password (a new random salt unless given)."""
    salt = salt if salt is not None else secrets.token_bytes(16)
    digest = hashlib.scrypt(
        password.encode("utf-8"), salt=salt, n=_SCRYPT_N, r=_SCRYPT_R, p=_SCRYPT_P, dklen=_DKLEN, maxmem=64 * 2**20
    )
    return f"scrypt${_SCRYPT_N}${_SCRYPT_R}${_SCRYPT_P}${_b64(salt)}${_b64(digest)}"


def verify_password(password: str, encoded: str) -> bool:
    """Constant-time check of a password against ``scrypt$...`` or ``pbkdf2_sha256$iterations$salt$hash``."""
    try:
        parts = encoded.split("$")
        if parts[0] == "scrypt" and len(parts) == 6:
            n, r, p = int(parts[1]), int(parts[2]), int(parts[3])
            salt, want = base64.b64decode(parts[4]), base64.b64decode(parts[5])
            got = hashlib.scrypt(password.encode("utf-8"), salt=salt, n=n, r=r, p=p, dklen=len(want),
                                 maxmem=256 * 2**20)
        elif parts[0] == "pbkdf2_sha256" and len(parts) == 4:
            salt, want = base64.b64decode(parts[2]), base64.b64decode(parts[3])
            got = hashlib.pbkdf2_hmac("sha256", password.encode("utf-8"), salt, int(parts[1]), len(want))
        else:
            return False
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(got, want)


@dataclass(frozen=True)
class UserRecord:
    name: str
    role: Role
    password_hash: str


def read_users(path: Path) -> dict[str, UserRecord]:
    """The users of a file; a missing file has none. Raises ValueError on a malformed file."""
    if not path.exists():
        return {}
    with open(path, "rb") as fh:
        doc = tomllib.load(fh)
    unknown = set(doc) - {"users"}
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)}")
    users: dict[str, UserRecord] = {}
    for i, entry in enumerate(doc.get("users", [])):
        if set(entry) != {"name", "role", "password"}:
            raise ValueError(f"{path}: users[{i}] needs exactly name, role, password")
        name, role, pw = entry["name"], entry["role"], entry["password"]
        if not isinstance(name, str) or not NAME_RE.match(name):
            raise ValueError(f"{path}: users[{i}].name {name!r} is not a valid user name")
        if role not in ROLES:
            raise ValueError(f"{path}: users[{i}].role {role!r}; roles are {', '.join(ROLES)}")
        if not isinstance(pw, str) or not pw.startswith(("scrypt$", "pbkdf2_sha256$")):
            raise ValueError(f"{path}: users[{i}].password must be a scrypt or pbkdf2_sha256 hash, never plain text")
        if name in users:
            raise ValueError(f"{path}: user {name!r} appears twice")
        users[name] = UserRecord(name, role, pw)
    return users


def write_users(path: Path, users: dict[str, UserRecord]) -> None:
    """Write the file atomically, readable by its owner only."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [
        "# oilpipe dispatch users: written by `python -m controller.service.dispatch.users`.",
        "# Passwords are scrypt hashes; roles: viewer, operator, engineer.",
        "",
    ]
    for u in sorted(users.values(), key=lambda u: u.name):
        lines += ["[[users]]", f'name = "{u.name}"', f'role = "{u.role}"', f'password = "{u.password_hash}"', ""]
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write("\n".join(lines))
    os.replace(tmp, path)


@dataclass
class _Failures:
    count: int = 0
    first: float = 0.0
    locked_until: float = 0.0


MAX_TRACKED_NAMES = 10000
"""Failure records kept (known and made-up names alike); the oldest go first."""
TRUSTED_ADDRESS_S = 86400.0
"""An address a user signed in from within this long is exempt from that user name's lockout. [s]"""


@dataclass
class UserStore:
    """The users file, reloaded when it changes, with a lockout after repeated failures.

    A user name (known or not: a made-up name is counted like a real one)
    with ``max_failures`` failed sign-ins within ``lockout_s`` is locked
    for ``lockout_s``, except from the client addresses this user signed in
    from within the last day (so an attacker guessing an operator's
    password does not lock the operator's own station out). The password
    check itself (:func:`verify_password`) is CPU work the dispatch server
    runs off its loop; :meth:`authenticate` does it inline (tools, tests).
    A successful login is remembered (keyed by an HMAC under a per-process
    key, never the password) so a reconnecting client does not pay the
    scrypt cost again.
    """

    path: Path
    max_failures: int = 5
    lockout_s: float = 60.0
    clock: Callable[[], float] = time.monotonic
    """The lockout's clock (monotonic seconds); a test injects its own."""
    _users: dict[str, UserRecord] = field(default_factory=dict, init=False)
    _mtime: float | None = field(default=None, init=False)
    _loaded: bool = field(default=False, init=False)
    _key: bytes = field(default_factory=lambda: secrets.token_bytes(32), init=False, repr=False)
    _good: dict[str, bytes] = field(default_factory=dict, init=False, repr=False)
    _failures: OrderedDict[str, _Failures] = field(default_factory=OrderedDict, init=False)
    _trusted: dict[str, dict[str, float]] = field(default_factory=dict, init=False)

    def reload(self) -> None:
        try:
            mtime = self.path.stat().st_mtime
        except FileNotFoundError:
            mtime = None
        if self._loaded and mtime == self._mtime:
            return
        self._loaded = True
        try:
            self._users = read_users(self.path)
        except (ValueError, tomllib.TOMLDecodeError) as exc:
            log.error("users file %s not loaded, nobody may log in: %s", self.path, exc)
            self._users = {}
        self._mtime = mtime
        self._good.clear()
        if not self._users:
            log.warning("no dispatch users in %s: create one with "
                        "`python -m controller.service.dispatch.users add NAME --role ROLE`", self.path)

    @property
    def users(self) -> dict[str, UserRecord]:
        self.reload()
        return dict(self._users)

    # The steps of a sign-in (the dispatch server runs the hash between them, off its loop) ----------
    def locked(self, name: str, address: str | None = None) -> float:
        """Seconds the user name stays locked for this address (0: it may try)."""
        f = self._failures.get(name)
        if f is None:
            return 0.0
        left = f.locked_until - self.clock()
        if left <= 0:
            return 0.0
        if address is not None and self.clock() - self._trusted.get(name, {}).get(address, -1e18) \
                < TRUSTED_ADDRESS_S:
            return 0.0
        return left

    def lookup(self, name: str) -> UserRecord | None:
        self.reload()
        return self._users.get(name)

    def _token(self, name: str, password: str) -> bytes:
        return hmac.new(self._key, f"{name}\0{password}".encode(), hashlib.sha256).digest()

    def cached(self, name: str, password: str) -> UserRecord | None:
        """The user when this very name and password signed in before (no hash needed)."""
        rec = self.lookup(name)
        if rec is not None and hmac.compare_digest(self._good.get(name, b""), self._token(name, password)):
            return rec
        return None

    def hash_of(self, name: str) -> str:
        """The stored hash, or a dummy one for an unknown name (the same cost: no enumeration by timing)."""
        rec = self.lookup(name)
        return rec.password_hash if rec is not None else _dummy_hash()

    def succeeded(self, name: str, password: str, address: str | None = None) -> None:
        self._good[name] = self._token(name, password)
        self._failures.pop(name, None)
        if address is not None:
            seen = self._trusted.setdefault(name, {})
            seen[address] = self.clock()
            if len(seen) > 64:
                del seen[min(seen, key=seen.get)]

    def failed(self, name: str) -> bool:
        """Count a failure of this name; True when it locks the name out."""
        now = self.clock()
        f = self._failures.pop(name, None) or _Failures(first=now)
        self._failures[name] = f
        while len(self._failures) > MAX_TRACKED_NAMES:
            self._failures.popitem(last=False)
        if now - f.first > max(self.lockout_s, 1.0):
            f.count, f.first = 0, now
        f.count += 1
        if f.count >= self.max_failures:
            f.locked_until = now + self.lockout_s
            f.count = 0
            log.warning("user %r locked out for %.0f s after %d failed logins", name, self.lockout_s,
                        self.max_failures)
            return True
        return False

    def authenticate(self, name: str, password: str, address: str | None = None) -> UserRecord | None:
        """The user if name and password match and the user is not locked out; else None (hash inline)."""
        left = self.locked(name, address)
        if left > 0:
            log.warning("login of %r refused: locked out for %.0f s more", name, left)
            return None
        rec = self.cached(name, password)
        if rec is not None:
            return rec
        rec = self.lookup(name)
        if verify_password(password, self.hash_of(name)) and rec is not None:
            self.succeeded(name, password, address)
            return rec
        self.failed(name)
        return None


@functools.cache
def _dummy_hash() -> str:
    return hash_password("not a password of anybody", salt=b"\0" * 16)


# ---------------------------------------------------------------------------- the tool
def _default_users_file() -> Path:
    from controller.service.dispatch.config import load_dispatch_config

    return load_dispatch_config().security.users_file


def _read_new_password(args: argparse.Namespace) -> str:
    if args.password_stdin:
        pw = sys.stdin.readline().rstrip("\n")
    else:
        pw = getpass.getpass("password: ")
        if getpass.getpass("again: ") != pw:
            raise SystemExit("passwords differ")
    if len(pw) < MIN_PASSWORD_LEN:
        raise SystemExit(f"a password needs at least {MIN_PASSWORD_LEN} characters")
    return pw


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--file", type=Path, default=None, help="users file (default: security.users_file of dispatch.toml)")
    sub = p.add_subparsers(dest="action", required=True)
    a = sub.add_parser("add", help="add a user or replace its role and password")
    a.add_argument("name")
    a.add_argument("--role", choices=ROLES, required=True)
    a.add_argument("--password-stdin", action="store_true", help="read the password from the first line of stdin")
    r = sub.add_parser("remove", help="remove a user")
    r.add_argument("name")
    sub.add_parser("list", help="list users and roles")


def run(args: argparse.Namespace) -> int:
    path = args.file or _default_users_file()
    users = read_users(path)
    if args.action == "list":
        for u in sorted(users.values(), key=lambda u: u.name):
            print(f"{u.name:24s} {u.role}")
        return 0
    if args.action == "remove":
        if users.pop(args.name, None) is None:
            print(f"no user {args.name!r} in {path}", file=sys.stderr)
            return 1
        write_users(path, users)
        print(f"removed {args.name} from {path}")
        return 0
    if not NAME_RE.match(args.name):
        print(f"invalid user name {args.name!r} (letters, digits, _ . @ -; at most 64)", file=sys.stderr)
        return 2
    users[args.name] = UserRecord(args.name, args.role, hash_password(_read_new_password(args)))
    write_users(path, users)
    print(f"{args.name} ({args.role}) written to {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m controller.service.dispatch.users",
                                     description="manage the users of the dispatch OPC UA server")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
