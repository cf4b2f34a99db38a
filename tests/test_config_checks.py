"""Dangerous loop files: each is refused (exit 2) or warned about (exit 0), naming the key.

Every case mutates a shipped loop file the way a plant engineer might get it wrong; the
expected line is exact. ``ERROR`` cases must exit 2 with exactly these lines, ``WARNING``
cases must pass with exactly these warnings on stderr (``FILE: warning: key: why``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from apc_gateway.cli import main
from apc_gateway.config import load_loop_config
from apc_gateway.config.checks import conflicts, warnings_for

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TANK = "quadtank-modbus.toml"
TANK_OPCUA = "quadtank-opcua.toml"
ERROR, WARNING = "error", "warning"
ACK = 'modbus = { table = "holding", address = 110, type = "uint16" }'

HB = 'modbus = { table = "holding", address = 101, type = "uint16" }'
MODE = 'modbus = { table = "holding", address = 100, type = "uint16" }'
END = "multicast_scouting = false\n"
CMDS = "multicast_scouting = false\n[telemetry.commands]\nenabled = true\n"
V2 = """[[inputs]]
name = "v2"
unit = "V"
modbus = { table = "holding", address = 104, type = "float32" }
applied_modbus = { table = "input", address = 10, type = "float32" }
range = [0.0, 10.0]
rate_max = 1.0
safe = 0.0
initial = 2.5
"""
A_TANK = (
    "A = [[[1.80292, 0.0321], [0.01289, 1.79744]], [[-0.81123, -0.02727], [-0.01168, -0.80588]]]"
)
B_TANK = "B = [[[0.11199, 0.00354], [0.00347, 0.09553]], [[-0.09452, 0.00043], [0.0018, -0.08093]]]"
B_ZERO = "B = [[[0.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]]"
ADAPTATION = (
    "enabled = true\nforgetting = 1.0\np0 = 1.0\nreset_threshold = 0.15\nreset_holdoff = 20\n"
    "dead_zone = 0.004"
)


def _write(tmp_path: Path, name: str, replacements: list[tuple[str, str]]) -> Path:
    text = (CONFIGS / name).read_text()
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / "case.toml"
    path.write_text(text)
    return path


CASES = [
    pytest.param(
        TANK,
        [(HB, 'modbus = { table = "holding", address = 101, type = "int16" }')],
        ERROR,
        [
            (
                "heartbeat.modulo: counting 0..65535 does not fit the int16 heartbeat.modbus "
                "(needs raw 0..65535; an int16 holds -32768..32767): the first count past it "
                "makes the whole write of the cycle fail, commands included; use modulo <= 32768"
            )
        ],
        id="heartbeat_int16_modulo_65536",
    ),
    pytest.param(
        TANK,
        [(HB, 'modbus = { table = "holding", address = 120, type = "float32", scale = 1e-3 }')],
        ERROR,
        [
            (
                "heartbeat.modulo: counting 0..65535 does not fit the float32 heartbeat.modbus "
                "(needs raw 0..6.5535e+07 with scale 0.001, offset 0; exact integers of a "
                "float32 end at 1.677722e+07): the first count past it makes the whole write of "
                "the cycle fail, commands included"
            )
        ],
        id="heartbeat_float32_modulo_too_big",
    ),
    pytest.param(
        TANK,
        [(HB, 'modbus = { table = "coil", address = 0, type = "bool" }')],
        ERROR,
        [
            (
                "heartbeat.modulo: counting 0..65535 does not fit the bool heartbeat.modbus (a "
                "coil holds only 0 or 1): the first count past it makes the whole write of the "
                "cycle fail, commands included"
            )
        ],
        id="heartbeat_coil",
    ),
    pytest.param(
        TANK,
        [("setpoint_range = [0.5, 9.5]", "setpoint_range = [0.5, 12.0]")],
        ERROR,
        [
            (
                "outputs[0].setpoint_range: [0.5, 12] must lie inside the measurement range [0, "
                "10]: a setpoint outside it reads as a bad measurement once reached"
            )
        ],
        id="setpoint_range_outside_range",
    ),
    pytest.param(
        TANK,
        [("bad_cycles_to_hold = 3", "bad_cycles_to_hold = 1e9")],
        ERROR,
        ["mode.bad_cycles_to_hold: must be <= 1000, got 1000000000.0"],
        id="bad_cycles_to_hold_1e9",
    ),
    pytest.param(
        TANK,
        [("bad_cycles_to_hold = 3", "bad_cycles_to_hold = 100")],
        WARNING,
        [
            (
                "mode.bad_cycles_to_hold: 100 cycles of bad measurements (100 s) pass before "
                "AUTO goes to HOLD; meanwhile the plant runs on the last output"
            )
        ],
        id="bad_cycles_to_hold_long",
    ),
    pytest.param(
        TANK,
        [("period_s = 1.0", "period_s = 1e-9")],
        ERROR,
        ["period_s: must be >= 0.001, got 1e-09"],
        id="period_1e-9",
    ),
    pytest.param(
        TANK,
        [
            ("period_s = 1.0", "period_s = 0.005"),
            ("timeout_s = 0.25", "timeout_s = 0.002"),
            ("tau_s = 3.0", "tau_s = 0.01"),
        ],
        WARNING,
        [
            (
                "period_s: 0.005 s is a wall period of 5 ms: a fieldbus round trip and the "
                "controller step take about a millisecond; expect overruns (skipped cycles)"
            )
        ],
        id="period_5ms",
    ),
    pytest.param(
        TANK,
        [("timeout_s = 0.25", "timeout_s = 2.0")],
        WARNING,
        [
            (
                "plant.timeout_s: 2 s is longer than the period (1 s): one late reply overruns "
                "the cycle and the next cycles are skipped"
            )
        ],
        id="timeout_longer_than_period",
    ),
    pytest.param(
        TANK,
        [("forgetting = 1.0", "forgetting = 1e-9")],
        ERROR,
        [
            (
                "controller.adaptation.forgetting: 1e-09 remembers about 1 samples, fewer than "
                "the 8 parameters it estimates: the model is never determined (use >= 0.875; "
                "0.98-0.995 is usual)"
            )
        ],
        id="forgetting_1e-9",
    ),
    pytest.param(
        TANK,
        [("forgetting = 1.0", "forgetting = 0.9")],
        WARNING,
        [
            (
                "controller.adaptation.forgetting: 0.9 remembers about 10 samples: noise moves "
                "the model (0.98-0.995 is usual)"
            )
        ],
        id="forgetting_0_9",
    ),
    pytest.param(
        TANK,
        [("A = [[[1.80292,", "A = [[[1e300,")],
        ERROR,
        [
            (
                "controller.prior.A[0][0][0]: 1e+300 is beyond +-1e+06: no plant model has such "
                "a coefficient (a unit or exponent typo?)"
            )
        ],
        id="prior_1e300",
    ),
    pytest.param(
        TANK,
        [
            (
                A_TANK,
                "A = [[[4.0, 0.0], [0.0, 4.0]], [[0.0, 0.0], [0.0, 0.0]]]",
            )
        ],
        ERROR,
        [
            (
                "controller.prior: the model's predictions grow by 256 over the horizon of 4 "
                "samples (largest pole 4): the law would act on exploding predictions"
            )
        ],
        id="prior_explosive",
    ),
    pytest.param(
        TANK,
        [
            (
                A_TANK,
                "A = [[[1.1, 0.0], [0.0, 0.5]], [[0.0, 0.0], [0.0, 0.0]]]",
            )
        ],
        WARNING,
        [
            (
                "controller.prior: the model of the increments is unstable (largest pole |z| = "
                "1.1): check the identification"
            )
        ],
        id="prior_unstable",
    ),
    pytest.param(
        TANK,
        [
            (
                B_TANK,
                B_ZERO,
            ),
            ("enabled = true\nforgetting", "enabled = false\n#forgetting"),
            ("p0 = 1.0", "#"),
            ("reset_threshold = 0.15", "#"),
            ("reset_holdoff = 20", "#"),
            ("dead_zone = 0.004", "#"),
        ],
        ERROR,
        [
            (
                "controller.prior.B: the model has no gain on the outputs within the horizon of "
                "4 samples (H is singular) and adaptation is off: the law can never move the "
                "inputs (a dead time longer than the horizon?)"
            )
        ],
        id="prior_no_gain_fixed",
    ),
    pytest.param(
        TANK,
        [
            (
                B_TANK,
                B_ZERO,
            )
        ],
        WARNING,
        [
            (
                "controller.prior.B: the model has no gain within the horizon (H is singular): "
                "no control action until the adaptation has learnt one"
            )
        ],
        id="prior_no_gain_adaptive",
    ),
    pytest.param(
        TANK,
        [
            (
                "A = [[[1.80292, 0.0321], [0.01289, 1.79744]], ",
                "A = [[[1.80292, 0.0321], [0.01289]], ",
            )
        ],
        ERROR,
        [
            (
                "controller.prior.A[0][1]: has 1 entries, need 2, one per output (n x outputs x "
                "outputs = 2 x 2 x 2)"
            )
        ],
        id="prior_ragged",
    ),
    pytest.param(
        TANK,
        [("AUTO = 2,", "AUTO = 70000,")],
        ERROR,
        [
            (
                "mode.codes: MONITOR = 0, MANUAL = 1, AUTO = 70000, HOLD = 3, TEST = 4 do not fit "
                "the uint16 mode.modbus (needs raw 0..70000; a uint16 holds 0..65535)"
            )
        ],
        id="mode_code_70000",
    ),
    pytest.param(
        TANK,
        [(MODE, 'modbus = { table = "holding", address = 100, type = "uint16", scale = 3.0 }')],
        ERROR,
        [
            (
                "mode.codes: MONITOR = 0, MANUAL = 1, AUTO = 2, HOLD = 3, TEST = 4 do not fit "
                "the uint16 mode.modbus (needs raw 0..1.33333 with scale 3, offset 0: not whole "
                "numbers)"
            )
        ],
        id="mode_code_fraction_scale",
    ),
    pytest.param(
        TANK,
        [('initial = "MONITOR"', 'initial = "AUTO"')],
        ERROR,
        [
            (
                "mode.initial: must not be AUTO: AUTO starts on an operator's request (mode "
                'register or command), never by itself after a (re)start, got "AUTO"'
            )
        ],
        id="mode_initial_auto",
    ),
    pytest.param(
        TANK,
        [('initial = "MONITOR"', 'initial = "HOLD"')],
        WARNING,
        [
            (
                "mode.initial: HOLD writes the safe outputs (v1 = 0, v2 = 0) at every start: "
                "there is no last output yet"
            )
        ],
        id="mode_initial_hold",
    ),
    pytest.param(
        TANK,
        [('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/0.0.0.0:7447"]'), (END, CMDS)],
        ERROR,
        [
            (
                "telemetry.commands.enabled: anyone who reaches tcp/0.0.0.0:7447 could switch "
                "the loop's mode and setpoints: give a telemetry.config_file with access control "
                "(docs/zenoh-security.md) or listen on 127.0.0.1 only"
            )
        ],
        id="commands_on_0000",
    ),
    pytest.param(
        TANK,
        [('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/[::]:7447"]'), (END, CMDS)],
        ERROR,
        [
            (
                "telemetry.commands.enabled: anyone who reaches tcp/[::]:7447 could switch the "
                "loop's mode and setpoints: give a telemetry.config_file with access control "
                "(docs/zenoh-security.md) or listen on 127.0.0.1 only"
            )
        ],
        id="commands_on_ipv6_any",
    ),
    pytest.param(
        TANK,
        [(END, "multicast_scouting = true\n[telemetry.commands]\nenabled = true\n")],
        ERROR,
        [
            (
                "telemetry.commands.enabled: anyone who reaches the LAN (multicast scouting) "
                "could switch the loop's mode and setpoints: give a telemetry.config_file with "
                "access control (docs/zenoh-security.md) or listen on 127.0.0.1 only"
            )
        ],
        id="commands_multicast",
    ),
    pytest.param(
        TANK,
        [('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/0.0.0.0:7447"]')],
        WARNING,
        [
            (
                "telemetry: tcp/0.0.0.0:7447 publishes the loop's values unencrypted and "
                "unauthenticated beyond this machine (give a telemetry.config_file with TLS)"
            )
        ],
        id="telemetry_on_0000",
    ),
    pytest.param(
        TANK,
        [("[telemetry]\nenabled = true", "[telemetry]\nenabled = false"), (END, CMDS)],
        WARNING,
        ["telemetry.commands.enabled: telemetry is off, so no command can arrive"],
        id="commands_without_telemetry",
    ),
    pytest.param(
        TANK,
        [
            (
                END,
                (
                    "multicast_scouting = false\n[telemetry.commands]\nenabled = "
                    'true\nallowed_modes = ["AUTO"]\n'
                ),
            )
        ],
        WARNING,
        [
            (
                "telemetry.commands.allowed_modes: an operator may start AUTO or MANUAL by "
                "command but cannot stop it (allow HOLD or MONITOR)"
            )
        ],
        id="commands_start_not_stop",
    ),
    pytest.param(
        TANK,
        [('mode = "peer"', 'mode = "client"\nconnect = ["tcp/10.0.0.5:7447"]')],
        ERROR,
        ["telemetry.listen: a zenoh client does not listen: set listen = []"],
        id="zenoh_client_listens",
    ),
    pytest.param(
        TANK,
        [('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["127.0.0.1:7447"]')],
        ERROR,
        [
            (
                "telemetry.listen[0]: must be a zenoh endpoint <protocol>/<address>, e.g. "
                '"tcp/127.0.0.1:7447", got "127.0.0.1:7447"'
            )
        ],
        id="zenoh_bad_endpoint",
    ),
    pytest.param(
        TANK,
        [('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tls/127.0.0.1:7447"]')],
        ERROR,
        [
            (
                "telemetry.listen[0]: a tls endpoint needs certificates: give them in a "
                "telemetry.config_file"
            )
        ],
        id="zenoh_tls_without_file",
    ),
    pytest.param(
        TANK,
        [('path = "state/quadtank.json"', 'path = "/etc/passwd"')],
        WARNING,
        [
            (
                "persistence.path: '/etc/passwd' is outside the loop file's directory; the "
                "gateway replaces that file every 30 cycles (with --state-dir only its name is "
                "used)"
            )
        ],
        id="persistence_absolute",
    ),
    pytest.param(
        TANK,
        [('path = "state/quadtank.json"', 'path = "../../quadtank.json"')],
        WARNING,
        [
            (
                "persistence.path: '../../quadtank.json' is outside the loop file's directory; "
                "the gateway replaces that file every 30 cycles (with --state-dir only its name "
                "is used)"
            )
        ],
        id="persistence_dotdot",
    ),
    pytest.param(
        TANK,
        [('path = "state/quadtank.json"', 'path = "state/"')],
        ERROR,
        ["persistence.path: 'state/' names a directory, not a state file"],
        id="persistence_directory",
    ),
    pytest.param(
        TANK,
        [('path = "state/quadtank.json"', 'path = "case.toml"')],
        ERROR,
        [
            (
                "persistence.path: is the loop file itself: the first save would overwrite it "
                "with the controller state"
            )
        ],
        id="persistence_is_loop_file",
    ),
    pytest.param(
        TANK,
        [("every_cycles = 30", "every_cycles = 1000000")],
        WARNING,
        ["persistence.every_cycles: a state every 278 h: a crash loses that much adaptation"],
        id="persistence_rare",
    ),
    pytest.param(
        TANK,
        [
            (
                'modbus = { table = "holding", address = 102, type = "float32" }',
                'modbus = { table = "holding", address = 102, type = "int16", scale = 1e-4 }',
            )
        ],
        ERROR,
        [
            (
                "inputs[0].range: commands [0, 10] do not fit the int16 inputs[0].modbus (needs "
                "raw 0..100000 with scale 0.0001, offset 0; an int16 holds -32768..32767): such "
                "a command makes the whole write of the cycle fail"
            )
        ],
        id="input_range_int16",
    ),
    pytest.param(
        TANK,
        [
            (
                'modbus = { table = "holding", address = 102, type = "float32" }',
                'modbus = { table = "coil", address = 5, type = "bool" }',
            )
        ],
        ERROR,
        [
            (
                "inputs[0].range: commands [0, 10] do not fit the bool inputs[0].modbus (a coil "
                "holds only 0 or 1): such a command makes the whole write of the cycle fail"
            )
        ],
        id="input_coil",
    ),
    pytest.param(
        TANK,
        [
            (
                'modbus = { table = "holding", address = 102, type = "float32" }',
                'modbus = { table = "holding", address = 102, type = "uint16" }',
            )
        ],
        WARNING,
        [
            (
                "inputs[0].modbus: a uint16 with scale 1 resolves [0, 10] in only 10 steps of 1: "
                "the command moves in jumps"
            )
        ],
        id="input_coarse_int",
    ),
    pytest.param(
        TANK,
        [
            (
                'modbus = { table = "input", address = 4, type = "float32" }',
                'modbus = { table = "discrete", address = 4, type = "bool" }',
            )
        ],
        ERROR,
        ["outputs[0].modbus: a controlled variable is a number, not a discrete bit"],
        id="output_discrete",
    ),
    pytest.param(
        TANK,
        [
            (
                'modbus = { table = "input", address = 4, type = "float32" }',
                'modbus = { table = "input", address = 4, type = "int16" }',
            )
        ],
        WARNING,
        ["outputs[0].modbus: an int16 with scale 1 resolves [0, 10] in only 10 steps of 1"],
        id="output_coarse_int",
    ),
    pytest.param(
        TANK,
        [
            (
                'setpoint_modbus = { table = "holding", address = 106, type = "float32" }',
                (
                    'setpoint_modbus = { table = "holding", address = 106, type = "int16", scale '
                    "= 1e-4 }"
                ),
            )
        ],
        ERROR,
        [
            (
                "outputs[0].setpoint_range: setpoints [0.5, 9.5] do not fit the int16 "
                "outputs[0].setpoint_modbus (needs raw 5000..95000 with scale 0.0001, offset 0; "
                "an int16 holds -32768..32767)"
            )
        ],
        id="setpoint_register_overflow",
    ),
    pytest.param(
        TANK,
        [
            (
                HB,
                (
                    'modbus = { table = "holding", address = 101, type = "uint16", word_order = '
                    '"little" }'
                ),
            )
        ],
        WARNING,
        ["heartbeat.modbus.word_order: ignored for a 16-bit uint16"],
        id="word_order_on_16bit",
    ),
    pytest.param(
        TANK,
        [("device_id = 1", "device_id = 0")],
        WARNING,
        [
            (
                "plant.device_id: 0 is the broadcast address behind a Modbus gateway: a serial "
                "device never answers it"
            )
        ],
        id="device_id_0",
    ),
    pytest.param(
        TANK,
        [("reconnect_initial_s = 0.05", "reconnect_initial_s = 1e-9")],
        WARNING,
        [
            (
                "plant.reconnect_initial_s: 1e-09 s between connection attempts floods a PLC "
                "that is restarting"
            )
        ],
        id="reconnect_flood",
    ),
    pytest.param(
        TANK,
        [("reconnect_max_s = 2.0", "reconnect_max_s = 3600")],
        WARNING,
        [
            (
                "plant.reconnect_max_s: after an outage the gateway may wait up to 3600 s before "
                "it tries to reconnect"
            )
        ],
        id="reconnect_slow",
    ),
    pytest.param(
        TANK,
        [('[heartbeat]\nmodbus = { table = "holding", address = 101, type = "uint16" }', "")],
        WARNING,
        [
            (
                "heartbeat: none: the PLC cannot tell that the gateway stopped and keeps its "
                "last command"
            )
        ],
        id="no_heartbeat",
    ),
    pytest.param(
        TANK,
        [('[mode]\nmodbus = { table = "holding", address = 100, type = "uint16" }', "[mode]")],
        WARNING,
        [
            (
                "mode: no mode register and no commands: no operator can request AUTO; the loop "
                "stays in MONITOR"
            )
        ],
        id="no_mode_register",
    ),
    pytest.param(
        TANK,
        [("rate_max = 1.0", "rate_max = 1e-6")],
        WARNING,
        [
            (
                "inputs[0].rate_max: crossing the range [0, 10] takes 1e+07 s: the loop can "
                "hardly move v1"
            )
        ],
        id="rate_max_tiny",
    ),
    pytest.param(
        TANK,
        [("max_rate = 2.0", "max_rate = 1e-5")],
        WARNING,
        [
            (
                "outputs[0].max_rate: y1 may move only 1e-05 per cycle (0.0001 % of its range): "
                "ordinary noise reads as a bad measurement"
            )
        ],
        id="max_rate_tiny",
    ),
    pytest.param(
        TANK,
        [
            (
                'driver = { kind = "first_order", tau_s = 3.0 }',
                'driver = { kind = "second_order", tau_s = 0.0 }',
            )
        ],
        ERROR,
        ["controller.driver.tau_s: second_order with tau_s = 0 s: tau must be > 0 s, got 0.0"],
        id="driver_second_order_tau_0",
    ),
    pytest.param(
        TANK,
        [("tau_s = 3.0", "tau_s = 1e13")],
        ERROR,
        ["controller.driver.tau_s: must be <= 1e+06, got 10000000000000.0"],
        id="driver_tau_huge",
    ),
    pytest.param(
        TANK,
        [("tau_s = 3.0", "tau_s = 0.0")],
        WARNING,
        [
            (
                "controller.driver.tau_s: 0 s is shorter than the period 1 s: the law asks for "
                "the setpoint at once, its most aggressive moves"
            )
        ],
        id="driver_tau_below_period",
    ),
    pytest.param(
        TANK,
        [
            (
                'driver = { kind = "first_order", tau_s = 3.0 }',
                'driver = { kind = "second_order", tau_s = 3.0, zeta = 0.1 }',
            )
        ],
        WARNING,
        ["controller.driver.zeta: 0.1: the reference overshoots 72.9 %"],
        id="driver_zeta_small",
    ),
    pytest.param(
        TANK,
        [
            (
                'driver = { kind = "first_order", tau_s = 3.0 }',
                'driver = { kind = "first_order", tau_s = 3.0, zeta = 0.7 }',
            )
        ],
        WARNING,
        ["controller.driver.zeta: ignored by a first_order driver"],
        id="driver_zeta_ignored",
    ),
    pytest.param(
        TANK,
        [
            (
                'driver = { kind = "first_order", tau_s = 3.0 }',
                'driver = [{ kind = "first_order", tau_s = "x" }, 3]',
            )
        ],
        ERROR,
        [
            'controller.driver[0].tau_s: must be a number, got "x"',
            "controller.driver[1]: must be a table, got 3",
        ],
        id="driver_list_pydantic_path",
    ),
    pytest.param(
        TANK,
        [('driver = { kind = "first_order", tau_s = 3.0 }', "driver = 3")],
        ERROR,
        ["controller.driver: must be a table or a list, got 3"],
        id="driver_wrong_kind",
    ),
    pytest.param(
        TANK,
        [("reset_threshold = 0.15", "reset_threshold = 0.001")],
        WARNING,
        [
            (
                "controller.adaptation.reset_threshold: not above dead_zone 0.004: every error "
                "the model could learn from resets the covariance instead, once every 21 samples"
            )
        ],
        id="reset_threshold_below_dead_zone",
    ),
    pytest.param(
        TANK,
        [("reset_threshold = 0.15", "reset_threshold = 50.0")],
        WARNING,
        [
            (
                "controller.adaptation.reset_threshold: not below the measurement ranges: it "
                "never triggers a covariance reset"
            )
        ],
        id="reset_threshold_never",
    ),
    pytest.param(
        TANK,
        [
            ("dead_zone = 0.004", "dead_zone = 20.0"),
            ("reset_threshold = 0.15", "reset_threshold = 30.0"),
        ],
        WARNING,
        [
            (
                "controller.adaptation.reset_threshold: not below the measurement ranges: it "
                "never triggers a covariance reset"
            ),
            (
                "controller.adaptation.dead_zone: 20 covers the whole measurement range: the "
                "model never adapts"
            ),
        ],
        id="dead_zone_everything",
    ),
    pytest.param(
        TANK,
        [("dead_zone = 0.004", "dead_zone = 0.004\ntrace_max = 1.0")],
        WARNING,
        [
            (
                "controller.adaptation.trace_max: 1 is below trace(P0) = p0 x 8 = 8: the bound "
                "engages at every covariance reset"
            )
        ],
        id="trace_max_below_p0",
    ),
    pytest.param(
        TANK,
        [("p0 = 1.0", "p0 = 1e300")],
        ERROR,
        ["controller.adaptation.p0: must be <= 1e+09, got 1e+300"],
        id="p0_1e300",
    ),
    pytest.param(
        TANK,
        [('offset = "delta"', 'offset = "delta"\nrcond_min = 0.5')],
        WARNING,
        ["controller.rcond_min: 0.5: the law damps any H that is not nearly perfectly conditioned"],
        id="rcond_min_high",
    ),
    pytest.param(
        TANK,
        [
            ('offset = "delta"', 'offset = "bias"'),
            (
                (
                    "enabled = true\nforgetting = 1.0\np0 = 1.0\nreset_threshold = "
                    "0.15\nreset_holdoff = 20\ndead_zone = 0.004"
                ),
                "enabled = false",
            ),
        ],
        WARNING,
        [
            (
                "controller.offset: bias needs adaptation to estimate the offset; with "
                "adaptation off the loop settles with a steady-state error"
            )
        ],
        id="bias_without_adaptation",
    ),
    pytest.param(
        TANK,
        [("enabled = true\nforgetting", "enabled = false\nforgetting")],
        WARNING,
        [
            (
                "controller.adaptation: enabled = false ignores dead_zone, forgetting, p0, "
                "reset_holdoff, reset_threshold"
            )
        ],
        id="adaptation_off_keys_ignored",
    ),
    pytest.param(
        TANK,
        [("bumpless_cycles = 10", "bumpless_cycles = 3600")],
        WARNING,
        [
            (
                "mode.bumpless_cycles: the bumpless transfer lasts 3600 s: AUTO acts fully only "
                "after that"
            )
        ],
        id="bumpless_long",
    ),
    pytest.param(
        TANK,
        [('name = "quadtank"', 'name = "' + "x" * 100_000 + '"')],
        ERROR,
        [
            (
                "name: must start with a letter and hold only letters, digits, '_' and '-' (<= "
                '64), got "xxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxx"... '
                "(100000 characters)"
            )
        ],
        id="huge_value_echo",
    ),
    pytest.param(
        TANK,
        [("p0 = 1.0", "p0 = " + "[" * 100_000 + "]" * 100_000 + "")],
        ERROR,
        ["not valid TOML: arrays or tables nested too deeply"],
        id="deep_nesting",
    ),
    pytest.param(
        TANK_OPCUA,
        [('endpoint = "opc.tcp://127.0.0.1:', 'endpoint = "opc.tcp://10.0.0.7:')],
        WARNING,
        [
            (
                "plant.security: none: anyone on the path to 10.0.0.7 can read and write the "
                "plant's values (OPC UA without signing or encryption)"
            )
        ],
        id="opcua_plain_remote",
    ),
    pytest.param(
        TANK,
        [
            (V2, ""),
            (
                B_TANK,
                "B = [[[0.11199], [0.00347]], [[-0.09452], [0.0018]]]",
            ),
        ],
        WARNING,
        [
            (
                "outputs: 2 outputs and 1 inputs: not every setpoint can be reached; the law "
                "makes a least-squares compromise"
            )
        ],
        id="more_outputs_than_inputs",
    ),
    pytest.param(
        TANK,
        [('on_stop = "MANUAL"', 'on_stop = "keep"')],
        WARNING,
        [
            (
                "mode.on_stop: keep leaves the mode register at the last mode (AUTO) after a "
                "stop: the PLC's heartbeat watchdog is then its only guard"
            )
        ],
        id="on_stop_keep",
    ),
    pytest.param(
        TANK,
        [("safe = 0.0\ninitial = 2.5", "safe = 0.0\nshutdown = 0.0\ninitial = 2.5")],
        WARNING,
        [
            (
                "inputs[0].shutdown: every stop of the service (a restart, an update) writes v1 "
                "= 0 when the loop was in AUTO or HOLD; leave it out to hand the output back as "
                "it is"
            )
        ],
        id="shutdown_pump_off",
    ),
    pytest.param(
        TANK,
        [(ACK, 'modbus = { table = "holding", address = 110, type = "uint16", offset = 5.0 }')],
        ERROR,
        [
            (
                "ack.modbus: the gateway clears the acknowledgement by writing 0 (needs raw "
                "-5..-5 with scale 1, offset 5; a uint16 holds 0..65535): that write would fail, "
                "commands included"
            )
        ],
        id="ack_offset_misfit",
    ),
    pytest.param(
        TANK,
        [
            (
                "frozen_motion = 0.01          # it should have moved 1 % of the range (0.1 V)",
                "frozen_motion = 0.01\nfrozen_after_s = 10.0",
            )
        ],
        WARNING,
        [
            (
                "outputs[0].frozen_after_s: 10 s: a steady, filtered or quantised sensor reads "
                "constant for longer; the loop would call it frozen"
            )
        ],
        id="frozen_after_short",
    ),
    pytest.param(
        TANK,
        [("frozen_motion = 0.01 ", "frozen_motion = 1e-6 ")],
        WARNING,
        [
            (
                "outputs[0].frozen_motion: 1e-06 of the range: a predicted move this small may "
                "not change a quantised reading at all; the loop would call it frozen"
            )
        ],
        id="frozen_motion_tiny",
    ),
    pytest.param(
        TANK,
        [("max_rate = 2.0", "max_rate = 2.0\nmodel_check = false")],
        WARNING,
        [
            (
                "outputs[0].model_check: off: a sensor that fails to a plausible value is only "
                "caught by its rate limit"
            )
        ],
        id="model_check_off",
    ),
    pytest.param(
        TANK,
        [("max_rate = 2.0", "max_rate = 2.0\nmodel_check_floor = 50.0")],
        WARNING,
        [
            (
                "outputs[0].model_check_floor: 50 is not below the range span: the model check "
                "never triggers"
            )
        ],
        id="model_check_floor_huge",
    ),
]


@pytest.mark.parametrize(("name", "replacements", "kind", "expected"), CASES)
def test_a_dangerous_file_is_refused_or_warned_about(
    tmp_path, capsys, name, replacements, kind, expected
):
    path = _write(tmp_path, name, replacements)
    code = main(["check", str(path)])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    if kind == ERROR:
        assert code == 2
        assert err.splitlines() == [f"{path}: {line}" for line in expected]
        assert out == ""
    else:
        assert code == 0
        assert out.startswith(f"{path}: ok (loop ")
        assert err.splitlines() == [f"{path}: warning: {line}" for line in expected]


def test_shipped_loop_files_warn_only_where_they_are_risky(capsys):
    for path in sorted(CONFIGS.glob("*.toml")):
        lines = warnings_for(load_loop_config(path), path=path)
        if path.name.startswith("mixer-"):  # loops before commissioning: no model yet
            assert len(lines) == 1 and "controller.prior: none yet" in lines[0], path.name
            continue
        assert lines == [], path.name


def test_run_judges_timing_at_its_speed():
    cfg = load_loop_config(CONFIGS / TANK)
    assert warnings_for(cfg, speed=1.0) == []
    assert warnings_for(cfg, speed=40.0) == [
        "warning: plant.timeout_s: 0.25 s is longer than the period (0.025 s at --speed 40): "
        "one late reply overruns the cycle and the next cycles are skipped"
    ]
    assert warnings_for(cfg, speed=400.0)[0] == (
        "warning: period_s: 1 s at --speed 400 is a wall period of 2.5 ms: a fieldbus round "
        "trip and the controller step take about a millisecond; expect overruns (skipped cycles)"
    )


def _second_loop(tmp_path: Path, name: str, replacements: list[tuple[str, str]]) -> Path:
    text = (CONFIGS / TANK).read_text().replace('name = "quadtank"', f'name = "{name}"', 1)
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def test_two_loops_that_fight_over_a_plc_register_or_a_state_file_are_refused(tmp_path, capsys):
    first = CONFIGS / TANK
    second = _second_loop(tmp_path, "tank2", [('"tcp/127.0.0.1:7447"', '"tcp/127.0.0.1:7450"')])
    assert main(["check", str(first), str(second)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"{second}: inputs[0].modbus: loop 'quadtank' ({first}) writes it too (inputs[0].modbus): "
        "two loops would fight over one output",
        f"{second}: inputs[1].modbus: loop 'quadtank' ({first}) writes it too (inputs[1].modbus): "
        "two loops would fight over one output",
        f"{second}: outputs[0].setpoint_modbus: loop 'quadtank' ({first}) writes it too "
        "(outputs[0].setpoint_modbus): two loops would fight over one output",
        f"{second}: outputs[1].setpoint_modbus: loop 'quadtank' ({first}) writes it too "
        "(outputs[1].setpoint_modbus): two loops would fight over one output",
        f"{second}: mode.modbus: loop 'quadtank' ({first}) writes it too (mode.modbus): two "
        "loops would fight over one output",
        f"{second}: heartbeat.modbus: loop 'quadtank' ({first}) writes it too "
        "(heartbeat.modbus): two loops would fight over one output",
        f"{second}: persistence.path: loop 'quadtank' ({first}) keeps its state in "
        "'quadtank.json' too: each would load the other's and start cold",
    ]


def test_two_loops_on_one_zenoh_endpoint_with_other_settings_are_refused(tmp_path):
    first = load_loop_config(CONFIGS / TANK)
    path = _second_loop(
        tmp_path,
        "tank2",
        [
            ("port = 5020", "port = 5021"),
            ('site = "lab"', 'site = "plant2"'),
            ('path = "state/quadtank.json"', 'path = "state/tank2.json"'),
        ],
    )
    second = load_loop_config(path)
    assert conflicts([(first, CONFIGS / TANK), (second, path)]) == [
        f"{path}: telemetry.listen: tcp/127.0.0.1:7447 is also the endpoint of loop "
        f"'quadtank' ({CONFIGS / TANK}) with other session settings: the second session "
        "cannot listen there"
    ]
    same_site = second.model_copy(update={"site": "lab"})
    assert conflicts([(first, CONFIGS / TANK), (same_site, path)]) == []  # one shared session


@pytest.mark.parametrize(
    ("acl", "refused"),
    [
        ('{ mode: "peer" }', True),
        ('{ // access_control: { enabled: true }\n mode: "peer" }', True),
        ("{ access_control: { enabled: false, rules: [] } }", True),
        ('{ access_control: { rules: [{ id: "a" }], enabled: true } }', False),
        ("{ transport: { link: { tls: { enable_mtls: true } } } }", False),
    ],
)
def test_commands_beyond_loopback_need_a_zenoh_file_with_access_control(
    tmp_path, capsys, acl, refused
):
    (tmp_path / "zenoh.json5").write_text(acl)
    path = _write(
        tmp_path,
        TANK,
        [
            ('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/0.0.0.0:7447"]'),
            (END, END + 'config_file = "zenoh.json5"\n[telemetry.commands]\nenabled = true\n'),
        ],
    )
    code = main(["check", str(path)])
    err = capsys.readouterr().err
    if refused:
        assert code == 2
        assert err == (
            f"{path}: telemetry.config_file: {tmp_path / 'zenoh.json5'} turns on neither "
            "access_control nor enable_mtls, and commands are enabled on tcp/0.0.0.0:7447: "
            "anyone who reaches them could command the loop\n"
        )
    else:
        assert code == 0
        assert err == ""


def test_check_says_what_fc23_does_and_the_one_request_layout_costs() -> None:
    from apc_gateway.config.checks import notes_for

    root = Path(__file__).resolve().parents[1] / "configs"
    one = load_loop_config(root / "quadtank-modbus-1req.toml")
    assert warnings_for(one) == []
    notes = notes_for(one, path="x.toml")
    assert len(notes) == 2
    assert notes[0].startswith("x.toml: note: plant.write_read: 'fc23': ")
    assert "an HMI change is seen one period later" in notes[0]
    assert "ILLEGAL_FUNCTION" in notes[0]
    assert "y1, y2, v1 applied, v2 applied" in notes[1] and "one period old" in notes[1]
    three = load_loop_config(root / "quadtank-modbus.toml")
    assert notes_for(three) == []
    fc23 = three.model_copy(update={"plant": three.plant.model_copy(update={"write_read": "fc23"})})
    assert len(notes_for(fc23)) == 1  # measurements in input registers: no dead time
    assert warnings_for(fc23) == []
