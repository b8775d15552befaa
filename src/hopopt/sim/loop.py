"""The sampled-data loop (`simulate`): sensors, controller, actuators and the hybrid integrator, tick by tick.

`simulate(params, scenario, controller, ...)` runs the sampled-data loop: at
each tick t_k = k / rate_hz the sensors sample the plant (`Estimator`), the
controller computes an `Actuation` from the estimate and the command, the
actuators limit it, and it is applied under a zero-order hold from
t_k + delay (link latency, `LatencyModel`) until the next one takes over.
Push start and end times split the interval too. Every tick is logged
(`RunLog`): true state, estimate, command, actuation, diagnostics, contact
mode, controller phase, event count; events are logged with their times.
"""

from __future__ import annotations

import math
import operator
import sys
import time
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from hopopt.interface import Actuation, Command, Controller, StateEstimate
from hopopt.models import so3
from hopopt.models.leg3rsr import chain_frames
from hopopt.params import Params
from hopopt.sim.actuators import Actuators
from hopopt.sim.contact import ContactMode
from hopopt.sim.disturbances import DisturbanceModel
from hopopt.sim.log import EventRecord, LogBuilder, RunLog
from hopopt.sim.plant import InitialCondition, PlantError, make_plant
from hopopt.sim.integrator import HybridIntegrator, IntegratorSettings
from hopopt.sim.scenario import Scenario, load_scenario
from hopopt.sim.sensing import Estimator, LatencyModel, preset
from hopopt.timing import ComputeClock, run_timing


__all__ = ["SimResult", "simulate", "ControllerOff", "FALL_ANGLE"]

FALL_ANGLE = math.radians(60.0)  # |roll| or |pitch| above this is a fall


class ControllerOff:
    """"Controller off": zero hip torques, zero thrusts (tests and passive drops)."""

    def __init__(self, rate_hz: float = 500.0):
        self.rate_hz = float(rate_hz)

    def reset(self, estimate: StateEstimate) -> None:
        pass

    def step(self, t: float, estimate: StateEstimate, command: Command) -> Actuation:
        return Actuation(tau_m=np.zeros(3), thrusts=np.zeros(3), diagnostics={"phase": 0})


@dataclass
class SimResult:
    """A run: `log` (a `RunLog`, indexed by signal name), `events` (`EventRecord`s), `meta` (dict)."""

    log: RunLog
    events: list[EventRecord]
    meta: dict = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.log[name]

    @property
    def fell(self) -> bool:
        return bool(self.meta.get("fell", False))


def _initial_condition(params: Params, scenario: Scenario, terrain, leg) -> InitialCondition:
    init = scenario.initial
    x, y = init.position_xy
    apex = params.hfa.h_des if init.apex_height is None else init.apex_height
    z = terrain.height(x, y) + apex
    R = so3.rpy_to_R(np.array(init.rpy))
    q = leg.ik([0.0, 0.0, -params.robot.l0])
    return InitialCondition(
        p=np.array([x, y, z]), v=np.array(init.velocity), R=np.asarray(R), omega=np.array(init.omega),
        q=q, qd=np.zeros(3), thrust=np.zeros(3),
    )  # fmt: skip


class _Codes:
    """Maps the string values of a diagnostic to stable integer codes."""

    def __init__(self):
        self.codes: dict[str, dict[str, int]] = {}

    def code(self, key: str, value: str) -> int:
        table = self.codes.setdefault(key, {})
        if value not in table:
            table[value] = len(table)
        return table[value]


def simulate(
    params: Params,
    scenario,
    controller,
    plant: str = "srb",
    sensing=None,
    seed: int | None = None,
    duration: float | None = None,
    progress: bool = True,
    propellers_enabled: bool = True,
    plant_options: dict | None = None,
    integrator_settings: IntegratorSettings | None = None,
    stop_on_fall: bool = True,
    timing: str | None = None,
) -> SimResult:
    """Run `scenario` with `controller` in the loop on the chosen plant.

    params: the robot (`hopopt.params.load()`); scenario: a `Scenario`, a
    packaged name or a path; controller: any object with the `Controller`
    protocol (rate_hz, reset, step); plant: "srb" or "multibody"; sensing:
    "ideal", "realistic" or a `SensingPreset` (default: the scenario's);
    seed (default: the scenario's) drives every random stream (terrain noise,
    sensors, latency, wind) through one `numpy.random.SeedSequence`;
    duration (s, default: the scenario's); propellers_enabled=False forces
    zero thrust (the controller is expected to be built leg-only by the
    caller); plant_options: keyword arguments of the plant class;
    stop_on_fall: end the run at the first fall (trunk or rotor on the
    ground, |roll| or |pitch| above 60 deg) or plant failure.
    timing: "modeled" or "wallclock" overrides the mode of the controller's
    timing model (`hopopt.timing`; default: the model's own, "modeled" for
    the packaged ones). The actuation of the tick at t_k is applied at
    t_k + link delay + the clock's tick latency (a seeded draw, or the
    measured wall time of `step` in wallclock mode); one arriving at or after
    t_k+1 is dropped and the previous one holds (`late_tick`). A controller
    with `bind_clock` gets the run's clock for its own (solve) latencies; one
    without a `timing` attribute has zero compute latency.
    """
    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
    scenario = load_scenario(scenario)
    if not isinstance(controller, Controller):
        raise TypeError(f"controller must implement the Controller protocol (rate_hz, reset, step); got {type(controller).__name__}")
    rate = float(controller.rate_hz)
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"controller.rate_hz must be positive (got {controller.rate_hz!r})")
    sensing_preset = preset(scenario.sensing if sensing is None else sensing)
    seed = scenario.seed if seed is None else seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer (got {seed!r})")
    duration = scenario.duration if duration is None else duration
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds (got {duration!r})")

    wall_start = time.perf_counter()
    timing_model = run_timing(controller, timing)
    # Spawned children are independent of how many are spawned: the first four
    # streams are the same as before the compute stream was added.
    rng_terrain, rng_sensors, rng_latency, rng_wind, rng_compute = (
        np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(5)
    )
    clock = ComputeClock(timing_model, rng_compute)
    if callable(getattr(controller, "bind_clock", None)):
        controller.bind_clock(clock)
    terrain = scenario.terrain.realize(rng_terrain)
    the_plant = make_plant(plant, params, terrain, **(plant_options or {}))
    integrator = HybridIntegrator(the_plant, integrator_settings)
    estimator = Estimator(params, sensing_preset, rng_sensors)
    period = 1.0 / rate
    latency = LatencyModel(sensing_preset, rng_latency, period)
    disturbances = DisturbanceModel(scenario.disturbances(params), rng_wind)
    actuators = Actuators(params, propellers_enabled=propellers_enabled)
    schedule = scenario.command

    state = the_plant.reset(_initial_condition(params, scenario, terrain, the_plant.leg))
    n_ticks = int(round(duration * rate))
    records: list[EventRecord] = []
    u_prev = the_plant.pack_input(np.zeros(3), np.zeros(3))
    integrator.start(state, u_prev, 0.0, records)

    first = the_plant.state_vector(state)
    estimator.reset(0.0, first.p, first.v, float(np.linalg.norm(the_plant.true_state(state).p_foot)))
    estimate0 = estimator.measure(0.0, first.p, first.v, first.R, first.omega, first.q, first.qd)
    controller.reset(estimate0)

    builder = LogBuilder(n_ticks)
    ch_t = builder.channel("t")
    ch_x = builder.channel("_x", (the_plant.log_size,))
    ch_aux = builder.channel("_aux", (len(integrator.last_aux),))
    ch_est = builder.channel("_est", (24,))
    ch_cmd = builder.channel("_cmd", (3,))
    ch_act = builder.channel("_act", (12,))
    ch_misc = builder.channel("_misc", (10,))
    ch_mode = builder.channel("contact_mode", (), np.int8)
    ch_patch = builder.channel("patch", (), np.int16)
    ch_est_contact = builder.channel("est_contact", (), np.int8)
    codes = _Codes()
    F_wind = np.zeros(3)
    skipped_diagnostics: set[str] = set()

    fall_detector = _FallDetector(params, terrain)
    fell, fall_time, fall_reason = False, None, None
    tick_times = np.arange(n_ticks) * period
    v_des_table = np.column_stack([np.interp(tick_times, schedule.t, schedule.v_x), np.interp(tick_times, schedule.t, schedule.v_y)])
    v_des_rows = v_des_table.tolist()  # floats: cheap to compare
    command: Command | None = None
    diagnostics_log: list[dict] = []  # converted to signals after the loop (cheaper than per-tick writes)
    has_wind = scenario.wind is not None
    bar = None
    if progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=n_ticks, unit="tick", desc=f"{scenario.name}/{the_plant.name}", mininterval=0.5, leave=False)
    loop_start = time.perf_counter()
    sv = the_plant.state_vector(state)
    applied = actuators.apply(np.zeros(3), np.zeros(3))  # what holds before the first actuation arrives
    n_late_ticks = 0
    for k in range(n_ticks):
        t = k * period
        estimate = estimator.measure(t, sv.p, sv.v, sv.R, sv.omega, sv.q, sv.qd)
        if command is None or v_des_rows[k] != v_des_rows[k - 1]:
            command = Command(v_xy_des=v_des_table[k], h_des=schedule.h_des)
        tic = time.perf_counter()
        actuation = controller.step(t, estimate, command)
        wall_step_s = time.perf_counter() - tic  # a diagnostic; the loop uses the clock's latency
        compute_latency = clock.tick_latency(wall_step_s)
        delay = latency.sample() + compute_latency
        late_tick = delay >= period
        if late_tick:
            # Arrives at or after the next tick: dropped, the previous actuation holds (hopopt.timing).
            n_late_ticks += 1
            u_new = u_prev
        else:
            applied = actuators.apply(actuation.tau_m, actuation.thrusts)
        if has_wind:
            F_wind = disturbances.wind_force(sv.v)
            disturbances.advance_wind(period)

        # Log the tick (the state sampled at t, before the new actuation acts; t and the command after the loop).
        ch_x[k] = the_plant.log_vector(state)
        np.concatenate((estimate.p, estimate.v, estimate.R.ravel(), estimate.omega, estimate.q, estimate.qd), out=ch_est[k])
        np.concatenate((actuation.tau_m, actuation.thrusts, applied.tau_m, applied.thrust_cmd), out=ch_act[k])  # applied: held if late
        ch_mode[k] = int(state.mode)
        ch_est_contact[k] = estimator.stance
        ch_patch[k] = state.patch
        diagnostics_log.append(actuation.diagnostics)

        # Integrate to the next tick under the zero-order hold.
        t_next = (k + 1) * period
        t_apply = t + delay
        breaks = disturbances.breakpoints(t, t_next) if disturbances.pushes else ()
        if breaks:
            cuts = sorted({t, t_next, *([t_apply] if delay > 0 and not late_tick else []), *breaks})
        elif delay > 0 and not late_tick:
            cuts = (t, t_apply, t_next)
        else:
            cuts = (t, t_next)
        if not late_tick:
            u_new = the_plant.pack_input(applied.tau_m, applied.thrust_cmd, F_wind)
        elif has_wind:
            u_new = u_new.copy()
            u_new[6:9] = F_wind
        if has_wind:
            u_prev = u_prev.copy()
            u_prev[6:9] = F_wind  # the wind of this tick acts under the previous actuation too
        n_events_before = len(records)
        try:
            for i in range(len(cuts) - 1):
                a, b = cuts[i], cuts[i + 1]
                u = u_prev if a < t_apply else u_new
                if disturbances.pushes:
                    push = disturbances.push_inputs(0.5 * (a + b), sv.R)
                    if push.active:
                        u = u.copy()
                        u[6:9] += push.F_extra
                        u[9:12] += push.tau_extra
                        u[12:15] = push.F_point
                        u[15:18] = push.r_point
                integrator.advance(state, u, a, b, records)
                if i == 0:
                    ch_aux[k] = integrator.start_aux
            reason = the_plant.check(state)
        except PlantError as err:  # raised by a plant whose state left its domain mid-step
            reason = f"plant: {err}"
        u_prev = u_new
        misc = ch_misc[k]
        misc[0], misc[1], misc[2] = wall_step_s * 1e6, delay, len(records) - n_events_before
        misc[8], misc[9] = compute_latency, late_tick
        if has_wind:
            misc[3:6] = F_wind
            misc[6:8] = disturbances.wind_velocity[:2]
        builder.count = k + 1
        sv = the_plant.state_vector(state)  # the next tick's sample
        if reason is None:
            reason = fall_detector(sv)
        if reason is not None:
            fell, fall_time, fall_reason = True, t_next, reason
            if stop_on_fall:
                break
        if bar is not None and k % 50 == 49:
            bar.update(50)
    if bar is not None:
        bar.close()

    builder.count = n_logged = len(diagnostics_log)
    # The per-tick values known before the run: the tick times, the command, no wind.
    ch_t[:n_logged] = tick_times[:n_logged]
    ch_cmd[:n_logged, 0:2] = v_des_table[:n_logged]
    ch_cmd[:n_logged, 2] = np.nan if schedule.h_des is None else schedule.h_des
    if not has_wind:
        ch_misc[:n_logged, 3:8] = 0.0
    _DiagnosticsLogger(builder, codes, skipped_diagnostics).log_all(diagnostics_log)
    arrays = builder.finish()
    signals = _signals(the_plant, arrays, params)
    loop_wall = time.perf_counter() - loop_start  # the loop and the log's assembly
    sim_time = builder.count * period
    meta = {
        "scenario": scenario.name,
        "scenario_path": scenario.source_path,
        "controller": type(controller).__name__,
        "controller_rate_hz": rate,
        "plant": the_plant.name,
        "sensing": sensing_preset.name,
        "seed": int(seed),
        "duration_s": float(duration),
        "simulated_s": float(sim_time),
        "propellers_enabled": bool(propellers_enabled),
        "params_source": params.source_path,
        "fell": fell,
        "fall_time_s": fall_time,
        "fall_reason": fall_reason,
        "timing": timing_model.to_dict(),
        "timing_mode": timing_model.mode,
        "late_ticks": n_late_ticks,
        "wall_time_s": time.perf_counter() - wall_start,
        "wall_loop_time_s": loop_wall,
        "wall_realtime_factor": sim_time / loop_wall if loop_wall > 0 else math.inf,
        "contact_modes": {m.name.lower(): int(m) for m in ContactMode},
        "patches": [p.name for p in terrain.patches],
        "diagnostic_codes": codes.codes,
        "diagnostics_not_logged": sorted(skipped_diagnostics),
        "integrator": {"steps": integrator.n_steps, "root_evaluations": integrator.n_root_evaluations,
                       "zeno": integrator.n_zeno},
        "l0": params.robot.l0,
    }  # fmt: skip
    log = RunLog(signals, records, meta)
    return SimResult(log=log, events=records, meta=meta)


class _DiagnosticsLogger:
    """Writes a controller's diagnostics dict into per-key channels (numbers, small arrays, string codes).

    The channel of each key is set up at its first appearance (float for
    numbers and booleans, the value's shape for arrays up to 64 entries, an
    integer code for strings and enums); values of another type later are
    skipped and listed in the run's metadata.
    """

    def __init__(self, builder: LogBuilder, codes: "_Codes", skipped: set):
        self.builder, self.codes, self.skipped = builder, codes, skipped
        self.keys = None
        self.writers: list = []

    def _setup(self, diagnostics: dict) -> None:
        known = {w[0] for w in self.writers}
        for key, value in diagnostics.items():
            if key in known or key in self.skipped:
                continue
            name = "phase" if key == "phase" else f"diag_{key}"
            if isinstance(value, Enum):
                value = value.value
            if isinstance(value, str):
                self.writers.append((key, self.builder.channel(name, (), np.int16), True))
            elif isinstance(value, (bool, np.bool_, int, float, np.integer, np.floating)):
                self.writers.append((key, self.builder.channel(name, (), float), False))
            else:
                try:
                    array = np.asarray(value, dtype=float)
                except (TypeError, ValueError):
                    self.skipped.add(key)
                    continue
                if array.size > 64:
                    self.skipped.add(key)
                    continue
                self.writers.append((key, self.builder.channel(name, array.shape, float), False))
        self.keys = set(diagnostics.keys())

    def log(self, k: int, diagnostics: dict) -> None:
        """Write the diagnostics of tick k."""
        if self.keys is None or diagnostics.keys() != self.keys:
            self._setup(diagnostics)
        for key, channel, coded in self.writers:
            self._write(k, key, channel, coded, diagnostics.get(key))

    def log_all(self, diagnostics_log: list[dict]) -> None:
        """Write the diagnostics of ticks 0, 1, ... (the result of `log` tick by tick, a column at a time).

        Runs of ticks with the same keys share their writers. A numeric
        column is converted by one `np.asarray` when that gives the channel's
        shape (a missing value, None, becomes NaN there, the channel's fill:
        the same as skipping it); otherwise (an array of another shape, a
        value that does not convert) it is written tick by tick. String codes
        are assigned tick by tick, in the order `log` would assign them.
        """
        start = 0
        while start < len(diagnostics_log):
            first = diagnostics_log[start]
            if self.keys is None or first.keys() != self.keys:
                self._setup(first)
            stop = start + 1
            while stop < len(diagnostics_log) and diagnostics_log[stop].keys() == self.keys:
                stop += 1
            run = diagnostics_log[start:stop]
            # Writers of keys this run lacks have nothing to write (a missing value is skipped).
            writers = [w for w in self.writers if w[0] in self.keys]
            if writers:
                # One pass over the dicts (a tuple of values per tick), then one column per key.
                getter = operator.itemgetter(*(key for key, _, _ in writers))
                rows = [getter(d) for d in run]
                columns = list(zip(*rows)) if len(writers) > 1 else [rows]
                coded = []
                for (key, channel, is_coded), column in zip(writers, columns):
                    if is_coded:
                        coded.append((key, channel, column))
                    else:
                        self._write_column(start, key, channel, column)
                for i in range(len(run)):
                    for key, channel, column in coded:
                        self._write(start + i, key, channel, True, column[i])
            start = stop

    def _write_column(self, start: int, key: str, channel: np.ndarray, values) -> None:
        rows = channel[start : start + len(values)]
        try:
            column = np.asarray(values, dtype=float)
        except (TypeError, ValueError):
            column = None
        if column is not None and column.shape == rows.shape:
            rows[...] = column
            return
        for k, value in enumerate(values, start):
            self._write(k, key, channel, False, value)

    def _write(self, k: int, key: str, channel: np.ndarray, coded: bool, value) -> None:
        if value is None:
            return
        try:
            if coded:
                channel[k] = self.codes.code(key, str(value.value if isinstance(value, Enum) else value))
            else:
                channel[k] = value
        except (TypeError, ValueError):
            self.skipped.add(key)


class _FallDetector:
    """|roll| or |pitch| above 60 deg, or a trunk point (CoM, hips, rotor hubs) at or below the ground."""

    NAMES = ("trunk", "hip_1", "hip_2", "hip_3", "rotor_1", "rotor_2", "rotor_3")

    def __init__(self, params: Params, terrain):
        self.terrain = terrain
        self.body_points = np.vstack([np.zeros(3), chain_frames(params.robot.leg).hips, params.robot.rotors.positions])
        self._points = [tuple(p) for p in self.body_points.tolist()]
        self._ground_xy = (math.inf, math.inf)
        self._ground = 0.0

    def __call__(self, sample) -> str | None:
        """sample: the plant's `state_vector` (p (3,) W, R (3, 3))."""
        R = sample.R
        x = sample.p
        r20, r21, r22 = R[2].tolist()
        px, py, pz = x.tolist()
        roll = math.atan2(r21, r22)
        pitch = math.asin(max(-1.0, min(1.0, -r20)))
        if abs(roll) > FALL_ANGLE or abs(pitch) > FALL_ANGLE:
            return f"attitude: roll {math.degrees(roll):.1f} deg, pitch {math.degrees(pitch):.1f} deg"
        # Cheap screen first (the ground under the CoM, refreshed every 5 cm of travel):
        # only look up the ground under each point when the trunk is low.
        if abs(px - self._ground_xy[0]) + abs(py - self._ground_xy[1]) > 0.05:
            self._ground_xy = (px, py)
            self._ground = self.terrain.height(px, py)
        # Lowest trunk point: the body points' heights are R[2] . r (no more than the hub radius below).
        lowest = pz + min(r20 * b[0] + r21 * b[1] + r22 * b[2] for b in self._points)
        if lowest - self._ground > 0.3:
            return None
        points = x[0:3] + self.body_points @ R.T
        for name, point in zip(self.NAMES, points):
            if point[2] <= self.terrain.height(float(point[0]), float(point[1])):
                return f"contact: {name} touched the ground"
        return None


def _signals(plant, arrays: dict, params: Params) -> dict[str, np.ndarray]:
    """Named signals from the packed per-tick arrays."""
    signals = {k: v for k, v in arrays.items() if not k.startswith("_")}
    signals.update(plant.log_signals(arrays["_x"], arrays["_aux"]))
    est = arrays["_est"]
    R_est = est[:, 6:15].reshape(-1, 3, 3)
    rpy_est = np.stack([
        np.arctan2(R_est[:, 2, 1], R_est[:, 2, 2]), np.arcsin(np.clip(-R_est[:, 2, 0], -1, 1)),
        np.arctan2(R_est[:, 1, 0], R_est[:, 0, 0]),
    ], axis=1)  # fmt: skip
    signals.update({
        "est_p": est[:, 0:3], "est_v": est[:, 3:6], "est_v_x": est[:, 3], "est_v_y": est[:, 4],
        "est_R": R_est, "est_rpy": rpy_est, "est_roll": rpy_est[:, 0], "est_pitch": rpy_est[:, 1],
        "est_yaw": rpy_est[:, 2], "est_omega": est[:, 15:18], "est_q": est[:, 18:21], "est_qd": est[:, 21:24],
    })  # fmt: skip
    cmd = arrays["_cmd"]
    signals.update({"cmd_v_xy": cmd[:, 0:2], "cmd_v_x": cmd[:, 0], "cmd_v_y": cmd[:, 1], "cmd_h_des": cmd[:, 2]})
    act = arrays["_act"]
    signals.update({"tau_cmd": act[:, 0:3], "thrust_cmd": act[:, 3:6], "tau_applied": act[:, 6:9], "thrust_applied": act[:, 9:12]})
    misc = arrays["_misc"]
    signals.update({
        "wall_controller_step_us": misc[:, 0], "delay_s": misc[:, 1], "events_in_tick": misc[:, 2].astype(int),
        "F_wind": misc[:, 3:6], "wind_xy": misc[:, 6:8], "compute_latency_s": misc[:, 8], "late_tick": misc[:, 9] > 0,
    })  # fmt: skip
    signals["in_contact"] = arrays["contact_mode"] != int(ContactMode.FLIGHT)
    return signals
