"""The operator's loop file, as validated pydantic models (frozen).

One TOML file describes one control loop: its period, the plant connection, the signals
(outputs = controlled variables, inputs = manipulated variables, their setpoints, the mode
and heartbeat registers), the controller, and persistence and telemetry. Unknown keys are
errors (a typo must not silently fall back to a default). ``apc-gateway schema`` prints
the JSON Schema of this format for editors.
"""

from __future__ import annotations

import itertools
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .invariants import check_prior_shape, hard_problems

__all__ = [
    "AckConfig",
    "AdaptationConfig",
    "CommandsConfig",
    "ControllerConfig",
    "DriverConfig",
    "HeartbeatConfig",
    "InputSignal",
    "LoopConfig",
    "ModbusPlant",
    "ModeConfig",
    "OpcUaPlant",
    "OpcUaSecurity",
    "OutputSignal",
    "PersistenceConfig",
    "PriorModel",
    "Register",
    "SecretRef",
    "TelemetryConfig",
]

_NAME = r"^[A-Za-z][A-Za-z0-9_-]{0,63}$"
_ENDPOINT = r"^[a-z][a-z0-9+.-]*/\S+$"
_OPCUA_ENDPOINT = r"^opc\.tcp://[^/\s]+(/\S*)?$"
_ENV_NAME = r"^[A-Za-z_][A-Za-z0-9_]*$"


class _Model(BaseModel):
    model_config = ConfigDict(
        extra="forbid", frozen=True, str_strip_whitespace=True, use_attribute_docstrings=True
    )


FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NodeId = Annotated[str, Field(min_length=1, max_length=1024)]
FilePath = Annotated[str, Field(min_length=1, max_length=4096)]
Unit = Annotated[str, Field(max_length=32)]
Seconds = Annotated[float, Field(gt=0, le=3600, allow_inf_nan=False)]
Endpoint = Annotated[str, Field(pattern=_ENDPOINT, max_length=256)]


class Register(_Model):
    """A Modbus location: table, zero-based protocol address, data type."""

    table: Literal["holding", "input", "coil", "discrete"]
    """Modbus table: holding/input registers (16-bit words) or coil/discrete bits."""
    address: Annotated[int, Field(ge=0, le=65535)]
    """Zero-based protocol address of the first register (or bit), 0-65535."""
    type: Literal["float32", "int16", "uint16", "int32", "uint32", "bool"] = "float32"
    """Data type; a float32 or 32-bit integer takes two registers, bool is for coils and
    discrete inputs."""
    word_order: Literal["big", "little"] | None = None
    """Word order of a two-register value; None: the plant's word_order."""
    scale: FiniteFloat = 1.0
    """Engineering value = raw * scale + offset (not 0)."""
    offset: FiniteFloat = 0.0
    """Engineering value = raw * scale + offset."""

    @model_validator(mode="after")
    def _consistent(self) -> Register:
        bit_table = self.table in ("coil", "discrete")
        if bit_table != (self.type == "bool"):
            raise ValueError(
                f"type {self.type!r} does not fit table {self.table!r} "
                "(coils and discrete inputs are bool, registers are not)"
            )
        if self.scale == 0:
            raise ValueError("scale must not be 0")
        width = 2 if self.type in ("float32", "int32", "uint32") else 1
        if self.address + width - 1 > 65535:
            raise ValueError(f"a {self.type} at address {self.address} runs past 65535")
        return self

    @property
    def width(self) -> int:
        """Registers (or bits) the value occupies."""
        return 2 if self.type in ("float32", "int32", "uint32") else 1

    @property
    def writable(self) -> bool:
        """Whether the Modbus table can be written by a client."""
        return self.table in ("holding", "coil")


def _check_range(value: tuple[float, float]) -> tuple[float, float]:
    lo, hi = value
    if not lo < hi:
        raise ValueError(f"must be [low, high] with low < high, got [{lo}, {hi}]")
    return value


class OutputSignal(_Model):
    """A controlled variable: a measurement with its setpoint.

    Frozen-sensor check: the value is BAD when it stays bit-for-bit identical for
    ``frozen_cycles`` readings although the prior model, fed with the inputs the plant
    received meanwhile, predicts it should have moved by ``frozen_motion`` of ``range``
    (``None`` disables this check; a steady plant whose inputs do not move is never
    judged), or when it is constant for ``frozen_after_s`` plant seconds whatever the
    inputs did (off by default: a steady, quantised or well-filtered sensor reads
    constant). A transmitter that updates slower than the loop needs ``frozen_cycles``
    above its update period.

    Model check (``model_check``): a reading whose one-step prediction error exceeds
    ``model_check_sigmas`` times the loop's recent error band plus ``model_check_floor``
    (default 5 % of ``range``) is a suspect measurement: BAD and latched like a rate
    violation.
    """

    name: Annotated[str, Field(pattern=_NAME)]
    """Name of the controlled variable (letters, digits, _ and -; starts with a letter)."""
    modbus: Register | None = None
    """Modbus register of the measurement (Modbus plants)."""
    node: NodeId | None = None
    """OPC UA node id of the measurement (OPC UA plants)."""
    range: tuple[FiniteFloat, FiniteFloat]
    """[low, high] of a valid measurement, in the signal's unit; outside it the value is
    BAD."""
    max_rate: PositiveFloat | None = None
    """Largest credible change per second (unit/s); a faster jump is BAD and latched. None:
    no rate check."""
    frozen_cycles: Annotated[int, Field(ge=2, le=100_000)] = 3
    """Readings in a row, bit-for-bit identical, before the frozen-sensor check judges the
    value."""
    frozen_motion: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] | None = 0.01
    """Predicted motion, as a share of range, above which an unchanged reading is frozen
    (None: off)."""
    frozen_after_s: PositiveFloat | None = None
    """Plant seconds of a constant value after which it is frozen whatever the inputs did
    (None: off)."""
    model_check: bool = True
    """Judge a reading with a one-step prediction error far outside the recent band a
    suspect measurement."""
    model_check_sigmas: Annotated[float, Field(ge=3, le=1000, allow_inf_nan=False)] = 8.0
    """Model check threshold in multiples of the recent prediction-error band."""
    model_check_floor: PositiveFloat | None = None
    """Smallest prediction error judged suspect, in the signal's unit (None: 5 % of
    range)."""
    setpoint_modbus: Register | None = None
    """HMI register of the setpoint (writable); a change there is a setpoint request."""
    setpoint_node: NodeId | None = None
    """OPC UA node of the setpoint (a change there is a setpoint request)."""
    setpoint_range: tuple[FiniteFloat, FiniteFloat] | None = None
    """[low, high] a setpoint must lie in (inside range); None: range."""
    setpoint_default: FiniteFloat
    """Setpoint at start, until the PLC, the console or the HMI changes it."""
    unit: Unit = ""
    """Engineering unit shown in telemetry and the HMI (e.g. V, cm, m)."""
    priority: PositiveFloat = 1.0
    """Weight of this output when the inputs cannot hold every output at its setpoint
    (saturation): the outputs of lower weight give way first (``docs/control.md``)."""
    operating_limits: tuple[FiniteFloat, FiniteFloat] | None = None
    """Operator low/high limits of this output (CV operating limits); setpoints are
    clamped into them. ``None``: no limits beyond the setpoint range."""
    low_limit_modbus: Register | None = None
    """HMI register of the operator low limit (a change is a request; see docs)."""
    high_limit_modbus: Register | None = None
    """HMI register of the operator high limit."""
    low_limit_node: NodeId | None = None
    """OPC UA node of the operator low limit."""
    high_limit_node: NodeId | None = None
    """OPC UA node of the operator high limit."""

    _range = field_validator("range", "setpoint_range", "operating_limits")(
        lambda v: v if v is None else _check_range(v)
    )

    @model_validator(mode="after")
    def _setpoint_inside(self) -> OutputSignal:
        if self.setpoint_range is not None:
            (lo, hi), (rlo, rhi) = self.setpoint_range, self.range
            if not rlo <= lo < hi <= rhi:
                raise ValueError(
                    f"setpoint_range: [{lo:g}, {hi:g}] must lie inside the measurement range "
                    f"[{rlo:g}, {rhi:g}]: a setpoint outside it reads as a bad measurement "
                    "once reached"
                )
        lo, hi = self.setpoint_range or self.range
        if not lo <= self.setpoint_default <= hi:
            raise ValueError(f"setpoint_default {self.setpoint_default} is outside [{lo}, {hi}]")
        if self.operating_limits is not None:
            olo, ohi = self.operating_limits
            if not (self.range[0] <= olo and ohi <= self.range[1]):
                raise ValueError(
                    f"operating_limits [{olo}, {ohi}] must lie inside the range "
                    f"[{self.range[0]}, {self.range[1]}]"
                )
            if not olo <= self.setpoint_default <= ohi:
                raise ValueError(
                    f"setpoint_default {self.setpoint_default} is outside the operating "
                    f"limits [{olo}, {ohi}]"
                )
        return self

    @property
    def model_check_band(self) -> float:
        """Smallest prediction error judged a suspect measurement (output units)."""
        if self.model_check_floor is not None:
            return self.model_check_floor
        return 0.05 * (self.range[1] - self.range[0])


class InputSignal(_Model):
    """A manipulated variable: the command the gateway writes."""

    name: Annotated[str, Field(pattern=_NAME)]
    """Name of the manipulated variable (letters, digits, _ and -; starts with a letter)."""
    modbus: Register | None = None
    """Modbus register the gateway writes the command to (holding register or coil)."""
    node: NodeId | None = None
    """OPC UA node the gateway writes the command to."""
    applied_modbus: Register | None = None
    """Read-back register of what the plant really receives; the model learns from it."""
    applied_node: NodeId | None = None
    """OPC UA node of the read-back of what the plant really receives."""
    range: tuple[FiniteFloat, FiniteFloat]
    """[low, high] of the command, in the signal's unit; the controller's output is clipped
    to it."""
    rate_max: PositiveFloat | None = None
    """Largest change of the command per second (unit/s); None: no rate limit."""
    safe: FiniteFloat
    """Safe command: the HOLD output with mode.hold_output = 'safe' and the start value
    without 'initial'."""
    shutdown: FiniteFloat | None = None
    """Command written when the gateway stops after driving the plant (AUTO or HOLD); leave
    out to write nothing."""
    initial: FiniteFloat | None = None
    """Command assumed at start before any read-back (default: safe)."""
    unit: Unit = ""
    """Engineering unit of the command (e.g. V)."""

    _range = field_validator("range")(_check_range)

    @model_validator(mode="after")
    def _values_inside(self) -> InputSignal:
        lo, hi = self.range
        for key in ("safe", "shutdown", "initial"):
            v = getattr(self, key)
            if v is not None and not lo <= v <= hi:
                raise ValueError(f"{key} = {v} is outside the range [{lo}, {hi}]")
        return self


class ModbusPlant(_Model):
    """Connection to a Modbus TCP server (the PLC)."""

    protocol: Literal["modbus"]
    """'modbus': Modbus TCP."""
    host: Annotated[str, Field(min_length=1, max_length=253)]
    """Host name or address of the PLC's Modbus TCP server."""
    port: Annotated[int, Field(ge=1, le=65535)] = 502
    """TCP port of the Modbus server."""
    device_id: Annotated[int, Field(ge=0, le=255)] = 1
    """Modbus unit (device) id."""
    timeout_s: Seconds = 0.5
    """Timeout of one request, s; a late reply counts as a failed read or write."""
    reconnect_initial_s: Seconds = 0.2
    """First wait before a reconnection, s; doubled after each failure."""
    reconnect_max_s: Seconds = 10.0
    """Longest wait between reconnections, s."""
    word_order: Literal["big", "little"] = "big"
    """Default word order of two-register values ('big': high word first)."""
    max_block: Annotated[int, Field(ge=1, le=125)] = 120
    """Most registers read in one request (block reads group neighbouring points)."""
    time_modbus: Register | None = None
    """Register where the plant publishes its own clock, s (plant emulators and simulators
    do); the gateway warns when that clock runs at another speed than its --speed."""
    write_read: Literal["off", "fc23"] = "off"
    """``"fc23"``: write the holding registers and read the holding block in one Read/Write
    Multiple Registers request (function 23) where the PLC supports it; the block then
    serves the next cycle's read (see ``docs/performance.md``)."""

    @model_validator(mode="after")
    def _backoff(self) -> ModbusPlant:
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError("reconnect_max_s must be >= reconnect_initial_s")
        return self


class SecretRef(_Model):
    """Where a secret lives: a file (mode 0600 or stricter) or an environment variable.

    Secrets never live in the loop file itself.
    """

    file: FilePath | None = None
    """File holding the secret (mode 0600 or stricter)."""
    env: Annotated[str, Field(pattern=_ENV_NAME, max_length=256)] | None = None
    """Environment variable holding the secret."""

    @model_validator(mode="after")
    def _one(self) -> SecretRef:
        if (self.file is None) == (self.env is None):
            raise ValueError("give exactly one of 'file' or 'env'")
        return self


class OpcUaSecurity(_Model):
    """Secure channel and user of an OPC UA connection."""

    policy: Literal["Basic256Sha256"] = "Basic256Sha256"
    """Security policy of the secure channel."""
    mode: Literal["Sign", "SignAndEncrypt"] = "SignAndEncrypt"
    """Message security mode: Sign or SignAndEncrypt."""
    certificate: FilePath
    """The gateway's client certificate (DER or PEM; apc-gateway certs makes one)."""
    private_key: SecretRef
    """Where the client certificate's private key lives."""
    server_certificate: FilePath | None = None
    """The server certificate to trust (or trust_dir; exactly one)."""
    trust_dir: FilePath | None = None
    """Directory of trusted server certificates (or server_certificate; exactly one)."""
    username: Annotated[str, Field(min_length=1, max_length=256)] | None = None
    """User name for the session (with password); None: anonymous."""
    password: SecretRef | None = None
    """Where the user's password lives (with username)."""
    application_uri: Annotated[str, Field(min_length=1, max_length=1024)] = "urn:apc-gateway:client"
    """Application URI of the client; must match the certificate's."""

    @model_validator(mode="after")
    def _trust(self) -> OpcUaSecurity:
        if (self.server_certificate is None) == (self.trust_dir is None):
            raise ValueError(
                "give exactly one of 'server_certificate' (pinned) or 'trust_dir' (trust store)"
            )
        if (self.username is None) != (self.password is None):
            raise ValueError("'username' and 'password' go together")
        return self


class OpcUaPlant(_Model):
    """Connection to an OPC UA server (the PLC)."""

    protocol: Literal["opcua"]
    """'opcua': OPC UA client."""
    endpoint: Annotated[str, Field(pattern=_OPCUA_ENDPOINT, max_length=1024)]
    """Server endpoint URL, opc.tcp://host:port/path."""
    namespace_uri: Annotated[str, Field(min_length=1, max_length=1024)] | None = None
    """Namespace URI that ns=... in node ids refers to (resolved at connect); None: indexes
    as written."""
    timeout_s: Seconds = 1.0
    """Timeout of one service call, s."""
    reconnect_initial_s: Seconds = 0.2
    """First wait before a reconnection, s; doubled after each failure."""
    reconnect_max_s: Seconds = 10.0
    """Longest wait between reconnections, s."""
    security: OpcUaSecurity | None = None
    """Secure channel and user; None: no security (refused with require_security)."""
    require_security: bool = False
    """Refuse to start without a security section."""
    time_node: NodeId | None = None
    """Node where the plant publishes its own clock, s (plant emulators and simulators do);
    the gateway warns when that clock runs at another speed than its --speed."""

    @model_validator(mode="after")
    def _checks(self) -> OpcUaPlant:
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError("reconnect_max_s must be >= reconnect_initial_s")
        if self.require_security and self.security is None:
            raise ValueError("require_security = true needs a [plant.security] section")
        return self


class ModeConfig(_Model):
    """The PLC's mode register and the mode rules."""

    modbus: Register | None = None
    """PLC register of the mode (holding register): the PLC's HMI requests modes there."""
    node: NodeId | None = None
    """OPC UA node of the mode."""
    codes: dict[
        Literal["MONITOR", "MANUAL", "AUTO", "HOLD", "TEST"],
        Annotated[int, Field(ge=0, le=2**32 - 1)],
    ] = {
        "MONITOR": 0,
        "MANUAL": 1,
        "AUTO": 2,
        "HOLD": 3,
        "TEST": 4,
    }
    """Register code of each mode. TEST (a step test drives the outputs, granted only to
    ``apc-gateway steptest``) may be left out: it gets 4, or the next free code."""
    initial: Literal["MONITOR", "MANUAL", "AUTO", "HOLD"] = "MONITOR"
    """Mode at start (MONITOR, MANUAL or HOLD; never AUTO)."""
    bad_cycles_to_hold: Annotated[int, Field(ge=1, le=1000)] = 3
    """Consecutive bad cycles (bad data, failed read or write) before HOLD."""
    bumpless_cycles: Annotated[int, Field(ge=1, le=100_000)] = 10
    """Cycles over which the difference at the switch to AUTO fades out."""
    hold_output: Literal["last", "safe"] = "last"
    """Output in HOLD: the last good command or each input's safe value."""
    on_stop: Literal["MANUAL", "MONITOR", "HOLD", "keep"] = "MANUAL"
    """Mode code written to the PLC when the gateway stops ('keep': none)."""

    @field_validator("codes")
    @classmethod
    def _codes(cls, v: dict[str, int]) -> dict[str, int]:
        if set(v) - {"TEST"} != {"MONITOR", "MANUAL", "AUTO", "HOLD"}:
            raise ValueError("must give a code for each of MONITOR, MANUAL, AUTO, HOLD")
        if len(set(v.values())) != len(v):
            raise ValueError("the mode codes must differ")
        if "TEST" not in v:
            taken = set(v.values())
            v = {**v, "TEST": 4 if 4 not in taken else max(taken) + 1}
        return v

    @field_validator("initial")
    @classmethod
    def _not_auto(cls, v: str) -> str:
        if v == "AUTO":
            raise ValueError(
                "must not be AUTO: AUTO starts on an operator's request (mode register or "
                "command), never by itself after a (re)start"
            )
        return v


class HeartbeatConfig(_Model):
    """The register the gateway increments every good cycle (PLC watchdog)."""

    modbus: Register | None = None
    """Register the gateway increments every good cycle (holding register)."""
    node: NodeId | None = None
    """OPC UA node the gateway increments every good cycle."""
    modulo: Annotated[int, Field(ge=2, le=65536)] = 65536
    """The heartbeat counts modulo this number."""


class AckConfig(_Model):
    """The register an HMI writes (any non-zero value) to acknowledge latched measurements.

    The gateway writes it back to 0 once it has acted, so the next acknowledgement is a
    new change.
    """

    modbus: Register | None = None
    """Register an HMI writes (non-zero) to acknowledge latched measurements."""
    node: NodeId | None = None
    """OPC UA node an HMI writes (non-zero) to acknowledge latched measurements."""


class DriverConfig(_Model):
    """Reference model of the driver block for one output (or all)."""

    kind: Literal["first_order", "second_order"] = "first_order"
    """Reference model of the desired trajectory: first or second order."""
    tau_s: Annotated[float, Field(ge=0, le=1e6, allow_inf_nan=False)]
    """Time constant of the reference model, s (0: jump to the setpoint)."""
    zeta: PositiveFloat = 1.0
    """Damping ratio of a second-order reference model."""
    constraint_aware: bool = False
    """Slow this output's desired trajectory so that the inputs stay inside their range
    and rate limits where a feasible trajectory exists (the paper's future work)."""


_Row = Annotated[list[FiniteFloat], Field(max_length=64)]
_Matrices = Annotated[list[Annotated[list[_Row], Field(max_length=64)]], Field(max_length=10)]


class PriorModel(_Model):
    """Prior ARX model: ``A`` (n, r, r) and ``B`` (m, r, s) as nested lists."""

    A: _Matrices
    """Prior ARX output coefficients A_1..A_n, shape (n, r, r) as nested lists."""
    B: _Matrices
    """Prior ARX input coefficients B_1..B_m, shape (m, r, s) as nested lists."""


class AdaptationConfig(_Model):
    """The adaptation mechanism (MRLS) and its supervision."""

    enabled: bool = True
    """Adapt the model online (MRLS); false keeps the prior."""
    forgetting: Annotated[float, Field(gt=0, le=1)] = 1.0
    """Forgetting factor gamma of the MRLS, (0, 1]; 1: no forgetting."""
    p0: Annotated[float, Field(gt=0, le=1e9, allow_inf_nan=False)] = 10.0
    """Initial (and reset) covariance diagonal P0."""
    reset_threshold: (
        PositiveFloat | Annotated[list[PositiveFloat], Field(min_length=1, max_length=64)] | None
    ) = None
    """Prediction error that resets the covariance (one value or one per output); None: from
    the noise (reset_sigma)."""
    reset_holdoff: Annotated[int, Field(ge=0, le=1_000_000)] = 20
    """Cycles after a covariance reset before another may happen."""
    reset_skip: Annotated[int, Field(ge=0, le=100)] | None = None
    """Samples not fitted after a reset (None: the model order n)."""
    trace_max: Annotated[float, Field(gt=0, le=1e15, allow_inf_nan=False)] | None = None
    """Bound on trace(P) against covariance wind-up (None: no bound)."""
    dead_zone: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    """Fixed dead zone on the one-step prediction error: smaller errors do not adapt (output
    units)."""
    dead_zone_sigma: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] = 3.0
    """Dead zone in standard deviations of the prediction error's noise (estimated
    online); the zone is the larger of this and ``dead_zone``. 0 disables."""
    reset_sigma: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] = 6.0
    """The reset threshold is at least this many noise standard deviations. 0 disables."""
    excitation_sigma: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] = 3.0
    """Information gate: fit a sample only when its output increments exceed the noise
    by this factor (RMS, in noise standard deviations). 0 disables."""


class ControllerConfig(_Model):
    """The MIMO-APC."""

    n: Annotated[int, Field(ge=1, le=10)]
    """Order of the ARX model in the outputs (A_1..A_n)."""
    m: Annotated[int, Field(ge=1, le=10)]
    """Order of the ARX model in the inputs (B_1..B_m)."""
    horizon: Annotated[int, Field(ge=1, le=100)]
    """Prediction horizon Np in periods."""
    offset: Literal["none", "bias", "delta"] = "delta"
    """Offset remedy: 'delta' (increments, offset-free), 'bias' (estimated bias) or 'none'
    (the paper's form)."""
    rcond_min: Annotated[float, Field(gt=0, lt=1)] = 1e-6
    """Below this reciprocal condition number of H the law is solved as damped least
    squares."""
    noise_filter_s: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    """Time constant of the predictor's noise filter (observer polynomial), s: trades the
    speed of disturbance rejection for quiet actuators; 0 is the paper's law. ``None``:
    1.5 periods."""
    noise_filter_order: Annotated[int, Field(ge=1, le=8)] = 4
    """Order of the noise filter (repeated poles)."""
    saturation_aware: bool = True
    """Solve the law again with the saturated inputs fixed (else only clip)."""
    constraint_margin: Annotated[float, Field(ge=0, le=0.25, allow_inf_nan=False)] = 0.02
    """Share of each input's range (at each end) and rate step the constraint-aware
    driver keeps free."""
    driver: DriverConfig | Annotated[list[DriverConfig], Field(min_length=1, max_length=64)]
    """The driver block's reference model: one for all outputs or one per output."""
    prior: PriorModel | None = None
    """The plant model the controller starts from. A new loop has none yet: ``apc-gateway
    steptest`` and ``apc-gateway identify --write`` make it; ``run`` refuses a loop without
    one (``docs/commissioning.md``)."""
    adaptation: AdaptationConfig = AdaptationConfig()
    """Online adaptation (MRLS) and its supervision (covariance resets, bounds, gates)."""


class PersistenceConfig(_Model):
    """Where and how often the controller state is saved."""

    path: FilePath | None = None
    """State file (model, covariance, histories): relative to the loop file's directory,
    or under ~/.local/state/apc-gateway when the loop file is in a source checkout; with
    --state-dir only its file name counts. None: no state without --state-dir."""
    every_cycles: Annotated[int, Field(ge=1, le=10_000_000)] = 60
    """Save the state every this many cycles (and at stop)."""


class CommandsConfig(_Model):
    """Operator commands over Zenoh (``apc/<site>/<loop>/cmd/...``); off by default."""

    enabled: bool = False
    """Accept operator commands over Zenoh (cmd, HMI); off by default."""
    allowed_modes: list[Literal["MONITOR", "MANUAL", "AUTO", "HOLD", "TEST"]] = [
        "MONITOR",
        "MANUAL",
        "AUTO",
        "HOLD",
        "TEST",
    ]
    """Modes a Zenoh command may request."""


class TelemetryConfig(_Model):
    """Zenoh telemetry (loopback-only by default).

    ``config_file`` names a Zenoh JSON5 configuration (TLS, access control) that is loaded
    first; the keys here then override its mode, endpoints and scouting.
    """

    enabled: bool = True
    """Publish telemetry and events over Zenoh."""
    mode: Literal["peer", "client"] = "peer"
    """Zenoh session mode: peer (listens) or client (connects to a router)."""
    connect: Annotated[list[Endpoint], Field(max_length=16)] = []
    """Zenoh endpoints to connect to (e.g. tcp/10.0.0.5:7447)."""
    listen: Annotated[list[Endpoint], Field(max_length=16)] = ["tcp/127.0.0.1:7447"]
    """Zenoh endpoints to listen on (loopback by default)."""
    multicast_scouting: bool = False
    """Find peers by multicast scouting (off: explicit endpoints only)."""
    queue_size: Annotated[int, Field(ge=1, le=1_000_000)] = 1000
    """Telemetry records queued for publishing; the oldest are dropped when full."""
    replay_telemetry: Annotated[int, Field(ge=0, le=100_000)] = 300
    """Last telemetry records kept for late subscribers (replay)."""
    replay_events: Annotated[int, Field(ge=0, le=100_000)] = 256
    """Last events kept for late subscribers (replay)."""
    config_file: FilePath | None = None
    """Zenoh JSON5 configuration loaded first (TLS, access control); the keys here override
    it."""
    commands: CommandsConfig = CommandsConfig()
    """Operator commands over Zenoh (apc/<site>/<loop>/cmd/...)."""

    @model_validator(mode="after")
    def _session(self) -> TelemetryConfig:
        if not self.enabled:
            return self
        file_listen = self.config_file is not None and "listen" not in self.model_fields_set
        if self.mode == "client" and self.listen and not file_listen:
            raise ValueError("listen: a zenoh client does not listen: set listen = []")
        if self.config_file is None:
            if self.mode == "client" and not self.connect and not self.multicast_scouting:
                raise ValueError("connect: a zenoh client needs at least one endpoint")
            if not (self.connect or self.listen or self.multicast_scouting):
                raise ValueError(
                    "listen: a zenoh peer with no 'listen' or 'connect' endpoint and "
                    "multicast scouting off can reach nobody"
                )
            for key in ("listen", "connect"):
                for k, ep in enumerate(getattr(self, key)):
                    if ep.startswith(("tls/", "quic/")):
                        raise ValueError(
                            f"{key}[{k}]: a {ep.split('/')[0]} endpoint needs certificates: "
                            "give them in a telemetry.config_file"
                        )
        return self


class LoopConfig(_Model):
    """One control loop."""

    name: Annotated[str, Field(pattern=_NAME)]
    """Name of the loop (unique per gateway; the Zenoh key apc/<site>/<name>)."""
    site: Annotated[str, Field(pattern=_NAME)] = "site"
    """Site of the loop (the Zenoh key apc/<site>/<name>)."""
    period_s: Annotated[float, Field(ge=0.001, le=3600, allow_inf_nan=False)]
    """Control period T, s (plant time)."""
    plant: Annotated[ModbusPlant | OpcUaPlant, Field(discriminator="protocol")]
    """Connection to the PLC: Modbus TCP or OPC UA (protocol selects)."""
    outputs: Annotated[list[OutputSignal], Field(min_length=1, max_length=64)]
    """Controlled variables (measurements with setpoints), r of them."""
    inputs: Annotated[list[InputSignal], Field(min_length=1, max_length=64)]
    """Manipulated variables (commands the gateway writes), s of them."""
    mode: ModeConfig = ModeConfig()
    """Mode register, mode codes and rules (initial mode, HOLD, bumpless transfer, stop)."""
    heartbeat: HeartbeatConfig | None = None
    """Register the gateway increments every good cycle (PLC watchdog)."""
    ack: AckConfig | None = None
    """Register an HMI writes to acknowledge latched measurements."""
    controller: ControllerConfig
    """The MIMO-APC: model orders, horizon, driver, prior model, adaptation."""
    persistence: PersistenceConfig = PersistenceConfig()
    """Saving the controller state (model, covariance) for a warm start."""
    telemetry: TelemetryConfig = TelemetryConfig()
    """Zenoh telemetry, events and operator commands."""

    @model_validator(mode="after")
    def _cross_checks(self) -> LoopConfig:
        names = [s.name for s in self.outputs] + [s.name for s in self.inputs]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(
                f"outputs/inputs: signal names must be unique, repeated: {', '.join(dupes)}"
            )
        r, s = len(self.outputs), len(self.inputs)
        c = self.controller
        if c.prior is not None:
            check_prior_shape(c.prior.A, (c.n, r, r), "controller.prior.A", "n", "output")
            check_prior_shape(c.prior.B, (c.m, r, s), "controller.prior.B", "m", "input")
        if isinstance(c.driver, list) and len(c.driver) != r:
            raise ValueError(f"controller.driver: give one driver or {r} (one per output)")
        thr = c.adaptation.reset_threshold
        if isinstance(thr, list) and len(thr) != r:
            raise ValueError(
                f"controller.adaptation.reset_threshold: give one value or {r}, got {len(thr)}"
            )
        if self.plant.protocol == "modbus":
            _check_modbus_points(self)
        else:
            _check_opcua_nodes(self)
        problems = hard_problems(self)
        if problems:
            raise ValueError("\n".join(problems))  # the loader reports one line each
        return self


def _check_modbus_points(cfg: LoopConfig) -> None:
    def need(reg: Register | None, where: str, writable: bool) -> None:
        if reg is None:
            raise ValueError(f"{where}: a Modbus loop needs a modbus location")
        if writable and not reg.writable:
            raise ValueError(f"{where}: table {reg.table!r} cannot be written")

    for i, o in enumerate(cfg.outputs):
        need(o.modbus, f"outputs[{i}].modbus", False)
        for key in ("setpoint_modbus", "low_limit_modbus", "high_limit_modbus"):
            if getattr(o, key) is not None:
                need(getattr(o, key), f"outputs[{i}].{key}", True)
    for i, inp in enumerate(cfg.inputs):
        need(inp.modbus, f"inputs[{i}].modbus", True)
    if cfg.mode.modbus is not None:
        need(cfg.mode.modbus, "mode.modbus", True)
    if cfg.heartbeat is not None:
        need(cfg.heartbeat.modbus, "heartbeat.modbus", True)
    if cfg.ack is not None:
        need(cfg.ack.modbus, "ack.modbus", True)
    # overlapping registers in the same table are a typo
    spans: list[tuple[str, int, int, str]] = []
    for where, reg in _registers(cfg):
        spans.append((reg.table, reg.address, reg.address + reg.width, where))
    spans.sort()
    for a, b in itertools.pairwise(spans):
        if a[0] == b[0] and b[1] < a[2]:
            raise ValueError(f"{b[3]}: overlaps {a[3]} ({a[0]} address {b[1]})")


def _check_opcua_nodes(cfg: LoopConfig) -> None:
    for i, o in enumerate(cfg.outputs):
        if o.node is None:
            raise ValueError(f"outputs[{i}].node: an OPC UA loop needs a node id")
    for i, inp in enumerate(cfg.inputs):
        if inp.node is None:
            raise ValueError(f"inputs[{i}].node: an OPC UA loop needs a node id")
    seen: dict[str, str] = {}
    for where, node in _nodes(cfg):
        if node in seen and not (
            where.endswith("applied_node") or seen[node].endswith("applied_node")
        ):
            raise ValueError(f"{where}: node {node[:60]!r} is also {seen[node]}")
        seen.setdefault(node, where)


def _nodes(cfg: LoopConfig) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    for i, o in enumerate(cfg.outputs):
        for key in ("node", "setpoint_node", "low_limit_node", "high_limit_node"):
            if getattr(o, key):
                out.append((f"outputs[{i}].{key}", getattr(o, key)))
    for i, inp in enumerate(cfg.inputs):
        for key in ("node", "applied_node"):
            if getattr(inp, key):
                out.append((f"inputs[{i}].{key}", getattr(inp, key)))
    if cfg.mode.node:
        out.append(("mode.node", cfg.mode.node))
    if cfg.heartbeat and cfg.heartbeat.node:
        out.append(("heartbeat.node", cfg.heartbeat.node))
    if cfg.ack and cfg.ack.node:
        out.append(("ack.node", cfg.ack.node))
    return out


def _registers(cfg: LoopConfig) -> list[tuple[str, Register]]:
    out: list[tuple[str, Register]] = []
    for i, o in enumerate(cfg.outputs):
        if o.modbus:
            out.append((f"outputs[{i}].modbus", o.modbus))
        for key in ("setpoint_modbus", "low_limit_modbus", "high_limit_modbus"):
            if getattr(o, key):
                out.append((f"outputs[{i}].{key}", getattr(o, key)))
    for i, inp in enumerate(cfg.inputs):
        if inp.modbus:
            out.append((f"inputs[{i}].modbus", inp.modbus))
        if inp.applied_modbus:
            out.append((f"inputs[{i}].applied_modbus", inp.applied_modbus))
    if cfg.mode.modbus:
        out.append(("mode.modbus", cfg.mode.modbus))
    if cfg.heartbeat and cfg.heartbeat.modbus:
        out.append(("heartbeat.modbus", cfg.heartbeat.modbus))
    if cfg.ack and cfg.ack.modbus:
        out.append(("ack.modbus", cfg.ack.modbus))
    time_modbus = getattr(cfg.plant, "time_modbus", None)
    if time_modbus is not None:  # the plant clock must not share a register with a signal
        out.append(("plant.time_modbus", time_modbus))
    return out
