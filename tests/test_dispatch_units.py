"""Pieces of the dispatch server without a network: users file and tool, alarm state, config."""

from __future__ import annotations

import base64
import hashlib
import io
import os
import time

import pytest

from controller.service.dispatch.alarms import AlarmBook, AlarmDef, Verdict, _high
from controller.service.dispatch.config import DispatchConfig, load_dispatch_config
from controller.service.dispatch.space import unece_unit_id
from controller.service.dispatch.users import (
    UserRecord,
    UserStore,
    hash_password,
    main,
    read_users,
    verify_password,
    write_users,
)
from oilline.config import ConfigError, default_config_dir


def test_password_hashes_verify_and_never_store_the_password():
    h = hash_password("correct horse battery")
    assert h.startswith("scrypt$16384$8$1$") and "correct" not in h
    assert verify_password("correct horse battery", h)
    assert not verify_password("correct horse batterx", h)
    assert hash_password("same", salt=b"s" * 16) == hash_password("same", salt=b"s" * 16)
    assert hash_password("same") != hash_password("same")  # a fresh salt each time
    # pbkdf2-sha256 hashes (as other tools write them) verify too.
    salt = b"0123456789abcdef"
    dk = hashlib.pbkdf2_hmac("sha256", b"pw-for-pbkdf2", salt, 1000)
    enc = f"pbkdf2_sha256$1000${base64.b64encode(salt).decode()}${base64.b64encode(dk).decode()}"
    assert verify_password("pw-for-pbkdf2", enc) and not verify_password("other", enc)
    assert not verify_password("x", "plain-text") and not verify_password("x", "scrypt$bad")


def test_users_file_refuses_plain_text_and_unknown_roles(tmp_path):
    p = tmp_path / "users.toml"
    p.write_text('[[users]]\nname = "a"\nrole = "operator"\npassword = "hunter2"\n')
    with pytest.raises(ValueError, match="never plain text"):
        read_users(p)
    p.write_text(f'[[users]]\nname = "a"\nrole = "admin"\npassword = "{hash_password("x")}"\n')
    with pytest.raises(ValueError, match="roles are"):
        read_users(p)
    assert read_users(tmp_path / "missing.toml") == {}


def test_dispatch_user_tool_adds_lists_and_removes(tmp_path, monkeypatch, capsys):
    path = tmp_path / "pki" / "users.toml"
    monkeypatch.setattr("sys.stdin", io.StringIO("a-long-password\n"))
    assert main(["--file", str(path), "add", "alice", "--role", "operator", "--password-stdin"]) == 0
    assert os.stat(path).st_mode & 0o777 == 0o600
    users = read_users(path)
    assert users["alice"].role == "operator" and verify_password("a-long-password", users["alice"].password_hash)
    monkeypatch.setattr("sys.stdin", io.StringIO("short\n"))
    with pytest.raises(SystemExit, match="at least 10"):
        main(["--file", str(path), "add", "bob", "--role", "viewer", "--password-stdin"])
    assert main(["--file", str(path), "list"]) == 0
    assert "alice" in capsys.readouterr().out
    assert main(["--file", str(path), "remove", "alice"]) == 0
    assert read_users(path) == {}
    assert main(["--file", str(path), "remove", "alice"]) == 1


def test_user_store_reloads_and_locks_out(tmp_path):
    path = tmp_path / "users.toml"
    now = [1000.0]
    store = UserStore(path, max_failures=2, lockout_s=0.5, clock=lambda: now[0])
    assert store.authenticate("otto", "operator-password") is None  # no file: nobody
    write_users(path, {"otto": UserRecord("otto", "operator", hash_password("operator-password"))})
    os.utime(path, (time.time() + 5, time.time() + 5))  # a new mtime even within the clock's resolution
    assert store.authenticate("otto", "operator-password").role == "operator"
    assert store.authenticate("otto", "nope") is None
    assert store.authenticate("otto", "nope") is None  # second failure: locked out
    assert store.authenticate("otto", "operator-password") is None
    now[0] += 0.4
    assert store.authenticate("otto", "operator-password") is None  # still inside the lockout
    now[0] += 0.2
    assert store.authenticate("otto", "operator-password") is not None


def test_alarm_book_states_and_acknowledge():
    book = AlarmBook(["A"])
    assert book.update({"A": Verdict(True, 600, "near", "High")}, 1.0) == ["A"]
    s = book.states["A"]
    assert s.active and not s.acked and s.retain
    assert book.update({"A": Verdict(True, 600, "near, fresher", "High")}, 2.0) == []  # same state, no event
    assert book.update({"A": Verdict(True, 900, "above", "HighHigh")}, 3.0) == ["A"]  # escalation
    e1 = s.new_event()
    assert book.acknowledge("A", b"other", "otto") == "event_id"
    assert book.acknowledge("A", e1, "otto", "on it") == "ok"
    e2 = s.new_event()  # the acknowledgement's own event
    # Again, with the same EventId or the acknowledgement's: already acknowledged (not an unknown EventId).
    assert book.acknowledge("A", e1, "otto") == "already"
    assert book.acknowledge("A", e2, "otto") == "already"
    assert book.acknowledge("A", b"never", "otto") == "event_id"
    assert book.update({"A": None}, 4.0) == []  # not judged this cycle: the state stays
    assert book.update({"A": Verdict(False)}, 5.0) == ["A"]
    assert not s.active and s.acked and not s.retain
    assert book.update({"A": Verdict(True, 600, "near", "High")}, 6.0) == ["A"]
    assert not book.states["A"].acked  # a new activation needs a new acknowledgement
    e3 = s.new_event()
    assert book.acknowledge("A", e2, "otto") == "event_id"  # an older event of an unacknowledged condition
    assert book.acknowledge("A", e3, "otto") == "ok"
    assert book.acknowledge("B", None, "otto") == "unknown"


def test_a_new_cause_of_an_active_alarm_is_a_new_event_fresher_numbers_are_not():
    """The warm-restart state failed first, then the historian too: the operators' condition must name the
    historian (its Message is the last event's), and the new cause needs a new acknowledgement."""
    book = AlarmBook(["HistorianFault"])
    state_only = Verdict(True, 700, "state cannot be saved", cause="state")
    assert book.update({"HistorianFault": state_only}, 1.0) == ["HistorianFault"]
    s = book.states["HistorianFault"]
    assert book.acknowledge("HistorianFault", s.new_event(), "otto") == "ok"
    assert book.update({"HistorianFault": state_only}, 2.0) == []
    both = Verdict(True, 700, "historian cannot write: 3 rows waiting; state cannot be saved", cause="historian+state")
    assert book.update({"HistorianFault": both}, 3.0) == ["HistorianFault"]
    assert s.message.startswith("historian cannot write") and not s.acked
    fresher = Verdict(True, 700, "historian cannot write: 9 rows waiting; state cannot be saved",
                      cause="historian+state")
    assert book.update({"HistorianFault": fresher}, 4.0) == []  # the backlog's count is no new event
    assert s.message.startswith("historian cannot write: 9")
    assert book.update({"HistorianFault": state_only}, 5.0) == ["HistorianFault"]  # the historian writes again
    assert book.update({"HistorianFault": Verdict(False)}, 6.0) == ["HistorianFault"]
    assert s.cause == ""


def test_limit_alarm_levels_with_hysteresis():
    d = AlarmDef("X", "p", "limit", "process", "", {"HighLimit": 38.0, "HighHighLimit": 40.0})
    assert not _high(37.9, d, "", "p", "bar").active
    assert _high(38.0, d, "", "p", "bar").level == "High"
    assert _high(40.1, d, "High", "p", "bar").level == "HighHigh"
    assert _high(39.9, d, "HighHigh", "p", "bar").level == "HighHigh"  # within 0.2 bar of the limit
    assert _high(39.7, d, "HighHigh", "p", "bar").level == "High"
    assert _high(37.9, d, "High", "p", "bar").active  # hysteresis below the High limit
    assert not _high(37.7, d, "High", "p", "bar").active


def test_dispatch_toml_restates_the_defaults_and_refuses_misspelt_keys(tmp_path):
    assert load_dispatch_config(default_config_dir() / "dispatch.toml") == DispatchConfig()
    assert DispatchConfig().security.allow_none_endpoint is False
    assert DispatchConfig().security.anonymous_viewer is False
    bad = tmp_path / "dispatch.toml"
    bad.write_text("[security]\nallow_none_endpont = true\n")
    with pytest.raises(ConfigError, match="allow_none_endpont"):
        load_dispatch_config(bad)


def test_unece_unit_ids():
    # OPC UA Part 8, EUInformation.UnitId: the ASCII bytes of the UNECE common code, big-endian.
    assert unece_unit_id("MQS") == 5067091
    assert unece_unit_id("BAR") == 4342098
    assert unece_unit_id("C26") == 4403766


def test_example_users_file_reads_and_lets_nobody_in(tmp_path):
    example = default_config_dir() / "users.example.toml"
    users = read_users(example)
    assert {u.role for u in users.values()} == {"viewer", "operator", "engineer"}
    store = UserStore(example)
    for name in users:
        for guess in ("", "PLACEHOLDER", name, "password"):
            assert store.authenticate(name, guess) is None


def test_every_variable_and_alarm_is_documented():
    from controller.service.dispatch.alarms import alarm_definitions
    from controller.service.dispatch.config import AlarmConfig
    from controller.service.dispatch.space import pipeline_methods, pipeline_variables
    from controller.validation import default_ranges
    from oilline.config import PlantConfig

    doc = (default_config_dir().parent / "docs" / "dispatch-opcua.md").read_text()
    plant = PlantConfig()
    paths = [v.path for v in pipeline_variables(plant, default_ranges(plant.pipeline), 2.0)]
    paths = [p.replace("NPS2", "NPS1") for p in paths]  # NPS2 is documented as "the same six"
    missing = [p for p in paths + [m.path for m in pipeline_methods()] if f"`{p}`" not in doc]
    missing += [d.name for d in alarm_definitions(plant, AlarmConfig())
                if d.name not in doc and d.name.replace("NPS2", "NPS1") not in doc]
    assert not missing, f"not in docs/dispatch-opcua.md: {missing}"


def test_empty_trust_store_refuses_every_client_instead_of_crashing(tmp_path):
    import asyncio

    from asyncua import ua
    from asyncua.ua.uaerrors import UaError
    from cryptography import x509
    from test_dispatch_harness import make_client_certificate

    from controller.service.dispatch.security import ClientTrust

    cert_path, _ = make_client_certificate(tmp_path / "clients", "someone")
    cert = x509.load_der_x509_certificate(cert_path.read_bytes())
    trust = ClientTrust(tmp_path / "trusted", tmp_path / "crl", tmp_path / "rejected")

    async def check() -> int:
        await trust.load()  # an empty trusted/ must not stop the server
        try:
            await trust.validate(cert, ua.ApplicationDescription())
        except UaError as exc:
            return exc.code
        return 0

    assert asyncio.run(check()) == ua.StatusCodes.BadCertificateUntrusted
    assert trust.refused == 1 and list((tmp_path / "rejected").iterdir())
