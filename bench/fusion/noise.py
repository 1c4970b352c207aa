"""Measurement noise of the camera-velocity update: front-end covariance -> eq. 16-18.

Two pieces (derivation with every Jacobian in docs/backend.md, "Camera noise"):

* :func:`mean_flow_cov_px2`: the covariance of a tracker's mean displacement (eq. 15)
  from the spread of its per-feature flows, robustly (MAD), over ``n``;
* :func:`camera_velocity_cov`: that covariance, the range noise and the gyro noise
  carried through eq. 16-18 to the planar camera velocity ``z (2,)`` in m/s, plus the
  calibrated floor for errors no front-end reports (``fusion.cam_floor_px``).
"""

from __future__ import annotations

import numpy as np

#: MAD -> 1-sigma of a normal distribution.
MAD_TO_SIGMA = 1.4826
#: Largest correlation coefficient kept in a robust 2x2 covariance (stays invertible).
MAX_CORR = 0.99
#: Parameters of the affine flow field fitted before the spread is taken.
AFFINE_DOF = 3
#: Residuals beyond this many MAD sigmas are left out of the affine field's refit.
OUTLIER_SIGMAS = 3.5


#: Rows u, v, u + v, u - v of a residual combination: the per-axis MAD sigmas and the
#: Gnanadesikan-Kettenring cross term's, in one product.
_COMBOS = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, -1.0]])


def _median_rows(a: np.ndarray) -> np.ndarray:
    """Median of each row of ``(k, n)``: ``np.median(a, axis=1)`` by one partition,
    without its per-call overhead (which dominates at a few hundred features)."""
    n = a.shape[1]
    h = n // 2
    if n % 2:
        return np.partition(a, h, axis=1)[:, h]
    part = np.partition(a, (h - 1, h), axis=1)
    return 0.5 * (part[:, h - 1] + part[:, h])


def _mad_sigmas(cols: np.ndarray) -> np.ndarray:
    """``(k,)`` MAD sigmas of the rows of ``(k, n)``."""
    return MAD_TO_SIGMA * _median_rows(np.abs(cols - _median_rows(cols)[:, None]))


def _cov_from_sigmas(s: np.ndarray) -> np.ndarray:
    """``(2, 2)`` from the MAD sigmas of ``u, v, u + v, u - v``, ``|rho| <= MAX_CORR``."""
    su, sv = s[0], s[1]
    lim = MAX_CORR * su * sv
    c = min(max(0.25 * (s[2] ** 2 - s[3] ** 2), -lim), lim)
    return np.array([[su * su, c], [c, sv * sv]])


def robust_cov_px2(r: np.ndarray) -> np.ndarray:
    """``(2, 2)`` robust covariance of ``(N, 2)`` residuals.

    Per axis the MAD sigma; the cross term by Gnanadesikan and Kettenring (1972),
    ``cov(u, v) = (s(u + v)^2 - s(u - v)^2) / 4`` with the MAD sigma ``s``, its
    correlation clipped to ``|rho| <= MAX_CORR``.
    """
    r = np.asarray(r, dtype=np.float64).reshape(-1, 2)
    return _cov_from_sigmas(_mad_sigmas(_COMBOS @ r.T))


def _affine_residuals(pts: np.ndarray, flow: np.ndarray,
                      sel: np.ndarray | None = None) -> np.ndarray:
    """``(4, N)`` combinations (:data:`_COMBOS`) of every flow's residual about the
    least-squares affine field fitted to the rows ``sel`` (all by default).

    The field is ``f ~ f_mean + B^T (x - x_mean)`` over ``sel`` with ``B = C^-1 sum dx
    df^T`` and ``C`` the points' 2x2 scatter, in closed form: the same fit as ``lstsq``
    on ``[1, x, y]``, without its per-call cost. ``lstsq`` only for a degenerate point
    set (all on one line: the slope across it is not determined).
    """
    p = pts if sel is None else pts[sel]
    f = flow if sel is None else flow[sel]
    pm, fm = p.mean(axis=0), f.mean(axis=0)
    dp = p - pm
    M = dp.T @ np.concatenate([dp, f - fm], axis=1)  # (2, 4): [C | sum dx df^T]
    c00, c01, c11 = M[0, 0], M[0, 1], M[1, 1]
    det = c00 * c11 - c01 * c01
    if det > 1e-10 * c00 * c11:
        B = np.array([[c11, -c01], [-c01, c00]]) @ M[:, 2:] / det
        a = fm - pm @ B
    else:
        beta = np.linalg.lstsq(np.column_stack([np.ones(len(p)), dp]), f, rcond=None)[0]
        B = beta[1:]
        a = beta[0] - pm @ B
    return _COMBOS @ (flow - a - pts @ B).T


def _refit_rows(cols: np.ndarray, s: np.ndarray) -> np.ndarray | None:
    """The features within ``OUTLIER_SIGMAS`` MAD sigmas ``s[:2]`` of the affine field on
    both axes (``cols``: :func:`_affine_residuals`), or None where no refit is made (no
    feature left out, or too few left to fit)."""
    lim = OUTLIER_SIGMAS * np.maximum(s[:2], 1e-9)
    inl = (np.abs(cols[0]) <= lim[0]) & (np.abs(cols[1]) <= lim[1])
    return inl if 2 * AFFINE_DOF < np.count_nonzero(inl) < len(inl) else None


def mean_flow_cov_px2(points_px: np.ndarray, flow_px: np.ndarray) -> np.ndarray:
    """``(2, 2)`` covariance (px^2) of the mean of ``(N, 2)`` per-feature flows.

    The flows of a plane seen by a moving camera vary across the image (rotation about
    the optical axis, divergence, tilt): that is motion, not noise. So the spread is
    taken about the least-squares affine field ``flow ~ a + B (x - x_mean)`` (whose
    value at the centroid is the mean flow itself; refitted once without residuals
    beyond ``OUTLIER_SIGMAS`` MAD sigmas), robustly (:func:`robust_cov_px2`),
    corrected for the fitted parameters (``N / (N - 3)``) and divided by ``N``: the
    covariance of a mean of ``N`` independent errors. With ``N <= 6`` the spread is
    about the median. Tracking errors correlated between features (blur, a common LK
    bias) are not in it; the back-end's floor covers them.

    It runs on every frame of every tracked method, so it is vectorised: at most two
    closed-form affine fits and four batched partitions, no Python loop.
    """
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    flow = np.asarray(flow_px, dtype=np.float64).reshape(-1, 2)
    n = len(flow)
    if n == 0:
        return np.full((2, 2), np.nan)
    if n > 2 * AFFINE_DOF:
        cols = _affine_residuals(pts, flow)
        s = _mad_sigmas(cols)
        # one refit without the gross outliers (mismatches would tilt the field)
        inl = _refit_rows(cols, s)
        if inl is not None:
            s = _mad_sigmas(_affine_residuals(pts, flow, inl))
        dof = n - AFFINE_DOF
    else:
        s = _mad_sigmas(_COMBOS @ (flow - np.median(flow, axis=0)).T)
        dof = max(n - 1, 1)
    return _cov_from_sigmas(s) * (n / dof) / n


def mean_flow_pull_px(points_px: np.ndarray, flow_px: np.ndarray) -> np.ndarray:
    """``(2,)`` px: how far the features that disagree with the rest pull the mean flow.

    The mean of ``(N, 2)`` flows (eq. 15) minus the affine field of the others (the
    refit of :func:`mean_flow_cov_px2` without the residuals beyond ``OUTLIER_SIGMAS``
    MAD sigmas) at the centroid: ``sum over those features of r_i / N``. Features on a
    moving object, on clutter above the floor or in a passing shadow move coherently
    but differently from the floor; the robust spread leaves them out, the mean does
    not, so its error has this part, which the spread cannot see. Zero when no feature
    is left out or ``N <= 6``.
    """
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    flow = np.asarray(flow_px, dtype=np.float64).reshape(-1, 2)
    n = len(flow)
    if n <= 2 * AFFINE_DOF:
        return np.zeros(2)
    cols = _affine_residuals(pts, flow)
    inl = _refit_rows(cols, _mad_sigmas(cols[:2]))
    if inl is None:
        return np.zeros(2)
    # the inliers' residuals about their own least-squares fit sum to zero
    return _affine_residuals(pts, flow, inl)[:2].mean(axis=1)


def camera_velocity_cov(z_mps: np.ndarray, *, h_m: float, dt_s: float, fx: float,
                        fy: float, cov_disp_px2: np.ndarray | None, sigma_h_m: float,
                        gyro_noise_density: float, R_camera_body: np.ndarray,
                        floor_px: float) -> np.ndarray:
    """``(2, 2)`` covariance (m^2/s^2) of the planar camera velocity ``z`` (eq. 16-18).

    ``z = h (-D d / dt + E w_c)`` with ``D = diag(1/fx, 1/fy)``, ``E = [[0, -1, 0],
    [1, 0, 0]]`` (eq. 17-18), ``w_c = R_camera_body w_body``. First order, independent
    sources:

    * displacement: ``J_d = -(h / dt) D``, covariance ``cov_disp_px2 + floor_px^2 I``;
    * altitude: ``J_h = z / h`` (both terms scale with ``h``), variance ``sigma_h^2``;
    * gyro: ``J_w = h E R_camera_body``, the mean rate over ``dt`` of white noise of
      density ``gyro_noise_density``: ``sigma^2 / dt`` per axis.

    The exact derotation's Jacobian at the principal point is eq. 17-18's, so one
    expression serves both modes.
    """
    cov_d = np.eye(2) * floor_px ** 2
    if cov_disp_px2 is not None:
        cov_d = cov_d + cov_disp_px2
    J_d = -(h_m / dt_s) * np.diag([1.0 / fx, 1.0 / fy])
    J_h = np.asarray(z_mps, dtype=float).reshape(2, 1) / h_m
    E = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    J_w = h_m * E @ np.asarray(R_camera_body, dtype=float)
    cov = (J_d @ cov_d @ J_d.T + sigma_h_m ** 2 * (J_h @ J_h.T)
           + (gyro_noise_density ** 2 / dt_s) * (J_w @ J_w.T))
    return 0.5 * (cov + cov.T)
