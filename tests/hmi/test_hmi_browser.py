"""The web HMI in a real browser (Playwright driving Debian's chromium) against a running
gateway with two tank loops, their emulators and a historian, all processes on 127.0.0.1.

Skipped, with the reason, only when the `chromium` binary is missing (`.ci/run` installs
it with apt-get as root); Playwright drives it through ``executable_path``, no download.
"""

from __future__ import annotations

import time

import pytest
from hmi_procs import (
    Http,
    browser_context,
    chromium_or_skip,
    close_context,
    control,
    running_fleet,
)

SPEED = 20.0
USERS = {"ann": ("operator", "operator-pass"), "vic": ("viewer", "viewer-pass1")}


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    exe = chromium_or_skip()
    tmp = tmp_path_factory.mktemp("hmi-browser")
    with running_fleet(tmp, SPEED, USERS, login=("ann", "operator-pass")) as fleet:
        yield {"exe": exe, **fleet}
    # every process has stopped: none of them died with a traceback, starting or stopping
    for name in ("gateway", "historian", "hmi"):
        assert "Traceback" not in fleet["procs"].log(name), fleet["procs"].log(name)


def _login(page, base: str, user: str, password: str) -> None:
    page.fill("#user", user)
    page.fill("#password", password)
    page.click("#login")


def _errors(page) -> list[str]:
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(f"page error: {exc}"))
    page.on(
        "console",
        lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None,
    )
    return errors


def test_operator_and_viewer_in_a_real_browser(plant):
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=20_000)

    base = f"http://127.0.0.1:{plant['port']}"
    procs = plant["procs"]
    api = Http(plant["port"])
    api.login("ann", "operator-pass")
    with sync_playwright() as pw:
        ctx = browser_context(pw, plant["exe"], viewport={"width": 1400, "height": 1000})
        try:
            page = ctx.new_page()
            page.set_default_timeout(20_000)
            errors = _errors(page)
            # no page without a login: the faceplate sends us to the login form
            page.goto(base + "/loop/lab/tank1")
            assert "/login?next=/loop/lab/tank1" in page.url
            page.goto(base + "/")
            _login(page, base, "ann", "operator-pass")
            page.wait_for_url(base + "/")
            # both loops of the running gateway
            for loop in ("tank1", "tank2"):
                row = page.locator(f"#row-lab-{loop}")
                expect(row).to_have_attribute("data-mode", "MONITOR")
                expect(row.locator("td.alive")).to_have_text("alive")
            expect(page.locator("#whoami")).to_have_text("ann (operator)")

            # the faceplate: AUTO, then a setpoint, and the trend follows it
            page.click("text=lab/tank1")
            page.wait_for_url(base + "/loop/lab/tank1")
            expect(page.locator("#mode-AUTO")).to_be_enabled()
            page.click("#mode-AUTO")
            expect(page.locator("#mode-result")).to_have_text("applied: mode is AUTO")
            expect(page.locator("#mode")).to_have_attribute("data-mode", "AUTO")
            expect(page.locator("#sp-y1")).to_have_attribute("max", "9.5")
            page.fill("#sp-y1", "7")
            page.click("#sp-apply-y1")
            expect(page.locator("#sp-result-y1")).to_contain_text("applied: setpoint y1 5.48")
            page.wait_for_function(
                """() => { const t = document.querySelector('#cv-trend').trend;
                           const y = t.last('y:y1'), sp = t.last('ysp:y1');
                           return sp && sp[1] === 7 && y && Math.abs(y[1] - 7) < 0.3; }""",
                timeout=40_000,
            )
            ys = page.evaluate(
                "() => document.querySelector('#cv-trend').trend.values('y:y1', 1e9).map(p => p[1])"
            )
            assert min(ys) < 5.6 and max(ys) > 6.7, ys[:5]  # it went from 5.48 to 7
            assert page.evaluate("() => document.querySelector('#y-y1').dataset.value")
            # the trend reopens from the historian
            page.reload()
            expect(page.locator("#history-source")).to_contain_text("history: historian")
            page.wait_for_function(
                "() => document.querySelector('#cv-trend').trend.values('ysp:y1').length > 20"
            )
            status = api.json("/api/fleet")["loops"]
            modes = {r["loop"]: r["mode"] for r in status}
            events = [(e["kind"], e["message"]) for e in api.json("/api/loops/lab/tank1")["events"]]
            assert modes == {"tank1": "AUTO", "tank2": "MONITOR"}, (modes, events)

            # an alarm: a bad measurement on tank2, shown on the overview, acknowledged
            assert control(plant["control"]["emu2"][1], {"fault": "nan:y1"})["ok"]
            page.goto(base + "/")
            alarm = page.locator("#alarms tr", has_text="lab/tank2").filter(has_text="fault")
            expect(alarm.first).to_be_visible()
            expect(page.locator("#row-lab-tank2 .alarm-count")).to_be_visible()
            control(plant["control"]["emu2"][1], {"clear": "all"})
            alarm_id = alarm.first.get_attribute("data-id")
            alarm.first.locator("button.ack").click()
            expect(page.locator(f'#alarms tr[data-id="{alarm_id}"]')).to_have_count(0)
            acked = {a["id"]: a for a in api.json("/api/alarms")["alarms"]}
            assert acked[alarm_id]["ack"]["by"] == "ann@hmi"
            # the audit log shows the operator's changes (from the loop) and the ack (HMI)
            page.goto(base + "/audit")
            expect(
                page.locator('#audit tr[data-kind="mode_change"]', has_text="ann@hmi via zenoh")
            ).not_to_have_count(0)
            expect(page.locator('#audit tr[data-kind="alarm_acknowledged"]')).to_have_count(1)
            assert not errors, errors
        finally:
            close_context(ctx)

        # a viewer sees everything, may change nothing; the attempt is refused and audited
        ctx = browser_context(pw, plant["exe"])
        try:
            page = ctx.new_page()
            page.set_default_timeout(20_000)
            errors = _errors(page)
            page.goto(base + "/loop/lab/tank1")
            _login(page, base, "vic", "viewer-pass1")
            page.wait_for_url(base + "/loop/lab/tank1")
            expect(page.locator("#mode")).to_have_attribute("data-mode", "AUTO")
            expect(page.locator("#mode-MANUAL")).to_be_disabled()
            expect(page.locator("#sp-apply-y1")).to_be_disabled()
            assert not errors, errors
            answer = page.evaluate(
                "() => APC.post('/api/loops/lab/tank1/setpoint', {output: 'y1', value: 3})"
            )
            assert answer["status"] == 403 and "viewer" in answer["data"]["error"]
            page.goto(base + "/audit")
            refused = page.locator('#audit tr[data-kind="hmi_refused"]', has_text="vic@hmi")
            expect(refused).to_have_count(1)
            expect(refused).to_contain_text("setpoint y1")
            assert [e for e in errors if "403" not in e] == [], errors
        finally:
            close_context(ctx)
    # the refused request changed nothing in the loop
    time.sleep(0.5)
    state = api.json("/api/loops/lab/tank1")["state"]
    assert state["ysp"]["y1"] == 7.0 and state["mode"] == "AUTO"
    records = api.json("/api/audit?seconds=3600")["records"]
    vic = [r for r in records if r["who"] == "vic@hmi" and r["kind"] == "hmi_refused"]
    assert len(vic) == 1 and vic[0]["new"] == {"output": "y1", "value": 3}
    log = procs.log("hmi")
    assert '"kind":"alarm_acknowledged"' in log and '"who":"vic@hmi"' in log
