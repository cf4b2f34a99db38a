"""Screenshots of the web HMI and its end-to-end latency, against a real running fleet.

Starts what the browser test starts (two quadruple-tank emulators, one gateway with loops
lab/tank1 and lab/tank2, a historian and the HMI, all on 127.0.0.1 free ports), drives
Debian's chromium with Playwright (``executable_path``, no browser download) and

- ``--shots DIR``: logs in as an operator, switches tank1 to AUTO, moves its y1 setpoint,
  lets the trend run and saves ``DIR/hmi-overview.png`` and ``DIR/hmi-faceplate.png``;
- ``--latency N``: measures N times the time from a change of a PLC value (the emulator's
  y1 of tank2 turns NaN through its control socket, as a failed sensor would) to the
  browser showing it (the faceplate's quality cell of y1 turns bad, seen by a
  MutationObserver), and prints the median and the 99th percentile.

Run from the checkout::

    ./run python tests/hmi/screenshots.py --shots docs --latency 60 --speed 20

Both clocks are the same machine's wall clock (``time.time()`` in Python, ``Date.now()``
in the page). The latency includes the wait for the gateway's next cycle (period
``period_s / speed``), the Modbus read, Zenoh, the HMI's SSE stream and the page's script.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from hmi_procs import (
    browser_context,
    close_context,
    control,
    running_fleet,
)

__all__ = ["latency", "main", "shots"]

USERS = {"ann": ("operator", "operator-pass")}
OBSERVER = """() => {
  window.__bad = [];
  const el = document.querySelector('#q-y1');
  new MutationObserver(() => {
    if (el.textContent !== '') window.__bad.push(Date.now());
  }).observe(el, {childList: true, characterData: true, subtree: true});
}"""


def _login(page: Any, base: str, path: str) -> None:
    page.goto(base + path)
    page.fill("#user", "ann")
    page.fill("#password", "operator-pass")
    page.click("#login")
    page.wait_for_url(base + path)


def shots(pw: Any, exe: str, fleet: dict[str, Any], out: Path, settle_s: float) -> list[Path]:
    """Save the overview and tank1's faceplate as PNG files in `out`; returns their paths."""
    base = f"http://127.0.0.1:{fleet['port']}"
    ctx = browser_context(pw, exe, viewport={"width": 1400, "height": 1000})
    try:
        page = ctx.new_page()
        page.set_default_timeout(30_000)
        _login(page, base, "/loop/lab/tank1")
        page.select_option("#window", "60")  # a one-minute trend window
        page.click("#mode-AUTO")
        page.wait_for_selector('#mode[data-mode="AUTO"]')
        page.fill("#sp-y1", "7")
        page.click("#sp-apply-y1")
        page.wait_for_function("() => document.querySelector('#sp-result-y1').textContent")
        time.sleep(settle_s)  # let the trend show the step response
        # a raised alarm on tank2, so the overview has one to show
        control(fleet["control"]["emu2"][1], {"fault": "nan:y2"})
        time.sleep(1.0)
        control(fleet["control"]["emu2"][1], {"clear": "all"})
        out.mkdir(parents=True, exist_ok=True)
        faceplate = out / "hmi-faceplate.png"
        page.screenshot(path=str(faceplate), full_page=True)
        page.goto(base + "/")
        page.wait_for_selector("#row-lab-tank2 td.alive")
        time.sleep(1.0)
        overview = out / "hmi-overview.png"
        page.screenshot(path=str(overview), full_page=True)
        return [overview, faceplate]
    finally:
        close_context(ctx)


def latency(pw: Any, exe: str, fleet: dict[str, Any], n: int) -> list[float]:
    """`n` measurements (seconds) from a PLC value change to the browser showing it."""
    base = f"http://127.0.0.1:{fleet['port']}"
    port = fleet["control"]["emu2"][1]
    ctx = browser_context(pw, exe)
    samples: list[float] = []
    try:
        page = ctx.new_page()
        page.set_default_timeout(30_000)
        _login(page, base, "/loop/lab/tank2")
        page.wait_for_function("() => document.querySelector('#y-y1').dataset.value")
        page.evaluate(OBSERVER)
        for i in range(n):
            control(port, {"clear": "all"})
            page.wait_for_function("() => document.querySelector('#q-y1').textContent === ''")
            time.sleep(0.3)
            page.evaluate("() => { window.__bad = []; }")
            t0 = time.time()
            assert control(port, {"fault": "nan:y1"})["ok"]
            page.wait_for_function("() => window.__bad.length > 0")
            seen = page.evaluate("() => window.__bad[0]") / 1000.0
            samples.append(seen - t0)
            print(f"  {i + 1}/{n}: {1000 * (seen - t0):.1f} ms", file=sys.stderr)
        control(port, {"clear": "all"})
        return samples
    finally:
        close_context(ctx)


def _p99(xs: list[float]) -> float:
    ordered = sorted(xs)
    return ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]


def main(argv: list[str] | None = None) -> int:
    """Command line: see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shots", type=Path, help="directory for the two PNG files")
    ap.add_argument("--latency", type=int, default=0, metavar="N", help="measurements")
    ap.add_argument("--speed", type=float, default=20.0, help="plant speed factor")
    ap.add_argument("--settle", type=float, default=25.0, help="seconds of trend to show")
    args = ap.parse_args(argv)
    exe = shutil.which("chromium")
    if exe is None:
        print("error: chromium not installed (apt-get install chromium)", file=sys.stderr)
        return 2
    if args.shots is None and args.latency <= 0:
        ap.error("nothing to do: give --shots DIR and/or --latency N")
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="apc-hmi-shots-") as tmp:
        login = ("ann", "operator-pass")
        fleet_up = running_fleet(Path(tmp), args.speed, USERS, login=login)
        with fleet_up as fleet, sync_playwright() as pw:
            if args.shots is not None:
                for path in shots(pw, exe, fleet, args.shots, args.settle):
                    print(f"wrote {path}")
            if args.latency > 0:
                xs = latency(pw, exe, fleet, args.latency)
                print(
                    f"PLC value -> browser, {len(xs)} samples at speed {args.speed:g}: "
                    f"median {1000 * statistics.median(xs):.1f} ms, "
                    f"p99 {1000 * _p99(xs):.1f} ms, "
                    f"min {1000 * min(xs):.1f} ms, max {1000 * max(xs):.1f} ms"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
