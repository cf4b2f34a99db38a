"""Helpers of the deploy tests: a stand-in for systemd's notify socket, processes, ports."""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time
import uuid


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class NotifyListener:
    """Records every datagram sent to an abstract AF_UNIX socket, with its arrival time."""

    def __init__(self) -> None:
        self.name = f"apc-gateway-test-{uuid.uuid4().hex[:12]}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name)
        self.sock.settimeout(0.05)
        self.lock = threading.Lock()
        self.messages: list[tuple[float, dict[str, str]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def address(self) -> str:
        return "@" + self.name

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            fields = dict(line.split("=", 1) for line in data.decode().split("\n") if line)
            with self.lock:
                self.messages.append((time.monotonic(), fields))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()

    def with_key(self, key: str, since: float = 0.0) -> list[tuple[float, str]]:
        with self.lock:
            return [(t, m[key]) for t, m in self.messages if key in m and t >= since]

    def wait_for(self, key: str, *, contains: str = "", since: float = 0.0, timeout: float):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, value in self.with_key(key, since):
                if contains in value:
                    return t, value
            time.sleep(0.02)
        seen = [m for _, m in self.messages]
        raise AssertionError(f"no {key} containing {contains!r} within {timeout} s; got {seen}")


def control(port: int, command: dict) -> dict:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall((json.dumps(command) + "\n").encode())
        return json.loads(s.makefile().readline())


def stop_process(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
