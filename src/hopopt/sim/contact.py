"""Terrain (flat, slope, height steps, patches with height noise) and the point-foot contact laws.

Terrain
-------
A `Terrain` is an ordered tuple of `Patch`es. The patch under a world point
(x, y) is the first one whose axis-aligned rectangle `x_range` x `y_range`
contains it; the last patch must cover the whole plane (both ranges infinite),
so every point has exactly one patch. A patch's surface is

    z = height + tan(slope) * (x cos(azimuth) + y sin(azimuth)) + noise(x, y),

a plane through (0, 0, height) rising along the azimuth (slope of any angle
below 80 deg), plus an optional smooth height-noise field: a sum of
`HeightNoise.components` plane waves with random directions, wave numbers
around 2 pi / wavelength and phases, scaled to the requested RMS amplitude
(drawn from the run's seed, so the field is part of the reproducible run).
Different `height`s on neighbouring patches are height steps.

Contact laws (per patch)
------------------------
Both laws are unilateral (the ground never pulls) with Coulomb friction of
coefficient `mu` in two modes, stick and slip:

* ``rigid``: at touchdown a plastic impact zeroes the foot's velocity with an
  impulse inside the friction cone (`plastic_impact`); if no impulse inside the
  cone can stop the foot it slides with the impulse on the cone's edge. In
  stance the foot is held by a bilateral point constraint (stick) or a normal
  constraint with the friction force -mu f_n s_hat opposing the slip
  direction s_hat (slip); the plant computes the constraint force.
  Liftoff happens when the normal constraint force reaches zero.
* ``compliant``: Hunt-Crossley normal force `f_n = max(0, k d^n + c d^n d_dot)`
  for a penetration d >= 0 (`hunt_crossley_sx`); it starts at zero at first
  contact (no impulse), never pulls, and the contact ends when d returns to
  zero. Tangentially the foot sticks (a tangential constraint) or slips with
  -mu f_n s_hat. Units: k in N/m^n, c in N s/m^(n+1).

During one stance the contact uses the tangent plane of the surface at the
touchdown point (`ContactFrame`): the foot slips millimetres to centimetres,
far below the wavelengths of the height noise, so the plane is exact to second
order in the slip distance. Patch boundaries are events only in flight (they
change the surface the foot will land on); a patch is latched for the whole
stance it was touched down on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import casadi as ca
import numpy as np

__all__ = [
    "ContactMode",
    "ContactLaw",
    "HeightNoise",
    "Patch",
    "Terrain",
    "TerrainField",
    "ContactFrame",
    "ImpactResult",
    "plastic_impact",
    "hunt_crossley_sx",
    "NOISE_COMPONENTS",
    "PATCH_PARAMS",
    "patch_height_sx",
]

NOISE_COMPONENTS = 4  # plane waves per noise field (fixed so that one CasADi Function serves every patch)
PATCH_PARAMS = 3 + 4 * NOISE_COMPONENTS  # (height, grad_x, grad_y, amplitudes, k_x, k_y, phases)


class ContactMode(IntEnum):
    """The plant's contact mode (logged as its integer value)."""

    FLIGHT = 0
    RIGID_STICK = 1
    RIGID_SLIP = 2
    COMPLIANT_STICK = 3
    COMPLIANT_SLIP = 4

    @property
    def in_contact(self) -> bool:
        return self is not ContactMode.FLIGHT

    @property
    def sticking(self) -> bool:
        return self in (ContactMode.RIGID_STICK, ContactMode.COMPLIANT_STICK)


def _positive(name: str, value, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise TypeError(f"{name} must be a number (got {type(value).__name__})")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        rule = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name} must be finite and {rule} (got {value!r})")
    return value


@dataclass(frozen=True)
class ContactLaw:
    """Contact law of a patch.

    kind: "rigid" or "compliant"; mu: Coulomb friction coefficient (-);
    stiffness k (N/m^exponent), damping c (N s/m^(exponent+1)) and exponent n
    (-) of the Hunt-Crossley force, used only by "compliant".
    """

    kind: str
    mu: float
    stiffness: float = 0.0
    damping: float = 0.0
    exponent: float = 1.0

    def __post_init__(self):
        if self.kind not in ("rigid", "compliant"):
            raise ValueError(f"law.kind must be 'rigid' or 'compliant' (got {self.kind!r})")
        _positive("law.mu", self.mu)
        if self.kind == "compliant":
            _positive("law.stiffness", self.stiffness)
            _positive("law.damping", self.damping, allow_zero=True)
            if not (1.0 <= _positive("law.exponent", self.exponent) <= 3.0):
                raise ValueError(f"law.exponent must be in [1, 3] (got {self.exponent})")

    @property
    def rigid(self) -> bool:
        return self.kind == "rigid"


@dataclass(frozen=True)
class HeightNoise:
    """Smooth random height field: RMS amplitude (m) and dominant wavelength (m)."""

    amplitude: float
    wavelength: float

    def __post_init__(self):
        _positive("noise.amplitude", self.amplitude, allow_zero=True)
        _positive("noise.wavelength", self.wavelength)


@dataclass(frozen=True)
class Patch:
    """A terrain patch: region, surface and contact law (world frame, m, rad)."""

    name: str
    law: ContactLaw
    x_range: tuple[float, float] = (-math.inf, math.inf)
    y_range: tuple[float, float] = (-math.inf, math.inf)
    height: float = 0.0  # m, surface height at (0, 0) before noise
    slope: float = 0.0  # rad, inclination of the plane
    slope_azimuth: float = 0.0  # rad, uphill direction measured from +x
    noise: HeightNoise | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("patch.name must be a non-empty string")
        if not isinstance(self.law, ContactLaw):
            raise TypeError(f"patch {self.name!r}: law must be a ContactLaw")
        for axis in ("x_range", "y_range"):
            lo, hi = getattr(self, axis)
            if not (lo < hi) or math.isnan(lo) or math.isnan(hi):
                raise ValueError(f"patch {self.name!r}: {axis} must be (low, high) with low < high (got {(lo, hi)})")
        if not math.isfinite(self.height):
            raise ValueError(f"patch {self.name!r}: height must be finite")
        if not (0.0 <= self.slope < math.radians(80.0)):
            raise ValueError(f"patch {self.name!r}: slope must be in [0, 80) deg (got {math.degrees(self.slope):.3g} deg)")
        if not math.isfinite(self.slope_azimuth):
            raise ValueError(f"patch {self.name!r}: slope_azimuth must be finite")

    @property
    def unbounded(self) -> bool:
        return all(math.isinf(v) for v in (*self.x_range, *self.y_range))

    def contains(self, x: float, y: float) -> bool:
        return self.x_range[0] <= x < self.x_range[1] and self.y_range[0] <= y < self.y_range[1]

    def inside_margin(self, x: float, y: float) -> float:
        """Signed distance-like margin (m): > 0 inside the rectangle, < 0 outside (min over the four edges)."""
        return min(x - self.x_range[0], self.x_range[1] - x, y - self.y_range[0], self.y_range[1] - y)


@dataclass(frozen=True)
class Terrain:
    """Ordered patches; the first containing a point wins; the last must cover the plane."""

    patches: tuple[Patch, ...]

    def __post_init__(self):
        patches = tuple(self.patches)
        object.__setattr__(self, "patches", patches)
        if not patches:
            raise ValueError("terrain.patches must contain at least one patch")
        if not patches[-1].unbounded:
            raise ValueError(
                f"terrain.patches: the last patch ({patches[-1].name!r}) must cover the whole plane "
                "(x_range and y_range infinite) so that every point has a patch"
            )
        names = [p.name for p in patches]
        if len(set(names)) != len(names):
            raise ValueError(f"terrain.patches: names must be unique (got {names})")

    @staticmethod
    def flat(law: ContactLaw, height: float = 0.0) -> "Terrain":
        return Terrain((Patch("ground", law, height=height),))

    def patch_index(self, x: float, y: float) -> int:
        for i, patch in enumerate(self.patches):
            if patch.contains(x, y):
                return i
        return len(self.patches) - 1

    def realize(self, rng: np.random.Generator) -> "TerrainField":
        """Draw the height-noise fields (one stream of the run's seed) and return the evaluable terrain."""
        return TerrainField(self, rng)


def patch_height_sx(x, y, params):
    """Surface height (SX) of a patch at (x, y); params (PATCH_PARAMS,) as packed by `TerrainField`."""
    K = NOISE_COMPONENTS
    z = params[0] + params[1] * x + params[2] * y
    for k in range(K):
        z = z + params[3 + k] * ca.sin(params[3 + K + k] * x + params[3 + 2 * K + k] * y + params[3 + 3 * K + k])
    return z


class TerrainField:
    """A `Terrain` with its noise drawn: heights, gradients, normals, patch parameters (numpy)."""

    def __init__(self, terrain: Terrain, rng: np.random.Generator):
        self.terrain = terrain
        K = NOISE_COMPONENTS
        packed = []
        for patch in terrain.patches:
            grad = math.tan(patch.slope) * np.array([math.cos(patch.slope_azimuth), math.sin(patch.slope_azimuth)])
            amplitude = np.zeros(K)
            kx = np.zeros(K)
            ky = np.zeros(K)
            phase = np.zeros(K)
            if patch.noise is not None and patch.noise.amplitude > 0:
                # K waves of equal RMS share: sum of K sines of amplitude a has RMS a sqrt(K / 2).
                amplitude[:] = patch.noise.amplitude * math.sqrt(2.0 / K)
                k0 = 2 * math.pi / patch.noise.wavelength
                wave_number = k0 * rng.uniform(0.7, 1.4, K)
                direction = rng.uniform(0.0, 2 * math.pi, K)
                kx[:] = wave_number * np.cos(direction)
                ky[:] = wave_number * np.sin(direction)
                phase[:] = rng.uniform(0.0, 2 * math.pi, K)
            packed.append(np.concatenate([[patch.height, grad[0], grad[1]], amplitude, kx, ky, phase]))
        self.params = np.array(packed)  # (n_patches, PATCH_PARAMS)
        self.params.setflags(write=False)

    @property
    def patches(self) -> tuple[Patch, ...]:
        return self.terrain.patches

    def patch_index(self, x: float, y: float) -> int:
        return self.terrain.patch_index(x, y)

    def height(self, x: float, y: float, index: int | None = None) -> float:
        """Surface height (m) at (x, y) on patch `index` (default: the patch there)."""
        P = self.params[self.patch_index(x, y) if index is None else index]
        K = NOISE_COMPONENTS
        arg = P[3 + K : 3 + 2 * K] * x + P[3 + 2 * K : 3 + 3 * K] * y + P[3 + 3 * K :]
        return float(P[0] + P[1] * x + P[2] * y + P[3 : 3 + K] @ np.sin(arg))

    def gradient(self, x: float, y: float, index: int | None = None) -> np.ndarray:
        """(dz/dx, dz/dy) of the surface of patch `index` at (x, y)."""
        P = self.params[self.patch_index(x, y) if index is None else index]
        K = NOISE_COMPONENTS
        kx, ky = P[3 + K : 3 + 2 * K], P[3 + 2 * K : 3 + 3 * K]
        c = P[3 : 3 + K] * np.cos(kx * x + ky * y + P[3 + 3 * K :])
        return np.array([P[1] + c @ kx, P[2] + c @ ky])

    def normal(self, x: float, y: float, index: int | None = None) -> np.ndarray:
        """Unit upward surface normal (3,) at (x, y)."""
        gx, gy = self.gradient(x, y, index)
        n = np.array([-gx, -gy, 1.0])
        return n / np.linalg.norm(n)

    def heights(self, xy: np.ndarray) -> np.ndarray:
        """Heights (m) under an (N, 2) array of points, each on its own patch."""
        return np.array([self.height(float(x), float(y)) for x, y in xy])


@dataclass(frozen=True)
class ContactFrame:
    """Local contact geometry latched at touchdown (world frame).

    anchor (3,) m: touchdown point (stick: where the foot is held; the
    tangent plane passes through it); normal (3,) unit upward; tangents (2, 3)
    orthonormal rows spanning the plane; patch: index of the patch.
    """

    anchor: np.ndarray
    normal: np.ndarray
    tangents: np.ndarray
    patch: int

    @staticmethod
    def at(point: np.ndarray, normal: np.ndarray, patch: int) -> "ContactFrame":
        n = np.asarray(normal, dtype=float)
        n = n / np.linalg.norm(n)
        # First tangent: world x projected on the plane (y if x is nearly normal).
        seed = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        t1 = seed - (seed @ n) * n
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        return ContactFrame(anchor=np.array(point, dtype=float), normal=n, tangents=np.array([t1, t2]), patch=int(patch))


def hunt_crossley_sx(d, d_dot, stiffness, damping, exponent):
    """Hunt-Crossley normal force (SX, N): max(0, k d^n + c d^n d_dot) for penetration d (m), rate d_dot (m/s).

    d is clamped at zero first, so a foot a hair above the surface gets no
    force and d^n stays real.
    """
    d_pos = ca.fmax(d, 0)
    d_n = d_pos**exponent
    return ca.fmax(0, stiffness * d_n + damping * d_n * d_dot)


@dataclass(frozen=True)
class ImpactResult:
    """Plastic impact at touchdown (world frame).

    impulse (3,) N s on the robot at the foot; u_plus (3,) foot velocity after
    the impact (m/s); sliding: True when the impulse is on the friction cone's
    edge and the foot keeps a tangential velocity; slip_direction (3,) unit
    tangential slip direction when sliding (zeros otherwise);
    painleve: True when no sliding impulse exists (the normal effective mass
    is negative along the friction direction); the impact then sticks with the
    unconstrained impulse and the plant reports it.
    """

    impulse: np.ndarray
    u_plus: np.ndarray
    sliding: bool
    slip_direction: np.ndarray
    painleve: bool = False


def _same_sign(x: float, y: float) -> bool:
    """np.sign(x) == np.sign(y) for two Python floats (False when either is NaN), without numpy's per-call cost."""
    return x == x and y == y and (x > 0) == (y > 0) and (x < 0) == (y < 0)


def plastic_impact(W: np.ndarray, u_minus: np.ndarray, normal: np.ndarray, mu: float) -> ImpactResult:
    """Plastic impact of a point foot with Coulomb friction.

    W (3, 3): Delassus matrix J_c M^-1 J_c^T (foot velocity change per unit
    impulse, m/s per N s), u_minus (3,) foot velocity before the impact, normal
    (3,) unit surface normal, mu friction coefficient. The stick impulse
    P = -W^-1 u_minus is taken when it lies in the cone |P_t| <= mu P_n.
    Otherwise the foot slides: P = P_n (n - mu s) with u_plus . n = 0 and s
    the unit direction of the tangential post-impact velocity. Writing s by
    its angle in the tangent plane makes that a scalar equation (u_plus,t
    parallel to s); it is bracketed on a 1 deg grid and bisected to machine
    precision. Every such solution dissipates energy (P . (u_minus + u_plus)
    / 2 = -mu P_n |u_plus,t| / 2 + P . u_minus / 2 <= 0); when the coupling
    in W admits several, the most dissipative is taken. When none exists
    (n^T W (n - mu s) <= 0 for the needed s: Painleve's paradox) the stick
    impulse is used and `painleve` is set.
    """
    n = np.asarray(normal, dtype=float)
    P = -np.linalg.solve(W, u_minus)
    P_n = float(P @ n)
    P_t = P - P_n * n
    if P_n >= 0 and np.linalg.norm(P_t) <= mu * P_n:
        return ImpactResult(P, u_minus + W @ P, False, np.zeros(3))
    frame = ContactFrame.at(np.zeros(3), n, 0)
    t1, t2 = frame.tangents
    u_n = float(u_minus @ n)

    def sliding(theta, cross_only=False):
        cos, sin = np.cos(theta), np.sin(theta)
        s = cos[..., None] * t1 + sin[..., None] * t2
        direction = n - mu * s
        WD = direction @ W.T
        denominator = WD @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            impulse_n = -u_n / denominator
        u_plus = u_minus + impulse_n[..., None] * WD
        ut_1, ut_2 = u_plus @ t1, u_plus @ t2  # tangential post-impact velocity
        cross = ut_1 * sin - ut_2 * cos
        if cross_only:  # the bisection needs only the sign of the cross term
            return cross
        along = ut_1 * cos + ut_2 * sin
        ok = (denominator > 1e-12) & (impulse_n >= 0) & (along > 0)
        return cross, ok, impulse_n, s, u_plus

    grid = np.linspace(0.0, 2 * np.pi, 361)
    cross, ok, _, _, _ = sliding(grid)
    sign = np.sign(cross)
    brackets = np.flatnonzero(ok[:-1] & ok[1:] & (sign[:-1] != sign[1:]))  # valid at both ends, a sign change
    best = None
    for k in brackets.tolist():
        a, b, fa = grid[k], grid[k + 1], float(cross[k])
        for _ in range(60):
            m = 0.5 * (a + b)
            fm = float(sliding(np.array(m), cross_only=True))
            if _same_sign(fm, fa):
                a, fa = m, fm
            else:
                b = m
        theta = np.array(0.5 * (a + b))
        _, valid, impulse_n, s, u_plus = sliding(theta)
        if not valid:
            continue
        impulse = float(impulse_n) * (n - mu * s)
        loss = -(impulse @ u_minus + 0.5 * impulse @ W @ impulse)
        if best is None or loss > best[0]:
            best = (loss, impulse, u_plus, s)
    if best is None:
        return ImpactResult(P, u_minus + W @ P, False, np.zeros(3), painleve=True)
    _, impulse, u_plus, s = best
    return ImpactResult(impulse, u_plus, True, s)
