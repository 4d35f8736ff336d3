"""
Smoothing and differentiation of joint-angle trajectories (thesis sec. 3.2, Fig. 3.2).

The thesis smoothed the joint angles with a cubic spline, differentiated the spline and fed
angles, velocities and accelerations to the equations of motion to get torques. A natural
cubic smoothing spline (``scipy.interpolate.make_smoothing_spline``) forces q'' = 0 at both
ends of the segment, which biases exactly the end-point accelerations (hence torques) that
the terminal conditions of inverse optimal control depend on. We use instead a penalised
regression spline (O'Sullivan 1986; Wand & Ormerod 2008):

    min_c  |y - B c|^2 + lam int (s^(d)(t))^2 dt,      s(t) = sum_i c_i B_i(t),

with B a clamped degree-5 B-spline basis on equally spaced knots (so the acceleration is
C^3 between knots and C^2 overall) and d = 4 by default. The null space of the penalty is
the cubic polynomials, i.e. as lam -> infinity the fit tends to the least-squares
cubic, the trajectory family of the forward solver (sec. 2.1.1); no boundary condition is
imposed. lam is chosen per joint by generalised cross-validation (GCV) or, when the noise
level is known, as the smoothest fit whose residual sum of squares stays within one
chi-square standard deviation of (n - edf) sigma^2 (discrepancy principle). Both are
evaluated in closed form from one eigendecomposition (Demmler-Reinsch basis), so a fit costs
well under a millisecond for typical segments.
"""
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline

DEGREE = 5
PENALTY_ORDER = 4
_LOG_LAM = np.linspace(-10.0, 14.0, 97)


@dataclass(frozen=True)
class SmoothingFit:
    """
    A fitted vector-valued smoothing spline.

    Attributes
    ----------
    spline : scipy.interpolate.BSpline
        Spline with coefficients (n_basis, D); time in the units of the data.
    lam : numpy.ndarray
        (D,) smoothing parameter chosen per column.
    edf : numpy.ndarray
        (D,) effective degrees of freedom (trace of the hat matrix).
    residual_std : numpy.ndarray
        (D,) RMS of the residuals at the samples.
    method : str
        'gcv', 'noise' or 'fixed'.

    """

    spline: BSpline
    lam: np.ndarray
    edf: np.ndarray
    residual_std: np.ndarray
    method: str

    def __call__(self, t, nu=0):
        """
        Evaluate the spline or its derivative.

        Parameters
        ----------
        t : array_like
            (N,) times.
        nu : int
            Derivative order (0 value, 1 velocity, 2 acceleration, ...).

        Returns
        -------
        numpy.ndarray
            (N, D) values.

        """
        t = np.asarray(t, dtype=float)
        spl = self.spline if nu == 0 else self.spline.derivative(nu)
        return np.asarray(spl(t, extrapolate=True)).reshape(t.shape[0], -1)


def _basis(t, n_segments, degree, order):
    """Clamped B-spline basis at t and the penalty matrix int B_i^(d) B_j^(d) dt."""
    t0, t1 = float(t[0]), float(t[-1])
    inner = np.linspace(t0, t1, n_segments + 1)
    knots = np.r_[[t0] * degree, inner, [t1] * degree]
    bmat = BSpline.design_matrix(t, knots, degree, extrapolate=True).toarray()
    nb = bmat.shape[1]
    if order > degree or order < 1:
        return knots, bmat, np.zeros((nb, nb))
    # Gauss-Legendre, exact for the degree 2 (degree - order) integrand on each interval
    n_gauss = degree - order + 1
    xg, wg = np.polynomial.legendre.leggauss(n_gauss)
    half = 0.5 * np.diff(inner)
    mid = 0.5 * (inner[1:] + inner[:-1])
    xq = (mid[:, None] + half[:, None] * xg[None, :]).ravel()
    wq = (half[:, None] * wg[None, :]).ravel()
    dmat = BSpline(knots, np.eye(nb), degree).derivative(order)(xq)
    return knots, bmat, dmat.T @ (wq[:, None] * dmat)


def smooth(t, y, lam='gcv', noise_std=None, degree=DEGREE, penalty_order=PENALTY_ORDER,
           n_segments=None):
    """
    Fit a penalised smoothing spline to samples of one or several trajectories.

    Parameters
    ----------
    t : array_like
        (n,) strictly increasing sample times.
    y : array_like
        (n,) or (n, D) samples.
    lam : {'gcv', 'noise'} or float or array_like
        Smoothing parameter: chosen by generalised cross-validation ('gcv', default), by
        matching ``noise_std`` ('noise'), or given (scalar or (D,)).
    noise_std : float or array_like, optional
        Noise standard deviation per column, for ``lam='noise'``.
    degree : int
        B-spline degree (5: acceleration is C^3-smooth between knots, C^2 overall).
    penalty_order : int
        Order d of the coefficient differences penalised (4: cubic null space).
    n_segments : int, optional
        Number of knot intervals (default about n/3, at most 40, at least 1, and fewer basis
        functions than samples).

    Returns
    -------
    SmoothingFit
        The fitted spline (evaluate with ``fit(t, nu)``).

    Raises
    ------
    ValueError
        On too few samples (< 4), non-increasing times or non-finite values.

    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if y.ndim == 1:
        y = y[:, None]
    n = t.shape[0]
    if n < 4 or y.shape[0] != n:
        raise ValueError(f'need at least 4 samples with one row each, got t {t.shape}, '
                         f'y {y.shape}')
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ValueError('samples must be finite')
    if not np.all(np.diff(t) > 0.0):
        raise ValueError('sample times must be strictly increasing')
    degree = int(min(degree, n - 2))
    if n_segments is None:
        n_segments = int(np.clip(n // 3, 1, 40))
    n_segments = int(max(1, min(n_segments, n - 1 - degree)))
    order = int(min(penalty_order, degree))
    knots, bmat, pen = _basis(t, n_segments, degree, order)
    nb = bmat.shape[1]
    # Exact null space of the penalty: B-spline coefficients of the polynomials of degree
    # < order (a clamped basis reproduces them exactly). Splitting it off before the
    # Demmler-Reinsch eigendecomposition keeps the unpenalised (cubic) part exact; the
    # eigenvalues of a 4th-derivative penalty span ~11 decades and would otherwise leak.
    tau = np.linspace(float(t[0]), float(t[-1]), 3 * nb)
    b_dense = BSpline.design_matrix(tau, knots, degree).toarray()
    rel = (tau - t[0]) / (t[-1] - t[0])
    poly = np.vander(rel, order, increasing=True)
    null_coef = np.linalg.lstsq(b_dense, poly, rcond=None)[0]          # (nb, order)
    full_q = np.linalg.qr(null_coef, mode='complete')[0]
    comp = full_q[:, order:]                                          # (nb, nb - order)
    x_mat = bmat @ null_coef
    qx = np.linalg.qr(x_mat)[0]                                       # (n, order)
    z_mat = bmat @ comp
    z_mat = z_mat - qx @ (qx.T @ z_mat)
    y_perp = y - qx @ (qx.T @ y)
    k_pen = comp.T @ pen @ comp
    gram = z_mat.T @ z_mat
    m = gram.shape[0]
    if m:
        gram += 1e-13 * np.trace(gram) / m * np.eye(m)
        # numpy's LAPACK: scipy.linalg's triangular solves pay an OpenBLAS threading
        # overhead of milliseconds on these tiny matrices
        chol = np.linalg.cholesky(gram)
        tmp = np.linalg.solve(chol, k_pen)
        a_mat = np.linalg.solve(chol, tmp.T)
        s_eig, u_eig = np.linalg.eigh(0.5 * (a_mat + a_mat.T))
        s_eig = np.clip(s_eig, 0.0, None)
        basis_map = np.linalg.solve(chol.T, u_eig)                   # L^-T U
    else:
        s_eig, basis_map = np.zeros(0), np.zeros((0, 0))
    q_mat = z_mat @ basis_map                                         # orthonormal columns
    z = q_mat.T @ y_perp                                              # (m, D)
    outside = np.sum(y_perp * y_perp, axis=0) - np.sum(z * z, axis=0)
    outside = np.clip(outside, 0.0, None)
    scale = 1.0 / max(float(np.median(s_eig)) if m else 1.0, 1e-300)
    lam_grid = scale * 10.0 ** _LOG_LAM
    shrink = 1.0 / (1.0 + lam_grid[:, None] * s_eig[None, :])     # (L, m)
    edf_grid = order + shrink.sum(axis=1)
    rss_grid = outside[None, :] + ((1.0 - shrink) ** 2) @ (z * z)  # (L, D)
    # floor at rounding level so that noise-free data pick the smoothest fit
    rss_grid = rss_grid + 1e-13 * np.sum(y * y, axis=0)[None, :]
    n_col = y.shape[1]
    if isinstance(lam, str):
        method = lam
        if lam == 'gcv':
            gcv = n * rss_grid / np.maximum(n - edf_grid, 1e-9)[:, None] ** 2
            pick = np.argmin(gcv, axis=0)
            lam_col = lam_grid[pick]
        elif lam == 'noise':
            if noise_std is None:
                raise ValueError("lam='noise' needs noise_std")
            sig2 = np.broadcast_to(np.asarray(noise_std, dtype=float) ** 2, (n_col,))
            # smoothest fit whose residuals are still consistent with the noise level:
            # RSS <= (n - edf) sigma^2 + sqrt(2 (n - edf)) sigma^2 (chi-square, one sd)
            dof = np.maximum(n - edf_grid, 1e-9)[:, None]
            ok = rss_grid <= (dof + np.sqrt(2.0 * dof)) * sig2[None, :]
            lam_col = np.empty(n_col)
            for j in range(n_col):
                good = np.flatnonzero(ok[:, j])
                lam_col[j] = lam_grid[good[-1]] if good.size else lam_grid[0]
        else:
            raise ValueError(f"lam must be 'gcv', 'noise' or a number, got {lam!r}")
    else:
        method = 'fixed'
        lam_col = np.broadcast_to(np.asarray(lam, dtype=float), (n_col,)).astype(float)
    shrink_c = 1.0 / (1.0 + lam_col[None, :] * s_eig[:, None])      # (m, D)
    gamma = basis_map @ (shrink_c * z)                                # (nb - order, D)
    beta = np.linalg.lstsq(x_mat, y - (bmat @ comp) @ gamma, rcond=None)[0]
    coef = null_coef @ beta + comp @ gamma
    edf = order + shrink_c.sum(axis=0)
    resid = y - bmat @ coef
    spline = BSpline(knots, coef, degree, extrapolate=True)
    return SmoothingFit(spline=spline, lam=lam_col, edf=edf,
                        residual_std=np.sqrt(np.mean(resid ** 2, axis=0)), method=method)
