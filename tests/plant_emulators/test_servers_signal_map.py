import json
import math
from pathlib import Path

import pytest

from plant_emulators.servers.signal_map import (
    PLANTS,
    WORD_ORDER,
    DataType,
    Mode,
    Role,
    Signal,
    SignalMap,
    SignalValueError,
    StatusBit,
    Table,
    UnknownSignalError,
    drone_signal_map,
    quadtank_signal_map,
)

MIXER = Path(__file__).parents[2] / "configs" / "models" / "mixer-2x3.toml"


def _arx_map() -> SignalMap:
    from plant_emulators.models.arx_file import load_arx_model
    from plant_emulators.servers.plants import ArxEmulatedPlant

    return ArxEmulatedPlant(load_arx_model(MIXER)).signal_map


MAPS = {"quadtank": quadtank_signal_map(), "drone": drone_signal_map(), "arx": _arx_map()}


@pytest.mark.parametrize("plant", PLANTS)
def test_layout_rules(plant: str) -> None:
    sm = MAPS[plant]
    assert sm.plant == plant
    assert sm.namespace_uri == f"urn:apc-gateway:plant-emulator:{plant}"
    for sig in sm:
        assert sig.node == f"{plant}.{sig.name}"
        assert sig.node_id() == f"ns=2;s={plant}.{sig.name}"
        assert sig.registers == (2 if sig.dtype is DataType.FLOAT32 else 1)
        # read-only data at 0-99, writable data at 100-199 (coils: the reset at 0)
        if sig.table is Table.HOLDING_REGISTER:
            assert sig.address >= 100 and sig.end <= 200
        elif sig.table is Table.INPUT_REGISTER:
            assert sig.end <= 100
        assert sig.writable == (sig.table in (Table.HOLDING_REGISTER, Table.COIL))
    # fixed addresses shared by both plants
    assert (sm["status"].table, sm["status"].address) == (Table.INPUT_REGISTER, 0)
    assert (sm["plant_time"].address, sm["plant_time"].dtype) == (2, DataType.FLOAT32)
    assert (sm["mode_request"].table, sm["mode_request"].address) == (Table.HOLDING_REGISTER, 100)
    assert (sm["heartbeat"].address, sm["heartbeat"].dtype) == (101, DataType.UINT16)
    assert sm["mode_request"].high == max(Mode) == 4
    # every command has an applied-command readback, every measurement a setpoint
    cmds = [s.name for s in sm.by_role(Role.COMMAND)]
    assert [s.name for s in sm.by_role(Role.APPLIED_COMMAND)] == [f"{c}_applied" for c in cmds]
    meas = [s.name for s in sm.by_role(Role.MEASUREMENT)]
    assert [s.name for s in sm.by_role(Role.SETPOINT)] == [f"{m}_sp" for m in meas]
    assert WORD_ORDER == "big"


def test_quadtank_ranges_follow_params() -> None:
    sm = quadtank_signal_map(kc=0.25, h_max=30.0, v_max=12.0)
    assert sm["y1"].high == pytest.approx(7.5)
    assert sm["y2_sp"].high == pytest.approx(7.5)
    assert sm["v1"].high == 12.0
    assert sm["h4"].high == 30.0
    assert [s.name for s in sm.by_role(Role.MEASUREMENT)] == ["y1", "y2"]
    assert [s.name for s in sm.by_role(Role.COMMAND)] == ["v1", "v2"]


def test_overlapping_addresses_and_duplicates_are_refused() -> None:
    a = Signal(
        "a", Role.COMMAND, "", 0, 1, Table.HOLDING_REGISTER, 100, DataType.FLOAT32, "p.a", ""
    )
    b = Signal("b", Role.COMMAND, "", 0, 1, Table.HOLDING_REGISTER, 101, DataType.UINT16, "p.b", "")
    with pytest.raises(ValueError, match="address 101"):
        SignalMap("p", (a, b), {})
    with pytest.raises(ValueError, match="duplicate"):
        SignalMap("p", (a, a), {})


def test_lookup_errors_name_the_signal() -> None:
    with pytest.raises(UnknownSignalError, match="no signal 'v9'"):
        MAPS["quadtank"]["v9"]
    assert "v1" in MAPS["quadtank"] and "v9" not in MAPS["quadtank"]


def test_validate() -> None:
    sm = MAPS["quadtank"]
    assert sm["v1"].validate(3) == 3.0
    # float32 rounding just above a limit is clipped to it
    assert sm["v1"].validate(10.0000001) == 10.0
    assert MAPS["drone"]["yaw_sp"].validate(3.1415927410125732) == math.pi
    for bad in (10.5, -0.1, math.nan, math.inf, "3", True, None):
        with pytest.raises(SignalValueError):
            sm["v1"].validate(bad)
    assert sm["mode_request"].validate(2.0) == 2
    for bad in (5, -1, 1.5):
        with pytest.raises(SignalValueError):
            sm["mode_request"].validate(bad)
    assert sm["alarm_reset"].validate(1) is True
    with pytest.raises(SignalValueError):
        sm["alarm_reset"].validate(2)


@pytest.mark.parametrize("plant", PLANTS)
def test_to_dict_is_json_and_complete(plant: str) -> None:
    sm = MAPS[plant]
    d = json.loads(json.dumps(sm.to_dict(), allow_nan=False))
    assert d["modbus"]["float32_word_order"] == "big"
    assert d["mode_enum"] == {"MONITOR": 0, "MANUAL": 1, "AUTO": 2, "HOLD": 3, "TEST": 4}
    assert [b["name"] for b in d["status_bits"]][:8] == [
        "fallback_active",
        "heartbeat_armed",
        "sensor_fault",
        "comm_fault",
        "saturated",
        "overflow",
        "alarm_latched",
        "lagging",
    ]
    assert [s["name"] for s in d["signals"]] == list(sm.names)
    keys = {
        "name",
        "role",
        "unit",
        "low",
        "high",
        "writable",
        "modbus_table",
        "modbus_address",
        "modbus_type",
        "opcua_node_id",
        "opcua_namespace_uri",
        "opcua_type",
    }
    for s in d["signals"]:
        assert keys <= set(s)
    assert d["signals"][2]["high"] is None  # plant time: unbounded


def test_status_bit_names() -> None:
    sm = MAPS["quadtank"]
    word = int(StatusBit.FALLBACK_ACTIVE | StatusBit.OVERFLOW) | 1 << 8
    assert sm.status_bit_names(word) == ["fallback_active", "overflow", "overflow_h1"]


@pytest.mark.parametrize("plant", PLANTS)
def test_docs_tables_match_the_map(plant: str) -> None:
    doc = (Path(__file__).parents[2] / "docs" / "emulators.md").read_text()
    section = doc.split(f"### {plant}\n", 1)[1].split("\n### ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 8 and cells[0].startswith("`"):
            rows[cells[0].strip("`")] = cells
    sm = MAPS[plant]
    assert list(rows) == list(sm.names)
    for sig in sm:
        _, role, _, _, table, address, dtype, node = rows[sig.name]
        span = str(sig.address) if sig.registers == 1 else f"{sig.address}\u2013{sig.end - 1}"
        assert (role, table, address, dtype) == (
            sig.role,
            sig.table.replace("_", " "),
            span,
            sig.dtype,
        )
        assert node == f"`{sig.node_id()}`"
