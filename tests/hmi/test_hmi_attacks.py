"""The HMI under attack: a hostile peer on the Zenoh fabric (markup in names, units and
messages; wrong types, NaN, huge and deep payloads; a malformed replay; many loops),
login-throttle and session attacks, open redirects, path traversal, leaking streams.

A real ``apc-gateway hmi`` process on 127.0.0.1 with a free port; the hostile "gateway"
is a Zenoh peer session of the test that the HMI connects to.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from urllib.parse import urlencode

import pytest
from hmi_procs import (
    Http,
    Procs,
    browser_context,
    chromium_or_skip,
    close_context,
    free_port,
    hmi,
    users_file,
    wait,
)

from apc_gateway.hmi.ingress import MAX_RECORD_BYTES, RejectedError, clean_record, clean_state
from apc_gateway.hmi.sessions import LoginThrottle

USERS = {
    "ann": ("operator", "operator-pass"),
    "vic": ("viewer", "viewer-pass1"),
    "eve": ("operator", "eve-password"),
}
XSS = '<img src=x onerror="window.__xss=1">"\'</script><script>window.__xss=2</script>'
BAD_SITE = "<img src=x onerror=alert(1)>"


def _telemetry(loop: str, **over):
    record = {
        "site": "lab",
        "loop": loop,
        "seq": 1,
        "time": time.time(),
        "mode": "MONITOR",
        "y": {"y1": 5.0},
        "ysp": {"y1": 5.0},
        "u": {"u1": 1.0},
        "quality": {"y1": "GOOD"},
    }
    record.update(over)
    return record


def _event(loop: str, seq: int, **over):
    record = {
        "site": "lab",
        "loop": loop,
        "seq": seq,
        "time": time.time(),
        "kind": "fault",
        "severity": "error",
        "message": XSS,
        "data": {"who": XSS},
    }
    record.update(over)
    return record


def _state(loop: str):
    return {
        "site": "lab",
        "loop": loop,
        "mode": "MONITOR",
        "comm_ok": True,
        "inputs_good": True,
        "latched": {XSS: "nan"},
        "faults": {},
        "limits": {XSS: [None, None]},
        "y": {XSS: 1.0},
        "ysp": {XSS: 2.0},
        "u": {"u1": 0.5},
        "quality": {XSS: "BAD"},
        "period_s": 1.0,
        "commands": {"enabled": True, "allowed_modes": ["MONITOR", "AUTO"]},
        "signals": {
            "outputs": {XSS: {"unit": XSS, "range": [0, 10], "setpoint_range": [0, 9]}},
            "inputs": {"u1": {"unit": XSS, "range": [0, 1], "rate_max": 1, "safe": 0}},
        },
        "diagnostics": {"law_status": XSS},
    }


class HostilePeer:
    """A Zenoh peer that plays a gateway and sends whatever the test wants."""

    def __init__(self) -> None:
        import zenoh

        from apc_gateway.telemetry.zenoh_sink import ZenohSettings, open_session

        self.zenoh = zenoh
        self.port = free_port()
        self.session = open_session(
            ZenohSettings(mode="peer", listen=(f"tcp/127.0.0.1:{self.port}",))
        )
        self.tokens = []
        self.queryables = []
        replay = {
            "schema": "apc-gateway/replay/1",
            "site": "lab",
            "loop": "evil",
            "stream": "events",
            "started": 0.0,
            "next_seq": 3,
            "first_seq": 1,
            # a malformed replay: times that are not numbers (sorted with numbers before)
            # and one that names another loop than the replay's
            "records": [
                _event("evil", 1, time="soon"),
                _event("evil", 2, message=XSS),
                _event("victim", 3),
            ],
        }

        def on_events(query) -> None:
            query.reply("apc/lab/evil/events", json.dumps(replay))

        def on_state(query) -> None:
            query.reply("apc/lab/evil/state", json.dumps(_state("evil")))
            query.reply("apc/lab/broken/state", json.dumps({"latched": [1, 2], "y": "x"}))
            query.reply(f"apc/{BAD_SITE}/x/state", json.dumps(_state("x")))

        self.queryables.append(self.session.declare_queryable("apc/lab/evil/events", on_events))
        self.queryables.append(self.session.declare_queryable("apc/lab/*/state", on_state))
        self.queryables.append(self.session.declare_queryable(f"apc/{BAD_SITE}/x/state", on_state))
        for key in ("apc/lab/evil/alive", f"apc/{BAD_SITE}/x/alive"):
            self.tokens.append(self.session.liveliness().declare_token(key))

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def put(self, stream: str, site: str, loop: str, payload: bytes | str) -> None:
        self.session.put(f"apc/{site}/{loop}/{stream}", payload)

    def close(self) -> None:
        for entity in self.tokens + self.queryables:
            entity.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hmi-attacks")
    procs = Procs(tmp)
    peer = HostilePeer()
    try:
        users = users_file(tmp / "users.json", USERS)
        started = time.monotonic()
        port = hmi(procs, users, tmp / "state", "--connect", peer.endpoint)
        api = Http(port)
        api.login("ann", "operator-pass")
        wait(
            lambda: api.json("/api/session")["fabric"] == "connected",
            30,
            "the HMI to watch the fabric",
            lambda: procs.log("hmi")[-2000:],
        )
        yield {"port": port, "procs": procs, "peer": peer, "api": api, "started": started}
    finally:
        procs.stop_all()
        peer.close()


def _flood(peer: HostilePeer) -> None:
    """What a hostile peer sends: good records with markup, and garbage."""
    peer.put("telemetry", "lab", "evil", json.dumps(_telemetry("evil", mode=XSS[:60])))
    peer.put("events", "lab", "evil", json.dumps(_event("evil", 10)))
    peer.put("events", "lab", "evil", json.dumps(_event("evil", 11, kind="mode_change")))
    bad = [
        b"not json",
        b"[1, 2, 3]",
        b"{}",
        json.dumps(_telemetry("evil", y="not a dict")).encode(),
        json.dumps(_telemetry("evil", y={"y1": "5"})).encode(),
        json.dumps(_telemetry("evil", time="later")).encode(),
        json.dumps(_telemetry("evil", quality=["GOOD"])).encode(),
        json.dumps(_telemetry("evil", site=BAD_SITE)).encode(),
        json.dumps({**_telemetry("evil"), "loop": None}).encode(),
        b'{"site": "lab", "loop": "evil", "seq": 1, "time": NaN, "y": {"y1": NaN}}',
        json.dumps(_telemetry("evil", pad="x" * (MAX_RECORD_BYTES + 10))).encode(),
        ('{"site":"lab","loop":"evil","time":1,"deep":' + "[" * 5000 + "]" * 5000 + "}").encode(),
        b"\xff\xfe",
    ]
    for payload in bad:
        peer.put("telemetry", "lab", "evil", payload)
    # records that claim to be another loop's than the key they come on
    peer.put("telemetry", "lab", "evil", json.dumps(_telemetry("victim")))
    peer.put("events", "lab", "evil", json.dumps(_event("victim", 20)))
    for event in (
        _event("evil", "12"),
        _event("evil", 13, time=None),
        _event("evil", 14, message={"html": XSS}),
        _event("evil", 15, data="x"),
        _event("evil", 16, severity=["error"]),
    ):
        peer.put("events", "lab", "evil", json.dumps(event))
    # NaN in an otherwise good record: kept, as null
    peer.put(
        "telemetry", "lab", "nan", b'{"site":"lab","loop":"nan","seq":2,"time":1e9,"y":{"y1":NaN}}'
    )


def _open_stream(port: int, api: Http, query: str = "") -> tuple[socket.socket, bytes]:
    """A raw live stream of `api`'s session: (socket, what came first)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=30)
    cookie = "; ".join(f"{k}={v}" for k, v in api.cookies.items())
    s.sendall(
        f"GET /api/stream{query} HTTP/1.1\r\nHost: 127.0.0.1\r\nCookie: {cookie}\r\n\r\n".encode()
    )
    first = b""
    while b"\r\n\r\n" not in first:
        chunk = s.recv(4096)
        if not chunk:
            break
        first += chunk
    return s, first


def test_a_hostile_peer_breaks_nothing(attacked):
    peer, api, procs = attacked["peer"], attacked["api"], attacked["procs"]
    # a live stream open while the garbage arrives
    stream, first = _open_stream(attacked["port"], api, "?site=lab&loop=evil")
    assert first.startswith(b"HTTP/1.1 200"), first
    wait(lambda: api.json("/api/session")["streams"] == 1, 20, "the stream to be listening")
    _flood(peer)
    wait(
        lambda: (
            {(r["site"], r["loop"]) for r in api.json("/api/fleet")["loops"]}
            >= {("lab", "evil"), ("lab", "nan")}
        ),
        20,
        "the hostile loops in the overview",
        lambda: procs.log("hmi")[-3000:],
    )
    wait(
        lambda: len(api.json("/api/loops/lab/evil")["events"]) >= 3,
        20,
        "the events of lab/evil",
        lambda: api.json("/api/loops/lab/evil"),
    )
    wait(lambda: api.json("/api/loops/lab/evil")["state"], 20, "the state of lab/evil")
    loops = api.json("/api/fleet")["loops"]
    assert all("<" not in r["site"] and "<" not in r["loop"] for r in loops), loops
    assert "broken" not in {r["loop"] for r in loops}  # its state was malformed: ignored
    assert "victim" not in {r["loop"] for r in loops}  # spoofed from lab/evil's keys
    detail = api.json("/api/loops/lab/evil")
    seqs = sorted(e["seq"] for e in detail["events"])
    assert seqs == [2, 10, 11], seqs  # the replay's good one and the live good ones
    assert detail["telemetry"]["y"] == {"y1": 5.0}
    assert detail["state"]["signals"]["outputs"][XSS]["unit"] == XSS  # kept as text
    nan = api.json("/api/loops/lab/nan")
    assert nan["telemetry"]["y"] == {"y1": None}
    # every read still answers
    for path in ("/api/alarms", "/api/audit?seconds=3600", "/api/loops/lab/evil/history"):
        api.json(path)
    # the stream is alive and every message is JSON
    data = first
    while b"event: event" not in data or b"event: telemetry" not in data:
        chunk = stream.recv(65536)
        assert chunk, data[-2000:]
        data += chunk
    stream.close()
    lines = data.rsplit(b"\n", 1)[0].split(b"\n")
    assert sum(1 for line in lines if line.startswith(b"data: {")) >= 3
    for line in lines:
        if line.startswith(b"data: "):
            json.loads(line[6:])
    # one log line per reason (a minute), no tracebacks; the HMI runs on
    log = procs.log("hmi")
    assert "Traceback" not in log, log[-3000:]
    assert "ignoring a telemetry record from the fabric" in log
    # (a reason is logged again after a minute: a slow machine may take longer than that)
    most = 1 + int((time.monotonic() - attacked["started"]) / 60.0)
    assert 1 <= log.count("'y' must be an object of numbers") <= most, log[-3000:]
    # bad names came from telemetry, a liveliness token and every state query (2 s)
    assert 1 <= log.count("a site or loop name that is not") <= most, log[-3000:]
    assert procs.procs[0][1].poll() is None


def test_markup_from_the_fabric_stays_text_in_the_browser(attacked):
    exe = chromium_or_skip()
    from playwright.sync_api import sync_playwright

    api, port = attacked["api"], attacked["port"]
    _flood(attacked["peer"])
    # two loops whose row ids used to be the same ("row-a-b-c")
    for site, loop in (("a-b", "c"), ("a", "b-c")):
        attacked["peer"].put(
            "telemetry", site, loop, json.dumps({**_telemetry(loop), "site": site})
        )
    wait(lambda: api.json("/api/loops/lab/evil")["state"], 20, "the state of lab/evil")
    wait(
        lambda: (
            {("a-b", "c"), ("a", "b-c")}
            <= {(r["site"], r["loop"]) for r in api.json("/api/fleet")["loops"]}
        ),
        20,
        "the loops a-b/c and a/b-c",
    )
    # a failed login with markup as the user name lands in the audit log
    web = Http(port)
    _, _, page = web.get("/login")
    token = page.decode().split('name="csrf" value="', 1)[1].split('"', 1)[0]
    form = urlencode({"user": XSS[:60], "password": "x", "csrf": token}).encode()
    web.request("POST", "/login", form, {"Content-Type": "application/x-www-form-urlencoded"})
    base = f"http://127.0.0.1:{port}"
    with sync_playwright() as pw:
        ctx = browser_context(pw, exe)
        try:
            page = ctx.new_page()
            page.set_default_timeout(20_000)
            page.add_init_script(
                "window.__xss = 0; window.__csp = [];"
                "document.addEventListener('securitypolicyviolation',"
                " (e) => window.__csp.push(e.violatedDirective + ' ' + e.blockedURI));"
            )
            page.goto(base + "/login")
            page.fill("#user", "vic")
            page.fill("#password", "viewer-pass1")
            page.click("#login")
            page.wait_for_url(base + "/")
            checks = {
                "/": "#alarms tbody tr",
                "/loop/lab/evil": "#events tbody tr",
                "/audit": "#audit tbody tr",
            }
            for path, rows in checks.items():
                page.goto(base + path)
                page.wait_for_selector(rows)
                if path == "/loop/lab/evil":
                    page.wait_for_selector(".card h3")
                text = page.inner_text("body")
                assert "<img src=x" in text, (path, text[:2000])  # shown, as text
                found = page.evaluate(
                    "() => ({xss: window.__xss, csp: window.__csp,"
                    " imgs: document.querySelectorAll('img').length,"
                    " scripts: [...document.scripts].filter(s => !s.src).length})"
                )
                assert found == {"xss": 0, "csp": [], "imgs": 0, "scripts": 0}, (path, found)
                if path == "/":
                    for loop in ("a-b/c", "a/b-c"):
                        page.wait_for_selector(f'#fleet tr[data-loop="{loop}"]')
                    # both rows stay after further summaries of either loop
                    for site, loop in (("a-b", "c"), ("a", "b-c")):
                        attacked["peer"].put(
                            "telemetry", site, loop, json.dumps({**_telemetry(loop), "site": site})
                        )
                    page.wait_for_timeout(1500)  # the overview's summaries: twice a second
                    n = page.evaluate(
                        "() => ['a-b/c', 'a/b-c'].map(k => document.querySelectorAll("
                        "`#fleet tr[data-loop='${k}']`).length)"
                    )
                    assert n == [1, 1], n
        finally:
            close_context(ctx)


def test_very_many_loops_and_leaking_streams(attacked):
    peer, api, procs = attacked["peer"], attacked["api"], attacked["procs"]
    for i in range(400):
        peer.put("telemetry", "many", f"l{i}", json.dumps({**_telemetry(f"l{i}"), "site": "many"}))
    wait(
        lambda: sum(r["site"] == "many" for r in api.json("/api/fleet")["loops"]) == 400,
        30,
        "400 loops",
    )
    assert api.json("/api/loops/many/l399")["telemetry"]["loop"] == "l399"
    # streams opened and dropped without reading: none stays behind
    wait(lambda: api.json("/api/session")["streams"] == 0, 30, "no stream of this session")
    for _ in range(3):
        socks = []
        for _ in range(8):
            s, first = _open_stream(attacked["port"], api)
            assert first.startswith(b"HTTP/1.1 200"), first
            socks.append(s)
        assert api.json("/api/session")["streams"] == 8
        # a ninth stream of the same session is refused: one user cannot take them all
        s, first = _open_stream(attacked["port"], api)
        s.close()
        assert first.startswith(b"HTTP/1.1 429"), first
        for s in socks:
            s.close()
        # the HMI notices the disconnects and forgets the streams
        wait(
            lambda: api.json("/api/session")["streams"] == 0,
            30,
            "the dropped streams to be forgotten",
            lambda: api.json("/api/session"),
        )
    # HEAD of the stream: no body, and no stream left behind
    head = socket.create_connection(("127.0.0.1", attacked["port"]), timeout=30)
    cookie = "; ".join(f"{k}={v}" for k, v in api.cookies.items())
    head.sendall(
        f"HEAD /api/stream HTTP/1.1\r\nHost: 127.0.0.1\r\nCookie: {cookie}\r\n\r\n".encode()
    )
    assert head.recv(4096).startswith(b"HTTP/1.1 ")
    head.close()
    wait(lambda: api.json("/api/session")["streams"] == 0, 30, "no stream left by HEAD")
    assert "Traceback" not in procs.log("hmi")


def test_session_and_login_attacks(attacked):
    port = attacked["port"]

    def form_login(web: Http, user: str, password: str, extra: dict | None = None, nxt="/"):
        _, _, page = web.get("/login")
        token = page.decode().split('name="csrf" value="', 1)[1].split('"', 1)[0]
        body = urlencode({"user": user, "password": password, "csrf": token, "next": nxt})
        headers = {"Content-Type": "application/x-www-form-urlencoded", **(extra or {})}
        return web.request("POST", "/login", body.encode(), headers)

    # session fixation: a login issues a new id and ends the session the browser had
    web = Http(port)
    web.login("ann", "operator-pass")
    first = web.cookies["apc_hmi_session"]
    web.login("ann", "operator-pass")
    assert web.cookies["apc_hmi_session"] != first
    old = Http(port)
    old.cookies = {"apc_hmi_session": first}
    assert old.get("/api/session")[0] == 401
    # a cookie planted before the login is not adopted
    planted = Http(port)
    planted.cookies["apc_hmi_session"] = "attacker-chosen"
    status, _, _ = form_login(planted, "ann", "operator-pass")
    assert status == 303 and planted.cookies["apc_hmi_session"] != "attacker-chosen"

    # open redirects through next=: always a path of this site
    for target in (
        "//evil.example/",
        "/\\evil.example",
        "/\t/evil.example",
        "/\n/evil.example",
        "https://evil.example/",
        "/ /evil.example",
        "javascript:alert(1)",
    ):
        status, hdrs, _ = form_login(Http(port), "ann", "operator-pass", nxt=target)
        assert status == 303 and hdrs["location"] == "/", (target, hdrs["location"])
    status, hdrs, _ = form_login(Http(port), "ann", "operator-pass", nxt="/loop/lab/evil")
    assert hdrs["location"] == "/loop/lab/evil"
    _, _, page = Http(port).get('/login?next="><script>alert(1)</script>')
    assert b"<script>" not in page

    # static files: nothing outside the folder, no page through /static
    for path in (
        "/static/../app.py",
        "/static/..%2fapp.py",
        "/static/%2e%2e%2fapp.py",
        "/static/..%2f..%2fpyproject.toml",
        "/static/overview.html",
        "/static/app.py",
    ):
        status, _, body = web.get(path)
        assert status == 404, (path, status, body[:100])
    assert web.get("/static/app.css")[0] == 200
    # the protective headers on every answer, errors included
    for path in ("/", "/static/nope.js", "/api/loops/a%20b/x", "/nowhere", "/login"):
        status, hdrs, _ = web.get(path)
        assert "'unsafe-inline'" not in hdrs["content-security-policy"], path
        assert "frame-ancestors 'none'" in hdrs["content-security-policy"], path
        assert hdrs["x-content-type-options"] == "nosniff", path
        assert hdrs["x-frame-options"] == "DENY" and hdrs["referrer-policy"] == "no-referrer"
    assert Http(port).get("/api/fleet")[1]["x-content-type-options"] == "nosniff"  # 401

    # GET never changes anything; JSON without the token neither
    assert web.get("/api/loops/lab/evil/mode")[0] == 405
    assert web.get("/logout")[0] == 405
    assert web.post_json("/api/alarms/ack", {"ids": ["x"]}, None)[0] == 403

    # a viewer may not acknowledge alarms, measurements or change limits
    viewer = Http(port)
    vcsrf = viewer.login("vic", "viewer-pass1")
    for path, body in (
        ("/api/alarms/ack", {"ids": ["lab/evil/10@1.0"]}),
        ("/api/loops/lab/evil/ack", {}),
        ("/api/loops/lab/evil/limits", {"output": "y1", "low": 1}),
        ("/api/loops/lab/evil/mode", {"mode": "AUTO"}),
    ):
        status, _, data = viewer.post_json(path, body, vcsrf)
        assert status == 403 and b"viewer" in data, (path, status, data)


def test_the_throttle_holds(tmp_path):
    """X-Forwarded-For changes nothing, and a login to one's own account does not clear
    the address's failures (password spraying with one valid account)."""
    procs = Procs(tmp_path)
    users = users_file(tmp_path / "users.json", USERS)
    try:
        port = hmi(procs, users, tmp_path / "state", "--connect", f"tcp/127.0.0.1:{free_port()}")
        statuses = _spray(port)
    finally:
        procs.stop_all()
    assert statuses[:5] == [401] * 5 and statuses[5] == 429, statuses


def _spray(port: int) -> list[int]:
    def form_login(web: Http, user: str, password: str, extra: dict | None = None):
        _, _, page = web.get("/login")
        token = page.decode().split('name="csrf" value="', 1)[1].split('"', 1)[0]
        body = urlencode({"user": user, "password": password, "csrf": token})
        headers = {"Content-Type": "application/x-www-form-urlencoded", **(extra or {})}
        return web.request("POST", "/login", body.encode(), headers)

    statuses = []
    for i in range(6):
        status, _, _ = form_login(
            Http(port), f"nobody{i}", "guess-guess", {"X-Forwarded-For": f"10.0.0.{i}"}
        )
        statuses.append(status)
        if i == 2:  # eve's own account, the right password
            assert form_login(Http(port), "eve", "eve-password")[0] == 303
    return statuses


def test_parallel_guesses_are_counted_before_they_are_checked():
    t = LoginThrottle(free=5, base_s=2.0, max_s=300.0, clock=lambda: 100.0)
    results = []
    barrier = threading.Barrier(20)

    def attempt() -> None:
        barrier.wait()
        results.append(t.begin("user:ann", "peer:x"))

    threads = [threading.Thread(target=attempt) for _ in range(20)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert sum(1 for r in results if r == 0) == 5  # only five got through to argon2
    t.succeeded("user:ann", begun=("peer:x",))
    # ann's count is cleared, the address keeps its four failures: one more locks it
    assert t.wait_s("user:ann") == 0 and t.wait_s("peer:x") == 0
    assert t.begin("user:bob", "peer:x") == 0 and t.wait_s("peer:x") > 0
    # days of attempts: the delay stays capped, no OverflowError
    big = LoginThrottle(free=1, clock=lambda: 0.0)
    for _ in range(1200):
        big.failed("user:x")
    assert big.wait_s("user:x") == 300.0


@pytest.mark.parametrize(
    ("record", "why"),
    [
        ({"site": "lab", "loop": "x", "time": 1.0, "y": {"a": [1]}}, "'y'"),
        ({"site": "a b", "loop": "x", "time": 1.0}, "site or loop name"),
        ({"site": "lab", "loop": "x", "time": 1.0, "seq": 1, "kind": "k", "m": "x" * 20000}, ""),
        ({"site": "lab", "loop": "x", "time": True}, "'time'"),
        ({"site": "lab", "loop": "x", "time": 1.0, "seq": 1.5}, "'seq'"),
        ({"site": "lab", "loop": "x", "time": 1.0, "mode": "M" * 100}, "'mode'"),
        ({"site": "lab", "loop": "x", "time": 1.0, "d": [[[[[[[[[[[[[[1]]]]]]]]]]]]]]}, "deeper"),
    ],
)
def test_ingress_rejects(record, why):
    stream = "events" if "kind" in record else "telemetry"
    with pytest.raises(RejectedError, match=why or "more than 16384 bytes"):
        clean_record(stream, record)


def test_ingress_keeps_good_data():
    t = clean_record("telemetry", _telemetry("x", y={"y1": float("nan")}, trace_p=float("inf")))
    assert t["y"] == {"y1": None} and t["trace_p"] is None
    e = clean_record("events", _event("x", 3, message="m" * 5000))
    assert len(e["message"]) == 2000
    assert clean_state(_state("x"))["latched"] == {XSS: "nan"}
    with pytest.raises(RejectedError):
        clean_state({"latched": ["y1"]})


def test_an_acknowledgement_from_a_worker_thread_reaches_the_streams_on_the_loop(tmp_path):
    import asyncio

    from apc_gateway.hmi.fleet import FleetHub, Listener
    from apc_gateway.hmi.journal import Journal

    journal = Journal(tmp_path / "hmi.sqlite")
    hub = FleetHub((), None, journal)
    threads: list[int] = []
    put = Listener.put

    def spy(self, kind, data):
        threads.append(threading.get_ident())
        put(self, kind, data)

    async def scenario() -> tuple[str, int]:
        hub._loop = asyncio.get_running_loop()
        hub._on_record("events", _event("t1", 5))
        listener = hub.listen("lab", "t1")
        while not listener.queue.empty():
            listener.queue.get_nowait()
        Listener.put = spy  # type: ignore[method-assign]
        try:
            event = hub.find_event(next(iter(hub.views["lab", "t1"].event_ids)))
            assert await asyncio.to_thread(hub.acknowledge, event, "ann@hmi") is not None
            kind, _ = await asyncio.wait_for(listener.queue.get(), 30)
        finally:
            Listener.put = put  # type: ignore[method-assign]
        return kind, threading.get_ident()

    try:
        kind, loop_thread = asyncio.run(scenario())
    finally:
        journal.close()
    assert kind == "ack" and threads and set(threads) == {loop_thread}


def test_logout_ends_the_sessions_streams_at_once(attacked):
    web = Http(attacked["port"])
    csrf = web.login("vic", "viewer-pass1")
    stream, first = _open_stream(attacked["port"], web, "?site=lab&loop=quiet")  # no messages
    assert first.startswith(b"HTTP/1.1 200"), first
    stream.settimeout(10)  # well before the 15 s keepalive that used to notice it
    status, _, _ = web.request(
        "POST",
        "/logout",
        urlencode({"csrf": csrf}).encode(),
        {"Content-Type": "application/x-www-form-urlencoded"},
    )
    assert status == 303
    data, deadline = first, time.monotonic() + 10
    while b"event: end" not in data:
        assert time.monotonic() < deadline, data[-500:]
        chunk = stream.recv(65536)
        assert chunk, data
        data += chunk
    stream.close()


def test_invented_loops_do_not_crowd_out_real_ones(tmp_path, monkeypatch):
    from apc_gateway.hmi import fleet
    from apc_gateway.hmi.journal import Journal

    monkeypatch.setattr(fleet, "MAX_LOOPS", 3)
    journal = Journal(tmp_path / "hmi.sqlite")
    try:
        hub = fleet.FleetHub((), None, journal)
        hub._on_record("telemetry", _telemetry("real"))
        for i in range(10):  # a peer invents names; the real loop keeps publishing
            hub._on_record("telemetry", _telemetry(f"fake{i}"))
            hub._on_record("telemetry", _telemetry("real"))
        assert len(hub.views) == 3 and ("lab", "real") in hub.views
        assert ("lab", "fake9") in hub.views and ("lab", "fake0") not in hub.views
    finally:
        journal.close()


def test_unknown_names_cost_the_same_argon2_work(tmp_path, monkeypatch):
    from apc_gateway.hmi import users as users_mod

    store = users_mod.UserStore(users_file(tmp_path / "users.json", {"ann": USERS["ann"]}))
    calls: list[str] = []
    real = users_mod._hasher

    class Counting:
        def verify(self, digest: str, password: str) -> bool:
            calls.append(digest)
            return real.verify(digest, password)

    monkeypatch.setattr(users_mod, "_hasher", Counting())
    assert store.verify("nobody", "operator-pass") is None
    assert store.verify("ann", "wrong-password") is None
    assert store.verify("ann", "operator-pass") is not None
    assert len(calls) == 3 and calls[0] == users_mod._DUMMY_HASH
    # the same argon2 parameters for the stand-in as for real users
    assert calls[0].split("$")[:4] == calls[1].split("$")[:4]


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "10.1.2.3", "hmi.example", "::ffff:127.0.0.1"])
def test_no_plain_http_off_loopback(host):
    from apc_gateway.hmi.server import ListenError, check_listen

    with pytest.raises(ListenError, match=f"refusing to listen on {host} without TLS"):
        check_listen(host, None, None)
    for loopback in ("127.0.0.1", "::1", "localhost", "127.0.0.2"):
        assert check_listen(loopback, None, None) is None


def test_behind_a_reverse_proxy(tmp_path, capsys):
    from apc_gateway.cli import main

    procs = Procs(tmp_path)
    users = users_file(tmp_path / "users.json", USERS)
    try:
        port = hmi(
            procs,
            users,
            tmp_path / "state",
            *("--connect", f"tcp/127.0.0.1:{free_port()}"),
            *("--public-url", "https://HMI.example:443/"),
        )
        web = Http(port)
        csrf = web.login("ann", "operator-pass")
        cookie = next(c for c in web.set_cookie_headers if c.startswith("apc_hmi_session="))
        assert "Secure" in cookie and "HttpOnly" in cookie
        path, body = "/api/loops/lab/tank1/mode", {"mode": "AUTO"}
        # the proxy's Host and scheme are not the browser's: the public origin counts
        status, _, data = web.post_json(path, body, csrf, {"Origin": "https://hmi.example"})
        assert status == 503 and b"no connection to the fabric" in data  # passed the checks
        for origin in (f"http://127.0.0.1:{port}", "https://evil.example", "null"):
            assert web.post_json(path, body, csrf, {"Origin": origin})[0] == 403, origin
    finally:
        procs.stop_all()
    for bad in ("hmi.example", "https://hmi.example/hmi", "ftp://hmi.example"):
        code = main(["hmi", "--users", str(users), "--public-url", bad])
        assert code == 2 and "--public-url" in capsys.readouterr().err, bad


def test_a_removed_user_loses_the_live_stream(tmp_path):
    from apc_gateway.hmi.users import remove_user

    procs = Procs(tmp_path)
    users = users_file(tmp_path / "users.json", USERS)
    try:
        port = hmi(procs, users, tmp_path / "state", "--connect", f"tcp/127.0.0.1:{free_port()}")
        web = Http(port)
        web.login("vic", "viewer-pass1")
        stream, first = _open_stream(port, web)  # no fabric: only keepalives from now on
        assert first.startswith(b"HTTP/1.1 200"), first
        remove_user(users, "vic")
        stream.settimeout(60)  # the next check is at the latest at the 15 s keepalive
        data, deadline = first, time.monotonic() + 60  # fabric messages come every 3 s
        while b"event: end" not in data:
            assert time.monotonic() < deadline, data[-500:]
            chunk = stream.recv(65536)
            assert chunk, data
            data += chunk
        stream.close()
        assert web.get("/api/session")[0] == 401
    finally:
        procs.stop_all()
