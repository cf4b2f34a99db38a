"""The fleet's router with TLS, mTLS and access control, with real sessions.

``deploy/zenoh/router-tls-acl.json5`` runs in an :class:`~apc_gateway.telemetry.router.ZenohRouter`;
a gateway's sink is a TLS client of it (``gateway-client.json5``, CN=gateway), and the
shipped operator and viewer client files are pointed at it. Through the router the viewer
sees telemetry, liveliness and state but its command never reaches the gateway; the
operator's does; a certificate with another CN gets nothing. The PKI is made with
``cryptography`` in a temporary directory (the helpers of ``test_zenoh_security``).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh
from test_zenoh_security import _ca, _leaf, _write

from apc_gateway.telemetry.records import alive_key, command_key, telemetry_key
from apc_gateway.telemetry.router import RouterSettings, ZenohRouter
from apc_gateway.telemetry.zenoh_sink import ZenohListener, ZenohSettings, ZenohSink

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy" / "zenoh"
TLS_DIR = "/etc/apc-gateway/tls/"
SITE = "north"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def fleet_pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("fleet-pki")
    tls = directory / "tls"
    tls.mkdir()
    ca, ca_key = _ca("apc fleet CA")
    _write(tls, "ca", ca, ca_key)
    _write(tls, "router", *_leaf("router", ca, ca_key, server=True))
    _write(tls, "gateway-client", *_leaf("gateway", ca, ca_key, server=False))
    for cn in ("operator", "viewer", "intruder"):
        _write(tls, cn, *_leaf(cn, ca, ca_key, server=False))
    return directory


def _rewrite(name: str, pki: Path, target: Path, endpoint: str, **extra: str) -> Path:
    text = (DEPLOY / name).read_text().replace(TLS_DIR, f"{pki}/tls/")
    for old, new in extra.items():
        text = text.replace(old, new)
    text = text.replace("tls/gateway.example:7447", endpoint).replace(
        "tls/router.example:7447", endpoint
    )
    target.write_text(text)
    return target


def _wait(predicate, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def test_the_router_acl_routes_what_each_role_may_see_and_send(
    fleet_pki: Path, tmp_path: Path
) -> None:
    port = _free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    router_cfg = _rewrite("router-tls-acl.json5", fleet_pki, tmp_path / "router.json5", endpoint)
    gw_cfg = _rewrite("gateway-client.json5", fleet_pki, tmp_path / "gw.json5", endpoint)
    op_cfg = _rewrite("operator.json5", fleet_pki, tmp_path / "op.json5", endpoint)
    viewer_cfg = _rewrite("viewer.json5", fleet_pki, tmp_path / "viewer.json5", endpoint)
    intruder_cfg = _rewrite(
        "viewer.json5",
        fleet_pki,
        tmp_path / "intruder.json5",
        endpoint,
        **{"viewer.pem": "intruder.pem", "viewer-key.pem": "intruder-key.pem"},
    )
    commands: list[tuple[str, bytes]] = []
    lock = threading.Lock()
    router = ZenohRouter(RouterSettings(listen=(endpoint,), config_file=str(router_cfg)))
    sink = None
    opened: list[ZenohListener] = []
    try:
        sink = ZenohSink(
            ZenohSettings(mode="client", listen=(), site=SITE, config_file=str(gw_cfg))
        )

        def on_command(name: str, payload: bytes, source: str) -> None:
            with lock:
                commands.append((name, payload))

        sink.register_loop("tank", lambda: {"mode": "AUTO"}, on_command)
        seen: dict[str, list[str]] = {"operator": [], "viewer": [], "intruder": []}
        alive: dict[str, list[bool]] = {"operator": [], "viewer": [], "intruder": []}
        listeners = {}
        for who, cfg in (("operator", op_cfg), ("viewer", viewer_cfg), ("intruder", intruder_cfg)):
            listeners[who] = ZenohListener(
                ZenohSettings(mode="client", config_file=str(cfg)),
                lambda stream, site, loop, payload, who=who: seen[who].append(stream),
                lambda site, loop, up, who=who: alive[who].append(up),
                site=SITE,
            )
            opened.append(listeners[who])
        stop = threading.Event()

        def publish() -> None:
            k = 0
            while not stop.is_set():
                sink.publish_telemetry(
                    "tank",
                    {
                        "cycle": k,
                        "mode": "AUTO",
                        "y": {"y1": 1.0},
                        "ysp": {"y1": 1.0},
                        "u": {"v1": 1.0},
                        "quality": {"y1": "GOOD"},
                        "prediction_error": {},
                        "trace_p": None,
                        "resets": 0,
                        "latency_ms": 1.0,
                        "overruns": 0,
                        "noise_std": {},
                    },
                )
                k += 1
                time.sleep(0.02)

        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        try:
            assert _wait(lambda: "telemetry" in seen["operator"] and "telemetry" in seen["viewer"])
            assert _wait(lambda: True in alive["operator"] and True in alive["viewer"])
            assert listeners["viewer"].get_state(SITE, "tank", timeout=5.0) == {"mode": "AUTO"}
            key = command_key(SITE, "tank", "mode")
            viewer = zenoh.open(zenoh.Config.from_file(str(viewer_cfg)))
            operator = zenoh.open(zenoh.Config.from_file(str(op_cfg)))
            try:
                for _ in range(10):  # the viewer tries, and tries again: denied at the router
                    viewer.put(key, json.dumps({"mode": "HOLD"}))
                    time.sleep(0.05)
                time.sleep(0.5)
                with lock:
                    assert commands == []
                operator.put(key, json.dumps({"mode": "HOLD"}))
                assert _wait(lambda: len(commands) == 1)
                with lock:
                    assert commands == [("mode", b'{"mode": "HOLD"}')]
            finally:
                viewer.close()
                operator.close()
            time.sleep(0.3)
            assert seen["intruder"] == [] and alive["intruder"] == []  # allowed nothing
        finally:
            stop.set()
            publisher.join(5)
        assert telemetry_key(SITE, "tank") and alive_key(SITE, "tank")
    finally:
        for listener in opened:
            listener.close()
        if sink is not None:
            sink.close()
        router.close()
