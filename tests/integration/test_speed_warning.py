"""A gateway without --speed against a sped-up emulator says so (it reads the plant clock)."""

from __future__ import annotations

import subprocess
import sys
import time

from conftest import CONFIGS, free_port
from test_gateway_process import emulator_process  # noqa: F401 - the fixture


def _gateway(tmp_path, modbus: int, speed: float) -> tuple[subprocess.Popen[str], str]:
    text = (CONFIGS / "quadtank-modbus.toml").read_text()
    text = text.replace("port = 5020", f"port = {modbus}").replace(
        'listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{free_port()}"]'
    )
    cfg = tmp_path / f"tank-{speed:g}.toml"
    cfg.write_text(text)
    args = [sys.executable, "-m", "apc_gateway.cli", "run", str(cfg)]
    args += ["--state-dir", str(tmp_path / "state"), "--speed", str(speed)]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return proc, str(cfg)


def _log_until(proc: subprocess.Popen[str], needle: str, timeout: float) -> tuple[bool, str]:
    """Read the gateway's log until `needle` or `timeout`, then stop the gateway."""
    import selectors

    assert proc.stderr is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stderr, selectors.EVENT_READ)
    seen, end = "", time.monotonic() + timeout
    try:
        while time.monotonic() < end and needle not in seen:
            if sel.select(timeout=0.2):
                line = proc.stderr.readline()
                if not line:
                    break
                seen += line
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return needle in seen, seen


def test_speed_1_against_an_emulator_at_40x_warns_with_the_flag_to_use(
    emulator_process,  # noqa: F811
    tmp_path,
):
    modbus, _ = emulator_process
    proc, _ = _gateway(tmp_path, modbus, 1.0)
    found, log = _log_until(proc, "the plant's clock runs at", 40)
    assert found, log[-3000:]
    line = next(ln for ln in log.splitlines() if "the plant's clock runs at" in ln)
    assert "WARNING" in line and "--speed 1:" in line and "--speed 40" in line


def test_the_matching_speed_says_nothing(emulator_process, tmp_path):  # noqa: F811
    modbus, _ = emulator_process
    proc, _ = _gateway(tmp_path, modbus, 40.0)
    found, log = _log_until(proc, "the plant's clock", 8)  # many windows of 2 s at 40x
    assert not found, log[-3000:]
    assert "Traceback" not in log
