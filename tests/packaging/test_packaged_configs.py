"""The loop files shipped as package data are the operator-facing ones in ``configs/``."""

from __future__ import annotations

from pathlib import Path

import pytest

import apc_gateway
from apc_gateway.configs_data import QUADTANK_MODBUS, QUADTANK_MODBUS_1REQ, packaged_loop_file
from apc_gateway.demo import shipped_config

ROOT = Path(__file__).resolve().parents[2]
PACKAGED = Path(apc_gateway.__file__).parent / "configs_data"


def test_every_packaged_loop_file_is_byte_identical_to_its_original_in_configs():
    copies = sorted(PACKAGED.glob("*.toml"))
    assert [p.name for p in copies] == sorted([QUADTANK_MODBUS, QUADTANK_MODBUS_1REQ])
    for copy in copies:
        original = ROOT / "configs" / copy.name
        assert copy.read_bytes() == original.read_bytes(), (
            f"{copy} differs from {original}: copy the file (cp {original} {copy})"
        )


def test_the_demo_and_the_bench_read_the_packaged_copy_not_the_source_tree():
    from apc_gateway.bench import gateway

    assert shipped_config() == packaged_loop_file() == PACKAGED / QUADTANK_MODBUS
    assert gateway._CONFIG == PACKAGED / QUADTANK_MODBUS
    assert shipped_config().is_file()


def test_an_unknown_packaged_loop_file_is_a_file_not_found_error():
    with pytest.raises(FileNotFoundError, match=r"tank\.toml: not a loop file shipped in"):
        packaged_loop_file("tank.toml")


def test_the_wheel_declares_the_loop_files_as_package_data():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "configs_data/*.toml" in project["tool"]["setuptools"]["package-data"]["apc_gateway"]
