"""3-RSR leg report: workspace, Jacobian conditioning, force capacity, Raibert reach, centroidal inertia.

`leg_report(params, out_dir)` computes everything from `Leg3RSR` (nothing is
assumed), writes `leg_report.png`, `leg_report.pdf` and `leg_report.json` into
`out_dir` and returns a `LegReport` whose `table()` is what `hopopt leg report`
prints.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from hopopt.fileio import write_json_atomically
from hopopt.hfa.planner import HFAPlanner
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.models.multibody import MultibodyRobot
from hopopt.params import Params

# Azimuths at which the workspace is sliced: toward chain 1 (90 deg), away from
# it, i.e. between chains 2 and 3 (270 deg), and half-way (0 deg). The 3-fold
# symmetry and each chain's mirror plane map every other direction into this
# range.
_SLICE_AZIMUTHS_DEG = (90.0, 0.0, 270.0)


@dataclass(frozen=True)
class StanceRow:
    """One leg length straight below the CoM (trunk level)."""

    leg_length_m: float
    hip_angles_deg: tuple[float, float, float]
    jacobian_condition: float
    vertical_force_capacity_N: float
    vertical_law_at_rest_N: float  # eq:push_impedance_energy at p_z = l, p_z_dot = 0 (bottom of stance)


@dataclass
class LegReport:
    """Numbers of the leg report; lengths in m, forces in N, angles in deg."""

    leg_length_range_vertical_m: tuple[float, float]
    stance: list[StanceRow]
    touchdown_force_demand_N: float
    raibert_reach_m: dict[str, float]  # max horizontal offset on the |p| = l0 sphere, per azimuth
    raibert_offset_examples_m: dict[str, float]
    workspace_slices: dict[str, dict[str, list[float]]] = field(repr=False)
    centroidal_inertia: dict[str, list[float]] = field(default_factory=dict)  # from the multibody model
    figure_path: str = ""
    raibert_clip_m: float = math.inf  # radius the controller clips the offsets to, min(l0, hfa.touchdown_offset_max)

    @property
    def min_force_capacity_N(self) -> float:
        return min(r.vertical_force_capacity_N for r in self.stance)

    def table(self) -> str:
        lines = [
            "3-RSR leg report (trunk level, foot straight below the CoM)",
            f"reachable leg length straight down: [{self.leg_length_range_vertical_m[0]:.4f}, "
            f"{self.leg_length_range_vertical_m[1]:.4f}] m",
            "",
            f"{'l (m)':>8} {'q1 q2 q3 (deg)':>22} {'cond(J)':>9} {'F_z max (N)':>12} {'law at rest (N)':>16}",
        ]
        for r in self.stance:
            q = " ".join(f"{x:6.2f}" for x in r.hip_angles_deg)
            lines.append(f"{r.leg_length_m:8.4f} {q:>22} {r.jacobian_condition:9.2f} {r.vertical_force_capacity_N:12.1f} {r.vertical_law_at_rest_N:16.1f}")
        margin = self.min_force_capacity_N / self.touchdown_force_demand_N
        lines += [
            "",
            f"vertical law at touchdown (eq:push_impedance_energy, falling from h_des): "
            f"{self.touchdown_force_demand_N:.1f} N; smallest capacity over stance "
            f"{self.min_force_capacity_N:.1f} N ({margin:.2f}x)",
            "'law at rest' is the vertical law at the bottom of stance (p_z = l, zero velocity); where it",
            "exceeds F_z max the allocator must scale f_cz_des down (eq:stance_force_qp torque bound)",
            "Raibert reach: largest horizontal foot offset on the |p_foot| = l0 sphere",
        ]
        for k, v in self.raibert_reach_m.items():
            lines.append(f"  azimuth {k:>6}: {v:.4f} m")
        ci = self.centroidal_inertia
        lines += [
            "Centroidal inertia of the multibody model (principal moments, kg m^2):",
            f"  extended flight (foot at l0):      {np.array2string(np.array(ci['principal_flight']), precision=5)}",
            f"  compressed stance ({1e3 * ci['compression_m']:.1f} mm):  {np.array2string(np.array(ci['principal_stance']), precision=5)}",
            f"  relative variation (%):            {np.array2string(100 * np.array(ci['relative_variation']), precision=2)}",
            f"  CoM shift in B at stance (mm):     {np.array2string(1e3 * np.array(ci['com_offset_stance_m']), precision=2, suppress_small=True)}",
        ]
        clip = self.raibert_clip_m
        lines.append(f"Raibert offsets eq:s2s_raibert for example velocities (v, v_des), before the clip at {clip:.3f} m:")
        for k, v in self.raibert_offset_examples_m.items():
            note = f"  (clipped to {math.copysign(clip, v):+.4f} m)" if abs(v) > clip else ""
            lines.append(f"  {k:>22}: {v:+.4f} m{note}")
        return "\n".join(lines)


def _vertical_range_at(leg: Leg3RSR, x: float, y: float, z_grid: np.ndarray) -> tuple[float, float] | None:
    ok = [leg.reachable([x, y, z]) for z in z_grid]
    if not any(ok):
        return None
    idx = np.flatnonzero(ok)
    return float(z_grid[idx[-1]]), float(z_grid[idx[0]])  # (highest z, lowest z)


def _raibert_reach(leg: Leg3RSR, azimuth: float) -> float:
    """Largest r with (r cos a, r sin a, -sqrt(l0^2 - r^2)) reachable (bisection)."""
    l0 = leg.l0

    def ok(r):
        return leg.reachable([r * math.cos(azimuth), r * math.sin(azimuth), -math.sqrt(l0**2 - r**2)])

    lo, hi = 0.0, l0 * (1 - 1e-9)
    if ok(hi):
        return hi
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def touchdown_force_demand(planner: HFAPlanner, params: Params) -> float:
    """f_cz_des of `eq:push_impedance_energy` at the touchdown detection after a fall from h_des."""
    p_z = params.robot.l0 - params.hfa.delta_td
    v_z = -math.sqrt(2 * params.robot.gravity * (params.hfa.h_des - p_z))
    return planner.vertical_force(p_z, v_z).f_cz_des


def leg_report(params: Params, out_dir: str | Path) -> LegReport:
    """Compute the leg report and write its figure and JSON into `out_dir`."""
    leg = Leg3RSR(params)
    planner = HFAPlanner(params)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    l_range = leg.leg_length_range([0, 0, -1])
    stance = []
    for length in np.linspace(params.robot.l0 - 0.08, params.robot.l0, 9):
        q = leg.ik([0, 0, -length])
        stance.append(
            StanceRow(
                leg_length_m=float(length),
                hip_angles_deg=tuple(float(x) for x in np.degrees(q)),
                jacobian_condition=float(np.linalg.cond(leg.jacobian(q))),
                vertical_force_capacity_N=leg.vertical_force_capacity([0, 0, -length]),
                vertical_law_at_rest_N=planner.vertical_force(length, 0.0).f_cz_des,
            )
        )

    z_grid = np.linspace(-0.62, -0.05, 300)
    slices = {}
    for az in _SLICE_AZIMUTHS_DEG:
        a = math.radians(az)
        offsets, z_top, z_bottom, cond = [], [], [], []
        for r in np.linspace(0.0, 0.48, 97):
            rng = _vertical_range_at(leg, r * math.cos(a), r * math.sin(a), z_grid)
            if rng is None:
                continue
            offsets.append(float(r))
            z_top.append(rng[0])
            z_bottom.append(rng[1])
            p_mid = [r * math.cos(a), r * math.sin(a), 0.5 * (rng[0] + rng[1])]
            cond.append(float(np.linalg.cond(leg.jacobian(leg.ik(p_mid)))))
        slices[f"{az:g} deg"] = {"offset_m": offsets, "z_top_m": z_top, "z_bottom_m": z_bottom, "cond_mid": cond}

    reach = {f"{az:g} deg": _raibert_reach(leg, math.radians(az)) for az in _SLICE_AZIMUTHS_DEG}
    k_v, k_r = params.hfa.k_v, params.hfa.k_r
    examples = {
        f"v=1.6, v_des=1.6 m/s": k_v * 1.6 - k_r * 1.6,
        f"v=1.6, v_des=0 m/s": k_v * 1.6,
        f"v=0, v_des=1.6 m/s": -k_r * 1.6,
        f"v=1.4 (push), v_des=0": k_v * 1.4,
    }
    report = LegReport(
        leg_length_range_vertical_m=l_range,
        stance=stance,
        touchdown_force_demand_N=touchdown_force_demand(planner, params),
        raibert_reach_m=reach,
        raibert_offset_examples_m=examples,
        workspace_slices=slices,
        raibert_clip_m=min(params.robot.l0, params.hfa.touchdown_offset_max),
    )
    inertia = MultibodyRobot(params).centroidal_inertia_report()
    report.centroidal_inertia = {
        "compression_m": float(inertia.compression),
        "principal_flight": inertia.principal_flight.tolist(),
        "principal_stance": inertia.principal_stance.tolist(),
        "relative_variation": inertia.relative_variation.tolist(),
        "com_offset_stance_m": inertia.com_offset_stance.tolist(),
    }
    report.figure_path = str(_plot(report, params, out))
    write_json_atomically(out / "leg_report.json", asdict(report))
    return report


def _plot(report: LegReport, params: Params, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 8), constrained_layout=True)
    ax = axes[0, 0]
    for name, s in report.workspace_slices.items():
        r = np.array(s["offset_m"])
        ax.fill_between(r, s["z_bottom_m"], s["z_top_m"], alpha=0.25, label=f"azimuth {name}")
    theta = np.linspace(0, math.pi / 2, 100)
    ax.plot(params.robot.l0 * np.sin(theta), -params.robot.l0 * np.cos(theta), "k--", label="|p_foot| = l0")
    ax.set(xlabel="horizontal foot offset (m)", ylabel="foot z in B (m)", title="Reachable workspace slices")
    ax.set_aspect("equal")
    ax.legend(fontsize=8)

    l = [r.leg_length_m for r in report.stance]
    ax = axes[0, 1]
    ax.plot(l, [r.vertical_force_capacity_N for r in report.stance], "o-", label="capacity within tau_max")
    ax.plot(l, [r.vertical_law_at_rest_N for r in report.stance], "s-", color="tab:orange", label="vertical law at rest (p_z = l)")
    ax.axhline(report.touchdown_force_demand_N, color="r", ls="--", label="vertical law at touchdown")
    ax.axvline(params.robot.l0, color="k", ls=":", label="l0")
    ax.set(xlabel="leg length l (m)", ylabel="vertical force (N)", title="Vertical force capacity over stance")
    ax.legend(fontsize=8)

    ax = axes[1, 0]
    ax.plot(l, [r.jacobian_condition for r in report.stance], "o-", label="straight down")
    ax.set(xlabel="leg length l (m)", ylabel="cond(J)", title="Jacobian condition number")
    ax2 = ax.twiny()
    for name, s in report.workspace_slices.items():
        ax2.plot(s["offset_m"], s["cond_mid"], "--", label=f"mid-height, azimuth {name}")
    ax2.set_xlabel("horizontal offset (m), dashed")
    ax2.legend(fontsize=7, loc="upper left")

    ax = axes[1, 1]
    names = list(report.raibert_reach_m)
    ax.bar(names, [report.raibert_reach_m[n] for n in names], color="tab:green", alpha=0.7, label="reach on |p| = l0")
    for i, (k, v) in enumerate(report.raibert_offset_examples_m.items()):
        ax.axhline(abs(v), ls=":", lw=1, color=f"C{i}", label=f"|offset| at {k}")
    ax.set(ylabel="horizontal offset (m)", title="Raibert foot-placement reach")
    ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Pro-OMEGA2 3-RSR leg")
    png = out / "leg_report.png"
    fig.savefig(png, dpi=120)
    fig.savefig(out / "leg_report.pdf")
    plt.close(fig)
    return png
