"""Helpers of the HMI tests: processes on 127.0.0.1 with free ports, an HTTP client with
cookies, Debian's chromium under Playwright (skipped with the reason when absent)."""

from __future__ import annotations

import http.client
import json
import os
import shutil
import socket
import ssl
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

import pytest

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
BROWSER_ARGS = [
    "--no-sandbox",
    "--headless",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait(
    predicate: Callable[[], Any], timeout: float, what: str, show: Callable[[], Any] | None = None
) -> Any:
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > end:
            extra = f": {show()}" if show is not None else ""
            raise AssertionError(f"timed out after {timeout} s waiting for {what}{extra}")
        time.sleep(0.05)


class Procs:
    """Processes a test started; :meth:`stop_all` ends them (in a finally)."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(self, name: str, *args: str, stdin: bytes | None = None) -> subprocess.Popen[bytes]:
        log = open(self.logs / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        proc = subprocess.Popen(
            [sys.executable, *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE if stdin is not None else subprocess.DEVNULL,
        )
        log.close()
        if stdin is not None and proc.stdin is not None:
            proc.stdin.write(stdin)
            proc.stdin.close()
        self.procs.append((name, proc))
        return proc

    def log(self, name: str) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop(self, name: str, timeout: float = 15.0) -> int | None:
        for n, proc in self.procs:
            if n == name:
                if proc.poll() is None:
                    proc.terminate()
                    try:
                        return proc.wait(timeout=timeout)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
                        return None
                return proc.returncode
        raise KeyError(name)

    def stop_all(self) -> None:
        for _, proc in reversed(self.procs):
            if proc.poll() is None:
                proc.terminate()
        for _, proc in reversed(self.procs):
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def emulator(procs: Procs, name: str, speed: float) -> tuple[int, int]:
    """A quadruple-tank emulator process: (modbus port, control port)."""
    modbus, control = free_port(), free_port()
    procs.start(
        name,
        *("-m", "plant_emulators", "quadtank", "--modbus", f"127.0.0.1:{modbus}"),
        *("--control", f"127.0.0.1:{control}", "--speed", str(speed), "--noise", "0.002"),
    )
    return modbus, control


def wait_emulator(procs: Procs, name: str, timeout: float = 20.0) -> None:
    wait(
        lambda: "ready plant=" in procs.log(name), timeout, f"{name} ready", lambda: procs.log(name)
    )


def control(port: int, command: dict[str, Any]) -> dict[str, Any]:
    """One request on an emulator's control socket (what a PLC's own HMI would change)."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall((json.dumps(command) + "\n").encode())
        return json.loads(s.makefile().readline())


def tank_file(tmp: Path, loop: str, modbus: int, zenoh: int, *, commands: bool = True) -> Path:
    """The shipped tank loop file as loop `loop` of site lab against this emulator."""
    text = (CONFIGS / "quadtank-modbus.toml").read_text()
    text = text.replace('name = "quadtank"', f'name = "{loop}"', 1)
    text = text.replace("port = 5020", f"port = {modbus}")
    text = text.replace('path = "state/quadtank.json"', f'path = "state/{loop}.json"')
    text = text.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{zenoh}"]')
    # a shared 2-core machine can stall a 50 ms cycle for a few hundred ms: the scenario
    # is about the HMI, so a loop in AUTO rides out 3 s of failed reads before HOLD
    text = text.replace("bad_cycles_to_hold = 3", "bad_cycles_to_hold = 60")
    if commands:
        text += "\n[telemetry.commands]\nenabled = true\n"
    path = tmp / f"{loop}.toml"
    path.write_text(text)
    return path


def users_file(path: Path, users: dict[str, tuple[str, str]]) -> Path:
    from apc_gateway.hmi.users import write_user

    for name, (role, password) in users.items():
        write_user(path, name, role, password)
    return path


class Http:
    """A tiny HTTP(S) client with a cookie jar that does not follow redirects."""

    def __init__(self, port: int, *, tls: bool = False) -> None:
        self.port, self.tls = port, tls
        self.cookies: dict[str, str] = {}
        self.set_cookie_headers: list[str] = []

    def _conn(self, timeout: float) -> http.client.HTTPConnection:
        if self.tls:
            ctx = ssl.create_default_context()
            ctx.check_hostname = False
            ctx.verify_mode = ssl.CERT_NONE
            return http.client.HTTPSConnection("127.0.0.1", self.port, timeout=timeout, context=ctx)
        return http.client.HTTPConnection("127.0.0.1", self.port, timeout=timeout)

    def request(
        self,
        method: str,
        path: str,
        body: bytes | None = None,
        headers: dict[str, str] | None = None,
        *,
        timeout: float = 10.0,
        read: bool = True,
    ) -> tuple[int, dict[str, str], bytes]:
        conn = self._conn(timeout)
        hdrs = dict(headers or {})
        if self.cookies:
            hdrs["Cookie"] = "; ".join(f"{k}={v}" for k, v in self.cookies.items())
        try:
            conn.request(method, path, body=body, headers=hdrs)
            resp = conn.getresponse()
            for k, v in resp.getheaders():
                if k.lower() == "set-cookie":
                    self.set_cookie_headers.append(v)
                    name, _, rest = v.partition("=")
                    value = rest.split(";", 1)[0]
                    if value in ('""', "") or "max-age=0" in v.lower():
                        self.cookies.pop(name, None)
                    else:
                        self.cookies[name] = value
            data = resp.read() if read else resp.read(200)
            return resp.status, {k.lower(): v for k, v in resp.getheaders()}, data
        finally:
            conn.close()

    def get(self, path: str, **kw: Any) -> tuple[int, dict[str, str], bytes]:
        return self.request("GET", path, **kw)

    def json(self, path: str) -> Any:
        status, _, body = self.get(path)
        assert status == 200, (path, status, body[:300])
        return json.loads(body)

    def post_json(
        self, path: str, obj: Any, csrf: str | None, extra: dict[str, str] | None = None
    ) -> tuple[int, dict[str, str], bytes]:
        headers = {"Content-Type": "application/json", **(extra or {})}
        if csrf is not None:
            headers["X-CSRF-Token"] = csrf
        return self.request("POST", path, json.dumps(obj).encode(), headers)

    def login(self, user: str, password: str) -> str:
        """Log in through the form; returns the session's CSRF token."""
        status, _, page = self.get("/login")
        assert status == 200
        token = page.decode().split('name="csrf" value="', 1)[1].split('"', 1)[0]
        form = urlencode({"user": user, "password": password, "csrf": token, "next": "/"})
        status, _headers, body = self.request(
            "POST",
            "/login",
            form.encode(),
            {"Content-Type": "application/x-www-form-urlencoded"},
        )
        assert status == 303, (status, body[:300])
        return str(self.json("/api/session")["csrf"])


def hmi(
    procs: Procs,
    users: Path,
    state: Path,
    *extra: str,
    name: str = "hmi",
    port: int | None = None,
    tls: bool = False,
) -> int:
    """An `apc-gateway hmi` process; returns its port once /login answers."""
    port = port or free_port()
    procs.start(
        name,
        *("-m", "apc_gateway.cli", "hmi", "--users", str(users)),
        *("--listen", f"127.0.0.1:{port}", "--state-dir", str(state), *extra),
    )
    client = Http(port, tls=tls)

    def up() -> bool:
        try:
            return client.get("/login", timeout=1.0)[0] == 200
        except OSError:
            return False

    wait(up, 20, "the HMI to serve /login", lambda: procs.log(name))
    return port


def chromium_or_skip() -> str:
    """Debian's chromium, or skip with the reason when (and only when) it is absent.

    The ``playwright`` package is a dev dependency: without it the test errors instead of
    skipping, so a broken environment is never mistaken for a missing browser. Under
    ``.ci/run`` as root (``APC_REQUIRE_CHROMIUM=1``) a missing chromium fails the test.
    """
    exe = shutil.which("chromium")
    if exe is None:
        if os.environ.get("APC_REQUIRE_CHROMIUM") == "1":  # .ci/run as root: never skip
            pytest.fail("chromium not installed (apt-get install chromium)", pytrace=False)
        pytest.skip("chromium not installed (apt-get install chromium)")
    return exe


def browser_context(playwright: Any, exe: str, **kw: Any) -> Any:
    """A fresh persistent chromium context (its own empty profile directory)."""
    profile = tempfile.mkdtemp(prefix="apc-hmi-chromium-")
    ctx = playwright.chromium.launch_persistent_context(
        profile, executable_path=exe, headless=True, args=BROWSER_ARGS, **kw
    )
    ctx._apc_profile = profile  # removed by close_context
    return ctx


def close_context(ctx: Any) -> None:
    try:
        ctx.close()
    finally:
        shutil.rmtree(ctx._apc_profile, ignore_errors=True)


@contextmanager
def running_fleet(
    tmp: Path, speed: float, users: dict[str, tuple[str, str]], *, login: tuple[str, str]
) -> Iterator[dict[str, Any]]:
    """Two tank emulators, one gateway running loops lab/tank1 and lab/tank2, a historian
    and an HMI, all on 127.0.0.1; yields once the HMI shows both loops alive.

    Yields ``{"port": hmi port, "procs": Procs, "control": {emu: (modbus, control)},
    "tmp": tmp}``; every process is stopped on the way out.
    """
    procs = Procs(tmp)
    try:
        ports = {name: emulator(procs, name, speed) for name in ("emu1", "emu2")}
        zport = free_port()
        files = [
            tank_file(tmp, "tank1", ports["emu1"][0], zport),
            tank_file(tmp, "tank2", ports["emu2"][0], zport),
        ]
        for name in ports:
            wait_emulator(procs, name)
        endpoint = f"tcp/127.0.0.1:{zport}"
        procs.start(
            "gateway",
            *("-m", "apc_gateway.cli", "run", *map(str, files)),
            *("--speed", str(speed), "--state-dir", str(tmp / "state")),
        )
        db = tmp / "historian.sqlite"
        procs.start(
            "historian",
            *("-m", "apc_gateway.cli", "historian", "--db", str(db), "--connect", endpoint),
            *("--stats-every", "3600"),
        )
        wait(db.exists, 20, "the historian's database", lambda: procs.log("historian"))
        path = users_file(tmp / "users.json", users)
        port = hmi(procs, path, tmp / "hmi-state", "--connect", endpoint, "--db", str(db))
        api = Http(port)
        api.login(*login)
        wait(
            lambda: (
                {(r["loop"], r["alive"]) for r in api.json("/api/fleet")["loops"]}
                == {("tank1", True), ("tank2", True)}
            ),
            30,
            "both loops in the HMI",
            lambda: (api.json("/api/fleet"), procs.log("gateway")[-2000:]),
        )
        yield {"port": port, "procs": procs, "control": ports, "tmp": tmp}
    finally:
        procs.stop_all()
