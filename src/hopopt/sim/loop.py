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
import os
import time
from dataclasses import dataclass, field

import numpy as np

from hopopt.interface import Actuation, Command, Controller, StateEstimate
from hopopt.models import so3
from hopopt.models.leg3rsr import chain_frames
from hopopt.params import Params
from hopopt.sim.actuators import Actuators
from hopopt.sim.contact import ContactMode
from hopopt.sim.disturbances import DisturbanceModel
from hopopt.sim.faults import FAULT_BITS, FaultModel
from hopopt.sim.log import DiagnosticCodes, DiagnosticsLogger, EventRecord, LogBuilder, RunLog
from hopopt.sim.plant import InitialCondition, PlantError, make_plant
from hopopt.sim.integrator import HybridIntegrator, IntegratorSettings
from hopopt.sim.scenario import Scenario, load_scenario
from hopopt.sim.progress import RunProgress
from hopopt.sim.sensing import Estimator, LatencyModel, preset
from hopopt.sim.statistics import TickStatistics
from hopopt.sim.units import signal_units
from hopopt.timing import ComputeClock, run_timing


__all__ = ["SimResult", "simulate", "ControllerOff", "RunInterrupted", "FALL_ANGLE", "check_log_memory"]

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


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT (or another signal the caller turned into a KeyboardInterrupt): the ticks so far.

    `result` is the `SimResult` up to the last whole tick, with
    `meta["interrupted"] = True`, `meta["interrupt_signal"]` and
    `meta["simulated_s"]` (the time reached). Raised by `simulate`; a
    subclass of KeyboardInterrupt, so code that does not know it still stops.
    """

    def __init__(self, result: "SimResult", signal_name: str = "SIGINT"):
        super().__init__(f"run interrupted by {signal_name} at {result.meta.get('simulated_s', 0.0):.3f} s simulated")
        self.result = result
        self.signal_name = signal_name


LOG_BLOCK_TICKS = 2048  # ticks held at full rate before they are decimated into the log
DIAGNOSTIC_ROW_BYTES = 1024  # allowance per logged row for a controller's diagnostics (the HFA's take about 500 B)
LOG_MEMORY_FACTOR = 3.0  # peak memory over the log's own size (growth by doubling, the signals built at the end, saving)


def _available_memory_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (Linux), else the physical memory; None when unknown."""
    try:
        with open("/proc/meminfo") as stream:
            for line in stream:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def _bytes_text(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} PB"


def check_log_memory(n_ticks: int, log_every: int, row_bytes: int, duration: float, rate: float) -> None:
    """Raise ValueError when the log of `n_ticks` ticks, every `log_every`-th kept, could not fit in memory."""
    n_rows = -(-n_ticks // log_every)
    needed = n_rows * (row_bytes + DIAGNOSTIC_ROW_BYTES) * LOG_MEMORY_FACTOR
    available = _available_memory_bytes()
    if available is None or needed <= 0.8 * available:
        return
    every = math.ceil(log_every * needed / (0.8 * available))
    raise ValueError(
        f"duration {duration:g} s at {rate:g} Hz logs {n_rows:,} ticks (every {log_every}), about {_bytes_text(needed)} "
        f"in memory, more than the {_bytes_text(available)} available; shorten the duration or keep every N-th tick "
        f"(--log-every N, log_every=N) with N >= {every}"
    )


class _Recorder:
    """The loop's rows: every tick of a block at full rate, decimated into the run log when the block is full.

    The loop writes row `i` of the block's channels (`LogBuilder`) and the
    tick's diagnostics; `flush` converts the diagnostics to columns, copies
    every `log_every`-th tick into the log (a `LogBuilder` grown in chunks)
    and, when ticks are skipped, feeds all of them to `TickStatistics` so
    the summary still sees every tick. Memory: one block plus the log.
    """

    def __init__(self, plant, params: Params, aux_size: int, n_ticks: int, log_every: int):
        self.plant, self.params, self.log_every = plant, params, int(log_every)
        self.block = LogBuilder(min(LOG_BLOCK_TICKS, n_ticks))
        self.log = LogBuilder(min(4 * LOG_BLOCK_TICKS, n_ticks), chunk=4 * LOG_BLOCK_TICKS, limit=-(-n_ticks // self.log_every))
        for name, shape, dtype in (
            ("t", (), float), ("_x", (plant.log_size,), float), ("_aux", (aux_size,), float), ("_est", (24,), float),
            ("_cmd", (3,), float), ("_act", (12,), float), ("_misc", (10,), float), ("contact_mode", (), np.int8),
            ("patch", (), np.int16), ("est_contact", (), np.int8),
        ):  # fmt: skip
            self.block.channel(name, shape, dtype)
            self.log.channel(name, shape, dtype)
        self.codes = DiagnosticCodes()
        self.skipped: set[str] = set()
        self.diagnostics_logger = DiagnosticsLogger(self.block, self.codes, self.skipped)
        self.diagnostics: list[dict] = []
        self.first_tick = 0  # tick index of the block's row 0
        self.statistics = TickStatistics(params.robot.l0) if self.log_every > 1 else None

    @property
    def capacity(self) -> int:
        return self.block.capacity

    def flush(self, n_rows: int, events: list, no_wind: bool) -> None:
        """Move the block's first n_rows (whole ticks) into the log; the block is empty afterwards."""
        if n_rows > 0:
            self.diagnostics_logger.log_all(self.diagnostics[:n_rows])
            arrays = {name: a[:n_rows] for name, a in self.block.arrays.items()}
            if no_wind:
                arrays["_misc"][:, 3:8] = 0.0
            first = (-self.first_tick) % self.log_every  # the block row of the first tick k with k % log_every == 0
            kept = range(first, n_rows, self.log_every)
            start = self.log.count
            self.log.grow(start + len(kept))
            for name, a in arrays.items():
                self.log.channel(name, a.shape[1:], a.dtype)[start : start + len(kept)] = a[first::self.log_every]
            self.log.count = start + len(kept)
            if self.statistics is not None:
                self.statistics.update(_signals(self.plant, arrays, self.params), events)
        self.first_tick += n_rows
        self.block.reset()
        self.diagnostics = []

    def finish(self, events: list) -> dict:
        if self.statistics is not None:
            self.statistics.finish(events)
        return self.log.finish()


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
    log_every: int = 1,
    engine: str = "python",
) -> SimResult:
    """Run `scenario` with `controller` in the loop on the chosen plant.

    params: the robot (`hopopt.params.load()`); scenario: a `Scenario`, a
    packaged name or a path; controller: any object with the `Controller`
    protocol (rate_hz, reset, step); plant: "srb" or "multibody"; sensing:
    "ideal", "realistic" or a `SensingPreset` (default: the scenario's);
    seed (default: the scenario's) drives every random stream (terrain noise,
    sensors, latency, wind) through one `numpy.random.SeedSequence`;
    duration (s, default: the scenario's; at least one control tick);
    propellers_enabled=False forces zero thrust (the controller is expected
    to be built leg-only by the caller); plant_options: keyword arguments of
    the plant class; stop_on_fall: end the run at the first fall (trunk or
    rotor on the ground, |roll| or |pitch| above 60 deg) or plant failure.
    timing: "modeled" or "wallclock" overrides the mode of the controller's
    timing model (`hopopt.timing`; default: the model's own, "modeled" for
    the packaged ones). The actuation of the tick at t_k is applied at
    t_k + link delay + the clock's tick latency (a seeded draw, or the
    measured wall time of `step` in wallclock mode); one arriving at or after
    t_k+1 is dropped and the previous one holds (`late_tick`). A controller
    with `bind_clock` gets the run's clock for its own (solve) latencies; one
    without a `timing` attribute has zero compute latency.
    log_every: keep every N-th tick in the log (ticks 0, N, 2N, ...); the
    events are all kept, `events_in_tick` counts the kept tick's own, and
    the summary's per-tick metrics see every tick
    (`meta["tick_statistics"]`, `hopopt.sim.statistics`). The log grows as
    it fills; a run whose log could not fit in the available memory is
    refused before it starts (ValueError saying how to shorten it).
    Interrupted (SIGINT, or a signal the caller turned into a
    KeyboardInterrupt), it raises `RunInterrupted` holding the run up to
    the last whole tick. The units of the signals are in `meta["units"]`
    (`RunLog.unit`).
    engine: "python" (default) runs the ticks in this loop; "compiled" runs
    whole ticks in C++ (`hopopt.sim.compiled_loop`: the SRB plant with the
    onboard HFA twin, `OnboardHFAController`) and returns the same
    `SimResult`, the Python engine's run bit for bit where numpy's BLAS can
    be called from C++; what it does not support (the multibody plant,
    another controller, wallclock timing) is refused with ValueError before
    the run starts. `meta["engine"]` says which ran.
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
    if isinstance(duration, bool) or not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds (got {duration!r})")
    period = 1.0 / rate
    n_ticks = int(round(duration * rate))
    if n_ticks < 1:
        raise ValueError(
            f"duration {duration:g} s is shorter than one control tick ({1e3 * period:g} ms at {rate:g} Hz); "
            f"give at least {period:g} s"
        )
    if isinstance(log_every, bool) or not isinstance(log_every, (int, np.integer)) or log_every < 1:
        raise ValueError(f"log_every must be a positive integer number of ticks (got {log_every!r})")
    log_every = int(log_every)
    if engine not in ("python", "compiled"):
        raise ValueError(f"engine must be 'python' or 'compiled' (got {engine!r})")

    wall_start = time.perf_counter()
    timing_model = run_timing(controller, timing)
    if engine == "compiled":
        from hopopt.sim.compiled_loop import check_supported

        check_supported(params, scenario, controller, plant, plant_options, timing_model, len(scenario.terrain.patches))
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
    faults = FaultModel(scenario.faults)  # fault injection (hopopt.sim.faults): sensors, link delay, rotors
    estimator = Estimator(params, sensing_preset, rng_sensors, faults=faults)
    latency = LatencyModel(sensing_preset, rng_latency, period)
    disturbances = DisturbanceModel(scenario.disturbances(params), rng_wind)
    actuators = Actuators(params, propellers_enabled=propellers_enabled)
    schedule = scenario.command

    state = the_plant.reset(_initial_condition(params, scenario, terrain, the_plant.leg))
    records: list[EventRecord] = []
    u_prev = the_plant.pack_input(np.zeros(3), np.zeros(3))
    if engine == "python":
        integrator.start(state, u_prev, 0.0, records)
        aux_size = len(integrator.last_aux)
    else:  # the compiled loop settles the initial state itself (below)
        from hopopt.sim.plant import NAUX as aux_size
    recorder = _Recorder(the_plant, params, aux_size, n_ticks, log_every)
    check_log_memory(n_ticks, log_every, recorder.log.row_bytes, duration, rate)

    first = the_plant.state_vector(state)
    estimator.reset(0.0, first.p, first.v, float(np.linalg.norm(the_plant.true_state(state).p_foot)))
    estimate0 = estimator.measure(0.0, first.p, first.v, first.R, first.omega, first.q, first.qd)
    controller.reset(estimate0)

    block = recorder.block.arrays
    ch_t, ch_x, ch_aux, ch_est = block["t"], block["_x"], block["_aux"], block["_est"]
    ch_cmd, ch_act, ch_misc = block["_cmd"], block["_act"], block["_misc"]
    ch_mode, ch_patch, ch_est_contact = block["contact_mode"], block["patch"], block["est_contact"]
    F_wind = np.zeros(3)

    fall_detector = _FallDetector(params, terrain)
    fell, fall_time, fall_reason = False, None, None
    h_des = np.nan if schedule.h_des is None else schedule.h_des
    command: Command | None = None
    v_des_table, v_des_rows, command_row = None, None, None
    has_wind = scenario.wind is not None
    bar = RunProgress(n_ticks, period, f"{scenario.name}/{the_plant.name}", enabled=progress)
    loop_start = time.perf_counter()
    sv = the_plant.state_vector(state)
    applied = actuators.apply(np.zeros(3), np.zeros(3))  # what holds before the first actuation arrives
    n_late_ticks = 0
    ticks_done = 0  # whole ticks: logged, integrated, checked
    interrupt_signal = None
    compiled_run = None
    if engine == "compiled":
        from hopopt.sim.compiled_loop import CompiledLoop

        compiled_run = CompiledLoop(
            plant=the_plant, state=state, controller=controller, estimator=estimator, latency=latency, clock=clock,
            disturbances=disturbances, faults=faults, actuators=actuators, schedule=schedule,
            settings=integrator.settings, body_points=fall_detector.body_points, fall_angle=FALL_ANGLE, n_ticks=n_ticks,
            period=period, stop_on_fall=stop_on_fall, profile=bool(os.environ.get("HOPOPT_PROFILE_LOOP")),
        )  # fmt: skip
        compiled_run.start(records)
        loop_start = time.perf_counter()
        try:
            compiled_run.run(recorder, records, bar, not has_wind)
        except KeyboardInterrupt as interrupt:  # the whole ticks handed over so far; RunInterrupted below
            interrupt_signal = getattr(interrupt, "signal_name", "SIGINT")
            compiled_run.collect(recorder, records)
        finally:
            bar.close()
        outcome = compiled_run.finish()
        ticks_done, n_late_ticks = outcome["ticks_done"], outcome["late_ticks"]
        fell, fall_time, fall_reason = outcome["fell"], outcome["fall_time"], outcome["fall_reason"]
    else:
        i = 0  # the tick's row in the recorder's block
        try:
            for k in range(n_ticks):
                t = k * period
                if i == 0:  # a new block: its commanded velocities
                    block_times = (recorder.first_tick + np.arange(recorder.capacity)) * period
                    v_des_table = np.column_stack([np.interp(block_times, schedule.t, schedule.v_x),
                                                   np.interp(block_times, schedule.t, schedule.v_y)])
                    v_des_rows = v_des_table.tolist()  # floats: cheap to compare
                estimate = estimator.measure(t, sv.p, sv.v, sv.R, sv.omega, sv.q, sv.qd)
                if command is None or v_des_rows[i] != command_row:
                    command = Command(v_xy_des=v_des_table[i], h_des=schedule.h_des)
                    command_row = v_des_rows[i]
                tic = time.perf_counter()
                actuation = controller.step(t, estimate, command)
                wall_step_s = time.perf_counter() - tic  # a diagnostic; the loop uses the clock's latency
                compute_latency = clock.tick_latency(wall_step_s)
                delay = faults.link_delay(t, latency.sample()) + compute_latency  # fault injection: a latency spike replaces the link delay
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

                # Record the tick (the state sampled at t, before the new actuation acts).
                ch_t[i] = t
                ch_x[i] = the_plant.log_vector(state)
                np.concatenate((estimate.p, estimate.v, estimate.R.ravel(), estimate.omega, estimate.q, estimate.qd), out=ch_est[i])
                ch_cmd[i, 0:2] = v_des_table[i]
                ch_cmd[i, 2] = h_des
                np.concatenate((actuation.tau_m, actuation.thrusts, applied.tau_m, applied.thrust_cmd), out=ch_act[i])  # applied: held if late
                ch_mode[i] = int(state.mode)
                ch_est_contact[i] = estimator.stance
                ch_patch[i] = state.patch
                recorder.diagnostics.append(actuation.diagnostics)

                # Integrate to the next tick under the zero-order hold.
                t_next = (k + 1) * period
                t_apply = t + delay
                breaks = disturbances.breakpoints(t, t_next) if disturbances.pushes else ()
                if faults.rotors:  # fault injection: a stuck rotor's start and end split the interval too
                    breaks = sorted({*breaks, *faults.breakpoints(t, t_next)})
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
                    for j in range(len(cuts) - 1):
                        a, b = cuts[j], cuts[j + 1]
                        u = u_prev if a < t_apply else u_new
                        if disturbances.pushes:
                            push = disturbances.push_inputs(0.5 * (a + b), sv.R)
                            if push.active:
                                u = u.copy()
                                u[6:9] += push.F_extra
                                u[9:12] += push.tau_extra
                                u[12:15] = push.F_point
                                u[15:18] = push.r_point
                        if faults.rotors:  # fault injection: a stuck rotor's thrust command is 0 at the plant input
                            u = faults.plant_input(0.5 * (a + b), u)
                        integrator.advance(state, u, a, b, records)
                        if j == 0:
                            ch_aux[i] = integrator.start_aux
                    reason = the_plant.check(state)
                except PlantError as err:  # raised by a plant whose state left its domain mid-step
                    reason = f"plant: {err}"
                u_prev = u_new
                misc = ch_misc[i]
                misc[0], misc[1], misc[2] = wall_step_s * 1e6, delay, len(records) - n_events_before
                misc[8], misc[9] = compute_latency, late_tick
                if has_wind:
                    misc[3:6] = F_wind
                    misc[6:8] = disturbances.wind_velocity[:2]
                ticks_done = k + 1
                i += 1
                sv = the_plant.state_vector(state)  # the next tick's sample
                if reason is None:
                    reason = fall_detector(sv)
                if i == recorder.capacity:
                    recorder.flush(i, records, not has_wind)
                    i = 0
                if reason is not None:
                    fell, fall_time, fall_reason = True, t_next, reason
                    if stop_on_fall:
                        break
                if k % 50 == 49:
                    bar.update(ticks_done)
        except KeyboardInterrupt as interrupt:  # keep the whole ticks so far; RunInterrupted below
            interrupt_signal = getattr(interrupt, "signal_name", "SIGINT")
        finally:
            bar.close()

    # Whole ticks only: an interrupted tick's partial row is dropped.
    recorder.flush(ticks_done - recorder.first_tick, records, not has_wind)
    records = [e for e in records if e.t <= ticks_done * period] if interrupt_signal else records
    arrays = recorder.finish(records)
    signals = _signals(the_plant, arrays, params)
    faults.log_signals(signals)  # fault injection: the `fault_active` bits; a stuck rotor's thrust_applied is 0
    loop_wall = time.perf_counter() - loop_start  # the loop and the log's assembly
    sim_time = ticks_done * period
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
        "ticks": int(ticks_done),
        "log_every": log_every,
        "interrupted": interrupt_signal is not None,
        "interrupt_signal": interrupt_signal,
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
        "diagnostic_codes": recorder.codes.codes,
        "diagnostics_not_logged": sorted(recorder.skipped),
        "integrator": outcome["integrator"] if compiled_run is not None else {
            "steps": integrator.n_steps, "root_evaluations": integrator.n_root_evaluations, "zeno": integrator.n_zeno},
        "engine": engine,
        "l0": params.robot.l0,
        "units": signal_units(signals, getattr(controller, "diagnostic_units", None)),
    }  # fmt: skip
    if recorder.statistics is not None:
        meta["tick_statistics"] = recorder.statistics.to_dict()
    if compiled_run is not None and compiled_run.config.profile:
        meta["compiled_profile"] = compiled_run.profile()  # HOPOPT_PROFILE_LOOP=1: wall time by part (benchmarks)
    # Fault injection and pushes as they acted (hopopt.sim.faults, DisturbanceModel.acted_pushes): the figures mark both.
    meta.update(faults=faults.records(sim_time), fault_bits=dict(FAULT_BITS), pushes=disturbances.acted_pushes(sim_time))
    log = RunLog(signals, records, meta)
    result = SimResult(log=log, events=records, meta=meta)
    if interrupt_signal is not None:
        raise RunInterrupted(result, interrupt_signal)
    return result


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
