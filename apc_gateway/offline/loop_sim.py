"""Run a loop file offline against an in-process plant model, faster than real time.

The live :class:`~apc_gateway.runtime.ControlLoop` runs, not a copy of it.
The loop is the same object the service runs (validation, modes, limits, bumpless
transfer, controller), driven cycle by cycle on a manual clock. Its fieldbus is a
:class:`SimulatedPlc`: the PLC registers (setpoints, mode, heartbeat) held in memory and
the loop's outputs and inputs wired, in order, to the plant model's outputs and inputs.
The plant advances one loop period between cycles with the input last written.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from apc_gateway.config.models import LoopConfig
from apc_gateway.fieldbus.base import Reading, SignalValue
from apc_gateway.runtime import ControlLoop, ManualClock, SignalPlan
from apc_gateway.telemetry.base import NullSink
from plant_emulators.models import DroneModel, QuadTankModel, load_params
from plant_emulators.models.base import PlantModel

from .closed_loop import ClosedLoopResult
from .scenario import Scenario

__all__ = ["SimulatedPlc", "arx_plant_for", "make_plant", "simulate_loop"]


class SimulatedPlc:
    """A PLC in memory: registers plus a plant model (implements ``FieldbusAdapter``).

    Parameters
    ----------
    plan : SignalPlan
        The loop's signals.
    plant : PlantModel
        Outputs map to ``plan.outputs`` and inputs to ``plan.inputs``, in order.
    setpoints : Mapping[str, float]
        Initial setpoint register per output.
    mode_code : int
        Initial value of the mode register.
    u0 : array_like, shape (s,)
        Input applied before the first write.
    """

    def __init__(
        self,
        plan: SignalPlan,
        plant: PlantModel,
        setpoints: Mapping[str, float],
        mode_code: int,
        u0: np.ndarray,
    ) -> None:
        if len(plan.outputs) != len(plant.output_names) or len(plan.inputs) != len(
            plant.input_names
        ):
            raise ValueError(
                f"the loop has {len(plan.outputs)} outputs and {len(plan.inputs)} inputs, "
                f"the plant {len(plant.output_names)} and {len(plant.input_names)}"
            )
        self.plan = plan
        self.plant = plant
        self.registers: dict[str, float] = {
            plan.setpoints[o]: float(v) for o, v in setpoints.items() if o in plan.setpoints
        }
        if plan.mode is not None:
            self.registers[plan.mode] = float(mode_code)
        self.u = np.array(u0, dtype=float)
        self.y = np.array(plant.outputs(), dtype=float)
        self.disturbance = np.zeros(len(plan.outputs))
        self.time = 0.0

    @property
    def connected(self) -> bool:
        """Always connected."""
        return True

    async def connect(self) -> None:
        """Nothing to open."""

    async def close(self) -> None:
        """Nothing to close."""

    async def read(self) -> Reading:
        """The plant's outputs (plus disturbance), the registers and the applied inputs."""
        values: dict[str, SignalValue] = {}
        for i, name in enumerate(self.plan.outputs):
            values[name] = SignalValue(float(self.y[i] + self.disturbance[i]))
        for j, name in enumerate(self.plan.inputs):
            values[name] = SignalValue(float(self.u[j]))
            if name in self.plan.applied:
                values[self.plan.applied[name]] = SignalValue(float(self.u[j]))
        for name, value in self.registers.items():
            values[name] = SignalValue(value)
        return Reading(values=values, started=self.time, finished=self.time)

    async def write(self, commands: Mapping[str, float]) -> None:
        """Commands go to the plant's inputs, the rest into registers."""
        for name, value in commands.items():
            if not math.isfinite(value):
                raise ValueError(f"{name}: refusing a non-finite write ({value})")
            if name in self.plan.inputs:
                self.u[self.plan.inputs.index(name)] = value
            else:
                self.registers[name] = float(value)

    def advance(self, dt: float) -> None:
        """Step the plant ``dt`` seconds with the current input."""
        self.y = np.array(self.plant.step(self.u.copy(), dt), dtype=float)
        self.time += dt


def arx_plant_for(
    config: LoopConfig, source: str, *, noise_std: float | None = None, seed: int = 1
) -> PlantModel:
    """A linear plant for ``config``: its own prior (``"identified"``) or a model file.

    Parameters
    ----------
    config : LoopConfig
    source : str
        ``"identified"``: the loop file's ``[controller.prior]`` as the plant, at rest at
        the loop's operating point (inputs ``initial`` else ``safe``, outputs
        ``setpoint_default``; with ``offset = "none"`` the
        prior is absolute and rests where its inputs put it). Otherwise the path of an ARX
        model file (``plant_emulators.models.arx_file``), signals matched by name.
    noise_std : float, optional
        Sensor noise (default: none for the prior, the file's ``noise_std``).
    seed : int

    Raises
    ------
    ValueError
        With what does not fit (no prior, names, sample time).
    """
    from plant_emulators.models.arx_file import load_arx_model
    from plant_emulators.models.arx_plant import ArxPlant
    from plant_emulators.models.base import ModelError

    T = config.period_s
    outs = [o.name for o in config.outputs]
    ins = [i.name for i in config.inputs]
    if source == "identified":
        prior = config.controller.prior
        if prior is None:
            raise ValueError(
                "--plant identified: the loop file has no [controller.prior] (apc-gateway "
                "identify --write gives it one), or use --plant arx:MODEL.toml"
            )
        A, B = np.array(prior.A, dtype=float), np.array(prior.B, dtype=float)
        u0 = np.array([i.initial if i.initial is not None else i.safe for i in config.inputs])
        y0 = np.array([o.setpoint_default for o in config.outputs], dtype=float)
        r = A.shape[1]
        c = (
            np.zeros(r)
            if config.controller.offset == "none"
            else (np.eye(r) - A.sum(axis=0)) @ y0 - B.sum(axis=0) @ u0
        )
        try:
            plant = ArxPlant(A, B, T, c=c, noise_std=noise_std or 0.0, seed=seed)
            plant.rest(u0)
        except (ModelError, np.linalg.LinAlgError) as exc:
            raise ValueError(f"--plant identified: the prior is no plant: {exc}") from None
        plant.output_names, plant.input_names = tuple(outs), tuple(ins)
        return plant  # type: ignore[return-value]
    try:
        spec = load_arx_model(source)
        if not math.isclose(spec.sample_time, T, rel_tol=1e-9):
            raise ValueError(
                f"--plant arx:{source}: the model is sampled every {spec.sample_time:g} s, "
                f"the loop runs every {T:g} s"
            )
        return spec.plant(noise_std=noise_std, seed=seed, outputs=outs, inputs=ins)  # type: ignore[return-value]
    except ModelError as exc:
        raise ValueError(f"--plant arx:{source}: {exc}") from None


def make_plant(scenario: Scenario) -> PlantModel:
    """The plant model a scenario names (with its noise and seed)."""
    if scenario.plant == "arx":
        raise ValueError(
            f"scenario {scenario.name!r} is for a linear model: give --plant identified or "
            "--plant arx:MODEL.toml"
        )
    if scenario.plant == "quadtank":
        return QuadTankModel(
            load_params(scenario.params), noise_std=scenario.noise_std, seed=scenario.seed
        )
    return DroneModel()


async def simulate_loop(
    config: LoopConfig, scenario: Scenario, plant: PlantModel | None = None
) -> tuple[ClosedLoopResult, ControlLoop]:
    """Run ``config`` through ``scenario``; return the trajectories and the loop.

    Persistence and telemetry are switched off; everything else is the live loop.
    """
    cfg = config.model_copy(
        update={
            "persistence": config.persistence.model_copy(update={"path": None}),
            "telemetry": config.telemetry.model_copy(update={"enabled": False}),
        }
    )
    plant = plant or make_plant(scenario)
    plan = SignalPlan.from_config(cfg)
    codes = cfg.mode.codes
    u0 = np.array([i.initial if i.initial is not None else i.safe for i in cfg.inputs])
    plc = SimulatedPlc(
        plan,
        plant,
        {o.name: o.setpoint_default for o in cfg.outputs},
        codes[cfg.mode.initial],
        u0,
    )
    clock = ManualClock(start=0.0)
    loop = ControlLoop(cfg, plc, NullSink(), clock=clock)
    T = cfg.period_s
    n = math.floor(scenario.duration_s / T)
    events = scenario.sorted_events()
    r, s = len(plan.outputs), len(plan.inputs)
    y_log, sp_log, u_log, e_log = (np.full((n, k), np.nan) for k in (r, r, s, r))
    resets0 = 0
    reset_times: list[float] = []
    for k in range(n):
        t = k * T
        while events and events[0].t <= t + 1e-9:
            ev = events.pop(0)
            if ev.mode is not None and plan.mode is not None:
                plc.registers[plan.mode] = float(codes[ev.mode])
            for out, value in ev.setpoints.items():
                if out not in plan.setpoints:
                    raise ValueError(f"scenario {scenario.name}: no setpoint register for {out!r}")
                plc.registers[plan.setpoints[out]] = float(value)
            if ev.flow_ratios:
                set_ratios = getattr(plant, "set_flow_ratios", None)
                if set_ratios is None:
                    raise ValueError(f"scenario {scenario.name}: the plant has no flow ratios")
                set_ratios(**ev.flow_ratios)
            for out, value in ev.output_disturbance.items():
                plc.disturbance[plan.outputs.index(out)] = value
        clock.time = t
        await loop.cycle()
        st = loop.status
        y_log[k] = [st.y.get(o, math.nan) for o in plan.outputs]
        sp_log[k] = [st.ysp.get(o, math.nan) for o in plan.outputs]
        u_log[k] = plc.u
        if loop.controller is not None:
            e_log[k] = loop.controller.estimator.last_error
            if loop.controller.estimator.resets != resets0:
                resets0 = loop.controller.estimator.resets
                reset_times.append(t)
        plc.advance(T)
    result = ClosedLoopResult(
        t=T * np.arange(n),
        y=y_log,
        ysp=sp_log,
        u=u_log,
        prediction_error=e_log,
        resets=resets0,
        sample_time=T,
        output_names=plan.outputs,
        input_names=plan.inputs,
        reset_times=tuple(reset_times),
        u_min=np.array([i.range[0] for i in cfg.inputs], dtype=float),
        u_max=np.array([i.range[1] for i in cfg.inputs], dtype=float),
    )
    return result, loop
