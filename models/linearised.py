"""The on-board (streaming, fixed-memory) magnetometer fit — Python twin of
``pipeline/firmware/thermocal_fit.c``.

The unit cannot keep its samples, so everything the solver needs is summed as
they arrive (:func:`accumulate`):

* ``S`` (35): Σ xᵃ yᵇ zᶜ, a+b+c ≤ 4, of the normalised reading m' = (m − ref)/scale;
* ``T`` (6×10): Σ gᵢgₖ φ(m') and ``V`` (3×20): Σ gᵢ m'ˣm'ʸm'ᶻ (degree ≤ 3), with ĝ
  the unit accelerometer vector (specific force, up when static);
* two 32-bit masks of the direction cells seen (4 equal-z bands × 8 sectors):
  gravity (ĝ) and field (m − start offset; zero offset without a start).

``ref`` is the start (factory) offset, or the first sample; ``scale`` the power
of two nearest the start field, or |first sample| (exact in binary).  Because
every residual below is a polynomial of degree ≤ 2 in m' (times ĝ), its sums of
squares and its Jacobian products are linear in these sums, so each iteration
works on two small Gram matrices — G (10×10) over φ(w) = [1, w, w⊗w] and H (13×13)
over ψ = [1, ĝ, ĝ⊗w], w = m' − c (c the centroid cut to 6 significant bits, so that
the C shifts its single-precision sums there exactly) — never on the samples
(:func:`solve`).  The C carries every sum with a low part (compensated sums and
products, a compensated shift and compensated quadratic forms); these are rounding
details with no Python counterpart.

Models (``model=``):

``3``        hard iron: offsets h and one gain a (A = a I).
``9``        offsets + symmetric soft-iron matrix.
``12``       offsets + full matrix + the constant dot product ĝ·A(m − h) = c
             (Gnepf & Weilenmann), needs the accelerometer; the rotation between
             magnetometer and accelerometer axes is found by trying the 24 proper
             signed axis permutations on the 9-parameter solution (or taken from
             the start matrix when one is given).
``classic``  Marchent & Foster quadric Ax²+…+Iz = 1 (least squares from G),
             centre, then the 3×3 eigen step by cyclic Jacobi; a hyperboloid
             or imaginary ellipsoid is refused (status ``degenerate``).

The iterative models are the linearised (Gauss–Newton) fit of the offsets and
matrix themselves (no ellipsoid polynomial, no eigen problem), residuals
r = |A(m − h)|² − 1 (≈ 2× the relative magnitude error) and, for 12,
W (ĝ·û − c) to first order in the direction û, W by variance components (the weighted
dot residuals as large as the magnitude residuals), started at 2 / max(cos I₀, 0.2).
Start: the linear sphere fit (closed form from G).  A step that raises the
cost (beyond rounding) is halved (≤ 10 times).  Converged when the largest
parameter change, in the normalised units, is below ``xtol`` (1e-10).  The
iteration count reported is the number of Gauss–Newton steps of all stages
(for ``classic``: the Jacobi sweeps).  The C code does exactly the same steps.

Acceptance checks (the limits of :data:`thermocal.models.magnetic.DEFAULT_LIMITS`,
or the start's) that need no samples: field magnitude, largest offset,
cond(A), residual RMS (from the cost: |A(m−h)|−1 ≈ r/2), direction-cell
coverage, thickness (√ of the smallest/largest eigenvalue of the centred
scatter, as ``check_planarity``), and for model 12 the dip spread
(std of ĝ·b̂ / cos I).  Status: ``ok``, ``not_converged``, ``degenerate``,
``poor_coverage``, ``rejected`` (a check failed), ``no_accel``.

Pure numerics: no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import FitError, jsonable, qc_result

# ---------------------------------------------------------------- shared constants (mirror C)
MODELS = ("3", "9", "12", "classic")
STATUS = ("ok", "not_converged", "degenerate", "poor_coverage", "rejected", "no_accel")
CHECKS = ("field", "offset", "condition", "residual", "coverage", "dip_std", "thickness")
MAX_ITER = 30                 # Gauss–Newton steps per stage
MAX_HALVINGS = 10
XTOL = 1e-10                  # largest parameter change (normalised units) to stop
COST_EPS = 1e-12              # cost rise per residual tolerated as rounding
CHOL_EPS = 1e-12              # relative pivot below which the normal matrix is singular
JACOBI_SWEEPS = 30
VC_ROUNDS, VC_TOL, VC_MIN, VC_MAX = 8, 1e-3, 0.1, 10.0   # constraint weight rounds (model 12)
MIN_SAMPLES = 10
MAX_NORM2 = 2.0 ** 32         # |m|² / scale² at or beyond this: a glitch, the sample is skipped
N_BANDS, N_SECTORS = 4, 8     # 32 direction cells
THICKNESS_MIN = 0.08          # as models.magnetic.check_planarity
DIP_LIMIT_KEYS = ("field_min_ut", "field_max_ut", "offset_max_ut", "condition_max",
                  "residual_max_frac", "coverage_min", "dip_std_max_deg")

# monomials xᵃyᵇzᶜ, degree 0…4, in the C order
EXPS = [(a, b, d - a - b) for d in range(5) for a in range(d, -1, -1) for b in range(d - a, -1, -1)]
_EIDX = {e: i for i, e in enumerate(EXPS)}
# φ basis: 1, x, y, z, xx, yy, zz, xy, xz, yz
PHI = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (2, 0, 0), (0, 2, 0), (0, 0, 2),
       (1, 1, 0), (1, 0, 1), (0, 1, 1)]
_QIDX = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]          # quadratic φ 4..9 and g pairs
_PAIR = {(i, k): n for n, (i, k) in enumerate(_QIDX)}
_PAIR.update({(k, i): n for (i, k), n in list(_PAIR.items())})
_SYM_E = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]         # symmetric-matrix parameters


def proper_permutations() -> list[np.ndarray]:
    """The 24 proper signed permutations, in the C enumeration order."""
    from .magnetic import signed_permutations
    return [P for P in signed_permutations() if np.linalg.det(P) > 0]


def pow2_near(x: float) -> float:
    """The power of two within √2 of x, 2^⌊log₂(x√2)⌋: the C takes it from the exponent
    bits of x√2 in binary32, so 1 unless 2^-126 ≤ x√2 < 2^128 (x ≤ 0 or not finite too)."""
    y = x * math.sqrt(2.0) if math.isfinite(x) else 0.0
    if not 2.0 ** -126 <= y < 2.0 ** 128:
        return 1.0
    return math.ldexp(1.0, math.frexp(y)[1] - 1)


# ---------------------------------------------------------------- start point
@dataclass
class FitStart:
    """Starting point of the on-board fit: the factory calibration and the limits."""
    offset_ut: list                   # h (3) [µT]
    matrix: list                      # A (3×3), |det| = 1
    field_ut: float
    limits: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return jsonable({"offset_ut": self.offset_ut, "matrix": self.matrix,
                         "field_ut": self.field_ut, "limits": self.limits})

    @classmethod
    def from_dict(cls, d: dict) -> "FitStart":
        return cls(offset_ut=list(d["offset_ut"]), matrix=[list(r) for r in d["matrix"]],
                   field_ut=float(d["field_ut"]), limits=dict(d.get("limits") or {}))


def default_limits() -> dict:
    from .magnetic import DEFAULT_LIMITS
    return {k: float(DEFAULT_LIMITS[k]) for k in DIP_LIMIT_KEYS}


# ---------------------------------------------------------------- accumulation
@dataclass
class Moments:
    """The fixed-size state of the streaming fit (see the module docstring)."""
    ref: np.ndarray
    scale: float
    S: np.ndarray                     # (35,)
    T: np.ndarray                     # (6, 10)
    V: np.ndarray                     # (3, 20)
    n: int
    n_acc: int
    cells_g: int                      # bit mask of gravity-direction cells
    cells_m: int                      # bit mask of field-direction cells
    bins_centre: np.ndarray


def direction_cell(u: np.ndarray) -> np.ndarray:
    """Cell 0…31 of (n,3) vectors: 4 equal-z bands (z/|u| cut at −½, 0, ½) × 8 azimuth
    sectors of 45° (sector k: atan2(y, x) + π in [kπ/4, (k+1)π/4)), found by comparisons
    as the C cell_of does."""
    nrm = np.sqrt(np.sum(u * u, axis=1))
    uz = u[:, 2]
    zi = (2 * uz >= -nrm).astype(int) + (uz >= 0) + (2 * uz >= nrm)
    X, Y = -u[:, 0], -u[:, 1]
    half = (Y < 0) | ((Y == 0) & (X < 0))              # angle of (X, Y) in [pi, 2 pi)
    k = np.where(half, 4, 0)
    X, Y = np.where(half, -X, X), np.where(half, -Y, Y)
    quarter = (X <= 0) & (Y > 0)                        # in [pi/2, pi): rotate by -pi/2
    k = k + np.where(quarter, 2, 0)
    X, Y = np.where(quarter, Y, X), np.where(quarter, -X, Y)
    k = k + ((Y >= X) & (Y > 0))
    return zi * N_SECTORS + k


def _mask(cells: np.ndarray) -> int:
    m = 0
    for c in np.unique(cells):
        m |= 1 << int(c)
    return m


def _monomials(x: np.ndarray, exps) -> np.ndarray:
    p = [np.ones((len(x), 5)) for _ in range(3)]
    for ax in range(3):
        for k in range(1, 5):
            p[ax][:, k] = p[ax][:, k - 1] * x[:, ax]
    return np.column_stack([p[0][:, a] * p[1][:, b] * p[2][:, c] for a, b, c in exps])


def accumulate(mag, accel=None, start: FitStart | None = None) -> Moments:
    """Sum the streaming state over (n,3) mag [µT] and optional (n,3) accel (rows with
    a non-finite value are skipped, as ``tc_fit_add`` does; an accel row of zeros
    or NaN counts as "no accel" for that sample)."""
    m = np.asarray(mag, float).reshape(-1, 3)
    a = None if accel is None else np.asarray(accel, float).reshape(-1, 3)
    if a is not None and len(a) != len(m):
        raise ValueError(f"on-board fit: accel has {len(a)} rows for {len(m)} mag rows")
    ok = np.all(np.isfinite(m), axis=1)
    m = m[ok]
    if a is not None:
        a = a[ok]
    if start is not None:
        ref = np.asarray(start.offset_ut, float)
        scale = pow2_near(float(start.field_ut))
        centre = ref.copy()
    elif len(m):
        ref = m[0].copy()
        scale = pow2_near(float(np.sqrt(m[0] @ m[0])))
        centre = np.zeros(3)
    else:
        ref, scale, centre = np.zeros(3), 1.0, np.zeros(3)
    # a reading beyond 2^16 fields is a glitch: skipped, as tc_fit_add does (it would
    # overflow the single-precision sums)
    sane = np.sum(m * m, axis=1) * (1.0 / scale) * (1.0 / scale) < MAX_NORM2
    m = m[sane]
    if a is not None:
        a = a[sane]
    x = (m - ref) * (1.0 / scale)
    X = _monomials(x, EXPS)
    S = X.sum(axis=0)
    T, V = np.zeros((6, 10)), np.zeros((3, 20))
    n_acc, cells_g = 0, 0
    if a is not None:
        gn = np.sqrt(np.sum(a * a, axis=1))
        ga = np.isfinite(gn) & (gn > 0)
        if ga.any():
            g = a[ga] / gn[ga][:, None]
            F = X[ga][:, [_EIDX[e] for e in PHI]]
            for p, (i, k) in enumerate(_QIDX):
                T[p] = (g[:, i] * g[:, k]) @ F
            for i in range(3):
                V[i] = g[:, i] @ X[ga][:, :20]
            n_acc = int(ga.sum())
            cells_g = _mask(direction_cell(g))
    cells_m = _mask(direction_cell(m - centre)) if len(m) else 0
    return Moments(ref=ref, scale=scale, S=S, T=T, V=V, n=int(len(m)), n_acc=n_acc,
                   cells_g=cells_g, cells_m=cells_m, bins_centre=centre)


# ---------------------------------------------------------------- small dense algebra (mirror C)
def _chol_solve(N: np.ndarray, b: np.ndarray):
    """Cholesky solve; None when a pivot ≤ CHOL_EPS × the largest diagonal (singular)."""
    n = len(b)
    L = np.zeros((n, n))
    dmax = max(float(np.max(np.diag(N))), 0.0)
    for j in range(n):
        s = N[j, j] - float(L[j, :j] @ L[j, :j])
        if not s > CHOL_EPS * dmax:
            return None
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            L[i, j] = (N[i, j] - float(L[i, :j] @ L[j, :j])) / L[j, j]
    y = np.zeros(n)
    for i in range(n):
        y[i] = (b[i] - float(L[i, :i] @ y[:i])) / L[i, i]
    x = np.zeros(n)
    for i in range(n - 1, -1, -1):
        x[i] = (y[i] - float(L[i + 1:, i] @ x[i + 1:])) / L[i, i]
    return x


def jacobi_eigen(M) -> tuple[np.ndarray, np.ndarray, int]:
    """Cyclic Jacobi on a symmetric 3×3: (eigenvalues, V columns, sweeps) — C: tc_jacobi3."""
    a = np.array(M, float)
    a = (a + a.T) / 2
    V = np.eye(3)
    sweeps = 0
    for _ in range(JACOBI_SWEEPS):
        off = a[0, 1] ** 2 + a[0, 2] ** 2 + a[1, 2] ** 2
        diag = a[0, 0] ** 2 + a[1, 1] ** 2 + a[2, 2] ** 2
        if off <= 1e-30 * diag or off == 0.0:
            break
        sweeps += 1
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = a[p, q]
            if apq == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * apq)
            t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
            if theta < 0:
                t = -t
            c = 1.0 / math.sqrt(t * t + 1.0)
            s = t * c
            J = np.eye(3)
            J[p, p] = J[q, q] = c
            J[p, q], J[q, p] = s, -s
            a = J.T @ a @ J
            a[p, q] = a[q, p] = 0.0
            V = V @ J
    return np.diag(a).copy(), V, sweeps


def trunc6(x: float) -> float:
    """x with its significand cut to 6 bits (toward zero), as the C trunc6: the centring
    point's powers and their binomial multiples are then exact in single precision."""
    m, e = math.frexp(x)
    return math.ldexp(math.trunc(m * 64.0) / 64.0, e)


def _cbrt(x: float) -> float:
    return math.copysign(abs(x) ** (1.0 / 3.0), x)


# ---------------------------------------------------------------- Gram matrices
def gram(mo: Moments) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(G, H, c): the Gram matrices in coordinates centred on c, the centroid cut to 6
    significant bits (:func:`trunc6`)."""
    S = mo.S
    n = max(S[0], 1.0)
    cen = np.array([trunc6(S[_EIDX[e]] / n) for e in ((1, 0, 0), (0, 1, 0), (0, 0, 1))])
    G = np.empty((10, 10))
    for k, ek in enumerate(PHI):
        for l_, el in enumerate(PHI):
            G[k, l_] = S[_EIDX[(ek[0] + el[0], ek[1] + el[1], ek[2] + el[2])]]
    # φ(m' − c) = L φ(m')
    L = np.zeros((10, 10))
    L[0, 0] = 1.0
    for i in range(3):
        L[1 + i, 1 + i] = 1.0
        L[1 + i, 0] = -cen[i]
    for q, (i, j) in enumerate(_QIDX):
        r = 4 + q
        L[r, r] = 1.0
        L[r, 1 + i] -= cen[j]
        L[r, 1 + j] -= cen[i]
        L[r, 0] += cen[i] * cen[j]
    Gc = L @ G @ L.T
    # χ = [ψ (13), φ (10)]: H = [[Σψψᵀ, Σψφᵀ], [Σφψᵀ, Σφφᵀ]] over the samples with accel
    H = np.zeros((23, 23))
    T, V = mo.T, mo.V
    H[0, 0] = mo.n_acc
    for i in range(3):
        H[0, 1 + i] = V[i, 0]
        for j in range(3):
            H[0, 4 + 3 * i + j] = V[i, 1 + j]
        for k in range(3):
            p = _PAIR[(i, k)]
            H[1 + i, 1 + k] = T[p, 0]
            for l_ in range(3):
                H[1 + i, 4 + 3 * k + l_] = T[p, 1 + l_]
                for j in range(3):
                    H[4 + 3 * i + j, 4 + 3 * k + l_] = T[p, 4 + _PAIR[(j, l_)]]
        for l_, el in enumerate(PHI):
            H[1 + i, 13 + l_] = V[i, _EIDX[el]]
            for j in range(3):
                e = list(el)
                e[j] += 1
                H[4 + 3 * i + j, 13 + l_] = V[i, _EIDX[tuple(e)]]
    H[:13, :13] = np.triu(H[:13, :13]) + np.triu(H[:13, :13], 1).T
    H[0, 13:] = G[0]                       # model 12 has the accelerometer on every sample
    H[13:, 13:] = G
    H[13:, :13] = H[:13, 13:].T
    Lp = np.eye(23)
    for i in range(3):
        for j in range(3):
            Lp[4 + 3 * i + j, 1 + i] = -cen[j]
    Lp[13:, 13:] = L
    Hc = Lp @ H @ Lp.T
    return Gc, Hc, cen


# ---------------------------------------------------------------- residual coefficients
def _quad_coeffs(Q, h):
    """Coefficients over φ(w) of (w − h)ᵀ Q (w − h)."""
    Qh = Q @ h
    return np.array([h @ Qh, -2 * Qh[0], -2 * Qh[1], -2 * Qh[2], Q[0, 0], Q[1, 1], Q[2, 2],
                     2 * Q[0, 1], 2 * Q[0, 2], 2 * Q[1, 2]])


def _dot_coeffs(B, h, c):
    """Coefficients over ψ (13) of ĝᵀ B (w − h) − c."""
    out = np.zeros(13)
    out[0] = -c
    out[1:4] = -(B @ h)
    out[4:] = B.reshape(-1)
    return out


def _dir_coeffs(A, h, c):
    """Coefficients over χ (23) of ĝᵀu − c − (c/2)(|u|² − 1), u = A (w − h): the dot of
    the *direction* û to first order (ĝᵀû ≈ ĝᵀu − (ĝᵀu/2)(|u|² − 1))."""
    rq = _quad_coeffs(A.T @ A, h)
    rq[0] -= 1.0
    return np.concatenate([_dot_coeffs(A, h, c), -0.5 * c * rq])


def _resid(kind, A, h, c, W):
    """Residual coefficients over χ (23) at (A, h, c): rm (magnitude; ψ part zero) and, for
    model 12, rc = W × the direction's dot residual (else None)."""
    rm = np.zeros(23)
    rm[13:] = _quad_coeffs(A.T @ A, h)
    rm[13] -= 1.0
    return rm, (W * _dir_coeffs(A, h, c) if kind == "12" else None)


def _system(kind, A, h, c, W, G, H):
    """(JᵀJ, Jᵀr, cost) of the stage at (A, h, c).  The Jacobian columns are central
    differences with step 1: the residual coefficients are quadratic along every single
    parameter, so the difference is the exact derivative (C: build_system)."""
    P = {"3": 4, "9": 9, "12": 13}[kind]
    Cm, Cc = np.zeros((23, P)), np.zeros((23, P))
    x = np.zeros(P)
    for k in range(P):
        for sg in (1.0, -1.0):
            x[k] = sg
            pm, pc = _resid(kind, *_unpack(kind, A, h, c, x), W)
            Cm[:, k] += 0.5 * sg * pm
            if pc is not None:
                Cc[:, k] += 0.5 * sg * pc
        x[k] = 0.0
    rm, rc = _resid(kind, A, h, c, W)
    Cm, rm = Cm[13:], rm[13:]
    cost = float(rm @ G @ rm)
    JTJ = Cm.T @ G @ Cm
    JTr = Cm.T @ (G @ rm)
    if kind == "12":
        JTJ = JTJ + Cc.T @ H @ Cc
        JTr = JTr + Cc.T @ (H @ rc)
        cost += float(rc @ H @ rc)
    return JTJ, JTr, cost


def _stage_cost(kind, A, h, c, W, G, H):
    Q = A.T @ A
    rm = _quad_coeffs(Q, h)
    rm[0] -= 1.0
    cost = float(rm @ G @ rm)
    if kind == "12":
        rc = W * _dir_coeffs(A, h, c)
        cost += float(rc @ H @ rc)
    return cost


def _unpack(kind, A, h, c, x):
    """Parameters after the step x."""
    A = A.copy()
    if kind == "3":
        A = A + x[0] * np.eye(3)
        k = 1
    elif kind == "9":
        for q, (i, j) in enumerate(_SYM_E):
            A[i, j] += x[q]
            if i != j:
                A[j, i] += x[q]
        k = 6
    else:
        A = A + x[:9].reshape(3, 3)
        k = 9
    h = h + x[k:k + 3]
    if kind == "12":
        c = c + x[k + 3]
    return A, h, c


def _gauss_newton(kind, A, h, c, W, G, H, n_res):
    """One stage; returns (A, h, c, iterations, status) with status ok/not_converged/degenerate."""
    for it in range(1, MAX_ITER + 1):
        JTJ, JTr, cost = _system(kind, A, h, c, W, G, H)
        x = _chol_solve(JTJ, -JTr)
        if x is None:
            return A, h, c, it, "degenerate"
        if float(np.max(np.abs(x))) < XTOL:
            A, h, c = _unpack(kind, A, h, c, x)
            return A, h, c, it, "ok"
        for _ in range(MAX_HALVINGS + 1):
            An, hn, cn = _unpack(kind, A, h, c, x)
            if _stage_cost(kind, An, hn, cn, W, G, H) <= cost + COST_EPS * n_res:
                break
            x = x * 0.5
        else:
            return A, h, c, it, "not_converged"
        A, h, c = An, hn, cn
    return A, h, c, MAX_ITER, "not_converged"


def _balance(A, h, c, W0, G, H, n, n_acc):
    """σ of the magnitude residuals / σ of the dot residuals weighted W0, clipped to 0.1…10."""
    Q = A.T @ A
    rm = _quad_coeffs(Q, h)
    rm[0] -= 1.0
    rc = _dir_coeffs(A, h, c)
    sm = math.sqrt(max(float(rm @ G @ rm), 0.0) / n)
    sc = math.sqrt(max(float(rc @ H @ rc), 0.0) / n_acc)
    return min(max(sm / max(W0 * sc, 1e-30), VC_MIN), VC_MAX)


def _sphere(G):
    """Linear sphere fit |w|² = 2 cᵀw + d from G: (centre, radius) or None."""
    idx = [1, 2, 3, 0]
    N = G[np.ix_(idx, idx)]
    rhs = G[idx][:, 4] + G[idx][:, 5] + G[idx][:, 6]
    x = _chol_solve(N, rhs)
    if x is None:
        return None
    cen = 0.5 * x[:3]
    r2 = x[3] + cen @ cen
    if not r2 > 0:
        return None
    return cen, math.sqrt(r2)


def _classic(G):
    """Marchent & Foster from G: (centre, T, sweeps) or (None, reason, sweeps)."""
    idx = [4, 5, 6, 7, 8, 9, 1, 2, 3]
    p = _chol_solve(G[np.ix_(idx, idx)], G[0, idx].copy())
    if p is None:
        return None, "quadric terms undetermined", 0
    A_, B_, C_, D_, E_, F_, Gx, Hy, Iz = p
    M = np.array([[A_, D_ / 2, E_ / 2], [D_ / 2, B_, F_ / 2], [E_ / 2, F_ / 2, C_]])
    g = np.array([Gx, Hy, Iz])
    ev, V, sweeps = jacobi_eigen(M)
    if not (np.all(ev > 0) or np.all(ev < 0)):
        return None, "hyperboloid", sweeps
    Minv = (V * (1.0 / ev)) @ V.T
    c = -0.5 * (Minv @ g)
    k = 1.0 + c @ M @ c
    gains = ev / k
    if not np.all(gains > 0):
        return None, "imaginary ellipsoid", sweeps
    Tm = (V * np.sqrt(gains)) @ V.T
    return c, Tm, sweeps


# ---------------------------------------------------------------- solve
def solve(mo: Moments, model="12", start: FitStart | None = None, limits: dict | None = None) -> dict:
    """Solve the streaming state: a plain dict (the C tc_fit_result_t, in µT)."""
    model = str(model)
    if model not in MODELS:
        raise ValueError(f"on-board fit: model '{model}' unknown; use one of {', '.join(MODELS)}")
    lim = default_limits()
    if start is not None:
        lim.update({k: float(v) for k, v in start.limits.items() if k in lim})
    lim.update({k: float(v) for k, v in (limits or {}).items() if k in lim})
    out = {"model": model, "status": "ok", "failed_checks": [], "iterations": 0,
           "offset_ut": None, "matrix": None, "field_ut": None, "dip_deg": None,
           "residual_rms_ut": None, "condition": None, "coverage": None, "thickness": None,
           "dip_std_deg": None, "n": mo.n, "n_accel": mo.n_acc, "limits": lim}
    if mo.n < MIN_SAMPLES:
        out["status"] = "poor_coverage"
        out["failed_checks"] = ["coverage"]
        return out
    if model == "12" and (mo.n_acc < MIN_SAMPLES or mo.n_acc != mo.n):
        out["status"] = "no_accel"
        return out
    G, H, cen = gram(mo)
    ev, _, _ = jacobi_eigen(G[1:4, 1:4])             # a ratio of eigenvalues: no 1/n
    thick = math.sqrt(max(ev.min(), 0.0) / ev.max()) if ev.max() > 0 else 0.0
    out["thickness"] = thick
    cov_mask = mo.cells_g if mo.n_acc > 0 else mo.cells_m
    coverage = bin(cov_mask).count("1") / (N_BANDS * N_SECTORS)
    out["coverage"] = coverage
    if thick < THICKNESS_MIN:
        out["status"] = "poor_coverage"
        out["failed_checks"] = ["thickness"]
        return out
    iters = 0
    c = 0.0
    status = "ok"
    if model == "classic":
        h, Tm, iters = _classic(G)
        if h is None:
            out.update(status="degenerate", iterations=iters, reason=Tm)
            return out
        A = Tm
    else:
        sp = _sphere(G)
        if sp is None:
            out["status"] = "degenerate"
            return out
        h, R = sp
        A = np.eye(3) / R
        n_res = mo.n
        if model in ("3", "9") or start is None:
            A, h, c, it, status = _gauss_newton("3" if model == "3" else "9", A, h, 0.0, 0.0,
                                                G, H, n_res)
            iters += it
        if model == "12" and status == "ok":
            if start is not None:
                A = np.asarray(start.matrix, float) * (mo.scale / float(start.field_ut))
                h = -cen
            else:
                best = None
                for P in proper_permutations():
                    dc = _dot_coeffs(P @ A, h, 0.0)
                    sd = float(H[0, :13] @ dc) / mo.n_acc
                    var = float(dc @ H[:13, :13] @ dc) / mo.n_acc - sd * sd
                    if best is None or var < best[0]:
                        best = (var, P)
                A = best[1] @ A
            dc = _dot_coeffs(A, h, 0.0)
            c = float(H[0, :13] @ dc) / mo.n_acc
            W = 2.0 / max(math.sqrt(max(1.0 - c * c, 0.0)), 0.2)
            W0 = W
            W_prev = g_prev = None
            for _ in range(VC_ROUNDS):
                A, h, c, it, status = _gauss_newton("12", A, h, c, W, G, H, n_res + mo.n_acc)
                iters += it
                if status != "ok":
                    break
                # variance components: the weight making the weighted dot residuals as large
                # as the magnitude residuals; fixed point W = W0·λ(W) found by secant steps
                gW = W0 * _balance(A, h, c, W0, G, H, mo.n, mo.n_acc) - W
                if abs(gW) < VC_TOL * W:
                    break
                if g_prev is None or gW == g_prev:
                    Wn = W + gW
                else:
                    Wn = W - gW * (W - W_prev) / (gW - g_prev)
                W_prev, g_prev = W, gW
                W = min(max(Wn, VC_MIN * W0), VC_MAX * W0)
        if status == "degenerate":
            out.update(status="degenerate", iterations=iters)
            return out
    # ---- physical units
    det = float(np.linalg.det(A))
    if not (math.isfinite(det) and abs(det) > 1e-30):
        out.update(status="degenerate", iterations=iters)
        return out
    k = _cbrt(abs(det))
    A_phys = A / k
    F = mo.scale / k
    h_phys = mo.ref + mo.scale * (cen + h)
    Q = A.T @ A
    rm = _quad_coeffs(Q, h)
    rm[0] -= 1.0
    rms_rel = math.sqrt(max(float(rm @ G @ rm), 0.0) / mo.n) / 2.0
    evq, _, _ = jacobi_eigen(A_phys.T @ A_phys)
    cond = math.sqrt(evq.max() / evq.min()) if evq.min() > 0 else float("inf")
    out.update(iterations=iters, offset_ut=h_phys.tolist(), matrix=A_phys.tolist(), field_ut=F,
               residual_rms_ut=F * rms_rel, condition=cond)
    if mo.n_acc > 0:
        dc = _dot_coeffs(A, h, 0.0)
        md = float(H[0, :13] @ dc) / mo.n_acc
        if mo.n_acc == mo.n:              # spread of the direction's dot (first order)
            dd = _dir_coeffs(A, h, md)
            e1 = float(H[0] @ dd) / mo.n_acc
            var = max(float(dd @ H @ dd) / mo.n_acc - e1 * e1, 0.0)
        else:
            var = max(float(dc @ H[:13, :13] @ dc) / mo.n_acc - md * md, 0.0)
        md = max(-1.0, min(1.0, md))
        cosI = math.sqrt(max(1.0 - md * md, 0.0))
        out["dip_deg"] = math.degrees(math.atan2(-md, cosI))
        out["dip_std_deg"] = math.degrees(math.sqrt(var) / max(cosI, 0.05))
    failed = []
    if not (lim["field_min_ut"] <= F <= lim["field_max_ut"]):
        failed.append("field")
    if float(np.max(np.abs(h_phys))) > lim["offset_max_ut"]:
        failed.append("offset")
    if not cond <= lim["condition_max"]:
        failed.append("condition")
    if not rms_rel <= lim["residual_max_frac"]:
        failed.append("residual")
    if coverage < lim["coverage_min"]:
        failed.append("coverage")
    if model == "12" and not out["dip_std_deg"] <= lim["dip_std_max_deg"]:
        failed.append("dip_std")
    out["failed_checks"] = failed
    if status != "ok":
        out["status"] = status
    elif "coverage" in failed:
        out["status"] = "poor_coverage"
    elif failed:
        out["status"] = "rejected"
    return out


# ---------------------------------------------------------------- fit_magnetic method
_REASONS = {
    "field": "field {F:.3g} outside {lo}–{hi} µT (units not µT, or a magnetic disturbance)",
    "offset": "hard-iron offset exceeds {omax} µT",
    "condition": "matrix condition {cond:.3g} > {cmax}",
    "residual": "residual RMS is {rp:.2f}% of the field (> {rmax:.1f}%)",
    "coverage": "only {cov:.0f}% of the 32 direction cells seen (< {cmin:.0f}%): rotate "
                "through more attitudes",
    "dip_std": "dip varies by {ds:.2f}° (> {dsmax}°): misalignment or accelerometer not "
               "calibrated",
}


def fit_linearised(mag, accel=None, static_mask=None, *, model="auto",
                   start: FitStart | dict | None = None, limits: dict | None = None):
    """The on-board fit on host arrays, as a :class:`~thermocal.models.magnetic.MagCalibration`.

    ``model`` "auto" = 12 when accel rows are given, else 9.  With accel and a
    ``static_mask``, only the static samples are summed (the unit adds samples
    at rest when it uses the accelerometer).  FitError (one line)
    when the state cannot give a solution (too few samples, planar data, no
    accelerometer for 12, degenerate / hyperboloid); a fit that did not converge
    or fails a check is returned with ``qc["pass"]`` False and the reasons.
    ``stats["onboard"]`` is the plain result of :func:`solve` (what the unit computes).
    """
    from .magnetic import MagCalibration
    if isinstance(start, dict):
        start = FitStart.from_dict(start)
    model = str(model)
    if model == "auto":
        model = "12" if accel is not None else "9"
    if static_mask is not None and accel is not None:
        keep = np.asarray(static_mask, bool).reshape(-1)
        mag = np.asarray(mag, float)
        if keep.size != len(mag):
            raise ValueError(f"mag fit: static_mask has {keep.size} values for {len(mag)} samples")
        mag, accel = mag[keep], np.asarray(accel, float)[keep]
    mo = accumulate(mag, accel, start)
    res = solve(mo, model, start, limits)
    st = res["status"]
    if res["matrix"] is None:
        if st == "poor_coverage" and mo.n < MIN_SAMPLES:
            why = f"only {mo.n} usable samples (need ≥ {MIN_SAMPLES})"
        elif st == "poor_coverage":
            why = f"data lie nearly in one plane (thickness {res['thickness']:.3f} < {THICKNESS_MIN})"
        elif st == "no_accel":
            why = (f"model 12 needs an accelerometer reading on every sample ({mo.n_acc} of "
                   f"{mo.n} have one)")
        else:
            why = ("the normal equations are singular or the quadric is not an ellipsoid "
                   f"({res.get('reason', 'degenerate')})")
        raise FitError(f"mag fit (linearised {model}): {why}; rotate the unit through more "
                       "attitudes" + (" or give accel_body" if st == "no_accel" else ""))
    lim = res["limits"]
    F = res["field_ut"]
    fmt = dict(F=F, lo=lim["field_min_ut"], hi=lim["field_max_ut"], omax=lim["offset_max_ut"],
               cond=res["condition"], cmax=lim["condition_max"],
               rp=100 * res["residual_rms_ut"] / F, rmax=100 * lim["residual_max_frac"],
               cov=100 * res["coverage"], cmin=100 * lim["coverage_min"],
               ds=res["dip_std_deg"] or 0.0, dsmax=lim["dip_std_max_deg"])
    reasons = [_REASONS[k].format(**fmt) for k in res["failed_checks"] if k in _REASONS]
    if st == "not_converged":
        reasons.append(f"fit did not converge in {res['iterations']} iterations")
    checks = {k: qc_result([_REASONS[k].format(**fmt) if k in _REASONS else f"{k} failed"]
                           if k in res["failed_checks"] else []) for k in CHECKS}
    qc = qc_result(reasons, warnings=[], checks=checks)
    cal = MagCalibration(method="linearised", matrix=res["matrix"],
                         offset_poly=[[v] for v in res["offset_ut"]], field_ut=F,
                         dip_deg=res["dip_deg"], residual_rms_ut=res["residual_rms_ut"],
                         coverage={"direction_cells_fraction": res["coverage"],
                                   "field_direction_fraction": res["coverage"],
                                   "n_points": mo.n},
                         qc=qc,
                         stats={"n_samples": mo.n, "n_points": mo.n, "points": "samples",
                                "iterations": res["iterations"],
                                "converged": st not in ("not_converged",),
                                "stop_reason": st, "n_params": {"3": 4, "9": 9, "12": 13,
                                                                "classic": 9}[model],
                                "model": model, "onboard": jsonable(res)})
    if model == "12" or accel is not None:
        from .magnetic import axis_map_name, nearest_signed_permutation, _sqrtm_inv_sym
        M = np.asarray(res["matrix"])
        if model == "12":
            cal.axis_map = axis_map_name(nearest_signed_permutation(M @ _sqrtm_inv_sym(M)))
    return cal
