"""One hop of the closed loop from an apex to the next apex (the step of the apex-to-apex return map).

`HopSimulator(params, controller).run(x0, v_des)` runs the sampled-data loop
of `hopopt.sim.loop.simulate` on the SRB plant from a full plant state
x0 at an apex (v_z = 0, flight) until the next apex after a stance, and
returns a `HopRecord`. The setting is the one of the orbit analysis: ideal
sensing (the `Estimator` with the "ideal" preset: the estimate is the true
state), no link latency, no disturbances, flat rigid ground (the packaged
indoor scenario's floor, checked to be flat and noise free).

Same zero-order-hold semantics as `simulate`, one tick at a time: at
t_k = k / rate_hz the estimator samples the plant, the controller steps, the
`Actuators` limit its output, the plant's `pack_input` packs it, and
`HybridIntegrator.advance` integrates [t_k, t_k+1] with it held, locating
the plant's events (touchdown, liftoff, slip, stick) inside the tick; then
`plant.check` and the simulator's fall detector run. Without latency,
pushes or wind, `simulate`'s tick reduces to exactly that single `advance`
call (its cut list is (t_k, t_k+1) and the input is the new actuation); the
loop here is that reduction, so a hop started at `simulate`'s initial state
reproduces `simulate`'s per-tick states bit for bit (tested). The tick is not
factored out of `simulate`: its latency, push and wind branches would have to
be threaded through a shared function in the simulator's hot loop, for no
change in what is computed here.

Modelling choices of the section (documented here because the orbit exists
only with them):

* **Clock re-synchronised at the apex.** Every hop starts with a controller
  tick at t = 0 at the apex. On the robot the tick phase at the apex drifts
  from hop to hop (the hop period is not a multiple of 2 ms), so the
  sampled-data system seen at the apex is not autonomous and has no exact
  periodic orbit; re-synchronising makes the hop a function of the apex
  state alone, and the return map autonomous. The held actuation of the
  previous hop's last tick is dropped at the apex (it would act only up to
  the next tick anyway).
* **Controller reset at the start of each hop** (`controller.reset(estimate)`),
  so that the hop is a pure function of the plant state. What this removes,
  per controller: the HFA keeps only its phase (flight at an apex, which
  `reset` sets from the leg length), the QP warm starts (dropped; its QPs are
  polished to the exact optimum of the active set, so warm or cold starts give
  the same solution) and the held foot target (recomputed at the first flight
  tick). The convex MPC / NMPC baselines keep more (`reset` drops the plan,
  the warm start, the solve clock, and re-learns the ground height, 0 m here
  from `loop.initial_ground_height`), so for them the reset does change the
  closed loop (the first solve of the hop is cold).
* **Zero compute latency.** The loop here applies no tick latency, and
  `hopopt.experiment.ControllerFactory` (what the CLI and the studies use)
  gives the built-in controllers `hopopt.timing.ZERO_TIMING`, so a plan is
  used on the tick it was solved from and no solve is late: the hop is a
  function of the state alone (a seeded latency draw would make it depend on
  how many ticks came before). The HFA's modeled tick latency (about 0.1 ms
  of the 2 ms period, `configs/timing.toml`) is left out of the analysis.

End of the hop: the first time after at least one plant touchdown that the
vertical CoM velocity crosses 0 from + to - in flight. The crossing is
located inside its tick: the tick's sub-steps are replayed from the tick's
start (exactly the sub-steps `advance` took), and inside the sub-step where
v_z changes sign the crossing is found by Brent's method on the plant's step
map s -> v_z(step(state, u, s)) (as `HybridIntegrator._locate` does for
events) to `APEX_TIME_TOL` = 1e-12 s, below the simulator's 1e-10 s event bracket.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from hopopt.interface import Command, Controller
from hopopt.params import Params
from hopopt.sim.actuators import Actuators
from hopopt.sim.contact import ContactMode, TerrainField
from hopopt.sim.integrator import HybridIntegrator, IntegratorSettings
from hopopt.sim.loop import _FallDetector
from hopopt.sim.log import EventRecord
from hopopt.sim.plant import NX, HybridState, InitialCondition, PlantError, make_plant
from hopopt.sim.scenario import load_scenario
from hopopt.sim.sensing import Estimator, preset

__all__ = ["HopFailed", "HopRecord", "HopSimulator", "flat_terrain", "APEX_TIME_TOL", "SUPPORTED_PLANTS"]

APEX_TIME_TOL = 1e-12  # s, bracket of the apex root (the simulator locates events to 1e-10 s)
SUPPORTED_PLANTS = ("srb",)


class HopFailed(RuntimeError):
    """A hop did not reach the next apex: fall, trunk on the ground, plant error, time limit, non-finite state.

    `reason` is the human-readable cause; `time_s` the hop time (s) it was detected at.
    """

    def __init__(self, reason: str, time_s: float | None = None):
        super().__init__(reason, time_s)  # both in args: the exception pickles across worker processes
        self.reason = reason
        self.time_s = time_s

    def __str__(self) -> str:
        where = "" if self.time_s is None else f" at t = {self.time_s:.4f} s into the hop"
        return f"hop failed{where}: {self.reason}"


@dataclass(frozen=True)
class HopRecord:
    """One apex-to-apex hop (times from the start apex, s; world frame W of the hop's start).

    x_end (27,): the SRB plant state (`SRBPlant.pack` order: p, v, R row-major,
    omega (B), q, qd, thrust) at the end apex; period_s: time of the end apex;
    apex_height_m: CoM height above the ground there; touchdown_time_s /
    liftoff_time_s: the first plant touchdown and the last liftoff;
    stance_time_s: their difference; n_ticks: controller ticks run (the last
    one's interval holds the apex); phase_ticks: run-length encoding of the
    controller's `phase` diagnostic per tick, ((phase, ticks), ...) (None
    entries when the controller reports no phase); events: plant events
    ((time s, name), ...); tick_states (n_ticks, 27): the plant state at each
    tick before its actuation acts (only with `run(..., record=True)`, else None).
    Also only with record=True (what the analytic Jacobian replays):
    tick_actuations (n_ticks, 6): the controller's output per tick (tau_m N m,
    thrusts N) before the actuator limits; tick_inputs (n_ticks, 6): what the
    plant got (applied tau_m, clipped thrust commands); tick_diagnostics: the
    controller's diagnostics dict per tick; event_records: the plant's
    `EventRecord`s (with their mode changes and reset info); event_ticks: the
    tick whose interval each event fired in.
    """

    x_end: np.ndarray
    period_s: float
    apex_height_m: float
    stance_time_s: float
    touchdown_time_s: float
    liftoff_time_s: float
    n_ticks: int
    phase_ticks: tuple
    events: tuple
    tick_states: np.ndarray | None = None
    tick_actuations: np.ndarray | None = None
    tick_inputs: np.ndarray | None = None
    tick_diagnostics: tuple | None = None
    event_records: tuple | None = None
    event_ticks: tuple | None = None


def flat_terrain() -> TerrainField:
    """The packaged indoor scenario's floor, realized; ValueError unless it is one flat, noise-free patch at z = 0.

    The orbit tool removes the horizontal position from the state, which is
    exact only on ground that is the same everywhere.
    """
    scenario = load_scenario("indoor")
    terrain = scenario.terrain.realize(np.random.default_rng(0))
    patches = terrain.patches
    if len(patches) != 1 or patches[0].height != 0.0 or patches[0].slope != 0.0 or patches[0].noise is not None:
        raise ValueError("the indoor scenario's terrain must be one flat patch at z = 0 without noise for the orbit tool")
    if np.any(terrain.params[0] != 0.0):
        raise ValueError("the indoor scenario's realized terrain is not flat (non-zero height, slope or noise parameters)")
    return terrain


def _run_lengths(values: list) -> tuple:
    runs: list[list] = []
    for value in values:
        if runs and runs[-1][0] == value:
            runs[-1][1] += 1
        else:
            runs.append([value, 1])
    return tuple((value, count) for value, count in runs)


def _check_start(x0) -> np.ndarray:
    x = np.asarray(x0, dtype=float)
    if x.shape != (NX,):
        raise ValueError(f"x0 must be the SRB plant state of shape ({NX},) (got {x.shape})")
    if not np.isfinite(x).all():
        raise ValueError("x0 must be finite (got non-finite entries)")
    R = x[6:15].reshape(3, 3)
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-9 or np.linalg.det(R) <= 0:
        raise ValueError("x0[6:15] must be a rotation matrix (row-major)")
    return x.copy()


class HopSimulator:
    """Apex-to-apex runs of one closed loop (owns the plant, the controller and the estimator: one workspace).

    params: the robot; controller: any `hopopt.interface.Controller` (reset at
    the start of every hop); plant: "srb" (the multibody plant is not
    supported by the orbit tool yet); max_time: time limit of a hop (s);
    integrator_settings: the simulator's (default: its defaults).
    """

    def __init__(
        self,
        params: Params,
        controller,
        plant: str = "srb",
        max_time: float = 2.0,
        integrator_settings: IntegratorSettings | None = None,
    ):
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        if not isinstance(controller, Controller):
            raise TypeError(f"controller must implement hopopt.interface.Controller (rate_hz, reset, step); got {type(controller).__name__}")
        rate = controller.rate_hz
        if isinstance(rate, bool) or not isinstance(rate, (int, float, np.floating, np.integer)) or not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"controller.rate_hz must be a positive number of Hz (got {rate!r})")
        if plant not in SUPPORTED_PLANTS:
            raise ValueError(
                f"plant {plant!r} is not supported by the orbit tool yet (supported: {', '.join(SUPPORTED_PLANTS)}); "
                "the section coordinates are the SRB plant's state"
            )
        if isinstance(max_time, bool) or not isinstance(max_time, (int, float)) or not (math.isfinite(max_time) and max_time > 0):
            raise ValueError(f"max_time must be a positive number of seconds (got {max_time!r})")
        self.params = params
        self.controller = controller
        self.period = 1.0 / float(rate)
        self.max_ticks = int(math.ceil(max_time / self.period))
        self.max_time = float(max_time)
        self.integrator_settings = integrator_settings or IntegratorSettings()
        self.terrain = flat_terrain()
        self.plant = make_plant(plant, params, self.terrain)
        self.actuators = Actuators(params)
        # Ideal sensing draws nothing from its stream; the generator is only the Estimator's argument.
        self.estimator = Estimator(params, preset("ideal"), np.random.default_rng(0))
        self.fall_detector = _FallDetector(params, self.terrain)

    def run(self, x0, v_des, record: bool = False) -> HopRecord:
        """One hop from the apex state x0 (27,) under the command v_des (2,) m/s (world frame, held).

        Raises `HopFailed` (fall, trunk on the ground, plant error, no apex
        within `max_time`, non-finite state) and ValueError for a bad x0.
        """
        x0 = _check_start(x0)
        command = Command(v_xy_des=np.asarray(v_des, dtype=float))
        plant, period = self.plant, self.period
        try:
            state = plant.reset(InitialCondition(p=x0[0:3], v=x0[3:6], R=x0[6:15].reshape(3, 3), omega=x0[15:18],
                                                 q=x0[18:21], qd=x0[21:24], thrust=x0[24:27]))  # fmt: skip
        except ValueError as err:
            raise HopFailed(f"start state rejected by the plant: {err}", 0.0) from None
        integrator = HybridIntegrator(plant, self.integrator_settings)  # fresh bookkeeping: the hop is a pure function of x0
        records: list[EventRecord] = []
        integrator.start(state, plant.pack_input(np.zeros(3), np.zeros(3)), 0.0, records)
        sample = plant.state_vector(state)
        self.estimator.reset(0.0, sample.p, sample.v, float(np.linalg.norm(plant.true_state(state).p_foot)))
        self.controller.reset(self._measure(0.0, sample))
        phases, ticks = [], [] if record else None
        extra: list = []  # with record: (actuation (6,), applied input (6,), diagnostics) per tick
        event_ticks: list[int] = []
        touched = False
        for k in range(self.max_ticks):
            t, t_next = k * period, (k + 1) * period
            if ticks is not None:
                ticks.append(state.x.copy())
            actuation = self.controller.step(t, self._measure(t, sample), command)
            phases.append(actuation.diagnostics.get("phase") if isinstance(actuation.diagnostics, dict) else None)
            try:
                applied = self.actuators.apply(actuation.tau_m, actuation.thrusts)
            except ValueError as err:
                raise HopFailed(f"controller: {err}", t) from None
            u = plant.pack_input(applied.tau_m, applied.thrust_cmd)
            if ticks is not None:
                extra.append((np.concatenate([actuation.tau_m, actuation.thrusts]), u[0:6].copy(), actuation.diagnostics))
            # A tick that starts rising in flight after a stance may hold the apex: keep its start to replay it.
            candidate = touched and state.mode is ContactMode.FLIGHT and state.x[5] > 0
            start = state.copy() if candidate else None
            n_events = len(records)
            try:
                integrator.advance(state, u, t, t_next, records)
                reason = plant.check(state)
            except PlantError as err:
                reason = f"plant: {err}"
            if reason is None:
                reason = self.fall_detector(plant.state_vector(state))
            if reason is not None:
                raise HopFailed(reason, t_next)
            touched = touched or any(r.name == "touchdown" for r in records[n_events:])
            event_ticks.extend([k] * (len(records) - n_events))
            sample = plant.state_vector(state)
            if candidate and state.mode is ContactMode.FLIGHT and state.x[5] <= 0:
                if len(records) != n_events:
                    raise HopFailed("an event in the apex tick (the apex must be in a tick of pure flight)", t_next)
                t_apex, x_end = self._locate_apex(start, u, t, t_next)
                return self._record(x_end, t_apex, k + 1, phases, records, ticks, extra, event_ticks)
        raise HopFailed(f"no apex after a stance within {self.max_time} s", self.max_time)

    def _measure(self, t, sample):
        return self.estimator.measure(t, sample.p, sample.v, sample.R, sample.omega, sample.q, sample.qd)

    def _locate_apex(self, start: HybridState, u: np.ndarray, t0: float, t1: float):
        """Time (s) and state (27,) where v_z = 0 inside the tick [t0, t1], replaying `advance`'s sub-steps."""
        plant = self.plant
        state, t = start, t0
        while t1 - t > 1e-13:
            h = plant.max_step(state)
            if t + h >= t1 - 1e-12:  # the same sub-step rule as HybridIntegrator.advance
                h = t1 - t
            out = plant.step(state, u, h)
            if out.x[5] <= 0:
                s = brentq(lambda s: float(plant.step(state, u, s).x[5]), 0.0, h, xtol=APEX_TIME_TOL, rtol=4 * np.finfo(float).eps)
                return t + s, plant.step(state, u, s).x.copy()
            plant.accept(state, out)
            t += h
        raise HopFailed("v_z changed sign in the tick but not in its replay (non-deterministic plant step)", t1)

    def _record(self, x_end, t_apex, n_ticks, phases, records, ticks, extra, event_ticks) -> HopRecord:
        if not np.isfinite(x_end).all():
            raise HopFailed("non-finite state at the apex", t_apex)
        touchdowns = [r.t for r in records if r.name == "touchdown"]
        liftoffs = [r.t for r in records if r.name == "liftoff"]
        if not liftoffs:
            raise HopFailed("apex reached without a liftoff event", t_apex)
        x_end.setflags(write=False)
        tick_states = tick_actuations = tick_inputs = tick_diagnostics = event_records = tick_of_events = None
        if ticks is not None:
            tick_states = np.array(ticks)
            tick_actuations = np.array([a for a, _, _ in extra])
            tick_inputs = np.array([u for _, u, _ in extra])
            for a in (tick_states, tick_actuations, tick_inputs):
                a.setflags(write=False)
            tick_diagnostics = tuple(d for _, _, d in extra)
            event_records, tick_of_events = tuple(records), tuple(event_ticks)
        return HopRecord(
            x_end=x_end, period_s=float(t_apex), apex_height_m=float(x_end[2] - self.terrain.height(float(x_end[0]), float(x_end[1]))),
            stance_time_s=float(liftoffs[-1] - touchdowns[0]), touchdown_time_s=float(touchdowns[0]),
            liftoff_time_s=float(liftoffs[-1]), n_ticks=int(n_ticks), phase_ticks=_run_lengths(phases),
            events=tuple((float(r.t), r.name) for r in records), tick_states=tick_states,
            tick_actuations=tick_actuations, tick_inputs=tick_inputs, tick_diagnostics=tick_diagnostics,
            event_records=event_records, event_ticks=tick_of_events,
        )  # fmt: skip
