"""Crash consistency of the state file: the real gateway killed with SIGKILL, again and again.

A quadruple-tank emulator process (Modbus TCP on a free port, at a raised speed) and an
``apc-gateway run`` process saving its state every cycle (``persistence.every_cycles =
1``). The gateway is killed with SIGKILL at a random moment after it started, then started
again, ``--kills`` times. After every kill the state file must be valid or absent; every
restart must warm-start, or cold-start with exactly one warning (and without a warning
only when there was no file); the temp files a kill left behind must be gone once the
restart has started; no traceback, ever.

Run as a benchmark (every restart is printed)::

    ./run python tests/faults/kill9.py --kills 200

``tests/faults/test_state_crash.py`` runs it with 20 kills.
"""

from __future__ import annotations

import argparse
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from apc_gateway.runtime import StateFileError, load_state

ROOT = Path(__file__).resolve().parents[2]
LOOP = "quadtank"
STATE = f"{LOOP}.json"
_OUTCOME = re.compile(
    r"(?P<warm>warm start from )|(?P<cold>no saved state at )|(?P<ignored>ignoring saved state \()"
)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Restart:
    """What one start of the gateway did, and what its kill left behind."""

    index: int
    outcome: str = "none"  # warm | cold | cold-warning | killed-early | none
    state_warnings: int = 0  # log lines about an ignored saved state
    file_at_start: str = "absent"  # valid | absent | invalid: ...
    stale_before: int = 0  # temp files left by the previous kill
    removed: int = 0  # of those, removed by this start
    delay_s: float = 0.0  # from the start outcome to the kill
    file_after_kill: str = "absent"
    tmp_after_kill: int = 0  # the kill landed inside a save
    sabotaged: bool = False  # the file was damaged on purpose before this start
    problems: list[str] = field(default_factory=list)

    def line(self) -> str:
        """One line for the benchmark's output."""
        return (
            f"restart {self.index:3d}: {self.outcome:12s} (file at start "
            f"{'damaged' if self.sabotaged else self.file_at_start}, "
            f"state warnings {self.state_warnings}, stale tmp {self.stale_before} -> removed "
            f"{self.removed}); killed after {self.delay_s:.3f} s: file {self.file_after_kill}, "
            f"tmp left {self.tmp_after_kill}"
            + (f"  PROBLEMS: {self.problems}" if self.problems else "")
        )


def _state_file(directory: Path) -> str:
    try:
        load_state(directory / STATE, LOOP)
    except FileNotFoundError:
        return "absent"
    except StateFileError as exc:
        return f"invalid: {exc}"
    return "valid"


def _temps(directory: Path) -> set[str]:
    return {p.name for p in directory.glob(f".{STATE}.*.tmp")}


def _loop_file(workdir: Path, modbus_port: int) -> Path:
    text = (ROOT / "configs" / "quadtank-modbus.toml").read_text()
    for old, new in (
        ("port = 5020", f"port = {modbus_port}"),
        ("every_cycles = 30", "every_cycles = 1"),
        ("[telemetry]\nenabled = true", "[telemetry]\nenabled = false"),
    ):
        assert old in text, old
        text = text.replace(old, new, 1)
    path = workdir / "tank.toml"
    path.write_text(text)
    return path


@contextmanager
def emulator(speed: float) -> Iterator[int]:
    """A quadruple-tank emulator process; yields its Modbus port."""
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "plant_emulators",
            "quadtank",
            "--modbus",
            f"127.0.0.1:{port}",
            "--control",
            f"127.0.0.1:{free_port()}",
            "--speed",
            str(speed),
            "--noise",
            "0.002",
            "--seed",
            "1",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None
        end = time.monotonic() + 30
        while time.monotonic() < end:
            line = proc.stdout.readline()
            if line.startswith("ready"):
                break
            if not line and proc.poll() is not None:
                raise RuntimeError(f"the emulator exited with {proc.returncode}")
        else:
            raise RuntimeError("the emulator did not get ready in 30 s")
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _wait_outcome(log: Path, proc: subprocess.Popen, timeout: float) -> re.Match[str] | None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = _OUTCOME.search(log.read_text(errors="replace"))
        if m is not None:
            return m
        if proc.poll() is not None:
            return None
        time.sleep(0.01)
    return None


def run_kills(
    kills: int,
    workdir: Path,
    *,
    seed: int = 1,
    speed: float = 40.0,
    max_delay: float = 0.4,
    early_kills: float = 0.15,
    sabotage: Callable[[int, Path], bool] | None = None,
    report: Callable[[Restart], None] | None = None,
) -> list[Restart]:
    """Start, kill -9 and restart the gateway ``kills`` times; return every restart.

    Parameters
    ----------
    kills : int
        SIGKILLs (the last start is stopped with SIGKILL too).
    workdir : Path
        Holds the loop file, the state directory and one log per start.
    seed : int
        Seed of the kill moments.
    speed : float
        Emulator and gateway speed (the tank's 1 s period is ``1 / speed`` s of wall time).
    max_delay : float
        Kill moments are uniform in ``[0, max_delay]`` s after the start's outcome; the
        first start waits for its first save.
    early_kills : float
        Share of the starts killed instead at a uniform moment in the first 2 s after the
        process was spawned, whatever it is doing then (outcome ``killed-early`` when it
        had not decided yet).
    sabotage : callable, optional
        ``sabotage(index, state_file)`` before each start; when it returns True it has
        damaged the file, and that start must cold-start with one warning. Starts that
        find a damaged file or stale temp files are not killed before their first save.
    report : callable, optional
        Called with each :class:`Restart` as soon as it is known.
    """
    rng = random.Random(seed)
    state_dir = workdir / "state"
    state_dir.mkdir(parents=True, exist_ok=True)
    restarts: list[Restart] = []
    with emulator(speed) as port:
        loop_file = _loop_file(workdir, port)
        for index in range(kills):
            sabotaged = sabotage is not None and sabotage(index, state_dir / STATE)
            r = Restart(index, file_at_start=_state_file(state_dir), sabotaged=sabotaged)
            stale = _temps(state_dir)
            r.stale_before = len(stale)
            log = workdir / f"gateway-{index:03d}.log"
            with log.open("w") as out:
                proc = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "apc_gateway.cli",
                        "run",
                        str(loop_file),
                        "--speed",
                        str(speed),
                        "--state-dir",
                        str(state_dir),
                        "--no-telemetry",
                    ],
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    cwd=workdir,
                )
            try:
                early = index > 0 and rng.random() < early_kills and not (sabotaged or stale)
                if early:  # anywhere in the start: imports, connection, load, first saves
                    r.delay_s = rng.uniform(0.0, 2.0)
                    time.sleep(r.delay_s)
                    m = _OUTCOME.search(log.read_text(errors="replace"))
                    if m is None:
                        r.outcome = "killed-early"
                else:
                    m = _wait_outcome(log, proc, 60)
                    if m is None:
                        r.problems.append(f"no start outcome (exit {proc.poll()})")
                if m is not None:
                    kinds = {"warm": "warm", "cold": "cold", "ignored": "cold-warning"}
                    r.outcome = kinds[m.lastgroup or ""]
                    r.removed = len(stale - _temps(state_dir))
                    if index == 0 or sabotaged:  # let the start save once
                        # (a damaged file is not absent: wait for a valid one, or a slow
                        # first save leaves the damage behind the kill)
                        end = time.monotonic() + 30
                        while _state_file(state_dir) != "valid" and time.monotonic() < end:
                            time.sleep(0.005)
                    if not early:
                        r.delay_s = rng.uniform(0.0, max_delay)
                        time.sleep(r.delay_s)
            finally:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
            text = log.read_text(errors="replace")
            r.state_warnings = sum(
                1 for line in text.splitlines() if "WARNING" in line and "saved state" in line
            )
            r.file_after_kill = _state_file(state_dir)
            r.tmp_after_kill = len(_temps(state_dir) - stale)
            _judge(r, text, stale)
            restarts.append(r)
            if report is not None:
                report(r)
    return restarts


def _judge(r: Restart, log: str, stale: set[str]) -> None:
    if "Traceback" in log:
        r.problems.append("a traceback in the log")
    if r.outcome == "warm" and r.state_warnings:
        r.problems.append("warm start with a state warning")
    if r.outcome == "cold-warning" and r.state_warnings != 1:
        r.problems.append(f"{r.state_warnings} state warnings, not one")
    if r.outcome == "cold" and (r.state_warnings or r.file_at_start != "absent"):
        r.problems.append("a silent cold start although a state file was there")
    if r.outcome not in ("none", "killed-early") and r.removed != len(stale):
        r.problems.append(f"{len(stale) - r.removed} stale temp files survived the start")
    if r.sabotaged and r.outcome != "cold-warning":
        r.problems.append("a damaged state file did not give a cold start with a warning")
    if r.file_after_kill.startswith("invalid"):
        r.problems.append(f"state file after the kill: {r.file_after_kill}")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; exit 1 if any restart broke a rule."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=200)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--speed", type=float, default=40.0)
    p.add_argument("--max-delay", type=float, default=0.4, help="s after the start outcome")
    p.add_argument("--early", type=float, default=0.15, help="share of kills during the start")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="kill9-") as tmp:
        started = time.monotonic()
        restarts = run_kills(
            args.kills,
            Path(tmp),
            seed=args.seed,
            speed=args.speed,
            max_delay=args.max_delay,
            early_kills=args.early,
            report=lambda r: print(r.line(), flush=True),
        )
        took = time.monotonic() - started
    print(summary(restarts, took))
    return 1 if any(r.problems for r in restarts) else 0


def summary(restarts: list[Restart], took: float) -> str:
    """One line of totals."""
    outcomes = Counter(r.outcome for r in restarts)
    invalid = sum(1 for r in restarts if r.file_after_kill.startswith("invalid"))
    return (
        f"{len(restarts)} kills in {took:.0f} s: "
        + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items()))
        + f"; kills inside a save (temp file left) {sum(1 for r in restarts if r.tmp_after_kill)}"
        + f"; stale temp files removed at the next start {sum(r.removed for r in restarts)}"
        + f"; state file invalid after a kill {invalid}"
        + f"; restarts breaking a rule {sum(1 for r in restarts if r.problems)}"
    )


if __name__ == "__main__":
    sys.exit(main())
