"""
The estimate of inverse optimal control and its diagnostics (thesis ch. 3).

:class:`IOCEstimate` holds the weights psi = (w_p, w_v) and how well they are determined:
the residual blocks of eqs. (3.3)-(3.6), the singular values and condition number of the
column-normalised weight columns, standard errors of log10 w (linear methods: from the
least-squares residual, :func:`diagnostics`; 'ml': the Gauss-Newton covariance of the
position fit, :func:`ml_diagnostics`) and identifiability flags (a negligible column, a
weight at its bound, bound multipliers that take over its effect, or a standard error above
``SE_LOG10_MAX``). :func:`nnls_small` solves the few-column non-negative least squares of
the linear estimators exactly.
"""
from dataclasses import dataclass, field
import math

import numpy as np


#: log10 reported for a weight estimated at its bound 0
LOG10_FLOOR = -6.0
#: largest standard error of log10 w (decades) for a weight to count as identifiable
SE_LOG10_MAX = 0.25
#: largest condition number (column-normalised) for the pair to be separable
COND_MAX = 1e8
#: a column whose effect at weight W_MAX is below this fraction of the right-hand side
#: counts as zero (the weight cannot be identified)
NEGLIGIBLE = 1e-8
#: largest weight the linear estimators return (larger ones are clipped and flagged)
W_MAX = 1e8


@dataclass(frozen=True)
class IOCEstimate:
    """
    Weights estimated from one trajectory and their diagnostics.

    Attributes
    ----------
    w_p, w_v : float
        Weights of the position and velocity terms (eq. (2.7)/(3.11) or (2.8)/(3.12)).
    log10_wp, log10_wv : float
        Their log10 (``LOG10_FLOOR`` where a weight is 0).
    residuals : dict
        RMS residuals of the state (3.3), costate (3.4)/(3.8), control (3.5)/(3.9) and
        terminal (3.6)/(3.10) conditions at the estimate.
    method : str
        'cubic' or 'kkt'.
    singular_values : tuple of float
        Of the reduced (w_p, w_v) system.
    condition_number : float
        Of the column-normalised reduced system (inf when a column vanishes).
    se_log10 : tuple of float
        Standard errors of log10 w_p, log10 w_v (inf at the bound).
    wp_identifiable, wv_identifiable : bool
        Identifiability flags (see module docstring).
    at_bound : tuple of bool
        Whether each weight sits at its bound 0.
    stationarity_rms : float
        RMS residual of the reduced system solved (cubic: grad_z J; kkt: the full KKT).
    relative_residual : float
        |reduced residual| / |right-hand side| (0 = conditions satisfied exactly).
    solve_ms : float
        Time of the estimation proper (assembly and solve), ms.
    success : bool
        False when the system is degenerate (no finite estimate).
    message : str
        Summary or reason for failure.

    """

    w_p: float
    w_v: float
    log10_wp: float
    log10_wv: float
    residuals: dict
    method: str
    singular_values: tuple
    condition_number: float
    se_log10: tuple
    wp_identifiable: bool
    wv_identifiable: bool
    at_bound: tuple
    stationarity_rms: float
    relative_residual: float
    solve_ms: float
    success: bool = True
    message: str = ''
    extra: dict = field(default_factory=dict)


def nnls_small(g, r):
    """
    Non-negative least squares min |G psi - r| s.t. psi >= 0 for a few columns, exactly.

    Parameters
    ----------
    g : numpy.ndarray
        (m, p) matrix, p small (all 2^p active sets are tried).
    r : numpy.ndarray
        (m,) right-hand side.

    Returns
    -------
    numpy.ndarray
        (p,) minimiser; among equal residuals the one with more zero weights.

    """
    m, p = g.shape
    best, best_cost = np.zeros(p), float(r @ r)
    for mask in range(1, 2 ** p):
        cols = [j for j in range(p) if mask >> j & 1]
        sub = g[:, cols]
        if not np.any(sub):
            continue
        sol = np.linalg.lstsq(sub, r, rcond=None)[0]
        if np.any(sol < 0.0):
            continue
        psi = np.zeros(p)
        psi[cols] = sol
        res = g @ psi - r
        cost = float(res @ res)
        if cost < best_cost * (1.0 - 1e-12):
            best, best_cost = psi, cost
    return best


def ml_diagnostics(jacobian, residual, psi, at_bound, relative_residual=math.nan):
    """
    Compute standard errors and identifiability of maximum-likelihood log-weights.

    Parameters
    ----------
    jacobian : numpy.ndarray
        (m, p) derivative of the position residuals with respect to (theta_p, theta_v,
        start state), theta = ln w, at the solution.
    residual : numpy.ndarray
        (m,) residuals at the solution, m.
    psi : numpy.ndarray
        (2,) weights.
    at_bound : tuple of str
        'lower', 'upper' or '' per weight.
    relative_residual : float
        Misfit relative to the motion (:meth:`MLRefinement.still_misfit`).

    Returns
    -------
    dict
        As :func:`diagnostics`: singular values and condition number of the (column-
        normalised) weight columns, se_log10 from the Gauss-Newton covariance
        s^2 (J^T J)^-1 with s^2 = |r|^2 / (m - p), identifiability flags.

    """
    m, p = jacobian.shape
    rss = float(residual @ residual)
    jw = jacobian[:, :2]
    col = np.linalg.norm(jw, axis=0)
    sv = np.linalg.svd(jw, compute_uv=False) if np.all(np.isfinite(jw)) else np.full(2, np.nan)
    if np.all(col > 0.0) and np.all(np.isfinite(jw)):
        svn = np.linalg.svd(jw / col, compute_uv=False)
        cond = float(svn[0] / svn[-1]) if svn[-1] > 0.0 else math.inf
    else:
        cond = math.inf
    try:
        cov = rss / max(m - p, 1) * np.linalg.pinv(jacobian.T @ jacobian)
        se = np.sqrt(np.clip(np.diag(cov)[:2], 0.0, None)) / math.log(10.0)
    except (np.linalg.LinAlgError, ValueError):
        se = np.full(2, math.inf)
    se = np.where(np.isfinite(se), se, math.inf)
    ident = tuple(bool(not at_bound[j] and se[j] <= SE_LOG10_MAX and cond <= COND_MAX)
                  for j in range(2))
    return {
        'singular_values': tuple(float(v) for v in sv), 'condition_number': cond,
        'se_log10': tuple(float(v) for v in se), 'identifiable': ident,
        'at_bound': tuple(bool(b) for b in at_bound),
        'stationarity_rms': math.sqrt(rss / max(m, 1)),
        'relative_residual': float(relative_residual),
    }


def drop_negligible(g, r):
    """Zero the weight columns that no plausible weight (<= W_MAX) could make matter."""
    col = np.linalg.norm(g, axis=0)
    g = g.copy()
    g[:, col * W_MAX <= NEGLIGIBLE * max(float(np.linalg.norm(r)), 1e-300)] = 0.0
    return g


def _log10(w):
    return float(math.log10(w)) if w > 0.0 else LOG10_FLOOR


def diagnostics(g, r, psi):
    """
    Compute identifiability diagnostics of a reduced weight system G psi = r.

    Parameters
    ----------
    g : numpy.ndarray
        (m, 2) columns = effect of w_p and w_v.
    r : numpy.ndarray
        (m,) right-hand side.
    psi : numpy.ndarray
        (2,) estimate.

    Returns
    -------
    dict
        singular_values, condition_number, se_log10, identifiable (2 bools), at_bound,
        stationarity_rms, relative_residual.

    """
    m = g.shape[0]
    col = np.linalg.norm(g, axis=0)
    sv = np.linalg.svd(g, compute_uv=False)
    rnorm = float(np.linalg.norm(r))
    if np.all(col > 0.0) and g.shape[1] <= m:
        svn = np.linalg.svd(g / col, compute_uv=False)
        cond = float(svn[0] / svn[-1]) if svn[-1] > 0.0 else math.inf
    else:                     # a vanishing column, or more unknowns than equations
        cond = math.inf
    res = g @ psi - r
    rss = float(res @ res)
    dof = max(m - g.shape[1], 1)
    gram = g.T @ g
    try:
        cov = rss / dof * np.linalg.inv(gram)
        se_w = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        se_w = np.full(g.shape[1], math.inf)
    se_log = np.where(psi > 0.0, se_w / (np.where(psi > 0.0, psi, 1.0) * math.log(10.0)),
                      math.inf)
    se_log = np.where(np.isfinite(se_log), se_log, math.inf)
    # a column that even the largest plausible weight could not make matter
    negligible = col * W_MAX <= NEGLIGIBLE * max(rnorm, 1e-300)
    at_bound = tuple(bool(v <= 0.0 or v >= W_MAX) for v in psi[:2])
    ident = tuple(bool(0.0 < psi[j] < W_MAX and not negligible[j]
                       and se_log[j] <= SE_LOG10_MAX and cond <= COND_MAX)
                  for j in range(2))
    return {
        'singular_values': tuple(float(v) for v in sv),
        'condition_number': cond,
        'se_log10': tuple(float(v) for v in se_log),
        'identifiable': ident,
        'at_bound': at_bound,
        'stationarity_rms': math.sqrt(rss / m),
        'relative_residual': math.sqrt(rss) / rnorm if rnorm > 0.0 else 0.0,
    }


def cartesian_target(arm, target):
    target = np.asarray(target, dtype=float).ravel()
    ncart = int(arm.f_fk.size1_out(0))
    if target.size == 3 and ncart == 2:
        target = target[[0, 2]]          # planar arm: (x, z) of a body-frame point
    if target.size != ncart:
        raise ValueError(f'target needs {ncart} coordinates for this arm, got {target.size}')
    return target


def make_estimate(psi, residuals, diag, method, solve_ms, extra=None):
    ok = bool(np.all(np.isfinite(psi)))
    msg = (f'{method}: log10 w_p = {_log10(psi[0]):.3f}, log10 w_v = {_log10(psi[1]):.3f}, '
           f'relative residual {diag["relative_residual"]:.2e}')
    if not diag['identifiable'][0] or not diag['identifiable'][1]:
        which = [n for n, ok_ in zip(('w_p', 'w_v'), diag['identifiable']) if not ok_]
        msg += '; not identifiable: ' + ', '.join(which)
    return IOCEstimate(
        w_p=float(psi[0]), w_v=float(psi[1]), log10_wp=_log10(psi[0]),
        log10_wv=_log10(psi[1]), residuals=residuals, method=method,
        singular_values=diag['singular_values'], condition_number=diag['condition_number'],
        se_log10=diag['se_log10'], wp_identifiable=diag['identifiable'][0],
        wv_identifiable=diag['identifiable'][1], at_bound=diag['at_bound'],
        stationarity_rms=diag['stationarity_rms'],
        relative_residual=diag['relative_residual'], solve_ms=solve_ms, success=ok,
        message=msg, extra=dict(extra or {}))
