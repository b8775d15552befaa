"""Contact, terrain and event location of the simulator: drop times, impacts, Coulomb slip, Zeno guard."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hopopt.models import so3
from hopopt.sim import ContactLaw, ContactMode, ControllerOff, Patch, Terrain, simulate
from hopopt.sim.contact import ContactFrame, HeightNoise, plastic_impact
from hopopt.sim.integrator import HybridIntegrator
from hopopt.sim.plant import Event, HybridState, InitialCondition, SRBPlant, StepOutput
from hopopt.sim.scenario import ScenarioError, load_scenario

RIGID = ContactLaw("rigid", mu=0.8)
COMPLIANT = ContactLaw("compliant", mu=0.8, stiffness=2e4, damping=3e3, exponent=1.0)


def _scenario_file(tmp_path, body: str, name="case") -> str:
    path = tmp_path / f"{name}.toml"
    path.write_text(body)
    return str(path)


def _drop_scenario(tmp_path, apex: float, terrain: str, duration=0.4) -> str:
    return _scenario_file(
        tmp_path,
        f"""
duration_s = {duration}
sensing = "ideal"
[initial]
apex_height_m = {apex}
[command]
t_s = [0.0]
v_x_mps = [0.0]
v_y_mps = [0.0]
{terrain}
""",
    )


# --------------------------------------------------------------------------- #
# Ballistic drop: the first touchdown at sqrt(2 h / g), to 1e-9 s
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize(
    "terrain",
    [
        '[[terrain]]\nname = "floor"\nlaw = "rigid"\nmu = 0.8',
        '[[terrain]]\nname = "grass"\nlaw = "compliant"\nmu = 0.7\nstiffness_Npm = 15000.0\ndamping_Nspm = 9000.0',
    ],
    ids=["rigid", "compliant"],
)
def test_ballistic_drop_touchdown_time(params, tmp_path, terrain):
    apex = 0.6123
    result = simulate(params, _drop_scenario(tmp_path, apex, terrain), ControllerOff(), progress=False)
    touchdown = result.log.events_named("touchdown")[0]
    h = apex - params.robot.l0  # the foot hangs l0 below the CoM
    expected = math.sqrt(2 * h / params.robot.gravity)
    assert abs(touchdown.t - expected) < 1e-9
    # Not a multiple of the 2 ms control period: the event was located inside a step.
    assert abs(expected / 0.002 - round(expected / 0.002)) > 0.01


def test_drop_onto_raised_patch_and_slope(params, tmp_path):
    """Dropped above a slope, the foot (straight below the CoM) lands where the plane is."""
    apex, slope, height = 0.7, math.radians(20.0), 0.05
    terrain = f'[[terrain]]\nname = "slope"\nlaw = "rigid"\nmu = 1.0\nheight_m = {height}\nslope_deg = 20.0'
    result = simulate(params, _drop_scenario(tmp_path, apex, terrain), ControllerOff(), progress=False)
    # The CoM starts at the apex above the ground under it; the foot is l0 below.
    touchdown = result.log.events_named("touchdown")[0]
    expected = math.sqrt(2 * (apex - params.robot.l0) / params.robot.gravity)
    assert abs(touchdown.t - expected) < 1e-9
    foot = np.array(touchdown.info["foot"])
    assert foot[2] == pytest.approx(height + math.tan(slope) * foot[0], abs=1e-9)
    assert result.log.events_named("touchdown")[0].info["patch"] == "slope"


def test_patch_boundary_event_in_flight(params, tmp_path):
    """A foot crossing into a higher patch in flight changes the landing surface at the located crossing."""
    terrain = """
[[terrain]]
name = "step"
law = "rigid"
mu = 0.8
x_range_m = [0.1, inf]
height_m = 0.03
[[terrain]]
name = "floor"
law = "rigid"
mu = 0.8
"""
    path = _scenario_file(
        tmp_path,
        f"""
duration_s = 0.35
sensing = "ideal"
[initial]
apex_height_m = 0.70
velocity_mps = [0.5, 0.0, 0.0]
[command]
t_s = [0.0]
v_x_mps = [0.0]
v_y_mps = [0.0]
{terrain}
""",
    )
    result = simulate(params, path, ControllerOff(), progress=False)
    names = [e.name for e in result.events]
    enter = result.log.events_named("patch_enter:step")
    assert enter, names
    # Foot straight below the CoM moving at 0.5 m/s: crossing x = 0.1 at t = 0.2 s.
    assert abs(enter[0].t - 0.1 / 0.5) < 1e-9
    touchdown = result.log.events_named("touchdown")[0]
    assert touchdown.info["patch"] == "step"
    # The foot falls 0.70 - l0 - 0.03 onto the step (after crossing x = 0.1 at 0.2 s, 4 cm above it).
    expected = math.sqrt(2 * (0.70 - params.robot.l0 - 0.03) / params.robot.gravity)
    assert abs(touchdown.t - expected) < 1e-9


# --------------------------------------------------------------------------- #
# Plastic impact with friction
# --------------------------------------------------------------------------- #


def _random_spd(rng_values):
    A = np.array(rng_values).reshape(3, 3)
    return A @ A.T + 0.05 * np.eye(3)


def test_plastic_impact_properties():
    """Impulse in the friction cone, no normal rebound, never energy gain, stick when it can; the Painleve branch (no check) stays rare."""
    checked = []

    @settings(max_examples=200, deadline=None, derandomize=True)
    @given(
        st.lists(st.floats(-1, 1), min_size=9, max_size=9),
        st.lists(st.floats(-3, 3), min_size=3, max_size=3),
        st.floats(0.05, 1.5),
    )
    def example(W_values, u_values, mu):
        W = _random_spd(W_values)
        u_minus = np.array(u_values)
        n = np.array([0.0, 0.0, 1.0])
        u_minus[2] = -abs(u_minus[2]) - 0.1  # approaching
        result = plastic_impact(W, u_minus, n, mu)
        P = result.impulse
        if result.painleve:
            return
        checked.append(1)
        P_n = P @ n
        P_t = P - P_n * n
        assert P_n >= -1e-12
        assert np.linalg.norm(P_t) <= mu * P_n * (1 + 1e-9) + 1e-12
        assert abs(result.u_plus @ n) < 1e-9
        # Kinetic energy change of the impact: P . u_minus + 1/2 P^T W P <= 0.
        assert P @ u_minus + 0.5 * P @ W @ P <= 1e-10
        if not result.sliding:
            assert np.linalg.norm(result.u_plus) < 1e-8
        else:
            u_t = result.u_plus - (result.u_plus @ n) * n
            # Friction impulse opposes the post-impact slip (maximal dissipation direction).
            assert np.allclose(result.slip_direction, u_t / np.linalg.norm(u_t), atol=1e-8)
            stick = -np.linalg.solve(W, u_minus)
            s_n = stick @ n
            assert s_n < 0 or np.linalg.norm(stick - s_n * n) > mu * s_n

    example()
    assert len(checked) >= 190, len(checked)  # of 200: the properties were checked, not skipped


# --------------------------------------------------------------------------- #
# Coulomb slip: it happens, and only when |f_t| reaches mu f_n
# --------------------------------------------------------------------------- #


def _stance_plant(params, law):
    terrain = Terrain.flat(law).realize(np.random.default_rng(0))
    leg = SRBPlant(params, terrain).leg
    q0 = leg.ik([0.0, 0.0, -params.robot.l0])
    plant = SRBPlant(params, terrain, joint_spring=(100.0, q0))
    state = plant.reset(
        InitialCondition(
            p=np.array([0.0, 0.0, params.robot.l0 + 0.05]), v=np.zeros(3), R=np.eye(3), omega=np.zeros(3),
            q=q0, qd=np.zeros(3), thrust=np.zeros(3),
        )  # fmt: skip
    )
    return plant, state


@pytest.mark.parametrize("law", [ContactLaw("rigid", mu=0.3), ContactLaw("compliant", mu=0.3, stiffness=5e4, damping=0.0)], ids=["rigid", "compliant"])
def test_slip_exactly_at_the_friction_limit(params, law):
    """A constant sideways push on the trunk of a robot bouncing on a spring leg: slip at |f_t| = mu f_n."""
    plant, state = _stance_plant(params, law)
    integrator = HybridIntegrator(plant)
    records = []
    u = plant.pack_input(np.zeros(3), np.zeros(3), F_ext=np.array([6.0, 2.0, 0.0]))
    ratios, t, dt = [], 0.0, 0.5e-3
    while t < 0.4 and not any(r.name == "slip" for r in records):
        integrator.advance(state, u, t, t + dt, records)
        t += dt
        if state.mode.sticking:
            f_c = plant.step(state, u, 0.0).aux[0:3]
            ratios.append(np.linalg.norm(f_c[0:2]) / f_c[2])
    slips = [r for r in records if r.name == "slip"]
    assert slips, [r.name for r in records]
    f_c = np.array(slips[0].info["f_c"])
    assert f_c[2] > 1.0  # a real load, not the end of the stance
    assert abs(np.linalg.norm(f_c[0:2]) / f_c[2] - law.mu) < 1e-5
    assert max(ratios[:-1]) < law.mu  # every stick sample before the event was inside the cone
    assert records[0].name == "touchdown"


def test_no_slip_when_friction_suffices(params):
    plant, state = _stance_plant(params, ContactLaw("rigid", mu=1.5))
    integrator = HybridIntegrator(plant)
    records = []
    u = plant.pack_input(np.zeros(3), np.zeros(3), F_ext=np.array([6.0, 2.0, 0.0]))
    t, dt, worst = 0.0, 0.5e-3, 0.0
    while t < 0.15:
        integrator.advance(state, u, t, t + dt, records)
        t += dt
        if state.mode.sticking:
            f_c = plant.step(state, u, 0.0).aux[0:3]
            worst = max(worst, np.linalg.norm(f_c[0:2]) / f_c[2])
    names = [r.name for r in records]
    assert "touchdown" in names and "slip" not in names
    assert 0.01 < worst < 1.5


# --------------------------------------------------------------------------- #
# Zeno guard (a bouncing ball with restitution: infinitely many impacts in finite time)
# --------------------------------------------------------------------------- #


@dataclass
class _BallPlant:
    """A 1D ball on the floor, x = (height, velocity); impact reverses velocity times e. Test-only plant."""

    restitution: float = 0.5
    name: str = "ball"
    resets: int = 0
    terrain: object = None
    _events: tuple = field(default=())

    def __post_init__(self):
        self._events = (Event("impact", 0, "falling", 1e-12, 1e-12, self._impact),)

    def _impact(self, state, u):
        state.x[1] = -self.restitution * state.x[1]
        state.x[0] = 0.0
        self.resets += 1
        return {}

    def events(self, mode, state=None):
        return self._events

    def mode_rank(self, mode):
        return 0

    def max_step(self, state):
        return 1e-3

    def step(self, state, u, h):
        z, v = state.x
        g = 9.81
        x = np.array([z + v * h - 0.5 * g * h * h, v - g * h])
        # The guard is the height, except right after an impact from the floor (v > 0).
        return StepOutput(x=x, guards=np.array([x[0]]), aux=np.zeros(1))

    def accept(self, state, out):
        state.x[:] = out.x


def test_zeno_guard_reports_and_advances():
    plant = _BallPlant()
    state = HybridState(x=np.array([0.2, 0.0]), mode=ContactMode.FLIGHT, frame=None, patch=0)
    integrator = HybridIntegrator(plant)
    records = []
    t = 0.0
    for _ in range(600):  # 1.2 s; the impacts accumulate at t = 3 sqrt(2 h / g) = 0.606 s
        integrator.advance(state, np.zeros(1), t, t + 0.002, records)
        t += 0.002
    zeno = [r for r in records if r.name == "zeno"]
    impacts = [r for r in records if r.name == "impact"]
    assert zeno, "the Zeno guard must report the impact accumulation"
    t_inf = math.sqrt(2 * 0.2 / 9.81) * (1 + 0.5) / (1 - 0.5)
    assert zeno[0].t < t_inf + 1e-3
    # The first impacts are exact (ballistic with restitution).
    t1 = math.sqrt(2 * 0.2 / 9.81)
    assert abs(impacts[0].t - t1) < 1e-9
    assert abs(impacts[1].t - (t1 + 2 * 0.5 * 9.81 * t1 / 9.81)) < 1e-9
    assert t == pytest.approx(1.2)


# --------------------------------------------------------------------------- #
# Terrain and scenario validation
# --------------------------------------------------------------------------- #


def test_terrain_field_heights_normals(params):
    terrain = Terrain(
        (
            Patch("bump", COMPLIANT, x_range=(0.0, 1.0), height=0.02, noise=HeightNoise(0.01, 0.5)),
            Patch("base", RIGID, slope=math.radians(10.0), slope_azimuth=math.radians(90.0)),
        )
    )
    field_ = terrain.realize(np.random.default_rng(3))
    assert field_.patch_index(0.5, 0.0) == 0 and field_.patch_index(1.5, 0.0) == 1
    # Slope along +y: dz/dy = tan 10 deg.
    assert field_.height(2.0, 1.0) == pytest.approx(math.tan(math.radians(10.0)))
    n = field_.normal(2.0, 1.0)
    assert n == pytest.approx([0.0, -math.sin(math.radians(10.0)), math.cos(math.radians(10.0))])
    # The noise gradient is the derivative of the noise height (central differences).
    x, y, e = 0.3, 0.2, 1e-6
    g = field_.gradient(x, y, 0)
    fd = [(field_.height(x + e, y, 0) - field_.height(x - e, y, 0)) / (2 * e),
          (field_.height(x, y + e, 0) - field_.height(x, y - e, 0)) / (2 * e)]  # fmt: skip
    assert g == pytest.approx(fd, abs=1e-7)
    heights = np.array([field_.height(x, 0.0, 0) - 0.02 for x in np.linspace(0, 1, 2001)])
    assert 0.004 < heights.std() < 0.02  # RMS about the 0.01 m asked


def test_terrain_rules():
    with pytest.raises(ValueError, match="last patch"):
        Terrain((Patch("a", RIGID, x_range=(0.0, 1.0)),))
    with pytest.raises(ValueError, match="mu"):
        ContactLaw("rigid", mu=-1.0)
    with pytest.raises(ValueError, match="kind"):
        ContactLaw("sticky", mu=1.0)
    with pytest.raises(ValueError, match="slope"):
        Patch("steep", RIGID, slope=math.radians(85.0))
    frame = ContactFrame.at(np.zeros(3), np.array([0.0, 0.3, 1.0]), 0)
    basis = np.vstack([frame.tangents, frame.normal])
    assert basis @ basis.T == pytest.approx(np.eye(3))


def test_scenario_errors_name_the_field(tmp_path):
    base = '[command]\nt_s = [0.0]\nv_x_mps = [0.0]\nv_y_mps = [0.0]\n[[terrain]]\nname = "f"\nlaw = "rigid"\nmu = 0.8\n'
    cases = {
        "duration_s = 1.0\nspeed = 3\n" + base: "speed: unknown key",
        "duration_s = -1.0\n" + base: "duration_s: must be positive",
        "duration_s = 1.0\nsensing = 'perfect'\n" + base: "sensing",
        "duration_s = 1.0\n" + base.replace('law = "rigid"', 'law = "rigid"\nstiffness_Npm = 3.0'): r"terrain\[0\].stiffness_Npm",
        "duration_s = 1.0\n" + base.replace("t_s = [0.0]", "t_s = [0.5]"): "command.t_s",
        "duration_s = 1.0\n" + base + '[[push]]\nstart_s = 0.1\nduration_s = 0.1\nforce_N = [1.0, 0.0]\npoint = "trunk"\n': r"push\[0\].force_N",
        "duration_s = 1.0\n" + base + '[[push]]\nstart_s = 0.1\nduration_s = 0.1\nforce_N = [1.0, 0.0, 0.0]\npoint = "nose"\n': r"push\[0\].point",
        "duration_s = 1.0\n[initial]\nrpy_deg = [70.0, 0.0, 0.0]\n" + base: r"initial.rpy_deg\[0\]",
        "duration_s = 1.0\n" + base.replace("mu = 0.8", 'mu = "high"'): r"terrain\[0\].mu",
    }
    for i, (text, message) in enumerate(cases.items()):
        path = tmp_path / f"bad{i}.toml"
        path.write_text(text)
        with pytest.raises(ScenarioError, match=message):
            load_scenario(str(path))
    with pytest.raises(FileNotFoundError, match="neither"):
        load_scenario("no_such_scenario")


def test_packaged_scenarios_load():
    for name in ("indoor", "outdoor", "push", "slope"):
        scenario = load_scenario(name)
        assert scenario.name == name and scenario.duration > 0
    indoor = load_scenario("indoor")
    v_y = [indoor.command.velocity(t)[1] for t in np.linspace(0, indoor.duration, 4701)]
    peaks = sorted(set(np.round(v_y, 6)))[-1]
    assert peaks == pytest.approx(1.6)
    assert max(v for v, t in zip(v_y, np.linspace(0, 9.4, 4701)) if t > 6.5) == pytest.approx(0.94)
    slope = load_scenario("slope")
    assert math.degrees(slope.terrain.patches[0].slope) == pytest.approx(30.0)
    push = load_scenario("push")
    lateral = [p for p in push.pushes if p.point == "trunk"][0]
    impulse = np.array(lateral.force) * lateral.duration
    assert impulse[0] / 3.75 == pytest.approx(1.4)


def test_initial_attitude_from_rpy(params, tmp_path):
    terrain = '[[terrain]]\nname = "floor"\nlaw = "rigid"\nmu = 0.8'
    path = _scenario_file(
        tmp_path,
        f'duration_s = 0.01\nsensing = "ideal"\n[initial]\nrpy_deg = [10.0, -5.0, 30.0]\n'
        f"[command]\nt_s = [0.0]\nv_x_mps = [0.0]\nv_y_mps = [0.0]\n{terrain}\n",
    )
    result = simulate(params, path, ControllerOff(), progress=False)
    R0 = result.log["R"][0]
    assert R0 == pytest.approx(np.asarray(so3.rpy_to_R(np.radians([10.0, -5.0, 30.0]))), abs=1e-12)
