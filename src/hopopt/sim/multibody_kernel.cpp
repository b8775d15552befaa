// Compiled step of the multibody plant (hopopt.sim.multibody_plant.MultibodyPlant).
//
// One call does what the Python reference path does with about a hundred
// Python-level calls: an RKMK4 step of the closed-loop Pinocchio model with
// the contact mode's foot force, and the guards and the auxiliary outputs at
// its end point. Every multibody quantity comes from the Pinocchio library
// itself (the explicit instantiations in libpinocchio_default that the Python
// bindings call): forwardKinematics, computeJointJacobians,
// updateFramePlacements, getFrameJacobian, constraintDynamics,
// getFrameClassicalAcceleration, integrate, dIntegrate, ccrba. The arithmetic
// around them is the reference path's, line by line (the same operations in
// the same order), with three differences that change the results only at
// the rounding level (checked to 1e-9 against the reference path by
// tests/test_multibody_speed.py):
//
// * the closed-loop response B = M_c^-1 G to the three unit foot forces is
//   solved with the factorization constraintDynamics has just made (one
//   triangular solve with three right-hand sides), where the reference path
//   calls constraintDynamics three more times and subtracts a0;
// * the linear solves are Eigen's partial-pivoting LU (the reference path:
//   LAPACK's, the same algorithm), the block-diagonal 15 x 15 dIntegrate
//   Jacobian one joint block at a time;
// * small products and dot products are Eigen's instead of numpy's.
//
// An evaluation is a pure function of (x, u, mode, contact frame, s_ref): the
// accelerations of the last end point are kept (keyed by those inputs' values)
// for the next step, and in flight they are computed only when a next step
// asks for them.
//
// Interface: plain C (ctypes), one input and one output array of doubles;
// the layout is in hopopt/sim/multibody_kernel.py (IN_*, OUT_*).

#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/constrained-dynamics.hpp>
#include <pinocchio/algorithm/joint-configuration.hpp>
#include <pinocchio/algorithm/centroidal.hpp>
#include <pinocchio/serialization.hpp>

#include <Eigen/LU>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <exception>
#include <memory>
#include <string>
#include <vector>

namespace
{
  using namespace pinocchio;
  using Eigen::Matrix3d;
  using Eigen::MatrixXd;
  using Eigen::Vector3d;
  using Eigen::VectorXd;

  // Input layout (keep in sync with multibody_kernel.py).
  constexpr int NX = 35, NQ = 17, NV = 15;
  constexpr int IN_X = 0, IN_U = 35, IN_MODE = 53, IN_ANCHOR = 54, IN_NORMAL = 57, IN_TANGENTS = 60,
                IN_LAW = 66, IN_SREF = 70, IN_KEY_END = 73, IN_H = 73, IN_PATCH = 74;
  constexpr int NOISE = 4;
  constexpr int IN_SIZE = IN_PATCH + 3 + 4 * NOISE;
  // Output layout: x1, then aux (f 3, foot 3, u_foot 3, height, closure), then guards (2).
  constexpr int OUT_X = 0, OUT_AUX = 35, OUT_GUARDS = 46, OUT_SIZE = 48;

  enum Mode
  {
    FLIGHT = 0,
    RIGID_STICK = 1,
    RIGID_SLIP = 2,
    COMPLIANT_STICK = 3,
    COMPLIANT_SLIP = 4
  };

  struct Constants
  {
    double baumgarte_rate, slip_regularization, spin_regularization;
    double kappa, thrust_tau, foot_spin_radius;
    bool spin_friction;
  };

  struct Evaluation
  {
    VectorXd a;
    Vector3d thrust_dot;
    Vector3d f, foot, u_foot;
    double height = 0.0, g0 = 0.0, g1 = 0.0, closure = 0.0;
  };

  struct Kernel
  {
    Model model;
    std::unique_ptr<Data> data;
    std::vector<RigidConstraintModel> cms;
    std::vector<RigidConstraintData> cds;
    ProximalSettings prox;
    FrameIndex trunk_id = 0, foot_id = 0;
    std::vector<std::pair<FrameIndex, FrameIndex>> knees;
    int hip_q[3] = {0, 0, 0}, hip_v[3] = {0, 0, 0};
    Matrix3d rotor_positions; // rows: rotors (B)
    Vector3d spins;
    Constants c{};

    // Workspaces
    VectorXd zero_nv, tau;
    Data::Matrix6x J_foot;
    MatrixXd rhs, dint;
    std::vector<std::pair<int, int>> joint_blocks; // (idx_v, nv) of each joint: dIntegrate is block diagonal

    // The accelerations of the last evaluated end point, keyed by its inputs.
    bool memo_valid = false;
    double memo_key[IN_KEY_END];
    VectorXd memo_a;
    Vector3d memo_td;

    std::string error;

    explicit Kernel(const std::string & text)
    {
      model.loadFromString(text);
      data.reset(new Data(model));
      zero_nv = VectorXd::Zero(model.nv);
      tau = VectorXd::Zero(model.nv);
      J_foot = Data::Matrix6x::Zero(6, model.nv);
      dint = MatrixXd::Zero(model.nv, model.nv);
      for (JointIndex j = 1; j < static_cast<JointIndex>(model.njoints); ++j)
        joint_blocks.emplace_back(model.joints[j].idx_v(), model.joints[j].nv());
      memo_a = VectorXd::Zero(model.nv);
      std::memset(memo_key, 0, sizeof(memo_key));
    }

    // Terrain height of the patch (params: height, grad x, grad y, amplitudes, kx, ky, phases).
    static double terrain_height(const double * P, double x, double y)
    {
      // Reference: P[0] + P[1] x + P[2] y + amplitudes @ sin(kx x + ky y + phase)
      double dot = 0.0;
      for (int k = 0; k < NOISE; ++k)
      {
        const double arg = P[3 + NOISE + k] * x + P[3 + 2 * NOISE + k] * y + P[3 + 3 * NOISE + k];
        dot += P[3 + k] * std::sin(arg);
      }
      return P[0] + P[1] * x + P[2] * y + dot;
    }

    double closure_residual() const
    {
      double worst = -1.0;
      for (const auto & pair : knees)
      {
        const Vector3d d = data->oMf[pair.first].translation() - data->oMf[pair.second].translation();
        worst = std::max(worst, d.cwiseAbs().maxCoeff());
      }
      return worst;
    }

    // The reference path's _evaluate: accelerations (and with full, the contact force, foot
    // kinematics, guards, closure residual) at one state. need_a: compute the accelerations
    // (always computed in contact modes, where the force needs them).
    void evaluate(
      const VectorXd & q,
      const VectorXd & v,
      const Vector3d & thrust,
      const double * in,
      bool full,
      bool need_a,
      Evaluation & out)
    {
      Data & d = *data;
      const int mode = static_cast<int>(in[IN_MODE]);
      const double * u = in + IN_U;
      bool has_external = false;
      for (int i = 6; i < 18; ++i)
        has_external = has_external || (u[i] != 0.0);
      const bool contact = mode != FLIGHT;
      if (full || contact || has_external)
      {
        forwardKinematics(model, d, q, v, zero_nv);
        computeJointJacobians(model, d); // from the placements just computed
        updateFramePlacements(model, d);
        J_foot.setZero();
        getFrameJacobian(model, d, foot_id, LOCAL_WORLD_ALIGNED, J_foot);
      }
      // Rotor wrench in the trunk frame, hip torques, external forces.
      const double t1 = thrust[0], t2 = thrust[1], t3 = thrust[2];
      const Vector3d arm = rotor_positions.transpose() * thrust;
      tau.setZero();
      tau[2] = t1 + t2 + t3;
      tau[3] = arm[1];
      tau[4] = -arm[0];
      tau[5] = -c.kappa * (spins[0] * t1 + spins[1] * t2 + spins[2] * t3);
      if (has_external)
      {
        const Matrix3d R = d.oMf[trunk_id].rotation();
        const Vector3d F_ext(u[6], u[7], u[8]), tau_ext(u[9], u[10], u[11]), F_point(u[12], u[13], u[14]),
          r_point(u[15], u[16], u[17]);
        const Vector3d F_body = R.transpose() * (F_ext + F_point);
        tau.segment<3>(0) += F_body;
        const Vector3d F_point_body = R.transpose() * F_point;
        tau.segment<3>(3) += R.transpose() * tau_ext + r_point.cross(F_point_body);
      }
      for (int i = 0; i < 3; ++i)
        tau[hip_v[i]] = u[i];
      if (need_a || contact)
        out.a = constraintDynamics(model, d, q, v, tau, cms, cds, prox);
      for (int i = 0; i < 3; ++i)
        out.thrust_dot[i] = (u[3 + i] - thrust[i]) / c.thrust_tau;
      if (!contact && !full)
        return;
      const auto J_f = J_foot.topRows<3>();
      out.foot = d.oMf[foot_id].translation();
      out.u_foot.noalias() = J_f * v;
      out.closure = full ? closure_residual() : 0.0;
      if (!contact)
      {
        const double * P = in + IN_PATCH;
        out.height = out.foot[2] - terrain_height(P, out.foot[0], out.foot[1]);
        out.f.setZero();
        out.g0 = out.height;
        out.g1 = 1.0;
        return;
      }
      const Vector3d gamma = getFrameClassicalAcceleration(model, d, foot_id, LOCAL_WORLD_ALIGNED).linear();
      const Vector3d n(in[IN_NORMAL], in[IN_NORMAL + 1], in[IN_NORMAL + 2]);
      const double mu = in[IN_LAW], stiffness = in[IN_LAW + 1], damping = in[IN_LAW + 2], exponent = in[IN_LAW + 3];
      const Vector3d omega_foot = J_foot.bottomRows<3>() * v;
      const double spin = n.dot(omega_foot);
      const double c_spin =
        c.spin_friction ? c.foot_spin_radius * mu * std::tanh(spin / c.spin_regularization) : 0.0;
      // G = J_f^T + J_w^T (-c_spin n n^T): the generalized forces of a unit foot force (with the spin friction's share).
      const Matrix3d nn = (-c_spin) * (n * n.transpose());
      const Eigen::Index m = d.constraint_chol.constraintDim();
      rhs.setZero(m + model.nv, 3);
      rhs.bottomRows(model.nv).noalias() = J_f.transpose();
      rhs.bottomRows(model.nv).noalias() += J_foot.bottomRows<3>().transpose() * nn;
      // B = M_c^-1 G with the KKT factorization of the evaluation just made (the rows of the
      // closure constraints have a zero right-hand side: B is the difference of two solutions).
      d.constraint_chol.solveInPlace(rhs);
      const auto B = rhs.bottomRows(model.nv);
      const Matrix3d W = J_f * B;
      const Vector3d a_foot0 = J_f * out.a + gamma;
      const double kp = c.baumgarte_rate * c.baumgarte_rate, kd = 2 * c.baumgarte_rate;
      const Vector3d anchor(in[IN_ANCHOR], in[IN_ANCHOR + 1], in[IN_ANCHOR + 2]);
      const Vector3d s_ref(in[IN_SREF], in[IN_SREF + 1], in[IN_SREF + 2]);
      const Vector3d e = out.foot - anchor;
      const Vector3d & u_foot = out.u_foot;
      Vector3d f;
      if (mode == RIGID_STICK)
      {
        const Vector3d b = -kd * u_foot - kp * e - a_foot0;
        f = W.partialPivLu().solve(b);
        const double f_n = f.dot(n);
        out.g0 = f_n;
        out.g1 = mu * f_n - (f - f_n * n).norm();
        out.height = e.dot(n);
      }
      else if (mode == RIGID_SLIP)
      {
        const double u_n = u_foot.dot(n);
        const Vector3d u_t = u_foot - u_n * n;
        Vector3d s = u_t + c.slip_regularization * s_ref;
        s = s / s.norm();
        const Vector3d direction = n - mu * s;
        const double f_n =
          (-kd * u_n - kp * e.dot(n) - n.dot(a_foot0)) / (n.transpose() * W).dot(direction);
        f = f_n * direction;
        out.g0 = f_n;
        out.g1 = u_t.dot(s_ref);
        out.height = e.dot(n);
      }
      else
      {
        const double pen = -e.dot(n);
        const double pen_dot = -u_foot.dot(n);
        const double d_pos = std::max(pen, 0.0);
        const double power = std::pow(d_pos, exponent);
        const double f_n = std::max(0.0, stiffness * power + damping * power * pen_dot);
        out.height = -pen;
        if (mode == COMPLIANT_STICK)
        {
          Eigen::Matrix<double, 3, 2> T;
          T.col(0) = Vector3d(in[IN_TANGENTS], in[IN_TANGENTS + 1], in[IN_TANGENTS + 2]);
          T.col(1) = Vector3d(in[IN_TANGENTS + 3], in[IN_TANGENTS + 4], in[IN_TANGENTS + 5]);
          const Vector3d pushed = a_foot0 + W * (f_n * n);
          const Eigen::Vector2d rhs_t = -kd * (T.transpose() * u_foot) - kp * (T.transpose() * e) - T.transpose() * pushed;
          const Eigen::Matrix2d WT = T.transpose() * W * T;
          const Eigen::Vector2d f_t = WT.partialPivLu().solve(rhs_t);
          f = f_n * n + T * f_t;
          out.g0 = pen;
          out.g1 = mu * f_n - f_t.norm();
        }
        else
        {
          const Vector3d u_t = u_foot - u_foot.dot(n) * n;
          Vector3d s = u_t + c.slip_regularization * s_ref;
          s = s / s.norm();
          f = f_n * (n - mu * s);
          out.g0 = pen;
          out.g1 = u_t.dot(s_ref);
        }
      }
      out.f = f;
      out.a.noalias() += B * f;
    }

    // xi_dot = dint^-1 v. dIntegrate is block diagonal (each joint's configuration moves with its
    // own velocity only): partial-pivoting LU per joint block, which is what the LU of the whole
    // matrix does (its pivots stay in the block and the updates of the other rows are by zeros).
    void solve_tangent(const VectorXd & v, VectorXd & out) const
    {
      out.resize(model.nv);
      for (const auto & block : joint_blocks)
      {
        const int i = block.first, n = block.second;
        if (n == 1)
          out[i] = v[i] / dint(i, i);
        else if (n == 3)
          out.segment<3>(i) = Eigen::Matrix3d(dint.block<3, 3>(i, i)).partialPivLu().solve(v.segment<3>(i));
        else if (n == 6)
          out.segment<6>(i) =
            Eigen::Matrix<double, 6, 6>(dint.block<6, 6>(i, i)).partialPivLu().solve(v.segment<6>(i));
        else
          out.segment(i, n) = MatrixXd(dint.block(i, i, n, n)).partialPivLu().solve(v.segment(i, n));
      }
    }

    bool memo_matches(const double * key) const
    {
      return memo_valid && std::memcmp(memo_key, key, sizeof(memo_key)) == 0;
    }

    void memo_store(const double * key, const Evaluation & ev)
    {
      std::memcpy(memo_key, key, sizeof(memo_key));
      memo_a = ev.a;
      memo_td = ev.thrust_dot;
      memo_valid = true;
    }

    // RKMK4 step of h seconds from in[IN_X] (the reference path's step).
    void step(const double * in, double * out)
    {
      // Plain vectors (not maps or blocks): the library's explicit instantiations take VectorXd.
      const Eigen::Map<const VectorXd> x0(in + IN_X, NX);
      const VectorXd q0 = x0.segment(0, NQ);
      const VectorXd v0 = x0.segment(NQ, NV);
      const Vector3d t0 = x0.segment<3>(NQ + NV);
      const double h = in[IN_H];
      Eigen::Map<VectorXd> x1(out + OUT_X, NX);
      const bool flight = static_cast<int>(in[IN_MODE]) == FLIGHT;

      // k1: the accelerations at x0 (kept from the previous step's end point when it is this state).
      Evaluation ev;
      VectorXd k_a(NV);
      Vector3d k_t;
      double key[IN_KEY_END];
      std::memcpy(key, in, sizeof(key));
      if (h == 0.0)
      {
        evaluate(q0, v0, t0, in, true, !flight, ev);
        if (!flight)
          memo_store(key, ev);
        x1 = x0;
      }
      else
      {
        if (memo_matches(key))
        {
          k_a = memo_a;
          k_t = memo_td;
        }
        else
        {
          evaluate(q0, v0, t0, in, false, true, ev);
          k_a = ev.a;
          k_t = ev.thrust_dot;
        }
        VectorXd xi_dots[4], accs[4];
        Vector3d thrust_dots[4];
        xi_dots[0] = v0;
        accs[0] = k_a;
        thrust_dots[0] = k_t;
        VectorXd xi(NV), v(NV), q(NQ);
        Vector3d thrust;
        const double fractions[3] = {0.5, 0.5, 1.0};
        for (int s = 0; s < 3; ++s)
        {
          const double fh = fractions[s] * h;
          xi = fh * xi_dots[s];
          v = v0 + fh * accs[s];
          thrust = t0 + fh * thrust_dots[s];
          integrate(model, q0, xi, q);
          evaluate(q, v, thrust, in, false, true, ev);
          dIntegrate(model, q0, xi, dint, ARG1);
          solve_tangent(v, xi_dots[s + 1]);
          accs[s + 1] = ev.a;
          thrust_dots[s + 1] = ev.thrust_dot;
        }
        const double w6 = h / 6.0;
        xi = w6 * (((xi_dots[0] + 2.0 * xi_dots[1]) + 2.0 * xi_dots[2]) + xi_dots[3]);
        const VectorXd v1 = v0 + w6 * (((accs[0] + 2.0 * accs[1]) + 2.0 * accs[2]) + accs[3]);
        const Vector3d t1 =
          t0 + w6 * (((thrust_dots[0] + 2.0 * thrust_dots[1]) + 2.0 * thrust_dots[2]) + thrust_dots[3]);
        integrate(model, q0, xi, q);
        x1.segment(0, NQ) = q;
        x1.segment(NQ, NV) = v1;
        x1.segment<3>(NQ + NV) = t1;
        // The end point: guards and aux (and in contact its accelerations, the next step's k1).
        std::memcpy(key, x1.data(), sizeof(double) * NX);
        evaluate(q, v1, t1, in, true, !flight, ev);
        if (!flight)
          memo_store(key, ev);
      }
      out[OUT_AUX + 0] = ev.f[0];
      out[OUT_AUX + 1] = ev.f[1];
      out[OUT_AUX + 2] = ev.f[2];
      out[OUT_AUX + 3] = ev.foot[0];
      out[OUT_AUX + 4] = ev.foot[1];
      out[OUT_AUX + 5] = ev.foot[2];
      out[OUT_AUX + 6] = ev.u_foot[0];
      out[OUT_AUX + 7] = ev.u_foot[1];
      out[OUT_AUX + 8] = ev.u_foot[2];
      out[OUT_AUX + 9] = ev.height;
      out[OUT_AUX + 10] = ev.closure;
      out[OUT_GUARDS + 0] = ev.g0;
      out[OUT_GUARDS + 1] = ev.g1;
    }

    // Everything the loop reads of a state between steps, in one pass: the sensors' sample as the
    // reference path's state_vector, p (3), v (3, W), R (9, row-major), omega (3, B), hip angles (3),
    // hip rates (3); then the rest of the reference path's log_vector: thrust (3), whole-robot CoM
    // (3), centroidal angular momentum (3, W), knee-coincidence residual (1); then the foot in the
    // trunk frame B (3, the workspace check) and whether x is finite (1.0 or 0.0; if not, the
    // kinematic quantities are NaN).
    void sample(const double * x, double * out)
    {
      Data & d = *data;
      bool finite = true;
      for (int i = 0; i < NX; ++i)
        finite = finite && std::isfinite(x[i]);
      const VectorXd q = Eigen::Map<const VectorXd>(x, NQ);
      const VectorXd v_pin = Eigen::Map<const VectorXd>(x + NQ, NV);
      const Eigen::Quaterniond quat(x[6], x[3], x[4], x[5]); // Pinocchio order (x, y, z, w)
      const Matrix3d R = quat.toRotationMatrix();
      const Vector3d p(x[0], x[1], x[2]), v_body(x[NQ], x[NQ + 1], x[NQ + 2]);
      const Vector3d v = R * v_body;
      for (int i = 0; i < 3; ++i)
      {
        out[i] = p[i];
        out[3 + i] = v[i];
        for (int j = 0; j < 3; ++j)
          out[6 + 3 * i + j] = R(i, j);
        out[15 + i] = x[NQ + 3 + i];
        out[18 + i] = x[hip_q[i]];
        out[21 + i] = x[NQ + hip_v[i]];
        out[24 + i] = x[NQ + NV + i];
      }
      const double nan = std::nan("");
      for (int i = 27; i < 37; ++i)
        out[i] = nan;
      out[37] = finite ? 1.0 : 0.0;
      if (!finite)
        return;
      ccrba(model, d, q, v_pin);
      for (int i = 0; i < 3; ++i)
      {
        out[27 + i] = d.com[0][i];
        out[30 + i] = d.hg.angular()[i];
      }
      framesForwardKinematics(model, d, q);
      out[33] = closure_residual();
      const Vector3d p_foot = R.transpose() * (d.oMf[foot_id].translation() - p);
      out[34] = p_foot[0];
      out[35] = p_foot[1];
      out[36] = p_foot[2];
    }
  };

  template<typename F>
  int guarded(Kernel * k, F && f)
  {
    try
    {
      f();
      return 0;
    }
    catch (const std::exception & err)
    {
      k->error = err.what();
      return 1;
    }
  }
} // namespace

extern "C" {

__attribute__((visibility("default"))) int mb_input_size()
{
  return IN_SIZE;
}

__attribute__((visibility("default"))) int mb_output_size()
{
  return OUT_SIZE;
}

// model_text: Model.saveToString(); closures: n x (joint1, joint2, p1 (3), p2 (3), Kp, Kd) with identity
// rotations (CONTACT_3D, LOCAL); frames: trunk, foot, n_knees x (upper, lower); hips: q indices (3), v indices (3);
// rotors: positions (9, row per rotor), spins (3); constants: kappa, thrust_tau, foot_spin_radius,
// spin_friction (0/1), baumgarte_rate, slip_regularization, spin_regularization; prox: accuracy, mu, max_iter.
__attribute__((visibility("default"))) void * mb_create(
  const char * model_text,
  int n_closures,
  const double * closures,
  int n_knees,
  const long * frames,
  const long * hips,
  const double * rotors,
  const double * constants,
  const double * prox,
  char * error,
  int error_size)
{
  try
  {
    std::unique_ptr<Kernel> k(new Kernel(std::string(model_text)));
    for (int i = 0; i < n_closures; ++i)
    {
      const double * cl = closures + 10 * i;
      const SE3 M1(Matrix3d::Identity(), Vector3d(cl[2], cl[3], cl[4]));
      const SE3 M2(Matrix3d::Identity(), Vector3d(cl[5], cl[6], cl[7]));
      RigidConstraintModel cm(
        CONTACT_3D, k->model, static_cast<JointIndex>(cl[0]), M1, static_cast<JointIndex>(cl[1]), M2, LOCAL);
      cm.m_baumgarte_parameters = RigidConstraintModel::BaumgarteCorrectorParameters(cl[8], cl[9]);
      k->cms.push_back(cm);
    }
    for (const auto & cm : k->cms)
      k->cds.emplace_back(cm);
    initConstraintDynamics(k->model, *k->data, k->cms, k->cds);
    k->prox = ProximalSettings(prox[0], prox[1], static_cast<int>(prox[2]));
    k->trunk_id = static_cast<FrameIndex>(frames[0]);
    k->foot_id = static_cast<FrameIndex>(frames[1]);
    for (int i = 0; i < n_knees; ++i)
      k->knees.emplace_back(static_cast<FrameIndex>(frames[2 + 2 * i]), static_cast<FrameIndex>(frames[3 + 2 * i]));
    for (int i = 0; i < 3; ++i)
    {
      k->hip_q[i] = static_cast<int>(hips[i]);
      k->hip_v[i] = static_cast<int>(hips[3 + i]);
    }
    for (int i = 0; i < 3; ++i)
    {
      for (int j = 0; j < 3; ++j)
        k->rotor_positions(i, j) = rotors[3 * i + j];
      k->spins[i] = rotors[9 + i];
    }
    k->c.kappa = constants[0];
    k->c.thrust_tau = constants[1];
    k->c.foot_spin_radius = constants[2];
    k->c.spin_friction = constants[3] != 0.0;
    k->c.baumgarte_rate = constants[4];
    k->c.slip_regularization = constants[5];
    k->c.spin_regularization = constants[6];
    if (k->model.nq != NQ || k->model.nv != NV)
      throw std::runtime_error("the model has nq, nv != 17, 15");
    return k.release();
  }
  catch (const std::exception & err)
  {
    std::strncpy(error, err.what(), static_cast<size_t>(error_size - 1));
    error[error_size - 1] = '\0';
    return nullptr;
  }
}

__attribute__((visibility("default"))) void mb_destroy(void * handle)
{
  delete static_cast<Kernel *>(handle);
}

__attribute__((visibility("default"))) int mb_step(void * handle, const double * in, double * out)
{
  Kernel * k = static_cast<Kernel *>(handle);
  return guarded(k, [&] { k->step(in, out); });
}

__attribute__((visibility("default"))) int mb_sample(void * handle, const double * x, double * out)
{
  Kernel * k = static_cast<Kernel *>(handle);
  return guarded(k, [&] { k->sample(x, out); });
}

__attribute__((visibility("default"))) const char * mb_error(void * handle)
{
  return static_cast<Kernel *>(handle)->error.c_str();
}

} // extern "C"
