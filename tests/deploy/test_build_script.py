"""The deploy scripts without an engine: build.sh's choices (a recording engine), smoke.py's.

A fake ``podman``/``docker`` on PATH records every call and answers like the real one
(image present or not, pull refused as without a registry, the built image's health
check), so the script's choices are checked without a container engine. The real build
is ``tests/deploy/test_container.py`` (marker ``container``).
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BUILD = ROOT / "deploy" / "container" / "build.sh"
HEALTH = {"Test": ["CMD", "apc-gateway", "health", "--file", "/tmp/apc-gateway.health"]}

FAKE = """#!/usr/bin/env python3
import json, os, sys
log = os.environ["FAKE_LOG"]
with open(log, "a") as f:
    f.write(json.dumps(sys.argv[1:]) + "\\n")
args = sys.argv[1:]
present = os.environ.get("FAKE_PRESENT", "").split(",")
if args[:2] == ["image", "exists"]:
    sys.exit(0 if args[2] in present else 1)
if args[:2] == ["image", "inspect"] and "--format" in args:
    fmt = args[args.index("--format") + 1]
    if fmt == "{{json .Config.Healthcheck}}":
        print(os.environ.get("FAKE_HEALTH", "null"))
    elif fmt == "{{.Size}}":
        print(430000000)
    sys.exit(0)
if args[:2] == ["image", "inspect"]:
    sys.exit(0 if args[2] in present else 1)
if args[0] == "pull":
    sys.exit(int(os.environ.get("FAKE_PULL_RC", "125")))
if args[0] == "build":
    sys.exit(0)
sys.exit(3)
"""


# what build.sh and the fake engine run, and nothing else: no real podman or docker
TOOLS = ("bash", "env", "python3", "dirname", "sed", "date", "timeout", "id", "cat")


def _tools_dir(tmp_path: Path) -> Path:
    tools = tmp_path / "tools"
    if not tools.exists():
        tools.mkdir()
        for name in TOOLS:
            found = shutil.which(name)
            assert found, f"{name} is needed by this test"
            (tools / name).symlink_to(found)
    return tools


def _engine_dir(tmp_path: Path, name: str) -> Path:
    bindir = tmp_path / "bin"
    bindir.mkdir(exist_ok=True)
    exe = bindir / name
    exe.write_text(FAKE)
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    return bindir


def _build(tmp_path: Path, *args: str, **env: str) -> tuple[subprocess.CompletedProcess, list]:
    log = tmp_path / "calls.jsonl"
    log.unlink(missing_ok=True)
    base_env = {
        "PATH": f"{tmp_path / 'bin'}:{_tools_dir(tmp_path)}",
        "HOME": str(tmp_path),
        "FAKE_LOG": str(log),
        "FAKE_HEALTH": json.dumps(HEALTH),
    }
    proc = subprocess.run(
        [str(_tools_dir(tmp_path) / "bash"), str(BUILD), *args],
        env={**base_env, **env},
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    calls = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    return proc, calls


def _build_call(calls: list) -> list[str]:
    (build,) = [c for c in calls if c[0] == "build"]
    return build


def test_without_a_registry_podman_builds_on_the_debootstrap_base_in_docker_format(tmp_path):
    _engine_dir(tmp_path, "podman")
    proc, calls = _build(
        tmp_path, "--tag", "localhost/apc-gateway:t", FAKE_PRESENT="localhost/py311-bookworm:base"
    )
    assert proc.returncode == 0, proc.stderr
    # the short name is qualified (podman has no search registry), then the pull fails
    assert ["pull", "-q", "docker.io/library/python:3.11-slim-bookworm"] in calls
    build = _build_call(calls)
    assert build[build.index("--build-arg") + 1] == "PYTHON_IMAGE=localhost/py311-bookworm:base"
    assert build[build.index("--format") + 1] == "docker"  # the HEALTHCHECK survives
    assert build[build.index("--isolation") + 1] == "chroot"
    ignorefile = build[build.index("--ignorefile") + 1]
    assert ignorefile == "deploy/container/Containerfile.dockerignore"
    assert build[build.index("-f") + 1] == "deploy/container/Containerfile"
    assert build[build.index("-t") + 1] == "localhost/apc-gateway:t"
    assert build[-1] == "."
    assert "--secret" not in build
    assert "cannot pull docker.io/library/python:3.11-slim-bookworm" in proc.stderr
    assert "430 MB, HEALTHCHECK kept" in proc.stderr


def test_with_a_registry_the_python_image_is_used_unchanged(tmp_path):
    _engine_dir(tmp_path, "podman")
    proc, calls = _build(tmp_path, PYTHON_IMAGE="python:3.11-slim", FAKE_PULL_RC="0")
    assert proc.returncode == 0, proc.stderr
    build = _build_call(calls)
    assert "PYTHON_IMAGE=docker.io/library/python:3.11-slim" in build
    assert "base docker.io/library/python:3.11-slim (pulled)" in proc.stderr


def test_docker_gets_the_short_name_and_reads_the_ignore_file_itself(tmp_path):
    _engine_dir(tmp_path, "docker")
    proc, calls = _build(tmp_path, FAKE_PRESENT="python:3.11-slim-bookworm")
    assert proc.returncode == 0, proc.stderr
    build = _build_call(calls)
    assert "PYTHON_IMAGE=python:3.11-slim-bookworm" in build
    assert "--format" not in build and "--ignorefile" not in build
    assert not any(c[0] == "pull" for c in calls)  # present: no pull


def test_the_ca_bundle_goes_in_as_a_build_secret(tmp_path):
    _engine_dir(tmp_path, "podman")
    ca = tmp_path / "ca.pem"
    ca.write_text("-----BEGIN CERTIFICATE-----\n")
    proc, calls = _build(
        tmp_path, PIP_CERT=str(ca), FAKE_PRESENT="docker.io/library/python:3.11-slim-bookworm"
    )
    assert proc.returncode == 0, proc.stderr
    build = _build_call(calls)
    assert build[build.index("--secret") + 1] == f"id=pip_cert,src={ca}"


def test_an_image_without_its_healthcheck_fails_the_build(tmp_path):
    _engine_dir(tmp_path, "podman")
    proc, _ = _build(tmp_path, FAKE_PRESENT="localhost/py311-bookworm:base", FAKE_HEALTH="null")
    assert proc.returncode == 1
    assert "localhost/apc-gateway:0.1.0 has no HEALTHCHECK (got: null)" in proc.stderr


@pytest.mark.parametrize(
    ("args", "env", "message"),
    [
        ((), {}, "no container engine found: apt-get install podman (or docker.io)"),
        (("--engine", "buildah"), {}, "--engine must be podman or docker, got 'buildah'"),
        (("--engine", "docker"), {}, "docker not found: apt-get install docker.io (or use podman)"),
        (("--tag",), {}, "--tag needs a value"),
        (("--fast",), {}, "unknown argument --fast (see --help)"),
    ],
)
def test_user_mistakes_get_one_line_that_says_what_is_missing(tmp_path, args, env, message):
    (tmp_path / "bin").mkdir()  # no engine on PATH
    proc, calls = _build(tmp_path, *args, **env)
    assert proc.returncode == 1
    assert proc.stderr == f"build.sh: {message}\n"
    assert calls == []


def test_a_missing_ca_bundle_is_named(tmp_path):
    _engine_dir(tmp_path, "podman")
    proc, calls = _build(
        tmp_path,
        PIP_CERT=str(tmp_path / "nope.pem"),
        FAKE_PRESENT="docker.io/library/python:3.11-slim-bookworm",
    )
    assert proc.returncode == 1
    assert f"PIP_CERT={tmp_path / 'nope.pem'} is not a readable file" in proc.stderr
    assert not any(c[0] == "build" for c in calls)


def test_the_scripts_are_executable_and_parse():
    for script in (BUILD, ROOT / "deploy/container/make-base.sh", ROOT / "deploy/systemd/smoke.py"):
        assert os.access(script, os.X_OK), f"{script} is not executable"
        if script.suffix == ".sh":
            proc = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
            assert proc.returncode == 0, proc.stderr


def _smoke_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("smoke", ROOT / "deploy/systemd/smoke.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_systemd_smoke_loop_file_is_the_shipped_one_on_other_ports(tmp_path):
    from apc_gateway.config import load_loop_config

    smoke = _smoke_module()
    path = tmp_path / "quadtank.toml"
    path.write_text(smoke.loop_file(41234, 41235))
    mine = load_loop_config(path).model_dump()
    shipped = load_loop_config(ROOT / "configs" / "quadtank-modbus.toml").model_dump()
    assert mine["plant"].pop("port") == 41234 and shipped["plant"].pop("port") == 5020
    assert mine["telemetry"].pop("listen") == ["tcp/127.0.0.1:41235"]
    shipped["telemetry"].pop("listen")
    assert mine == shipped


def test_systemd_smoke_names_a_missing_podman(tmp_path):
    (tmp_path / "bin").mkdir()
    proc = subprocess.run(
        [str(_tools_dir(tmp_path) / "python3"), str(ROOT / "deploy/systemd/smoke.py")],
        env={"PATH": str(_tools_dir(tmp_path)), "HOME": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr == "smoke: podman not found: apt-get install podman\n"
