"""The users file (argon2 hashes, roles, mode 0600), `apc-gateway hmi-user`, sessions,
CSRF tokens and the login throttle (injected clocks), the alarm rule and the journal."""

from __future__ import annotations

import io
import json
import stat

import pytest

from apc_gateway.cli import main
from apc_gateway.hmi.journal import Journal, alarm_id, is_alarm
from apc_gateway.hmi.sessions import LoginThrottle, SessionStore, same_token
from apc_gateway.hmi.users import UsersFileError, UserStore, has_role, write_user


def test_hmi_user_add_list_remove(tmp_path, capsys, monkeypatch):
    path = tmp_path / "etc" / "users.json"
    monkeypatch.setattr("sys.stdin", io.StringIO("s3cret-pass\n"))
    assert main(["hmi-user", "add", "ann", "--role", "operator", "--users", str(path)]) == 0
    assert "added ann (operator)" in capsys.readouterr().out
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    text = path.read_text()
    assert "s3cret-pass" not in text and "$argon2id$" in text
    doc = json.loads(text)
    assert doc["schema"] == "apc-gateway/hmi-users/1" and doc["users"]["ann"]["role"] == "operator"
    store = UserStore(path)
    assert store.verify("ann", "s3cret-pass").role == "operator"
    assert store.verify("ann", "s3cret-pasS") is None and store.verify("bob", "x" * 9) is None

    monkeypatch.setattr("sys.stdin", io.StringIO("another-pass\n"))
    assert main(["hmi-user", "add", "ann", "--role", "engineer", "--users", str(path)]) == 0
    assert "updated ann (engineer)" in capsys.readouterr().out
    assert store.get("ann").role == "engineer"  # re-read: the change counts at once
    assert store.verify("ann", "s3cret-pass") is None
    assert main(["hmi-user", "list", "--users", str(path)]) == 0
    assert capsys.readouterr().out == "ann\tengineer\n"
    assert main(["hmi-user", "remove", "ann", "--users", str(path)]) == 0
    capsys.readouterr()
    assert store.get("ann") is None

    for argv, stdin, message in (
        (["add", "bob", "--role", "admin"], "password1\n", "invalid choice: 'admin'"),
        (["add", "bo b", "--role", "viewer"], "password1\n", "invalid user name"),
        (["add", "bob", "--role", "viewer"], "short\n", "at least 8 characters"),
        (["add", "bob", "--role", "viewer"], "", "at least 8 characters"),
        (["remove", "nobody"], "", "no user 'nobody'"),
    ):
        monkeypatch.setattr("sys.stdin", io.StringIO(stdin))
        assert main(["hmi-user", *argv, "--users", str(path)]) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (argv, err)
    path.write_text("{not json")
    assert main(["hmi-user", "list", "--users", str(path)]) == 2
    assert "not JSON" in capsys.readouterr().err


def test_roles_and_a_broken_file_keeps_the_last_good_users(tmp_path):
    assert has_role("engineer", "operator") and has_role("operator", "operator")
    assert not has_role("viewer", "operator") and not has_role("root", "viewer")
    path = tmp_path / "users.json"
    write_user(path, "vic", "viewer", "viewer-pass1")
    store = UserStore(path)
    path.write_text("garbage")  # a bad edit while the HMI runs
    assert store.get("vic").role == "viewer"
    path.unlink()
    with pytest.raises(UsersFileError, match="no such users file"):
        UserStore(path)


def test_sessions_expire_and_tokens_compare():
    now = [1000.0]
    sessions = SessionStore(idle_s=60, max_age_s=300, clock=lambda: now[0])
    s = sessions.create("ann", "127.0.0.1")
    assert sessions.get(s.id) is s and len(s.csrf) >= 40 and s.csrf != s.id
    now[0] += 59
    assert sessions.get(s.id) is s  # touched
    now[0] += 59
    assert sessions.alive(s)
    now[0] += 61
    assert sessions.get(s.id) is None and not sessions.alive(s)
    s2 = sessions.create("ann")
    for _ in range(6):
        now[0] += 55
        sessions.get(s2.id)
    assert sessions.get(s2.id) is None  # max age
    s3 = sessions.create("vic")
    assert sessions.end_user("vic") == 1 and sessions.get(s3.id) is None
    assert same_token("abc", "abc") and not same_token("abc", "abd")
    assert not same_token(None, "x") and not same_token("", "")


def test_login_throttle_doubles_and_clears():
    now = [0.0]
    t = LoginThrottle(free=3, base_s=2.0, max_s=10.0, clock=lambda: now[0])
    for _ in range(3):
        assert t.wait_s("user:ann") == 0
        t.failed("user:ann", "peer:1")
    assert t.wait_s("user:ann") == pytest.approx(2.0)
    t.failed("user:ann")
    assert t.wait_s("user:ann") == pytest.approx(4.0)
    now[0] += 4.0
    assert t.wait_s("user:ann") == 0
    for _ in range(5):
        t.failed("user:ann")
    assert t.wait_s("user:ann") == pytest.approx(10.0)  # capped
    assert t.wait_s("user:bob", "peer:1") == 0  # the address's lock-out (2 s) is over
    t.succeeded("user:ann")
    assert t.wait_s("user:ann") == 0


def test_alarm_rule_and_journal(tmp_path, caplog):
    fault = {
        "site": "lab",
        "loop": "t1",
        "seq": 6,
        "time": 17.5,
        "kind": "fault",
        "severity": "error",
        "message": "bad measurement",
    }
    assert is_alarm(fault)
    assert is_alarm({**fault, "kind": "mode_change", "severity": "warning"})
    assert not is_alarm({**fault, "severity": "info"})
    assert not is_alarm({**fault, "kind": "command_rejected", "severity": "warning"})
    assert alarm_id(fault) == "lab/t1/6@17.5" == alarm_id({**fault, "time": 17.5})
    caplog.set_level("INFO", logger="apc_gateway.audit")
    journal = Journal(tmp_path / "hmi.sqlite")
    assert journal.acknowledge(fault, "ann@hmi", now=20.0)
    assert not journal.acknowledge(fault, "vic@hmi", now=21.0)  # once
    rec = journal.audit(
        "alarm_acknowledged",
        "ann@hmi",
        "alarm fault",
        site="lab",
        loop="t1",
        now=20.0,
        rid=alarm_id(fault),
    )
    journal.close()
    again = Journal(tmp_path / "hmi.sqlite")  # stored: survives a restart
    assert again.all_acks() == {"lab/t1/6@17.5": {"by": "ann@hmi", "at": 20.0}}
    assert again.audit_records(0, 100) == [rec]
    line = next(r.getMessage() for r in caplog.records if r.name == "apc_gateway.audit")
    record = json.loads(line.split("AUDIT ", 1)[1])
    assert list(record) == [
        "site",
        "loop",
        "time",
        "kind",
        "who",
        "what",
        "old",
        "new",
        "outcome",
        "reason",
        "id",
    ]
    again.close()


def test_group_readable_only_as_a_systemd_credential(tmp_path, monkeypatch):
    path = tmp_path / "users.json"
    write_user(path, "ann", "operator", "operator-pass")
    path.chmod(0o440)  # how systemd's LoadCredential= hands the file over
    monkeypatch.delenv("CREDENTIALS_DIRECTORY", raising=False)
    with pytest.raises(UsersFileError, match="readable by others"):
        UserStore(path)
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(tmp_path))
    assert UserStore(path).get("ann").role == "operator"
    path.chmod(0o444)  # others: never
    with pytest.raises(UsersFileError, match="readable by others"):
        UserStore(path)
    path.chmod(0o460)  # group-writable: never
    with pytest.raises(UsersFileError, match="readable by others"):
        UserStore(path)


def test_browser_tests_skip_only_without_chromium_and_never_in_ci(monkeypatch):
    import hmi_procs

    monkeypatch.setattr(hmi_procs.shutil, "which", lambda name: None)
    monkeypatch.delenv("APC_REQUIRE_CHROMIUM", raising=False)
    with pytest.raises(pytest.skip.Exception, match=r"^chromium not installed \(apt-get"):
        hmi_procs.chromium_or_skip()
    monkeypatch.setenv("APC_REQUIRE_CHROMIUM", "1")
    with pytest.raises(pytest.fail.Exception, match="chromium not installed"):
        hmi_procs.chromium_or_skip()
    monkeypatch.setattr(hmi_procs.shutil, "which", lambda name: f"/usr/bin/{name}")
    assert hmi_procs.chromium_or_skip() == "/usr/bin/chromium"
