"""Tilt-compensated compass heading and the 24 axis-aligned mountings.

Frames: body = calibrated-accelerometer frame; world ENU (x east, y north,
z up).  ``accel_body`` is specific force (points *up* at rest, m/s²; only its
direction is used), ``mag_body`` the calibrated field (µT; only its direction
is used).  Heading is the azimuth of the device's forward axis, clockwise
from magnetic north, in degrees [0, 360).

Mounting: the user names the body face that points *down* and the body face
that points *forward* (e.g. ``("-z", "+y")``, the default: z up, y forward).
Faces are ``"+x" "-x" "+y" "-y" "+z" "-z"``; forward must be perpendicular
to down, giving 6 × 4 = 24 mountings (:data:`MOUNTINGS`).

Near ±90° pitch the horizontal projection of the forward axis vanishes and
its azimuth becomes noise, then flips.  Beyond ``switch_pitch_deg`` the
heading is taken from the device's up face instead (nose up: the up face
points backwards, so its reverse is used; nose down: the up face itself) —
the "choose another forward axis" rule.  Set ``switch_pitch_deg=90`` to
disable it.
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from .compiled import jit

FACES: dict[str, np.ndarray] = {
    "+x": np.array([1.0, 0, 0]), "-x": np.array([-1.0, 0, 0]),
    "+y": np.array([0, 1.0, 0]), "-y": np.array([0, -1.0, 0]),
    "+z": np.array([0, 0, 1.0]), "-z": np.array([0, 0, -1.0]),
}
DEFAULT_MOUNTING = ("-z", "+y")


def _face(name: str) -> np.ndarray:
    key = str(name).strip().lower()
    if len(key) == 2 and key[0] in "xyz" and key[1] in "+-":
        key = key[1] + key[0]
    if len(key) == 1 and key in "xyz":
        key = "+" + key
    if key not in FACES:
        raise ValueError(f"mounting: face '{name}' unknown; use one of "
                         f"{', '.join(FACES)}")
    return FACES[key]


def mounting_axes(mounting=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, forward, up) unit vectors of the device, in body coordinates.

    ``mounting`` is None (default ``("-z", "+y")``), a pair ``(down, forward)``
    of face names, a dict ``{"down": ..., "forward": ...}`` or a string
    ``"down=-z,forward=+y"``.
    """
    if mounting is None:
        mounting = DEFAULT_MOUNTING
    if isinstance(mounting, str):
        parts = dict(p.split("=", 1) for p in mounting.replace(" ", "").split(",") if "=" in p)
        if "down" not in parts or "forward" not in parts:
            raise ValueError(f"mounting: '{mounting}' not understood; write "
                             "'down=-z,forward=+y'")
        mounting = (parts["down"], parts["forward"])
    if isinstance(mounting, dict):
        mounting = (mounting.get("down"), mounting.get("forward"))
    down, fwd = _face(mounting[0]), _face(mounting[1])
    if abs(down @ fwd) > 0.5:
        raise ValueError(f"mounting: forward face {mounting[1]} must be perpendicular "
                         f"to the down face {mounting[0]}")
    up = -down
    right = np.cross(fwd, up)
    return right, fwd, up


def mounting_name(mounting=None) -> str:
    """Canonical text ``"down=-z,forward=+y"`` of a mounting."""
    _, f, u = mounting_axes(mounting)
    inv = {tuple(v): k for k, v in FACES.items()}
    return f"down={inv[tuple(-u)]},forward={inv[tuple(f)]}"


def _all_mountings() -> list[tuple[str, str]]:
    out = []
    for d in FACES:
        for f in FACES:
            if abs(FACES[d] @ FACES[f]) < 0.5:
                out.append((d, f))
    return out


MOUNTINGS: list[tuple[str, str]] = _all_mountings()   # the 24 (down, forward) pairs


def mounting_matrix(mounting=None) -> np.ndarray:
    """3×3 rotation device → body (columns right, forward, up of the device)."""
    r, f, u = mounting_axes(mounting)
    return np.column_stack([r, f, u])


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / n


def pitch_deg(accel_body: np.ndarray, mounting=None) -> np.ndarray:
    """Pitch of the forward axis above the horizontal (deg, nose up positive)."""
    _, f, _ = mounting_axes(mounting)
    return _asin_deg(_unit(np.atleast_2d(np.asarray(accel_body, float))) @ f)


def tilt_compensated_heading(accel_body: np.ndarray, mag_body: np.ndarray,
                             mounting=None, *, switch_pitch_deg: float = 70.0,
                             return_switched: bool = False):
    """Heading (deg, [0, 360)) of the device's forward axis, clockwise from magnetic north.

    accel_body (n,3) specific force [m/s²] and mag_body (n,3) [µT], both in the
    body frame.  Beyond ``switch_pitch_deg`` of pitch the heading comes from
    the device's up face (see module docstring); with ``return_switched``
    also returns the (n,) bool mask of samples where that happened.
    """
    _, f, u_dev = mounting_axes(mounting)
    return heading_of_axis(accel_body, mag_body, f, u_dev, switch_pitch_deg=switch_pitch_deg,
                           return_switched=return_switched)


def heading_of_axis(accel_body: np.ndarray, mag_body: np.ndarray, forward: np.ndarray,
                    up_face: np.ndarray | None = None, *, switch_pitch_deg: float = 90.0,
                    return_switched: bool = False):
    """Heading (deg) of any body-frame direction ``forward`` (3,), e.g. a fitted pointing axis.

    ``up_face`` (3,), perpendicular to ``forward``, is used beyond
    ``switch_pitch_deg`` (see :func:`tilt_compensated_heading`).
    """
    k = _compass_terms(accel_body, mag_body, forward, up_face, switch_pitch_deg)
    hd = _heading_deg(k[1], k[2])
    return (hd, k[3]) if return_switched else hd


def compass_points(accel_body: np.ndarray, mag_body: np.ndarray, mounting=None, *,
                   switch_pitch_deg: float = 70.0) -> dict[str, np.ndarray]:
    """Per sample (n,) what a compass check scores: ``pitch_deg`` (:func:`pitch_deg`),
    ``heading_deg`` (:func:`tilt_compensated_heading`), ``dip_deg`` (the field's angle
    below the horizontal: arcsin of −f·B / (|f| |B|)) and ``field`` (|B|, the unit of
    ``mag_body``), all from one pass over the samples."""
    _, f, u_dev = mounting_axes(mounting)
    sin_p, y, x, _, cos_fb, field = _compass_terms(accel_body, mag_body, f, u_dev,
                                                   switch_pitch_deg)
    return {"pitch_deg": _asin_deg(sin_p), "heading_deg": _heading_deg(y, x),
            "dip_deg": _asin_deg(-cos_fb), "field": field}


def _asin_deg(s: np.ndarray) -> np.ndarray:
    return np.rad2deg(np.arcsin(np.clip(s, -1, 1)))


def _heading_deg(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """atan2(y, x) in degrees, [0, 360) (numpy's arctan2: its SIMD version differs from
    libm's in the last bit, so it stays outside the kernels)."""
    return _degrees_0_360(np.arctan2(y, x))


@jit
def _degrees_0_360(rad):
    """In place: radians → degrees (numpy's rad2deg: × 180/π) wrapped into [0, 360) as
    ``np.remainder(d, 360)`` does (fmod, then + 360 for a negative remainder, −0 → +0;
    for |d| < 360, fmod(d, 360) is d itself), then 360 → 0."""
    k = 180.0 / np.pi
    for i in range(rad.shape[0]):
        d = rad[i] * k
        if d > 0.0:
            d = d if d < 360.0 else d % 360.0
        elif d < 0.0:
            d = d + 360.0 if d > -360.0 else d % 360.0
        elif d == 0.0:
            d = 0.0
        rad[i] = 0.0 if d >= 360.0 else d
    return rad


def _compass_terms(accel_body, mag_body, forward, up_face, switch_pitch_deg: float):
    """(sin pitch, east and north components of the heading axis, switched, cos of the
    angle between accel and field, |field|), each (n,): :func:`_compass_kernel` on
    checked C-contiguous float arrays."""
    a = np.atleast_2d(np.asarray(accel_body, float))
    m = np.atleast_2d(np.asarray(mag_body, float))
    if a.shape != m.shape or a.ndim != 2 or a.shape[-1] != 3:
        raise ValueError(f"heading: accel_body {a.shape} and mag_body {m.shape} must both "
                         "be (n, 3)")
    f = np.asarray(forward, float)
    f = f / np.linalg.norm(f)
    u_dev = f if up_face is None else np.asarray(up_face, float)
    sin_switch = float(np.sin(np.deg2rad(min(float(switch_pitch_deg), 90.0))))
    return _compass_kernel(np.ascontiguousarray(a), np.ascontiguousarray(m),
                           np.ascontiguousarray(f), np.ascontiguousarray(u_dev, float),
                           sin_switch)


@jit
def _compass_kernel(a, m, f, u_dev, sin_switch):
    """Per sample, :func:`_compass_row`'s terms in one pass."""
    n = a.shape[0]
    sin_p = np.empty(n)
    y = np.empty(n)
    x = np.empty(n)
    switched = np.empty(n, np.bool_)
    cos_am = np.empty(n)
    field = np.empty(n)
    for i in range(n):
        sin_p[i], y[i], x[i], switched[i], cos_am[i], field[i] = _compass_row(
            a[i, 0], a[i, 1], a[i, 2], m[i, 0], m[i, 1], m[i, 2], f, u_dev, sin_switch)
    return sin_p, y, x, switched, cos_am, field


@jit
def _compass_row(a0, a1, a2, m0, m1, m2, f, u_dev, sin_switch):
    """One sample's (sin p, h·east, h·north, switched, cos(accel, field), |field|):
    :func:`_compass_up`, then :func:`_compass_rest`."""
    na, u0, u1, u2, s = _compass_up(a0, a1, a2, f)
    return (s,) + _compass_rest(a0, a1, a2, m0, m1, m2, na, u0, u1, u2, s, f, u_dev,
                                sin_switch)


@jit
def _compass_up(a0, a1, a2, f):
    """|accel|, the unit up vector and sin p = up·f (summed left to right: numpy's
    ``up @ f`` for every axis-aligned f, the 24 mountings; for an oblique f — a fitted
    pointing axis — OpenBLAS's matrix-vector order can differ in the last bit, which
    only matters for a sample within one rounding of the switch angle, never at
    ``heading_of_axis``'s default 90°).  ``np.divide``: IEEE division (±inf, NaN for a
    zero vector, as numpy gives), no ZeroDivisionError."""
    na = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    u0, u1, u2 = np.divide(a0, na), np.divide(a1, na), np.divide(a2, na)
    return na, u0, u1, u2, u0 * f[0] + u1 * f[1] + u2 * f[2]


@jit
def _compass_rest(a0, a1, a2, m0, m1, m2, na, u0, u1, u2, s, f, u_dev, sin_switch):
    """(h·east, h·north, switched, cos(accel, field), |field|) of one sample from
    :func:`_compass_up`'s terms: the operations the numpy version did, in the same order
    (east = unit(m × up), north = up × east, h = f or −sign(sin p)·u_dev beyond the
    switch, then h·east and h·north; f·m / (|f| |m|) and |m|)."""
    c0, c1, c2 = m1 * u2 - m2 * u1, m2 * u0 - m0 * u2, m0 * u1 - m1 * u0
    nc = np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    e0, e1, e2 = np.divide(c0, nc), np.divide(c1, nc), np.divide(c2, nc)
    n0, n1, n2 = u1 * e2 - u2 * e1, u2 * e0 - u0 * e2, u0 * e1 - u1 * e0
    sw = np.abs(s) > sin_switch
    if sw:
        g = -np.sign(s)
        h0, h1, h2 = g * u_dev[0], g * u_dev[1], g * u_dev[2]
    else:
        h0, h1, h2 = f[0], f[1], f[2]
    nm = np.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    return (h0 * e0 + h1 * e1 + h2 * e2, h0 * n0 + h1 * n1 + h2 * n2, sw,
            np.divide(a0 * m0 + a1 * m1 + a2 * m2, na * nm), nm)


LEVEL_MARGIN = 1e-12    # relative: |sin p| this close to sin(limit) is decided by arcsin


def level_bounds(max_pitch_deg: float) -> tuple[float, float]:
    """(lo, hi): |sin p| < lo is surely |pitch| < ``max_pitch_deg`` (0 < it < 90) and
    |sin p| > hi surely not, as :func:`pitch_deg` computes pitch (arcsin is monotonic; its
    rounding moves the angle by ~1e-16 relative, the margin by ~1e-12); in between (and
    NaN) :func:`below_pitch` decides."""
    if not 0.0 < max_pitch_deg < 90.0:
        raise ValueError(f"max_pitch_deg {max_pitch_deg:g} must be in (0, 90)")
    lim = float(np.sin(np.deg2rad(max_pitch_deg)))
    return lim * (1.0 - LEVEL_MARGIN), lim * (1.0 + LEVEL_MARGIN)


def below_pitch(sin_p: np.ndarray, max_pitch_deg: float) -> np.ndarray:
    """(n,) bool: |pitch| < ``max_pitch_deg``, pitch as :func:`pitch_deg` takes it from sin p."""
    return np.abs(_asin_deg(np.asarray(sin_p, float))) < max_pitch_deg


def wrap180(deg: np.ndarray) -> np.ndarray:
    """Wrap angles (deg) into [-180, 180)."""
    return (np.asarray(deg, float) + 180.0) % 360.0 - 180.0


def true_heading_from_rotation(rot_body_to_world: np.ndarray, mounting=None,
                               *, switch_pitch_deg: float = 70.0) -> np.ndarray:
    """Reference heading (deg) from true attitudes (n,3,3 body→world, ENU), same rule.

    Uses magnetic north = world +y (the simulator's convention).
    """
    R = np.asarray(rot_body_to_world, float).reshape(-1, 3, 3)
    up_body = R[:, 2, :]                       # world z expressed in body
    north_body = R[:, 1, :]
    return tilt_compensated_heading(up_body, north_body, mounting,
                                    switch_pitch_deg=switch_pitch_deg)


def evaluate_mountings(correct_fn, measure_fn, rotations_world: np.ndarray,
                       mountings: Iterable = MOUNTINGS, *,
                       switch_pitch_deg: float = 70.0) -> dict:
    """Orientation-independence test: calibrate once, score heading in every mounting.

    ``rotations_world`` (n,3,3): attitudes of the *device* (device → world).
    For each mounting M (device → body), the body attitude is R_dev Mᵀ;
    ``measure_fn(R_body (n,3,3)) -> (accel_body (n,3), mag_raw (n,3), temp_c (n,) or None)``
    simulates the readings; ``correct_fn(mag_raw, temp_c) -> mag_body``
    applies the calibration under test.  Returns per-mounting RMS / max heading
    error (deg) and the worst mounting.
    """
    Rdev = np.asarray(rotations_world, float).reshape(-1, 3, 3)
    rows = []
    for mt in mountings:
        M = mounting_matrix(mt)
        Rb = Rdev @ M.T
        acc, raw, temp = measure_fn(Rb)
        mb = correct_fn(raw, temp)
        est = tilt_compensated_heading(acc, mb, mt, switch_pitch_deg=switch_pitch_deg)
        ref = true_heading_from_rotation(Rb, mt, switch_pitch_deg=switch_pitch_deg)
        err = wrap180(est - ref)
        rows.append({"mounting": mounting_name(mt), "rms_deg": float(np.sqrt(np.mean(err ** 2))),
                     "max_deg": float(np.max(np.abs(err)))})
    worst = max(rows, key=lambda r: r["rms_deg"])
    return {"per_mounting": rows, "worst": worst,
            "mean_rms_deg": float(np.mean([r["rms_deg"] for r in rows]))}


def inclination_of_axis(accel_body: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Elevation (deg) of a body-frame direction above the horizontal (up positive)."""
    up = _unit(np.atleast_2d(np.asarray(accel_body, float)))
    a = np.asarray(axis, float)
    return _asin_deg(up @ (a / np.linalg.norm(a)))


def fit_pointing_axis(groups: Sequence, hint=None) -> dict:
    """Body-frame pointing axis from groups of shots rotated about one fixed direction.

    ``groups``: list of ``(accel_body (k,3), mag_body (k,3))``, each taken while
    the device was rolled about a fixed pointing direction.  Gravity and field
    are fixed in the world, so ``p·up`` and ``p·b̂`` are constant within a
    group: p is the direction that minimises their within-group variance
    (smallest right singular vector).  ``hint`` (3,) picks the sign.  Returns
    ``{"axis": [x,y,z], "offset_deg": angle from hint, "rms": residual}``.
    """
    rows = []
    for acc, mag in groups:
        up, bn = _unit(np.asarray(acc, float)), _unit(np.asarray(mag, float))
        if len(up) < 3:
            raise ValueError("fit_pointing_axis: each group needs at least 3 shots")
        rows += [up - up.mean(axis=0), bn - bn.mean(axis=0)]
    X = np.vstack(rows)
    _, sv, vt = np.linalg.svd(X, full_matrices=False)
    p = vt[-1]
    h = np.array([0.0, 1.0, 0.0]) if hint is None else np.asarray(hint, float)
    if p @ h < 0:
        p = -p
    off = float(np.rad2deg(np.arccos(np.clip(p @ h / np.linalg.norm(h), -1, 1))))
    return {"axis": p.tolist(), "offset_deg": off, "rms": float(sv[-1] / np.sqrt(len(X)))}
