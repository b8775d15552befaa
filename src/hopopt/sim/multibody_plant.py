"""The multibody plant: Pinocchio model with the leg's link masses and the 3-RSR loop closures.

`MultibodyPlant` (also importable from `hopopt.sim.plant`, and built by
`make_plant("multibody", ...)`) shares the plant interface, the contact modes,
the events and the reset maps with the SRB plant (`hopopt.sim.plant`); this
module holds its dynamics. Two implementations of the same step:

* the compiled step (default): `hopopt.sim.multibody_kernel`, one C++ call
  per RKMK4 step against the Pinocchio library of the `pin` wheel (built once
  and cached; about 20 us per 1 ms flight step, four `constraintDynamics`);
* the reference path (`reference=True`, and the fallback when the kernel
  cannot be built): the straightforward Python, one Pinocchio call at a time.

Both give the same trajectory to rounding: the compiled step solves the
foot's closed-loop response with the factorization of the evaluation it has
(the reference path calls `constraintDynamics` three more times and
subtracts), and its small linear solves and products are Eigen's instead of
numpy's; tests/test_multibody_speed.py compares the two on random states and
modes and over a closed-loop second of `indoor` (1e-9).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from hopopt.models._casadi import BufferedFunction
from hopopt.params import Params
from hopopt.sim.contact import ContactMode, TerrainField
from hopopt.sim.plant import (
    BAUMGARTE_RATE,
    NAUX,
    NU,
    SLIP_REGULARIZATION,
    SPIN_REGULARIZATION,
    HybridState,
    InitialCondition,
    KinematicSample,
    SRBPlant,
    StepOutput,
    TrueState,
    _check_plant_arguments,
    _ContactResets,
    _cross3,
    _state_signals,
)

__all__ = ["MultibodyPlant"]

_warned_unavailable = False


class MultibodyPlant(_ContactResets):
    """Multibody plant: Pinocchio model with the leg's link masses and the 3-RSR loop closures.

    `hopopt.models.multibody.MultibodyRobot` gives the model (free-flyer
    trunk with rigid rotors, three RSR chains, two CONTACT_3D loop closures,
    hip armature). Every dynamics evaluation is one `pinocchio.constraintDynamics`
    with the two closures (ProximalSettings with mu = 0: an exact KKT solve),
    Baumgarte-stabilized (`CLOSURE_BAUMGARTE`), plus, in contact modes, the
    response B = M_c^-1 G of the closed-loop system to a unit foot force
    (G = J_foot^T, plus the spin friction's share), so the foot's Delassus
    matrix W = J_foot B and every contact mode, guard, impact and reset is
    the SRB plant's, with the leg's inertia. The loops are re-projected
    (`MultibodyRobot.project`, momentum preserving) whenever the
    knee-coincidence residual exceeds 1e-9 m, so the drift stays below 1e-6 m.

    Integration: RKMK4 on the configuration manifold, q(xi) = integrate(q0, xi)
    with xi_dot = dIntegrate_dv(q0, xi)^-1 v, 1 ms in flight, 0.5 ms on rigid
    ground, less on stiff compliant ground (as the SRB plant).

    State x (35,) = (q_pin (17,), v_pin (15,), thrust (3,)); the logged p, R,
    v, omega are the trunk frame B's (origin at the whole-robot CoM of the
    reference pose), and `com`, `h_ang` (centroidal angular momentum about the
    actual CoM, world) are logged too. External forces enter as generalized
    forces through the trunk's and the foot's frame Jacobians; the rotors sit
    on the trunk (`params.robot.rotors`). The spin friction resists the foot
    link's own spin about the normal (the SRB plant, having no foot link, uses
    the trunk's); `spin_friction=False` removes it from both.

    Implementation (module docstring): the compiled step of
    `hopopt.sim.multibody_kernel` by default; `reference=True` runs the
    Python reference path (B from three more `constraintDynamics` calls), which
    is also the fallback, with a warning, when the kernel cannot be built
    (`kernel_unavailable` says why; `HOPOPT_NO_JIT=1` forces it).
    """

    name = "multibody"
    CLOSURE_BAUMGARTE = (1e4, 200.0)  # Kp (1/s^2), Kd (1/s): 100 rad/s, critically damped
    CLOSURE_PROJECTION = 1e-9  # m

    def __init__(
        self,
        params: Params,
        terrain: TerrainField,
        step_scale: float = 1.0,
        spin_friction: bool = True,
        robot=None,
        reference: bool = False,
    ):
        import pinocchio as pin

        from hopopt.models.multibody import MultibodyRobot

        _check_plant_arguments(params, terrain, step_scale)
        if not isinstance(reference, bool):
            raise TypeError(f"reference must be a bool (got {type(reference).__name__})")
        self._pin = pin
        self.params = params
        self.terrain = terrain
        self.robot = robot if robot is not None else MultibodyRobot(params)
        self.leg = self.robot.leg
        self.model = self.robot.model
        self.data = self.model.createData()
        self.nq, self.nv = self.model.nq, self.model.nv
        self.cms = self.robot.constraint_models
        for cm in self.cms:
            cm.setBaumgarteCorrectorParameters(pin.BaumgarteCorrectorParameters(*self.CLOSURE_BAUMGARTE))
        self.cds = self.robot.create_constraint_datas(self.cms)
        pin.initConstraintDynamics(self.model, self.data, self.cms, self.cds)
        self.prox = pin.ProximalSettings(1e-12, 0.0, 1)
        self.LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        lay = self.robot.layout
        self.hip_q, self.hip_v = list(lay.hip_q), list(lay.hip_v)
        self.foot_id = self.robot.frame_id("foot")
        self.trunk_id = self.robot.frame_id("trunk")
        self.knee_frames = [(self.robot.frame_id(f"knee_{i}"), self.robot.frame_id(f"knee_{i}_lower")) for i in (2, 3)]
        rotors = params.robot.rotors
        self.rotor_positions = np.array(rotors.positions)
        self.spins = np.array(rotors.spin_directions)
        self.kappa = rotors.drag_torque_ratio
        self.thrust_tau = rotors.time_constant
        self.step_scale = float(step_scale)
        if not isinstance(spin_friction, bool):
            raise TypeError(f"spin_friction must be a bool (got {type(spin_friction).__name__})")
        self.spin_friction = spin_friction
        self.foot_spin_radius = params.robot.leg.foot_spin_radius  # m, rho_s
        self.mass = params.robot.mass
        self.gravity = params.robot.gravity
        self.nx = self.nq + self.nv + 3
        self.log_size = 34
        self.zero_input = np.zeros(NU)
        self._zero_nv = np.zeros(self.nv)
        self._cache = None  # reference path: (x bytes, u id, mode, frame id, s_ref bytes, evaluation)
        self._u_terms = None
        self._max_step_compliant = {}
        self._build_events()
        self.reference = reference
        self.kernel_unavailable: str | None = None
        self._kernel = None if reference else self._load_kernel()
        self._kernel_frame = None  # the ContactFrame whose geometry is in the kernel's input (held: ids are not reused)
        self._kernel_patch = None
        self._reach = BufferedFunction(self.leg.functions["leg_ik"])  # the workspace check's IK, on buffers
        self._hip_height = self.leg.geometry.hip_height
        self._sample_key = None  # state bytes of the cached sample
        self._sample = None  # (KinematicSample, log row, foot in B, finite)

    def _load_kernel(self):
        global _warned_unavailable
        from hopopt.sim.multibody_kernel import KernelUnavailable, MultibodyKernel

        try:
            return MultibodyKernel(self)
        except KernelUnavailable as err:
            self.kernel_unavailable = str(err)
            if not _warned_unavailable:
                warnings.warn(f"hopopt.sim: the multibody plant's compiled step is unavailable ({err}); "
                              "running the Python reference path (same trajectory, slower)", stacklevel=3)  # fmt: skip
                _warned_unavailable = True
            return None

    # ------------------------------------------------------------------ #
    # Dynamics
    # ------------------------------------------------------------------ #

    pack_input = staticmethod(SRBPlant.pack_input)

    def step(self, state: HybridState, u: np.ndarray, h: float) -> StepOutput:
        """RKMK4 step of h seconds in the current mode (state is not modified)."""
        kernel = self._kernel
        if kernel is None:
            return self._step_reference(state, u, h)
        inp = kernel.inp
        inp[0:35] = state.x
        inp[35:53] = u
        mode = state.mode
        inp[53] = mode
        if mode is not ContactMode.FLIGHT:
            frame = state.frame
            if frame is not self._kernel_frame:
                law = self.terrain.patches[frame.patch].law
                inp[54:57] = frame.anchor
                inp[57:60] = frame.normal
                inp[60:66] = frame.tangents.ravel()
                inp[66:70] = (law.mu, law.stiffness, law.damping, law.exponent)
                self._kernel_frame = frame
            inp[70:73] = state.s_ref
        patch = state.patch
        if patch != self._kernel_patch:
            inp[74:] = self.terrain.params[patch]
            self._kernel_patch = patch
        inp[73] = h
        out = kernel.step().copy()  # x1 (35), aux (11), guards (2): the StepOutput's arrays are views of this copy
        aux = out[35:46]
        if mode is ContactMode.FLIGHT and len(self.terrain.patches) > 1:
            guards = np.array([out[46], *self._patch_guards(aux[3:6], patch)])
        else:
            guards = out[46:48]
        return StepOutput(x=out[0:35], guards=guards, aux=aux)

    def accept(self, state: HybridState, out: StepOutput) -> bool:
        """Take the step's end point; re-project the loops when they drifted (returns True then); update s_ref."""
        state.x = out.x.copy()
        projected = False
        if out.aux[NAUX] > self.CLOSURE_PROJECTION:
            nq, nv = self.nq, self.nv
            projection = self.robot.project(state.x[:nq], state.x[nq : nq + nv], tol=1e-12)
            state.x[:nq], state.x[nq : nq + nv] = projection.q, projection.v
            self._cache = None
            projected = True
        self._update_slip_reference(state, out)
        return projected

    def _contact_mobility(self, state: HybridState) -> np.ndarray:
        """The foot's contact mobility W (3, 3) at the current configuration."""
        W, _ = self._delassus(state)
        return W

    # --- the reference path (the straightforward Python, one Pinocchio call at a time) --- #

    def _input_terms(self, u: np.ndarray):
        """Per-input constants (cached by the array's identity: u is not modified in place)."""
        if self._u_terms is not None and self._u_terms[0] is u:
            return self._u_terms[1]
        has_external = bool(np.any(u[6:18] != 0.0))
        terms = (u[0:3].copy(), u[3:6].copy(), has_external, u[6:9].copy(), u[9:12].copy(), u[12:15].copy(), u[15:18].copy())
        self._u_terms = (u, terms)
        return terms

    def _evaluate(self, q, v, thrust, u, mode, frame, s_ref, full=False):
        """Accelerations (and with full=True the contact force, foot kinematics, guards) at one state."""
        pin, model, data = self._pin, self.model, self.data
        pin.forwardKinematics(model, data, q, v, self._zero_nv)
        pin.computeJointJacobians(model, data)  # from the placements just computed
        pin.updateFramePlacements(model, data)
        R = data.oMf[self.trunk_id].rotation
        J_foot = pin.getFrameJacobian(model, data, self.foot_id, self.LWA)
        tau_m, thrust_cmd, has_external, F_ext, tau_ext, F_point, r_point = self._input_terms(u)
        # Rotor wrench in the trunk frame (the free-flyer's LOCAL coordinates take body-frame
        # wrenches about the trunk origin directly): sum_i r_i x e3 t_i and the drag about e3.
        t1, t2, t3 = thrust.tolist()
        arm = self.rotor_positions.T @ thrust
        tau = np.zeros(self.nv)
        tau[2] = t1 + t2 + t3
        tau[3] = arm[1]
        tau[4] = -arm[0]
        tau[5] = -self.kappa * (self.spins[0] * t1 + self.spins[1] * t2 + self.spins[2] * t3)
        if has_external:
            F_body = R.T @ (F_ext + F_point)
            tau[0:3] += F_body
            tau[3:6] += R.T @ tau_ext + _cross3(r_point, R.T @ F_point)
        tau[self.hip_v] = tau_m
        a0 = pin.constraintDynamics(model, data, q, v, tau, self.cms, self.cds, self.prox).copy()
        thrust_dot = (thrust_cmd - thrust) / self.thrust_tau
        if mode is ContactMode.FLIGHT and not full:
            return a0, thrust_dot
        J_f = J_foot[:3]
        foot = data.oMf[self.foot_id].translation.copy()
        u_foot = J_f @ v
        closure = 0.0
        if full:
            closure = max(
                float(np.max(np.abs(data.oMf[a].translation - data.oMf[b].translation))) for a, b in self.knee_frames
            )
        if mode is ContactMode.FLIGHT:
            height = foot[2] - self.terrain.height(float(foot[0]), float(foot[1]), self._patch_for_eval)
            return a0, thrust_dot, np.zeros(3), foot, u_foot, height, (height, 1.0), closure
        gamma = pin.getFrameClassicalAcceleration(model, data, self.foot_id, self.LWA).linear.copy()
        law = self.terrain.patches[frame.patch].law
        n = frame.normal
        spin = float(n @ (J_foot[3:] @ v))
        c_spin = self.foot_spin_radius * law.mu * math.tanh(spin / SPIN_REGULARIZATION) if self.spin_friction else 0.0
        G = J_f.T + J_foot[3:].T @ (-c_spin * np.outer(n, n))
        B = np.empty((self.nv, 3))
        for i in range(3):
            B[:, i] = pin.constraintDynamics(model, data, q, v, tau + G[:, i], self.cms, self.cds, self.prox) - a0
        W = J_f @ B
        a_foot0 = J_f @ a0 + gamma
        kp, kd = BAUMGARTE_RATE**2, 2 * BAUMGARTE_RATE
        e = foot - frame.anchor
        if mode is ContactMode.RIGID_STICK:
            f = np.linalg.solve(W, -kd * u_foot - kp * e - a_foot0)
            f_n = float(f @ n)
            guards = (f_n, law.mu * f_n - float(np.linalg.norm(f - f_n * n)))
            height = float(e @ n)
        elif mode is ContactMode.RIGID_SLIP:
            u_n = float(u_foot @ n)
            u_t = u_foot - u_n * n
            s = u_t + SLIP_REGULARIZATION * s_ref
            s = s / np.linalg.norm(s)
            direction = n - law.mu * s
            f_n = (-kd * u_n - kp * float(e @ n) - float(n @ a_foot0)) / float(n @ W @ direction)
            f = f_n * direction
            guards = (f_n, float(u_t @ s_ref))
            height = float(e @ n)
        else:
            d = -float(e @ n)
            d_dot = -float(u_foot @ n)
            d_pos = max(d, 0.0)
            f_n = max(0.0, law.stiffness * d_pos**law.exponent + law.damping * d_pos**law.exponent * d_dot)
            height = -d
            if mode is ContactMode.COMPLIANT_STICK:
                T = frame.tangents.T
                rhs = -kd * (T.T @ u_foot) - kp * (T.T @ e) - T.T @ (a_foot0 + W @ (f_n * n))
                f_t = np.linalg.solve(T.T @ W @ T, rhs)
                f = f_n * n + T @ f_t
                guards = (d, law.mu * f_n - float(np.linalg.norm(f_t)))
            else:
                u_t = u_foot - float(u_foot @ n) * n
                s = u_t + SLIP_REGULARIZATION * s_ref
                s = s / np.linalg.norm(s)
                f = f_n * (n - law.mu * s)
                guards = (d, float(u_t @ s_ref))
        if not full:
            return a0 + B @ f, thrust_dot
        return a0 + B @ f, thrust_dot, f, foot, u_foot, height, guards, closure

    def _eval_state(self, x, u, state):
        key = (x.tobytes(), id(u), state.mode, id(state.frame), state.patch, state.s_ref.tobytes())
        if self._cache is not None and self._cache[0] == key and self._cache[1] is u:
            return self._cache[2]
        self._patch_for_eval = state.patch
        q, v, thrust = x[: self.nq], x[self.nq : self.nq + self.nv], x[self.nq + self.nv :]
        result = self._evaluate(q, v, thrust, u, state.mode, state.frame, state.s_ref, full=True)
        self._cache = (key, u, result)
        return result

    def _step_reference(self, state: HybridState, u: np.ndarray, h: float) -> StepOutput:
        """The reference path's RKMK4 step (state is not modified)."""
        pin, model = self._pin, self.model
        nq, nv = self.nq, self.nv
        x0 = state.x
        q0, v0, t0 = x0[:nq], x0[nq : nq + nv], x0[nq + nv :]
        k_a, k_t, *_ = self._eval_state(x0, u, state)
        if h == 0.0:
            x1 = x0.copy()
        else:
            self._patch_for_eval = state.patch
            xi_dots, accs, thrust_dots = [v0], [k_a], [k_t]
            for fraction in (0.5, 0.5, 1.0):
                xi = fraction * h * xi_dots[-1]
                v = v0 + fraction * h * accs[-1]
                thrust = t0 + fraction * h * thrust_dots[-1]
                q = pin.integrate(model, q0, xi)
                a, t_dot = self._evaluate(q, v, thrust, u, state.mode, state.frame, state.s_ref)
                J = pin.dIntegrate(model, q0, xi, pin.ArgumentPosition.ARG1)
                xi_dots.append(np.linalg.solve(J, v))
                accs.append(a)
                thrust_dots.append(t_dot)
            w = (1.0, 2.0, 2.0, 1.0)
            xi = h / 6.0 * sum(c * k for c, k in zip(w, xi_dots))
            v1 = v0 + h / 6.0 * sum(c * k for c, k in zip(w, accs))
            t1 = t0 + h / 6.0 * sum(c * k for c, k in zip(w, thrust_dots))
            q1 = pin.integrate(model, q0, xi)
            x1 = np.concatenate([q1, v1, t1])
        _, _, f, foot, u_foot, height, guards, closure = self._eval_state(x1, u, state)
        aux = np.concatenate([f, foot, u_foot, [height], [closure]])
        guard_array = np.array(guards, dtype=float)
        if state.mode is ContactMode.FLIGHT and len(self.terrain.patches) > 1:
            guard_array = np.concatenate([guard_array[:1], self._patch_guards(foot, state.patch)])
        return StepOutput(x=x1, guards=guard_array, aux=aux[:NAUX + 1])

    # ------------------------------------------------------------------ #
    # Kinematics for resets and logging
    # ------------------------------------------------------------------ #

    def reset(self, initial: InitialCondition) -> HybridState:
        """Assemble the closed loops at the hip angles, set the twist, project onto the constraint manifold."""
        R = np.asarray(initial.R, dtype=float)
        q = self.robot.assemble(np.asarray(initial.q, float), base_position=np.asarray(initial.p, float), base_rotation=R)
        v = np.zeros(self.nv)
        v[0:3] = R.T @ np.asarray(initial.v, float)
        v[3:6] = initial.omega
        v[self.hip_v] = initial.qd
        v[list(self.robot.layout.passive_v)] = self.robot.passive_velocity_map(q) @ np.asarray(initial.qd, float)
        projection = self.robot.project(q, v)
        x = np.concatenate([projection.q, projection.v, np.asarray(initial.thrust, float)])
        state = HybridState(x=x, mode=ContactMode.FLIGHT, frame=None, patch=0)
        foot, _ = self._foot_kinematics(state)
        state.patch = self.terrain.patch_index(float(foot[0]), float(foot[1]))
        if foot[2] - self.terrain.height(float(foot[0]), float(foot[1]), state.patch) <= 0:
            raise ValueError("initial condition: the foot starts below the ground; start in flight")
        return state

    def _foot_kinematics(self, state: HybridState):
        pin, model, data = self._pin, self.model, self.data
        q, v = state.x[: self.nq], state.x[self.nq : self.nq + self.nv]
        pin.forwardKinematics(model, data, q, v)
        pin.updateFramePlacements(model, data)
        foot = data.oMf[self.foot_id].translation.copy()
        u_foot = pin.getFrameVelocity(model, data, self.foot_id, self.LWA).linear.copy()
        return foot, u_foot

    def _delassus(self, state: HybridState):
        """Foot Delassus matrix W = J_foot B and the closed-loop response B (nv, 3) to a unit foot force."""
        pin, model, data = self._pin, self.model, self.data
        nq, nv = self.nq, self.nv
        q, v = state.x[:nq], state.x[nq : nq + nv]
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        J_f = pin.getFrameJacobian(model, data, self.foot_id, self.LWA)[:3]
        tau = np.zeros(nv)
        a0 = pin.constraintDynamics(model, data, q, v, tau, self.cms, self.cds, self.prox).copy()
        B = np.empty((nv, 3))
        for i in range(3):
            B[:, i] = pin.constraintDynamics(model, data, q, v, tau + J_f[i], self.cms, self.cds, self.prox) - a0
        W = J_f @ B
        x = state.x
        cache_owner = self

        def apply_impulse(P):
            x[nq : nq + nv] += B @ P
            cache_owner._cache = None

        self._cache = None
        return W, apply_impulse

    def _contact_force(self, state: HybridState, u: np.ndarray) -> np.ndarray:
        return self.step(state, u, 0.0).aux[0:3].copy()

    def state_vector(self, state: HybridState) -> KinematicSample:
        """The sampled rigid-body and joint state (what the sensors see).

        With the compiled step the sample of a state is kept while its values
        are the same (its arrays are shared by the callers: do not modify them).
        """
        if self._kernel is None:
            return self._state_vector_reference(state.x)
        return self._compiled_sample(state.x)[0]

    def _compiled_sample(self, x: np.ndarray):
        """(KinematicSample, log row, foot in B, finite) of x from the kernel, kept while x has the same values."""
        key = x.tobytes()
        if key != self._sample_key:
            out = self._kernel.sample(x).copy()
            sample = KinematicSample(out[0:3], out[3:6], out[6:15].reshape(3, 3), out[15:18], out[18:21], out[21:24])
            self._sample = (sample, out[0:34], out[34:37], bool(out[37]))
            self._sample_key = key
        return self._sample

    def _state_vector_reference(self, x: np.ndarray) -> KinematicSample:
        q, v = x[: self.nq], x[self.nq : self.nq + self.nv]
        R = self._pin.Quaternion(q[3:7]).toRotationMatrix()  # Pinocchio order (x, y, z, w)
        return KinematicSample(q[0:3].copy(), R @ v[0:3], R, v[3:6].copy(), q[self.hip_q].copy(), v[self.hip_v].copy())

    def true_state(self, state: HybridState, u: np.ndarray | None = None) -> TrueState:
        aux = self.step(state, self.zero_input if u is None else u, 0.0).aux
        s = self.state_vector(state)
        foot = aux[3:6].copy()
        return TrueState(
            p=s.p.copy(), v=s.v.copy(), R=s.R.copy(), omega=s.omega.copy(), q=s.q.copy(), qd=s.qd.copy(),
            thrust=state.x[self.nq + self.nv :].copy(), p_foot=s.R.T @ (foot - s.p), foot=foot,
            foot_velocity=aux[6:9].copy(), f_c=aux[0:3].copy(), mode=state.mode,
        )  # fmt: skip

    def log_vector(self, state: HybridState) -> np.ndarray:
        x = state.x
        if self._kernel is not None:
            return self._compiled_sample(x)[1].copy()
        s = self.state_vector(state)
        pin, model, data = self._pin, self.model, self.data
        q, v = x[: self.nq], x[self.nq : self.nq + self.nv]
        pin.ccrba(model, data, q, v)
        com = data.com[0].copy()
        h_ang = np.array(data.hg.angular)
        pin.framesForwardKinematics(model, data, q)
        closure = max(float(np.max(np.abs(data.oMf[a].translation - data.oMf[b].translation))) for a, b in self.knee_frames)
        return np.concatenate([s.p, s.v, s.R.ravel(), s.omega, s.q, s.qd, x[self.nq + self.nv :], com, h_ang, [closure]])

    def log_signals(self, x: np.ndarray, aux: np.ndarray) -> dict[str, np.ndarray]:
        signals = _state_signals(
            p=x[:, 0:3], v=x[:, 3:6], R=x[:, 6:15].reshape(-1, 3, 3), omega=x[:, 15:18], q=x[:, 18:21],
            qd=x[:, 21:24], thrust=x[:, 24:27], aux=aux[:, :NAUX],
        )  # fmt: skip
        signals.update({"com": x[:, 27:30], "h_ang": x[:, 30:33], "closure_residual": x[:, 33]})
        return signals

    def check(self, state: HybridState) -> str | None:
        """Why the state is outside the plant's domain (non-finite, leg outside its workspace), or None."""
        x = state.x
        if self._kernel is None:
            if not np.isfinite(x).all():
                return "plant: non-finite state"
            s = self.state_vector(state)
            foot, _ = self._foot_kinematics(state)
            reachable = self.leg.reachable(s.R.T @ (foot - s.p))
        else:
            _, _, p_foot, finite = self._compiled_sample(x)
            if not finite:
                return "plant: non-finite state"
            reachable = bool(self._reach(p_foot)[1] >= 0 and p_foot[2] < self._hip_height)  # = Leg3RSR.reachable
        if not reachable:
            return "plant: the foot left the 3-RSR workspace"
        return None
