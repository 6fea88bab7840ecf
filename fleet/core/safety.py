"""The collision-safety filter: the smallest change to (v, ω) that keeps robots apart and off obstacles.

Each robot's lookahead point p = (x + l cos θ, y + l sin θ) moves as u = R(θ)·[v, l ω]; barrier rows
h = |p_i − p_k|² − D² with ḣ ≥ −γh, each robot taking half of each pair (shifted by the pair's mean
point velocity in the reciprocal form), obstacles taken wholly; the QP over u is solved exactly by
its candidates, a satisfied nominal passes through bit for bit, an infeasible one falls back to the
least violating command, and a face-to-face stall turns right. The model, the proofs, the screens that
keep it cheap and the assumptions of the guarantee: docs/safety.md, "How the filter works".
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from fleet.core.arrays import Array

NDArrayBool = NDArray[np.bool_]
IndexArray = NDArray[np.intp]

FEASIBILITY_TOL = 1e-9
"""Row violation (m/s, rows are normalised) below which a candidate counts as feasible."""

_DEADLOCK_MIN_SPEED_MPS = 1e-3
"""A nominal point speed below this is a robot meaning to stand still, not one in a deadlock."""

_PARALLEL_TOL = 1e-12
_CHUNK_ROBOTS = 256
_CHUNK_ELEMENTS = 2_000_000
"""Robots per batch of QPs shrink so that a batch's candidates × rows stay below this (16 MB of floats):
a dense crowd (hundreds of rows each) must not take the machine's memory."""


@dataclass(frozen=True)
class SafetyLimits:
    """What the filter keeps and within what: separation, vehicle limits, lookahead l, gain γ (ḣ ≥ −γh)."""

    min_separation_m: float
    max_speed_mps: float
    max_omega_radps: float
    lookahead_m: float = 0.1
    gain_per_s: float = 4.0
    margin_m: float = 0.0
    deadlock_fraction: float = 0.1
    deadlock_turn_rad: float = 0.3
    reciprocal: bool = False
    """Whether the callers (the robots' safety layer, the simulator) pass velocities for the reciprocal form."""
    velocity_agreement_mps: float | None = None
    """δ: each reciprocal half is tightened by this (m/s), so that the pair keeps ḣ ≥ −γh while the two robots'
    ū differ by up to 2δ (module docstring); None: 0 here, `velocity_agreement_mps(limits, period_s)` in the
    callers."""

    def __post_init__(self) -> None:
        for name in ("max_speed_mps", "max_omega_radps", "lookahead_m", "gain_per_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0 (got {value})")
        for name in ("min_separation_m", "margin_m", "deadlock_fraction", "deadlock_turn_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0 (got {value})")
        if self.deadlock_fraction >= 1.0:
            raise ValueError(f"deadlock_fraction must be < 1 (got {self.deadlock_fraction})")
        agreement = self.velocity_agreement_mps
        if agreement is not None and not (math.isfinite(agreement) and agreement >= 0.0):
            raise ValueError(f"velocity_agreement_mps must be finite and >= 0 (got {agreement})")

    @property
    def agreement_mps(self) -> float:
        """δ as the rows use it (unset: 0)."""
        return 0.0 if self.velocity_agreement_mps is None else self.velocity_agreement_mps

    @property
    def robot_distance_m(self) -> float:
        """D between two robots' lookahead points: the centres' separation plus 2 l."""
        return self.min_separation_m + self.margin_m + 2.0 * self.lookahead_m

    def obstacle_distance_m(self, radius_m: Array | float) -> Array:
        """D between a robot's lookahead point and an obstacle's centre."""
        return np.asarray(radius_m, dtype=np.float64) + 0.5 * (self.min_separation_m + self.margin_m) + self.lookahead_m

    @property
    def max_point_speed_mps(self) -> float:
        """The fastest the lookahead point moves within the limits: the rectangle's corner."""
        return math.hypot(self.max_speed_mps, self.lookahead_m * self.max_omega_radps)


@dataclass(frozen=True)
class SafeCommand:
    """The filtered command of one robot and what the filter did.

    `active`: a barrier changed the command (else v, ω are the nominal's own floats); `closest_m`:
    from this robot's centre to the nearest neighbour's centre or obstacle's edge (inf if none);
    `fallback`: no command satisfied every barrier, this is the least violating; `deadlock`: the
    deadlock breaker turned the nominal to the right.
    """

    v_mps: float
    omega_radps: float
    active: bool
    closest_m: float
    fallback: bool
    deadlock: bool = False


@dataclass(frozen=True)
class SafeFleetCommand:
    """`SafeCommand` for N robots, each field an array of shape (N,)."""

    v_mps: Array
    omega_radps: Array
    active: NDArrayBool
    closest_m: Array
    fallback: NDArrayBool
    deadlock: NDArrayBool


def point_acceleration_mps2(limits: SafetyLimits) -> float:
    """The assumed bound on how fast a robot's point velocity changes, s·W: its top speed s swung round at the
    turn-rate limit W. An assumption about the commands (the tracking law's are smooth; the filter's own
    output can jump when a row starts to bind), not a limit any vehicle enforces (docs/safety.md)."""
    return limits.max_point_speed_mps * limits.max_omega_radps


def velocity_agreement_mps(limits: SafetyLimits, period_s: float) -> float:
    """The default δ: the published point velocities two robots may disagree on by a pose period plus a period's
    latency (2T) give |ū_i − ū_k| ≤ a·2T (each robot's part differs by at most a·2T, halved, twice), so
    δ = a·T covers it, with a = `point_acceleration_mps2`."""
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ValueError(f"period_s must be finite and > 0 (got {period_s})")
    return point_acceleration_mps2(limits) * period_s


def minimum_sensing_radius_m(limits: SafetyLimits, period_s: float) -> float:
    """The smallest sensing radius (between centres) that keeps the guarantee for cooperative robots.

    A neighbour not sensed at one period has |p_i − p_k| > r − 2l; to be sensed before it can reach D
    its lookahead points, closing at most 2·(max point speed), need r ≥ D + 2l + 2·speed·period.
    """
    return limits.robot_distance_m + 2.0 * limits.lookahead_m + 2.0 * limits.max_point_speed_mps * period_s


def smooth_sensing_radius_m(limits: SafetyLimits) -> float:
    """The sensing radius beyond which a cooperative neighbour's row cannot bind at full speed.

    Robot i's row lets its point close at γ(ρ² − D²)/(4ρ) at lookahead distance ρ; that reaches the
    point's top speed s at ρ = 2s/γ + √(4s²/γ² + D²); 2l more converts to centres. A neighbour entering
    beyond it changes no command at once (the filter is safe with any radius above
    `minimum_sensing_radius_m`; this one is also smooth).
    """
    s, g, d = limits.max_point_speed_mps, limits.gain_per_s, limits.robot_distance_m
    return 2.0 * s / g + math.sqrt(4.0 * s * s / (g * g) + d * d) + 2.0 * limits.lookahead_m


def lookahead_points(x_m: Array, y_m: Array, theta_rad: Array, lookahead_m: float) -> Array:
    """p = (x + l cos θ, y + l sin θ) of each pose, shape (..., 2)."""
    return np.stack(
        (np.asarray(x_m) + lookahead_m * np.cos(theta_rad), np.asarray(y_m) + lookahead_m * np.sin(theta_rad)),
        axis=-1,
    )


def to_point_velocity(
    theta_rad: Array | float, v_mps: Array | float, omega_radps: Array | float, lookahead_m: float
) -> Array:
    """u = R(θ)·[v, l ω], shape (..., 2)."""
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    lw = lookahead_m * np.asarray(omega_radps)
    return np.stack((c * v_mps - s * lw, s * v_mps + c * lw), axis=-1)


def from_point_velocity(theta_rad: Array, u: Array, lookahead_m: float) -> tuple[Array, Array]:
    """(v, ω) from u: [v, l ω] = R(θ)ᵀ u."""
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    return c * u[..., 0] + s * u[..., 1], (-s * u[..., 0] + c * u[..., 1]) / lookahead_m


def limit_rows(theta_rad: Array, limits: SafetyLimits) -> tuple[Array, Array]:
    """The four limit lines n·u ≤ b of each heading: shapes (..., 4, 2) and (..., 4)."""
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    heading = np.stack((c, s), axis=-1)
    side = np.stack((-s, c), axis=-1)
    a = np.stack((heading, -heading, side, -side), axis=-2)
    lw = limits.lookahead_m * limits.max_omega_radps
    b = np.broadcast_to(np.array([limits.max_speed_mps, limits.max_speed_mps, lw, lw]), a.shape[:-1]).copy()
    return a, b


def solve_qp_2d(a: Array, b: Array, u_nom: Array, tol: float = FEASIBILITY_TOL) -> Array | None:
    """argmin |u − u_nom|² subject to a·u ≤ b (a (m, 2), b (m,)), exactly; None when infeasible."""
    a = np.asarray(a, dtype=np.float64).reshape(1, -1, 2)
    b = np.asarray(b, dtype=np.float64).reshape(1, -1)
    u, ok = _qp_batch(a, b, np.asarray(u_nom, dtype=np.float64).reshape(1, 2), tol)
    return u[0] if ok[0] else None


def _qp_batch(a: Array, b: Array, u_nom: Array, tol: float) -> tuple[Array, NDArrayBool]:
    """n independent 2-D QPs (a (n, m, 2), b (n, m), u_nom (n, 2)) by their candidates (module docstring).

    Rows with a = 0 are padding (they must have b ≥ 0). Returns u (n, 2) and whether each was feasible.
    """
    n, m, _ = a.shape
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        norm2 = np.einsum("nmk,nmk->nm", a, a)
        excess = np.einsum("nmk,nk->nm", a, u_nom) - b
        proj = u_nom[:, None, :] - (excess / np.where(norm2 > 0.0, norm2, np.nan))[..., None] * a
        j, k = np.triu_indices(m, 1)
        aj, ak, bj, bk = a[:, j], a[:, k], b[:, j], b[:, k]
        det = aj[..., 0] * ak[..., 1] - aj[..., 1] * ak[..., 0]
        det = np.where(np.abs(det) > _PARALLEL_TOL, det, np.nan)
        vertex = np.stack(
            ((bj * ak[..., 1] - bk * aj[..., 1]) / det, (aj[..., 0] * bk - ak[..., 0] * bj) / det), axis=-1
        )
        cand = np.concatenate((u_nom[:, None, :], proj, vertex), axis=1)
        violation = np.einsum("nck,nmk->ncm", cand, a) - b[:, None, :]
        ok = np.all(violation <= tol, axis=2)  # NaN candidates compare False
        dist2 = np.where(ok, np.sum((cand - u_nom[:, None, :]) ** 2, axis=2), np.inf)
    best = np.argmin(dist2, axis=1)
    rows = np.arange(n)
    return cand[rows, best], ok[rows, best]


def _qp_chunked(a: Array, b: Array, u_nom: Array, tol: float) -> tuple[Array, NDArrayBool]:
    """`_qp_batch` in batches of robots small enough that candidates × rows stay below `_CHUNK_ELEMENTS`."""
    rows = a.shape[1]
    per_robot = (1 + rows + rows * (rows - 1) // 2) * rows
    chunk = max(1, min(_CHUNK_ROBOTS, _CHUNK_ELEMENTS // per_robot))
    u = np.zeros_like(u_nom)
    ok = np.zeros(len(u_nom), dtype=bool)
    for start in range(0, len(u_nom), chunk):
        part = slice(start, start + chunk)
        u[part], ok[part] = _qp_batch(a[part], b[part], u_nom[part], tol)
    return u, ok


@lru_cache(maxsize=64)
def _triples(rows: int, barrier_rows: int) -> IndexArray:
    """Index triples of `rows` constraints with at least one of the first `barrier_rows` (the LP's vertices)."""
    combos = np.array(list(itertools.combinations(range(rows), 3)), dtype=np.intp).reshape(-1, 3)
    return combos[combos[:, 0] < barrier_rows]


def least_violation(a: Array, b: Array, limit_a: Array, limit_b: Array) -> tuple[Array, float]:
    """min over u within the limits of max_j (a_j·u − b_j), exactly: (u at the optimum, t*).

    The LP in (u, t): a_j·u − t ≤ b_j, limit_a·u ≤ limit_b, minimise t. The limits bound u and every
    barrier row bounds t below, so the polyhedron has vertices and the optimum is one: the feasible
    solution of a 3 × 3 system of three of its rows with the least t.
    """
    m = len(b)
    if m == 0:
        return np.zeros(2), -math.inf
    g = np.vstack((np.column_stack((a, -np.ones(m))), np.column_stack((limit_a, np.zeros(len(limit_b))))))
    h = np.concatenate((b, limit_b))
    idx = _triples(len(h), m)
    mats, rhs = g[idx], h[idx]
    with np.errstate(divide="ignore", invalid="ignore"):  # triples of parallel rows are singular: left out next
        det = np.linalg.det(mats)
    good = np.abs(det) > _PARALLEL_TOL
    z = np.linalg.solve(mats[good], rhs[good][..., None])[..., 0]
    feasible = np.all(z @ g.T - h <= FEASIBILITY_TOL * (1.0 + np.abs(h)), axis=1)
    if not np.any(feasible):  # cannot happen for a bounded, feasible LP; stop as the last resort
        return np.zeros(2), float(np.max(-b))
    z = z[feasible]
    best = int(np.argmin(z[:, 2]))
    return z[best, :2], float(z[best, 2])


def _solve_rows(
    a: Array,
    b: Array,
    theta_rad: Array,
    u_nom: Array,
    u_sat: Array,
    limits: SafetyLimits,
    wall: NDArrayBool | None = None,
) -> tuple[Array, NDArrayBool, NDArrayBool]:
    """Filtered u of n robots from their barrier rows (a (n, m, 2), b (n, m); a = 0 pads): u, fallback, deadlock.
    `wall` (n, m): the rows that are obstacles', which the fallback keeps whole while it can (`_fallback`)."""
    la, lb = limit_rows(theta_rad, limits)
    # Rows no command within the limits can reach are implied by the limits: drop them (mark as padding).
    reachable = b < limits.max_point_speed_mps
    a = np.where(reachable[..., None], a, 0.0)
    b = np.where(reachable, b, 1.0)
    keep = np.any(reachable, axis=0)
    a, b = a[:, keep], b[:, keep]
    wall = np.zeros(b.shape, dtype=bool) if wall is None else wall[:, keep] & reachable[:, keep]
    full_a, full_b = np.concatenate((a, la), axis=1), np.concatenate((b, lb), axis=1)
    u, ok = _qp_chunked(full_a, full_b, u_nom, FEASIBILITY_TOL)
    fallback = ~ok
    lost = np.flatnonzero(fallback)
    if len(lost):
        live = np.any(a[lost] != 0.0, axis=2)
        u_lp = np.zeros((len(lost), 2))
        relaxed = np.ones((len(lost), a.shape[1]))
        for j, i in enumerate(lost):
            u_lp[j], relaxed[j] = _fallback(a[i], b[i], live[j], wall[i] & live[j], la[i], lb[i], u_nom[i])
        u_fb, ok_fb = _qp_chunked(full_a[lost], np.concatenate((relaxed, lb[lost]), axis=1), u_nom[lost], 2e-9)
        u[lost] = np.where(ok_fb[:, None], u_fb, u_lp)
    speed_nom = np.hypot(u_sat[:, 0], u_sat[:, 1])
    speed = np.hypot(u[:, 0], u[:, 1])
    stalled = ~fallback & (speed_nom > _DEADLOCK_MIN_SPEED_MPS) & (speed <= limits.deadlock_fraction * speed_nom)
    still = stalled.copy()
    for turn_rad in (limits.deadlock_turn_rad, 0.5 * math.pi):  # a little to the right; if boxed, square right
        if not np.any(still):
            break
        c, s = math.cos(turn_rad), math.sin(turn_rad)
        turned = np.column_stack(
            (c * u_sat[still, 0] + s * u_sat[still, 1], -s * u_sat[still, 0] + c * u_sat[still, 1])
        )
        u_turn, ok_turn = _qp_chunked(full_a[still], full_b[still], turned, FEASIBILITY_TOL)
        u_still = u[still]
        u_still[ok_turn] = u_turn[ok_turn]
        u[still] = u_still
        moved = np.hypot(u_still[:, 0], u_still[:, 1]) > limits.deadlock_fraction * speed_nom[still]
        still[np.flatnonzero(still)[moved]] = False
    return u, fallback, stalled


def _fallback(
    a: Array, b: Array, live: NDArrayBool, wall: NDArrayBool, la: Array, lb: Array, u_nom: Array
) -> tuple[Array, Array]:
    """One boxed-in robot's least violating command (`least_violation`) and its rows relaxed by that violation
    (padding 1), for the QP nearest the nominal among the commands violating no row by more.

    Walls first: a neighbour runs the same filter and makes way too, an obstacle does not. So while the
    obstacles' rows and the limits alone leave a command, those rows stay whole and only the neighbours'
    are relaxed; else (inside an obstacle's barrier already) every row is, equally."""
    soft = live & ~wall
    hard_a, hard_b = np.concatenate((la, a[wall])), np.concatenate((lb, b[wall]))
    if wall.any() and soft.any() and solve_qp_2d(hard_a, hard_b, u_nom) is not None:
        u_lp, t_star = least_violation(a[soft], b[soft], hard_a, hard_b)
        return u_lp, np.where(soft, b + max(t_star, 0.0) + FEASIBILITY_TOL, np.where(wall, b, 1.0))
    u_lp, t_star = least_violation(a[live], b[live], la, lb)
    return u_lp, np.where(live, b + max(t_star, 0.0) + FEASIBILITY_TOL, 1.0)


def _to_command(theta_rad: Array, u: Array, limits: SafetyLimits) -> tuple[Array, Array]:
    """(v, ω) of filtered u, clipped onto the limits (a candidate may sit FEASIBILITY_TOL outside)."""
    v, omega = from_point_velocity(theta_rad, u, limits.lookahead_m)
    return (
        np.clip(v, -limits.max_speed_mps, limits.max_speed_mps),
        np.clip(omega, -limits.max_omega_radps, limits.max_omega_radps),
    )


def _saturated(v_nom: Array | float, omega_nom: Array | float, limits: SafetyLimits) -> tuple[Array, Array]:
    """(v, ω) clipped to the limits; minimum(maximum()) is np.clip's result without its wrappers' cost."""
    v, w = limits.max_speed_mps, limits.max_omega_radps
    return np.minimum(np.maximum(v_nom, -v), v), np.minimum(np.maximum(omega_nom, -w), w)


def rows_from_offsets(
    d: Array,
    reach_m: Array,
    share: Array,
    limits: SafetyLimits,
    mean_u: Array | None = None,
    agreement_mps: Array | None = None,
) -> tuple[Array, Array]:
    """Barrier rows n·u ≤ b (unit n, b in m/s) from offsets d = p − (the other point), shape (R, 2).

    Row: −2 d·u ≤ share·γ·(|d|² − reach²) − 2 d·ū − 2|d|δ, divided by 2|d|: b − δ after normalisation; ū (R, 2)
    is the pair's mean measured point velocity (0 when None), δ (R,) the reciprocal rows' margin (0 when None).
    A coincident pair (d = 0) gives 0·u ≤ ±1: unsatisfiable if inside.
    """
    dist = np.hypot(d[:, 0], d[:, 1])
    rhs = share * limits.gain_per_s * (dist**2 - reach_m**2)
    if mean_u is not None:
        rhs = rhs - 2.0 * np.einsum("rk,rk->r", d, mean_u)
    if agreement_mps is not None:
        rhs = rhs - 2.0 * dist * agreement_mps
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(dist[:, None] > 0.0, -d / dist[:, None], 0.0)
        b = np.where(dist > 0.0, rhs / (2.0 * dist), np.where(rhs >= 0.0, 1.0, -1.0))
    return a, b


def barrier_rows(
    point: Array,
    neighbour_points: Array,
    obstacles_xyr_m: Array,
    limits: SafetyLimits,
    mean_point_velocities: Array | None = None,
) -> tuple[Array, Array]:
    """One robot's barrier rows n·u ≤ b: its K neighbours (half each) first, then its M obstacles (whole).

    `mean_point_velocities` (K, 2): ū = (û_i + û_k)/2 of each pair, from measured velocities (module
    docstring), each such half tightened by δ = `limits.agreement_mps`; a row of NaN, or None, for a plain
    half (ū = 0, no δ).
    """
    k = len(neighbour_points)
    d = np.concatenate((point - neighbour_points, point - obstacles_xyr_m[:, :2]))
    reach = np.concatenate((np.full(k, limits.robot_distance_m), limits.obstacle_distance_m(obstacles_xyr_m[:, 2])))
    share = np.concatenate((np.full(k, 0.5), np.ones(len(obstacles_xyr_m))))
    mean_u = agreement = None
    if mean_point_velocities is not None:
        mine = np.asarray(mean_point_velocities, dtype=np.float64).reshape(-1, 2)
        reciprocal = np.all(np.isfinite(mine), axis=1)
        mean_u = np.concatenate((np.where(reciprocal[:, None], mine, 0.0), np.zeros((len(obstacles_xyr_m), 2))))
        agreement = np.concatenate((np.where(reciprocal, limits.agreement_mps, 0.0), np.zeros(len(obstacles_xyr_m))))
    return rows_from_offsets(d, reach, share, limits, mean_u, agreement)


_FLOAT_PATH_MAX_ROWS = 64
"""Up to this many neighbours and obstacles, `filter_command` decides pass-through in plain floats."""


def _passes_in_floats(
    x_m: float,
    y_m: float,
    theta_rad: float,
    v_nom_mps: float,
    omega_nom_radps: float,
    poses: list[list[float]],
    obstacles: list[list[float]],
    limits: SafetyLimits,
    means: list[list[float]] | None = None,
) -> tuple[bool, float]:
    """(no barrier row binds the saturated nominal, closest_m), in plain floats: what `filter_command`
    decides with numpy for the rows of `barrier_rows` (`means`: the pairs' ū, NaN for a plain half), at a
    fraction of the cost."""
    look, gain = limits.lookahead_m, limits.gain_per_s
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    px, py = x_m + look * c, y_m + look * s
    v = min(max(v_nom_mps, -limits.max_speed_mps), limits.max_speed_mps)
    lw = look * min(max(omega_nom_radps, -limits.max_omega_radps), limits.max_omega_radps)
    ux, uy = c * v - s * lw, s * v + c * lw
    closest = math.inf
    passes = True
    reach2 = limits.robot_distance_m**2
    agreement = limits.agreement_mps
    for n, (nx, ny, nt) in enumerate(poses):
        closest = min(closest, math.hypot(nx - x_m, ny - y_m))
        if passes:
            dx, dy = px - (nx + look * math.cos(nt)), py - (ny + look * math.sin(nt))
            mean = None if means is None else means[n]
            if mean is None or not (math.isfinite(mean[0]) and math.isfinite(mean[1])):
                passes = _row_passes(dx, dy, 0.5 * gain, reach2, ux, uy)
            else:
                passes = _row_passes(dx, dy, 0.5 * gain, reach2, ux, uy, mean[0], mean[1], agreement)
    for ox, oy, radius in obstacles:
        closest = min(closest, math.hypot(ox - x_m, oy - y_m) - radius)
        if passes:
            reach = radius + 0.5 * (limits.min_separation_m + limits.margin_m) + look
            passes = _row_passes(px - ox, py - oy, gain, reach * reach, ux, uy)
    return passes, closest


def _row_passes(
    dx: float,
    dy: float,
    share_gain: float,
    reach2: float,
    ux: float,
    uy: float,
    mean_x: float = 0.0,
    mean_y: float = 0.0,
    agreement_mps: float | None = None,
) -> bool:
    """The row n·u ≤ b of `rows_from_offsets` for offset d holds at u, in floats (with ū and δ when δ is given)."""
    dist = math.hypot(dx, dy)
    rhs = share_gain * (dist * dist - reach2)
    if agreement_mps is not None:
        rhs = rhs - 2.0 * (dx * mean_x + dy * mean_y)
        rhs = rhs - 2.0 * dist * agreement_mps
    if dist > 0.0:
        return (-dx / dist) * ux + (-dy / dist) * uy <= rhs / (2.0 * dist)
    return rhs >= 0.0


def filter_command(
    x_m: float,
    y_m: float,
    theta_rad: float,
    v_nom_mps: float,
    omega_nom_radps: float,
    neighbour_poses: Array | None,
    obstacles_xyr_m: Array | None,
    limits: SafetyLimits,
    neighbour_velocities: Array | None = None,
    own_velocity: tuple[float, float] | None = None,
    mean_point_velocities: Array | None = None,
) -> SafeCommand:
    """One robot's safe command nearest its nominal (v, ω).

    `neighbour_poses` (K, 3): x_m, y_m, theta_rad of each neighbour (the heading places its lookahead
    point, so both robots of a pair compute the same barrier); `obstacles_xyr_m` (M, 3): x_m, y_m,
    radius_m. Optionally the measured velocities, (K, 2) v_mps, omega_radps of the neighbours and
    (v_mps, omega_radps) of this robot, for the pairs' reciprocal form (module docstring): both or neither.
    Or `mean_point_velocities` (K, 2): each pair's ū as both robots computed it from the same two published
    poses (the robots' safety layer), a NaN row for a plain half. Reciprocal halves are tightened by
    δ = `limits.agreement_mps`. The pass-through test runs in plain floats (an agent calls this every
    period); numpy only builds the QP when a row binds.
    """
    if (neighbour_velocities is None) != (own_velocity is None):
        raise ValueError("neighbour_velocities and own_velocity go together: give both or neither")
    if mean_point_velocities is not None and neighbour_velocities is not None:
        raise ValueError("give mean_point_velocities or the measured velocities, not both")
    none_near = (neighbour_poses is None or len(neighbour_poses) == 0) and (
        obstacles_xyr_m is None or len(obstacles_xyr_m) == 0
    )
    if none_near:
        return SafeCommand(v_nom_mps, omega_nom_radps, False, math.inf, False)
    poses = (
        np.zeros((0, 3)) if neighbour_poses is None else np.asarray(neighbour_poses, dtype=np.float64).reshape(-1, 3)
    )
    obstacles = (
        np.zeros((0, 3)) if obstacles_xyr_m is None else np.asarray(obstacles_xyr_m, dtype=np.float64).reshape(-1, 3)
    )
    means = None
    if mean_point_velocities is not None:
        means = np.asarray(mean_point_velocities, dtype=np.float64).reshape(-1, 2)
        if len(means) != len(poses):
            raise ValueError(f"mean_point_velocities has {len(means)} rows for {len(poses)} neighbours")
    if neighbour_velocities is None and len(poses) + len(obstacles) <= _FLOAT_PATH_MAX_ROWS:
        passes, closest = _passes_in_floats(
            float(x_m),
            float(y_m),
            float(theta_rad),
            float(v_nom_mps),
            float(omega_nom_radps),
            poses.tolist(),
            obstacles.tolist(),
            limits,
            None if means is None else means.tolist(),
        )
        if passes:
            return SafeCommand(v_nom_mps, omega_nom_radps, False, closest, False)
    centre_n = np.hypot(poses[:, 0] - x_m, poses[:, 1] - y_m)
    edge_o = np.hypot(obstacles[:, 0] - x_m, obstacles[:, 1] - y_m) - obstacles[:, 2]
    closest = float(min(np.min(centre_n, initial=math.inf), np.min(edge_o, initial=math.inf)))
    look = limits.lookahead_m
    point = np.array([x_m + look * math.cos(theta_rad), y_m + look * math.sin(theta_rad)])
    neighbour_points = lookahead_points(poses[:, 0], poses[:, 1], poses[:, 2], look)
    mean_u = means
    if neighbour_velocities is not None and own_velocity is not None:
        vel = np.asarray(neighbour_velocities, dtype=np.float64).reshape(-1, 2)
        theirs = to_point_velocity(poses[:, 2], vel[:, 0], vel[:, 1], look)
        mine = to_point_velocity(theta_rad, own_velocity[0], own_velocity[1], look)
        mean_u = 0.5 * (theirs + mine)
    a, b = barrier_rows(point, neighbour_points, obstacles, limits, mean_u)
    v_sat, omega_sat = _saturated(np.float64(v_nom_mps), np.float64(omega_nom_radps), limits)
    u_sat = to_point_velocity(theta_rad, v_sat, omega_sat, look)
    if np.all(a @ u_sat <= b):
        return SafeCommand(v_nom_mps, omega_nom_radps, False, closest, False)
    u_nom = to_point_velocity(theta_rad, np.float64(v_nom_mps), np.float64(omega_nom_radps), look)
    theta = np.array([theta_rad])
    wall = np.arange(len(b)) >= len(poses)  # barrier_rows: the neighbours' rows, then the obstacles'
    u, fallback, deadlock = _solve_rows(a[None], b[None], theta, u_nom[None], u_sat[None], limits, wall[None])
    v, omega = _to_command(theta, u, limits)
    return SafeCommand(float(v[0]), float(omega[0]), True, closest, bool(fallback[0]), bool(deadlock[0]))


def neighbour_pairs(xy_m: Array, radius_m: float) -> tuple[IndexArray, IndexArray]:
    """Every ordered pair (i, k), i ≠ k, of points no farther apart than radius_m, sorted by (i, k).

    A grid of cells radius_m wide: each point looks in its own cell and the eight around it, so the cost
    grows with N times the density, not N².
    """
    xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    if n < 2 or not radius_m > 0.0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    cell = np.floor((xy - xy.min(axis=0)) / radius_m).astype(np.int64) + 1
    width = int(cell[:, 1].max()) + 2
    key = cell[:, 0] * width + cell[:, 1]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    firsts, seconds = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            wanted = key + dx * width + dy
            lo = np.searchsorted(sorted_key, wanted, side="left")
            hi = np.searchsorted(sorted_key, wanted, side="right")
            count = hi - lo
            total = int(count.sum())
            if total == 0:
                continue
            owner = np.repeat(np.arange(n), count)
            offset = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
            firsts.append(owner)
            seconds.append(order[np.repeat(lo, count) + offset])
    i, k = np.concatenate(firsts), np.concatenate(seconds)
    near = (i != k) & (np.hypot(*(xy[i] - xy[k]).T) <= radius_m)
    i, k = i[near], k[near]
    by = np.lexsort((k, i))
    return i[by], k[by]


def _unordered_pairs(xy: Array, radius_m: float) -> tuple[IndexArray, IndexArray, Array]:
    """Every pair i < k of points no farther apart than radius_m (squared distances, a hair generous),
    sorted by (i, k), and their squared distances: `neighbour_pairs` over half the cells around each
    point, for `NeighbourList`."""
    n = len(xy)
    if n < 2:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp), np.zeros(0)
    cell = np.floor((xy - xy.min(axis=0)) / radius_m).astype(np.int64) + 1
    width = int(cell[:, 1].max()) + 2
    key = cell[:, 0] * width + cell[:, 1]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    firsts, seconds = [np.zeros(0, dtype=np.intp)], [np.zeros(0, dtype=np.intp)]
    own = 0
    for dx, dy in ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1)):  # each pair of cells once
        wanted = key + dx * width + dy
        lo = np.searchsorted(sorted_key, wanted, side="left")
        count = np.searchsorted(sorted_key, wanted, side="right") - lo
        total = int(count.sum())
        if total == 0:
            continue
        offset = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
        firsts.append(np.repeat(np.arange(n), count))
        seconds.append(order[np.repeat(lo, count) + offset])
        if (dx, dy) == (0, 0):
            own = total  # the own cell's candidates come first: every pair both ways, each point with itself
    i, k = np.concatenate(firsts), np.concatenate(seconds)
    x, y = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])  # 1-D gathers are the cheap ones
    gap_x, gap_y = x[i] - x[k], y[i] - y[k]
    near = gap_x * gap_x + gap_y * gap_y <= (radius_m * (1.0 + 1e-9)) ** 2
    near &= (i < k) | (np.arange(len(i)) >= own)
    i, k, gap2 = i[near], k[near], (gap_x * gap_x + gap_y * gap_y)[near]
    pair = np.minimum(i, k) * n + np.maximum(i, k)
    by = np.argsort(pair)
    return pair[by] // n, pair[by] % n, gap2[by]


class NeighbourList:
    """A Verlet list: the unordered pairs within `radius_m + skin_m` at its last build, rebuilt only when
    some robot has moved more than skin_m / 2 since, apart from the fleet's mean displacement t (or the
    fleet's size changed).

    Exact: a common translation changes no distance, so with e_i = |c_i − (c_i at the build) − t| ≤ skin/2,
    |c_i − c_k| at the build ≤ |c_i − c_k| now + e_i + e_k: two robots within radius_m now were within
    radius_m + skin_m at the build, and no pair within radius_m is missed. A formation driving together
    keeps its list long. A simulator keeps one across its steps.

    Nearest neighbours: with e = max e_i and n_i robot i's nearest distance at the build, its nearest now
    is at most n_i + 2e away, and was within n_i + 4e at the build: only pairs with a build distance
    within max(n_i, n_k) + 4e can be either robot's nearest (`nearest_pairs`).
    """

    def __init__(self, radius_m: float, skin_m: float) -> None:
        if not (math.isfinite(radius_m) and radius_m > 0.0 and math.isfinite(skin_m) and skin_m > 0.0):
            raise ValueError(f"radius_m and skin_m must be finite and > 0 (got {radius_m}, {skin_m})")
        self.radius_m = radius_m
        self.skin_m = skin_m
        self.builds = 0
        self._built_x = self._built_y = np.zeros(0)
        empty = np.zeros(0, dtype=np.intp)
        self._pairs = self._nearest = (empty, empty)
        self._beyond_nearest_m = np.zeros(0)
        self._moved_m = 0.0
        self._nearest_for_m = -1.0
        # the rebuild threshold a hair inside skin/2, against the rounding of the displacement
        self._moved2 = (0.5 * skin_m * (1.0 - 1e-9)) ** 2

    def pairs(self, xy_m: Array) -> tuple[IndexArray, IndexArray]:
        """(i, k) with i < k, sorted by (i, k): a superset of the pairs within radius_m of `xy_m` (N, 2)."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        x, y = xy[:, 0], xy[:, 1]
        if self.builds == 0 or len(x) != len(self._built_x) or self._moved(x, y):
            i, k, gap2 = _unordered_pairs(xy, self.radius_m + self.skin_m)
            gap_m = np.sqrt(gap2)
            nearest_m = np.full(len(x), math.inf)
            np.minimum.at(nearest_m, i, gap_m)
            np.minimum.at(nearest_m, k, gap_m)
            self._pairs = (i, k)
            self._beyond_nearest_m = gap_m - np.maximum(nearest_m[i], nearest_m[k])
            self._built_x, self._built_y = x.copy(), y.copy()
            self._moved_m, self._nearest_for_m = 0.0, -1.0
            self.builds += 1
        return self._pairs

    def nearest_pairs(self) -> tuple[IndexArray, IndexArray]:
        """The pairs of the last `pairs` call that can be either robot's nearest now (class docstring)."""
        allowed_m = 4.0 * self._moved_m + 1e-9  # a hair over, against rounding
        if allowed_m != self._nearest_for_m:
            keep = np.flatnonzero(self._beyond_nearest_m <= allowed_m)
            self._nearest = (self._pairs[0][keep], self._pairs[1][keep])
            self._nearest_for_m = allowed_m
        return self._nearest

    def _moved(self, x: Array, y: Array) -> bool:
        """Whether some robot moved more than skin/2 since the build, beyond the fleet's mean displacement."""
        if len(x) == 0:
            return False
        dx, dy = x - self._built_x, y - self._built_y
        dx -= dx.sum() / len(dx)
        dy -= dy.sum() / len(dy)
        dx *= dx
        dy *= dy
        dx += dy
        moved2 = float(dx.max())
        # rounded up to a 16th of the skin, so that `nearest_pairs` selects again only now and then
        step_m = self.skin_m / 16.0
        self._moved_m = math.ceil(math.sqrt(moved2) * (1.0 + 1e-9) / step_m) * step_m
        return moved2 > self._moved2


def filter_fleet(
    states: Array,
    nominal: Array,
    limits: SafetyLimits,
    sensing_radius_m: float,
    obstacles_xyr_m: Array | None = None,
    velocities: Array | None = None,
    neighbours: NeighbourList | None = None,
) -> SafeFleetCommand:
    """Every robot's `filter_command` at once, each with the robots within sensing_radius_m of its centre.

    `states` (N, 3): x_m, y_m, theta_rad; `nominal` (N, 2): v_mps, omega_radps; `obstacles_xyr_m`
    (M, 3); `velocities` (N, 2) optional: measured v_mps, omega_radps, for the reciprocal form;
    `neighbours` optional: a `NeighbourList` kept across calls (radius at least sensing_radius_m), else
    the pairs are found afresh. Every robot filters (each takes half of each pair). Each pair's two rows
    are first tested unnormalised (−2 d·u against γ h / 2, with a slack) in one pass over the pairs; only
    robots that may bind get their exact rows; robots no row binds keep their nominal floats; the others'
    QPs are solved together, vectorised.
    """
    states = np.asarray(states, dtype=np.float64).reshape(-1, 3)
    nominal = np.asarray(nominal, dtype=np.float64).reshape(-1, 2)
    obstacles = (
        np.zeros((0, 3)) if obstacles_xyr_m is None else np.asarray(obstacles_xyr_m, dtype=np.float64).reshape(-1, 3)
    )
    n = len(states)
    look = limits.lookahead_m
    x, y, theta = states[:, 0], states[:, 1], states[:, 2]
    v_out, omega_out = nominal[:, 0].copy(), nominal[:, 1].copy()
    active = np.zeros(n, dtype=bool)
    fallback = np.zeros(n, dtype=bool)
    deadlock = np.zeros(n, dtype=bool)

    if neighbours is None:
        i_all, k_all = neighbour_pairs(states[:, :2], sensing_radius_m)
        up = i_all < k_all
        i_u, k_u = i_all[up], k_all[up]
    elif neighbours.radius_m < sensing_radius_m:
        raise ValueError(f"the neighbour list's radius {neighbours.radius_m} m is below the sensing radius")
    else:
        i_u, k_u = neighbours.pairs(states[:, :2])
    i_c, k_c = (i_u, k_u) if neighbours is None else neighbours.nearest_pairs()
    # Every array over the pairs is 1-D: gathers of columns are several times cheaper than of rows.
    centre2 = x[i_c] - x[k_c]
    centre2 *= centre2
    dy = y[i_c] - y[k_c]
    dy *= dy
    centre2 += dy
    radius2 = sensing_radius_m * sensing_radius_m
    closest2 = np.full(n, math.inf)  # each robot's nearest: within the radius, or none is
    np.minimum.at(closest2, i_c, centre2)
    np.minimum.at(closest2, k_c, centre2)
    nearest_m = np.sqrt(closest2)
    sensed = closest2 <= radius2
    closest = np.where(sensed, nearest_m, math.inf)
    if len(obstacles):
        edge = np.hypot(x[:, None] - obstacles[None, :, 0], y[:, None] - obstacles[None, :, 1]) - obstacles[None, :, 2]
        i_o, k_o = np.nonzero(edge <= sensing_radius_m)
        np.minimum.at(closest, i_o, edge[i_o, k_o])
    else:
        i_o = k_o = np.zeros(0, dtype=np.intp)
    if not sensed.any() and len(i_o) == 0:
        return SafeFleetCommand(v_out, omega_out, active, closest, fallback, deadlock)

    # Screen per robot, without trigonometry: a row with a neighbour at lookahead distance ρ can bind
    # only if 2ρ|u| > γ(ρ² − D²)/2, i.e. ρ < ρ*(|u|) = 2|u|/γ + √(4|u|²/γ² + D²) (the smooth sensing
    # radius' bound at this robot's own point speed |u| = |(v, l ω)|), and ρ ≥ (nearest centre) − 2l.
    # With measured velocities the row is n·(u_i − ū) ≤ γh/(4ρ) − δ: the same bound at the speed
    # |u_i − û_i/2| + max_k |û_k|/2 + δ ≥ |u_i − ū| + δ (the triangle inequality; the fleet's largest |û|).
    v_sat, omega_sat = _saturated(nominal[:, 0], nominal[:, 1], limits)
    lw = look * omega_sat
    gain, top, reach2 = limits.gain_per_s, limits.max_point_speed_mps, limits.robot_distance_m**2
    vel = None
    if velocities is None:
        speed2 = (v_sat * v_sat + lw * lw) * (4.0 / (gain * gain))
    else:
        vel = np.asarray(velocities, dtype=np.float64).reshape(-1, 2)
        v_meas, lw_meas = vel[:, 0], look * vel[:, 1]
        # |u_sat − û/2| in the robot's own frame (a rotation keeps lengths): no trigonometry
        dv, dw = v_sat - 0.5 * v_meas, lw - 0.5 * lw_meas
        speed = np.sqrt(dv * dv + dw * dw)
        speed += 0.5 * math.sqrt(float(np.max(v_meas * v_meas + lw_meas * lw_meas))) + limits.agreement_mps
        speed2 = speed * speed * (4.0 / (gain * gain))
    rho_star = np.sqrt(speed2) + np.sqrt(speed2 + reach2)
    maybe = nearest_m - 2.0 * look < rho_star * (1.0 + 1e-9) + 1e-9
    maybe[i_o] = True  # an obstacle's row may bind: such a robot's QP needs its robot rows too
    if not maybe.any():
        return SafeFleetCommand(v_out, omega_out, active, closest, fallback, deadlock)
    screened = np.flatnonzero(maybe[i_u] | maybe[k_u])
    i_s, k_s = i_u[screened], k_u[screened]

    c, s = np.cos(theta), np.sin(theta)
    px, py = x + look * c, y + look * s  # lookahead_points, sharing cos and sin
    ux, uy = c * v_sat - s * lw, s * v_sat + c * lw  # to_point_velocity
    u_meas = None
    if vel is not None:
        lw_meas = look * vel[:, 1]
        u_meas = np.column_stack((c * vel[:, 0] - s * lw_meas, s * vel[:, 0] + c * lw_meas))

    # The screened pairs, unnormalised (rows_from_offsets times 2|d| > 0), with d = p_i − p_k: robot
    # i's row binds iff d·u_i < −(γ h / 2 − 2 d·ū) / 2, robot k's iff d·u_k > (γ h / 2 + 2 d·ū) / 2.
    # A slack above the rounding of both sides (|u| ≤ the point's top speed, 2|d| ≤ |d|² + 1) only lets
    # more robots through to the exact test below, which decides.
    dpx, dpy = px[i_s] - px[k_s], py[i_s] - py[k_s]
    q = dpx * dpx + dpy * dpy
    slack_per_q, slack_0 = 1e-9 * (gain + top), 1e-9 * (gain * reach2 + top + 1.0)
    bound = (0.25 * gain - slack_per_q) * q - (0.25 * gain * reach2 + slack_0)
    bound_i = bound_k = bound
    if u_meas is not None:
        shift = 0.5 * (dpx * (u_meas[i_s, 0] + u_meas[k_s, 0]) + dpy * (u_meas[i_s, 1] + u_meas[k_s, 1]))
        tighten = np.sqrt(q) * limits.agreement_mps  # δ unnormalised: |d| δ off each half
        bound_i, bound_k = bound - shift - tighten, bound + shift - tighten
    # Pairs beyond the sensing radius are tested too: a robot they flag only reaches the exact test.
    may_bind = np.zeros(n, dtype=bool)
    may_bind[i_s[dpx * ux[i_s] + dpy * uy[i_s] < -bound_i]] = True
    may_bind[k_s[dpx * ux[k_s] + dpy * uy[k_s] > bound_k]] = True
    may_bind[i_o] = True
    maybe &= may_bind  # the screen holds: every pair of a robot still in was screened in
    if not maybe.any():
        return SafeFleetCommand(v_out, omega_out, active, closest, fallback, deadlock)
    points = np.column_stack((px, py))
    u_sat = np.column_stack((ux, uy))

    # The exact rows of the robots that may bind (both directions of their pairs, and their obstacles),
    # in filter_command's order: robots by index, then obstacles.
    i_n, k_n = i_s[maybe[i_s] | maybe[k_s]], k_s[maybe[i_s] | maybe[k_s]]
    sensed_pair = (x[i_n] - x[k_n]) ** 2 + (y[i_n] - y[k_n]) ** 2 <= radius2
    i_n, k_n = i_n[sensed_pair], k_n[sensed_pair]
    sel_i, sel_k = maybe[i_n], maybe[k_n]
    owner_r = np.concatenate((i_n[sel_i], k_n[sel_k]))
    other_r = np.concatenate((k_n[sel_i], i_n[sel_k]))
    by = np.lexsort((other_r, owner_r))
    owner_r, other_r = owner_r[by], other_r[by]
    if len(owner_r) + len(i_o) == 0:
        return SafeFleetCommand(v_out, omega_out, active, closest, fallback, deadlock)
    d = np.concatenate((points[owner_r] - points[other_r], points[i_o] - obstacles[k_o, :2]))
    reach = np.concatenate(
        (np.full(len(owner_r), limits.robot_distance_m), limits.obstacle_distance_m(obstacles[k_o, 2]))
    )
    share = np.concatenate((np.full(len(owner_r), 0.5), np.ones(len(i_o))))
    owner = np.concatenate((owner_r, i_o))
    mean_u = agreement = None
    if u_meas is not None:
        mean_u = np.concatenate((0.5 * (u_meas[owner_r] + u_meas[other_r]), np.zeros((len(i_o), 2))))
        agreement = np.concatenate((np.full(len(owner_r), limits.agreement_mps), np.zeros(len(i_o))))
    a, b = rows_from_offsets(d, reach, share, limits, mean_u, agreement)

    binding = np.einsum("rk,rk->r", a, u_sat[owner]) > b
    robots = np.unique(owner[binding])
    if len(robots) == 0:
        return SafeFleetCommand(v_out, omega_out, active, closest, fallback, deadlock)

    # Pad each active robot's rows into (n, m_max) arrays; padding rows are 0·u ≤ 1.
    mine = np.isin(owner, robots)
    is_wall = np.arange(len(owner)) >= len(owner_r)  # the obstacles' rows come after the pairs'
    owner_m, a_m, b_m, wall_m = owner[mine], a[mine], b[mine], is_wall[mine]
    order = np.argsort(owner_m, kind="stable")
    owner_m, a_m, b_m, wall_m = owner_m[order], a_m[order], b_m[order], wall_m[order]
    slot_of = np.searchsorted(robots, owner_m)
    counts = np.bincount(slot_of, minlength=len(robots))
    column = np.arange(len(owner_m)) - np.repeat(np.cumsum(counts) - counts, counts)
    a_pad = np.zeros((len(robots), int(counts.max()), 2))
    b_pad = np.ones((len(robots), int(counts.max())))
    wall_pad = np.zeros((len(robots), int(counts.max())), dtype=bool)
    a_pad[slot_of, column] = a_m
    b_pad[slot_of, column] = b_m
    wall_pad[slot_of, column] = wall_m

    u_nom = to_point_velocity(theta[robots], nominal[robots, 0], nominal[robots, 1], look)
    u, fb, dl = _solve_rows(a_pad, b_pad, theta[robots], u_nom, u_sat[robots], limits, wall_pad)
    v_out[robots], omega_out[robots] = _to_command(theta[robots], u, limits)
    active[robots], fallback[robots], deadlock[robots] = True, fb, dl
    return SafeFleetCommand(v_out, omega_out, active, closest, fallback, deadlock)
