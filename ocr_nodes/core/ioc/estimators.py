"""
Inverse optimal control: estimate the cost weights psi = (w_p, w_v) of an observed motion.

Three estimators, R = I fixing the scale and the weights constrained non-negative:

``method='kkt'`` -- the thesis's formulation (sec. 3.1). The observed states and torques
x_1..x_M, u_1..u_M on the grid of eq. (3.1) with t_f from the data must satisfy the first
order conditions of the trapezoidal transcription (3.1)-(3.3): the costate conditions (3.4)
in the form (3.8), the control conditions (3.5)/(3.9) and the free-final-time condition
(3.6)/(3.10), with multipliers lambda_2..lambda_M (lambda_1 appears only in the k = 1 costate
equation and absorbs it). The unknowns (psi, lambda) enter linearly; the matrix is block
banded in lambda plus one dense row (3.10). lambda is eliminated exactly (banded normal
equations, factorised once by sparse LU, with a Sherman-Morrison update for the dense row),
leaving a two-column non-negative least squares in psi that is solved by enumerating the
active sets (~100x faster than the same problem solved densely, see ``ocr bench ioc``). The
state conditions (3.3) do not involve the unknowns; their residual (the trapezoidal defects
of the data) is reported.

``method='cubic'`` -- consistent with the forward solver (:class:`CubicOCP`, sec. 2.1.1):
each joint angle is a cubic of time with the start state fixed,
q(s) = q0 + qd0 t_f s + b2 s^2 + b3 s^3, s = t/t_f, z = (b2, b3, t_f) (2 nq + 1 numbers),
torques by inverse dynamics on the M grid and the energy of eq. (2.3). A trajectory the
forward solver returns is a stationary point of J(z) = w_p h_p(z) + w_v h_v(z) + E(z), so

    w_p grad_z h_p(z) + w_v grad_z h_v(z) - sum_i mu_i grad_z c_i(z) = -grad_z E(z),

2 nq + 1 equations linear in (w_p, w_v) and in the multipliers mu_i >= 0 of the forward
solver's bounds c_i >= 0 that are active on the trajectory (final joint angles and speeds,
t_f, joint angles and speeds along the path; :meth:`CubicIOC.active_constraints` -- for the
punch the speed bound is usually active). The observed segment is projected onto the family
by a position-space fit of the segment directions (:func:`fit_cubic_directions`), the
derivatives come from per-grid-point CasADi functions (compiled to C when a compiler is
available, as the forward solver does), and the small non-negative least squares is solved
exactly.

``method='ml'`` (the default) -- maximum likelihood under tracker noise
(:meth:`CubicIOC.refine`): the weights and start state whose forward-optimal trajectory fits
the tracked segment directions best, by Levenberg-Marquardt over (log w, start state) with
warm-started forward solves and implicit-function sensitivities, started from the 'cubic'
estimate (and from a coarse weight-grid scan when that start fits clearly worse than the
best cubic). On data of the forward model it returns the 'cubic' estimate (exact); with
tracker noise it is far more accurate, because the linear stationarity conditions are
evaluated on a noisy cubic and amplify its errors (they are also sensitive to t_f: one
30 Hz frame of error in the segment end moves log10 w_p by ~0.5; 'ml' lets the model choose
t_f and is insensitive). It costs 10-100 forward solves with noise (see ``ocr bench ioc``).

Why the thesis's estimates are biased: the simulated data of Tables 3.1 and 3.6 came from
the cubic parameterisation, whose optimum satisfies the stationarity conditions of the
restricted family, not the KKT conditions of the trapezoidal transcription (which
approximate the unrestricted optimum). Asking the cubic optimum to satisfy (3.8)-(3.10)
leaves residuals that the least squares absorbs into the weights. On data of the
trapezoidal transcription itself the 'kkt' estimator is exact (test_ioc, ``report-ioc
--trapezoidal``); on cubic data 'cubic'/'ml' are exact.

Diagnostics: the residual blocks of eqs. (3.3)-(3.6) at the estimate (RMS over each block,
lambda re-optimised for the estimated psi, so the methods are comparable), singular values
and the condition number of the column-normalised weight columns, and a standard error of
log10 w (linear methods: from the least-squares residual; 'ml': Gauss-Newton covariance of
the position fit). A weight is flagged non-identifiable when its column is negligible (e.g.
the hand ends exactly on the target, so grad h_p = 0), when it sits at a bound, when bound
multipliers leave the system underdetermined, or when its log10 standard error exceeds
``SE_LOG10_MAX``.
"""
from dataclasses import dataclass, field
import math
import time

import casadi as ca
import numpy as np
from ocr_nodes.core.ocp.costs import cost_class, trapezoid_weights
import scipy.sparse as sp
from scipy.sparse.linalg import splu

METHODS = ('ml', 'cubic', 'kkt')
DEFAULT_METHOD = 'ml'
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


def ml_diagnostics(jacobian, residual, psi, at_bound):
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
        'stationarity_rms': math.sqrt(rss / max(m, 1)), 'relative_residual': 0.0,
    }


def _drop_negligible(g, r):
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


def _cart_target(arm, target):
    target = np.asarray(target, dtype=float).ravel()
    ncart = int(arm.f_fk.size1_out(0))
    if target.size == 3 and ncart == 2:
        target = target[[0, 2]]          # planar arm: (x, z) of a body-frame point
    if target.size != ncart:
        raise ValueError(f'target needs {ncart} coordinates for this arm, got {target.size}')
    return target


# ---------------------------------------------------------------------------------------
# thesis formulation: KKT conditions of the trapezoidal transcription, eqs. (3.3)-(3.10)
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KKTSystem:
    """
    The linear system of eqs. (3.8)-(3.10) in (psi, lambda_2..lambda_M) and the defects.

    Attributes
    ----------
    a_lam : scipy.sparse.csr_matrix
        Coefficients of lambda in the costate, control and terminal rows.
    a_psi : numpy.ndarray
        (rows, 2) coefficients of (w_p, w_v) (non-zero in the k = M costate rows only).
    rhs : numpy.ndarray
        Right-hand side (control rows R u, terminal row the energy sum).
    blocks : dict
        Row slices of the 'costate', 'control' and 'terminal' blocks.
    defects : numpy.ndarray
        (M - 1, 2 nq) trapezoidal defects g_2..g_M of eq. (3.3) of the data.

    """

    a_lam: object
    a_psi: np.ndarray
    rhs: np.ndarray
    blocks: dict
    defects: np.ndarray


class KKTIOC:
    """
    The thesis's estimator (sec. 3.1): least squares on the discrete KKT conditions.

    Parameters
    ----------
    arm : Arm3D or Arm2D
        Arm model (uses ``f_xdot``, ``f_fk``, ``f_hand_vel``).
    action : {'reach', 'punch'}
        Cost structure, eq. (3.11) or (3.12).
    n_points : int
        Grid size M of eq. (3.1).

    """

    def __init__(self, arm, action, n_points=101):
        self.arm = arm
        self.action = action
        self.cost = cost_class(action)
        self.n_points = int(n_points)
        nq = arm.nq
        n = 2 * nq
        x = ca.SX.sym('x', n)
        u = ca.SX.sym('u', nq)
        xdot = arm.f_xdot(x, u)
        lin = ca.Function('lin', [x, u], [xdot, ca.jacobian(xdot, x), ca.jacobian(xdot, u)])
        self._lin = lin.map(self.n_points)
        c = ca.SX.sym('c', int(arm.f_fk.size1_out(0)))
        feats = ca.vertcat(*self.cost.features(arm, x, c))
        self._term = ca.Function('terminal_jac', [x, c], [ca.jacobian(feats, x).T])
        self._pattern = self._sparsity()

    def _sparsity(self):
        """Row/column indices of the lambda coefficients (fixed for given M, nq)."""
        m, nq = self.n_points, self.arm.nq
        n = 2 * nq
        rows, cols = [], []
        ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing='ij')
        for j in range(m - 1):          # costate k = j + 2, lambda_k block j, lambda_k+1
            rows.append(j * n + ii.ravel())
            cols.append(j * n + jj.ravel())
            if j < m - 2:
                rows.append(j * n + ii.ravel())
                cols.append((j + 1) * n + jj.ravel())
        off = (m - 1) * n
        ci, cj = np.meshgrid(np.arange(nq), np.arange(n), indexing='ij')
        for i in range(m):              # control k = i + 1
            blocks = [0] if i == 0 else ([m - 2] if i == m - 1 else [i - 1, i])
            for b in blocks:
                rows.append(off + i * nq + ci.ravel())
                cols.append(b * n + cj.ravel())
        return np.concatenate(rows), np.concatenate(cols)

    def assemble(self, x, u, tf, target):
        """
        Build the linear system of eqs. (3.8)-(3.10) for an observed trajectory.

        Parameters
        ----------
        x : array_like
            (M, 2 nq) states on the grid.
        u : array_like
            (M, nq) torques on the grid.
        tf : float
            Duration t_f, s.
        target : array_like
            Target hand position.

        Returns
        -------
        KKTSystem
            The system and the state defects.

        """
        m, nq = self.n_points, self.arm.nq
        n = 2 * nq
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.shape != (m, n) or u.shape != (m, nq):
            raise ValueError(f'expected x ({m}, {n}) and u ({m}, {nq}), got {x.shape}, '
                             f'{u.shape}')
        c = _cart_target(self.arm, target)
        delta = float(tf) / (m - 1)
        f_all, fx_all, fu_all = self._lin(x.T, u.T)
        f = np.asarray(f_all).T                                   # (M, n)
        fx = np.asarray(fx_all).reshape(n, m, n).transpose(1, 0, 2)   # (M, n, n)
        fu = np.asarray(fu_all).reshape(n, m, nq).transpose(1, 0, 2)  # (M, n, nq)
        eye = np.eye(n)
        minus = np.transpose(eye - 0.5 * delta * fx, (0, 2, 1))   # (I - D/2 F_k)^T
        plus = -np.transpose(eye + 0.5 * delta * fx, (0, 2, 1))   # -(I + D/2 F_k)^T
        bt = np.transpose(fu, (0, 2, 1))                          # B_k^T (M, nq, n)
        vals = []
        for j in range(m - 1):
            k = j + 1                                             # 0-based grid index of k
            vals.append(minus[k].ravel())
            if j < m - 2:
                vals.append(plus[k].ravel())
        for i in range(m):
            count = 1 if i in (0, m - 1) else 2
            vals.extend([bt[i].ravel()] * count)
        data = np.concatenate(vals)
        rows, cols = self._pattern
        n_cost = (m - 1) * n
        n_ctrl = m * nq
        a0 = sp.csr_matrix((data, (rows, cols)), shape=(n_cost + n_ctrl, (m - 1) * n))
        term_row = (f[1:] + f[:-1]).ravel()                      # (f_k + f_k-1)^T lambda_k
        a_lam = sp.vstack([a0, sp.csr_matrix(term_row[None, :])], format='csr')
        a_psi = np.zeros((n_cost + n_ctrl + 1, 2))
        a_psi[n_cost - n:n_cost] = np.asarray(self._term(x[-1], c))
        coef = np.full(m, 2.0)
        coef[0] = coef[-1] = 1.0
        rhs = np.zeros(n_cost + n_ctrl + 1)
        rhs[n_cost:n_cost + n_ctrl] = (coef[:, None] * u).ravel()    # R = I
        w = trapezoid_weights(m)
        rhs[-1] = float(np.sum(w * np.sum(u * u, axis=1)))
        defects = x[1:] - x[:-1] - 0.5 * delta * (f[1:] + f[:-1])
        blocks = {'costate': slice(0, n_cost), 'control': slice(n_cost, n_cost + n_ctrl),
                  'terminal': slice(n_cost + n_ctrl, n_cost + n_ctrl + 1)}
        return KKTSystem(a_lam=a_lam, a_psi=a_psi, rhs=rhs, blocks=blocks, defects=defects)

    @staticmethod
    def reduce(system):
        """
        Eliminate lambda: return the reduced system G psi = r and the lambda map.

        Parameters
        ----------
        system : KKTSystem
            From :meth:`assemble`.

        Returns
        -------
        g : numpy.ndarray
            (rows, 2) reduced matrix (I - P) A_psi, P the projector onto range(A_lambda).
        r : numpy.ndarray
            (rows,) reduced right-hand side (I - P) b.
        lam_of : callable
            psi -> least-squares lambda for that psi.

        """
        a = system.a_lam
        a0 = a[:-1]
        t_row = np.asarray(a[-1].todense()).ravel()
        n0 = (a0.T @ a0).tocsc()
        lu = splu(n0, permc_spec='MMD_AT_PLUS_A')
        rhs = np.column_stack([a.T @ system.a_psi[:, 0], a.T @ system.a_psi[:, 1],
                               a.T @ system.rhs])
        y = lu.solve(rhs)
        v = lu.solve(t_row)
        # Sherman-Morrison for N = N0 + t t^T (the dense terminal row)
        y = y - np.outer(v, (t_row @ y) / (1.0 + t_row @ v))
        g = system.a_psi - np.column_stack([a @ y[:, 0], a @ y[:, 1]])
        r = system.rhs - a @ y[:, 2]

        def lam_of(psi):
            return y[:, 2] - y[:, :2] @ np.asarray(psi, dtype=float)

        return g, r, lam_of

    @staticmethod
    def block_residuals(system, psi, lam):
        """
        RMS residual of each condition block at (psi, lambda).

        Parameters
        ----------
        system : KKTSystem
            From :meth:`assemble`.
        psi : array_like
            (2,) weights.
        lam : array_like
            Multipliers lambda_2..lambda_M stacked.

        Returns
        -------
        dict
            'state' (3.3), 'costate' (3.4), 'control' (3.5), 'terminal' (3.6).

        """
        res = system.a_lam @ lam + system.a_psi @ np.asarray(psi, dtype=float) - system.rhs
        out = {'state': float(np.sqrt(np.mean(system.defects ** 2)))}
        for name, sl in system.blocks.items():
            out[name] = float(np.sqrt(np.mean(res[sl] ** 2)))
        return out

    def residuals_at(self, x, u, tf, target, psi):
        """Residual blocks of eqs. (3.3)-(3.6) for given weights (lambda re-optimised)."""
        system = self.assemble(x, u, tf, target)
        _, _, lam_of = self.reduce(system)
        return self.block_residuals(system, psi, lam_of(psi))

    def estimate(self, x, u, tf, target):
        """
        Estimate (w_p, w_v) from a trajectory on the grid (thesis sec. 3.1).

        Parameters
        ----------
        x : array_like
            (M, 2 nq) states x_1..x_M on the grid of eq. (3.1).
        u : array_like
            (M, nq) torques.
        tf : float
            Duration, s.
        target : array_like
            Target hand position (3 for the 3D arm; (x, z) or a 3-vector for the planar).

        Returns
        -------
        IOCEstimate
            Weights, residual blocks and diagnostics.

        """
        t0 = time.perf_counter()
        return self.solve(self.assemble(x, u, tf, target), t0)

    def solve(self, system, t0=None):
        """
        Solve an assembled system for the weights (non-negative least squares).

        Parameters
        ----------
        system : KKTSystem
            From :meth:`assemble`.
        t0 : float, optional
            ``time.perf_counter()`` at the start, for ``solve_ms``.

        Returns
        -------
        IOCEstimate
            Weights, residual blocks and diagnostics.

        """
        t0 = time.perf_counter() if t0 is None else t0
        g, r, lam_of = self.reduce(system)
        psi = np.minimum(nnls_small(_drop_negligible(g, r), r), W_MAX)
        res = self.block_residuals(system, psi, lam_of(psi))
        diag = diagnostics(g, r, psi)
        return _make_estimate(psi, res, diag, 'kkt', (time.perf_counter() - t0) * 1e3)


def _make_estimate(psi, residuals, diag, method, solve_ms, extra=None):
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


# ---------------------------------------------------------------------------------------
# consistent formulation: stationarity of the cubic-parameterised problem (sec. 2.1.1)
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CubicFit:
    """
    Least-squares cubic of an observed segment in the forward solver's parameters.

    Attributes
    ----------
    q0, qd0 : numpy.ndarray
        (nq,) start state of the cubic.
    z : numpy.ndarray
        (2 nq + 1,) decision vector (b2, b3, t_f) of q(s) = q0 + qd0 t_f s + b2 s^2 + b3 s^3.
    rms : numpy.ndarray
        (nq,) RMS deviation of the samples from the cubic, rad.

    """

    q0: np.ndarray
    qd0: np.ndarray
    z: np.ndarray
    rms: np.ndarray

    @property
    def tf(self):
        """Duration t_f, s."""
        return float(self.z[-1])

    def evaluate(self, t):
        """
        Angles, velocities and accelerations of the cubic at times t (from its start).

        Parameters
        ----------
        t : array_like
            (N,) times in s, 0 at the start of the segment.

        Returns
        -------
        tuple of numpy.ndarray
            q, qd, qdd, each (N, nq).

        """
        nq = self.q0.shape[0]
        tf = self.tf
        s = np.asarray(t, dtype=float)[:, None] / tf
        b2, b3 = self.z[:nq], self.z[nq:2 * nq]
        q = self.q0 + self.qd0 * tf * s + b2 * s ** 2 + b3 * s ** 3
        qd = self.qd0 + (2.0 * b2 * s + 3.0 * b3 * s ** 2) / tf
        qdd = (2.0 * b2 + 6.0 * b3 * s) / tf ** 2 + 0.0 * s
        return q, qd, qdd


def fit_cubic(t, q, tf=None, weights=None):
    """
    Least-squares cubic per joint over a segment (the forward solver's trajectory family).

    Parameters
    ----------
    t : array_like
        (n,) sample times, s, 0 at the start of the segment (samples may start later).
    q : array_like
        (n, nq) joint angles.
    tf : float, optional
        Segment duration (default: the last sample time).
    weights : array_like, optional
        (n,) sample weights.

    Returns
    -------
    CubicFit
        Start state and (b2, b3, t_f).

    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    tf = float(t[-1] if tf is None else tf)
    if not tf > 0.0:
        raise ValueError(f'segment duration must be positive, got {tf}')
    s = t / tf
    vand = np.vander(s, 4, increasing=True)
    if weights is not None:
        sw = np.sqrt(np.asarray(weights, dtype=float))[:, None]
        coef = np.linalg.lstsq(vand * sw, q * sw, rcond=None)[0]
    else:
        coef = np.linalg.lstsq(vand, q, rcond=None)[0]
    rms = np.sqrt(np.mean((q - vand @ coef) ** 2, axis=0))
    z = np.concatenate([coef[2], coef[3], [tf]])
    return CubicFit(q0=coef[0].copy(), qd0=coef[1] / tf, z=z, rms=rms)


def _coef_to_fit(coef, tf, rms):
    return CubicFit(q0=coef[0].copy(), qd0=coef[1] / tf,
                    z=np.concatenate([coef[2], coef[3], [tf]]), rms=rms)


def canonical_cubic(fit, q_ref):
    """
    Describe the same motion with its start angles nearest to a reference posture.

    Adds multiples of 2 pi to each joint's cubic and, for the 3D arm, picks the z-y-x
    Euler branch (thz + pi, pi - thy, thx + pi) whose start is nearer ``q_ref``; both
    describe the same positions, but the forward solver's joint bounds are absolute.

    Parameters
    ----------
    fit : CubicFit
        A cubic (start state and (b2, b3, t_f)).
    q_ref : array_like
        (nq,) reference posture (e.g. the arm hanging: (0, 0, pi/2, 0) or (pi/2, 0)).

    Returns
    -------
    CubicFit
        The equivalent cubic.

    """
    nq = fit.q0.shape[0]
    q_ref = np.asarray(q_ref, dtype=float)
    q0, qd0 = fit.q0.copy(), fit.qd0.copy()
    b2, b3 = fit.z[:nq].copy(), fit.z[nq:2 * nq].copy()
    if nq == 4:
        alt = q0[:3] + np.array([math.pi, 0.0, math.pi])
        alt[1] = math.pi - q0[1]

        def dist(a):
            d = np.angle(np.exp(1j * (a - q_ref[:3])))
            return float(d @ d)

        if dist(alt) < dist(q0[:3]):
            q0[:3] = alt
            qd0[1], b2[1], b3[1] = -qd0[1], -b2[1], -b3[1]
    n_shift = nq - 1 if nq == 4 else nq       # the elbow angle of the 3D arm is not wrapped
    k = np.round((q0[:n_shift] - q_ref[:n_shift]) / (2.0 * math.pi))
    q0[:n_shift] -= 2.0 * math.pi * k
    return CubicFit(q0=q0, qd0=qd0, z=np.concatenate([b2, b3, fit.z[2 * nq:]]), rms=fit.rms)


def _dir_fun(nq):
    from ocr_nodes.core.tracking.ik import segment_directions_2d, segment_directions_3d
    return segment_directions_3d if nq == 4 else segment_directions_2d


def _direction_residuals(vand, coef, dirs, dfun, jac=True):
    """Stacked position-space direction misfits of a cubic and their coefficient Jacobian."""
    nq = coef.shape[1]
    q = vand @ coef
    n_u, n_f, dn_u, dn_f = dfun(q)
    res, jacs = [], []
    for n_obs, length, which in dirs:
        model, dmod = (n_u, dn_u) if which == 'upper' else (n_f, dn_f)
        ok = np.all(np.isfinite(n_obs), axis=1)
        res.append((length * (model - n_obs))[ok].ravel())
        if jac:   # d r / d coef[k, j] = L dn/dq_j * vand[:, k]
            jk = length * dmod[ok][:, :, None, :] * vand[ok][:, None, :, None]
            jacs.append(jk.reshape(-1, 4 * nq))
    r = np.concatenate(res)
    return r, (np.concatenate(jacs) if jac else None)


def fit_cubic_directions(t, dirs, tf, init, max_iter=30, tol=1e-9):
    """
    Maximum-likelihood cubic from tracked segment directions (Levenberg-Marquardt).

    Tracker noise is on joint positions, not on angles: near a straight elbow the upper-arm
    roll, hence all three shoulder angles, are nearly unobservable and angle samples from
    frame-by-frame IK are very noisy there. This fit instead minimises the position-space
    misfit of the cubic's segment directions,

        sum_t sum_s  L_s^2 |n_s(q(t)) - n_obs_s(t)|^2,   s = upper arm, forearm (, wrist),

    with L_s the tracked segment length (so each term is a position error in metres), over
    the cubic coefficients (q0, qd0 t_f, b2, b3) of every joint. The cubic in time carries
    the roll through the near-straight frames.

    Parameters
    ----------
    t : array_like
        (T,) frame times from the segment start, s.
    dirs : list of tuple
        ``(n_obs (T, d), length, which)`` with ``which`` 'upper' or 'fore': observed unit
        vectors (d = 3 for the 3D arm, 2 = (x, z) for the planar arm) and a weight length (m).
    tf : float
        Segment duration, s.
    init : CubicFit
        Starting cubic (e.g. :func:`fit_cubic` of IK angles).
    max_iter : int
        Iteration limit.
    tol : float
        Relative decrease of the cost below which iteration stops.

    Returns
    -------
    CubicFit
        The refined cubic; ``rms`` holds the RMS position misfit (m) per segment term.

    """
    from ocr_nodes.core.tracking.ik import segment_directions_2d, segment_directions_3d
    t = np.asarray(t, dtype=float)
    nq = init.q0.shape[0]
    dfun = segment_directions_3d if nq == 4 else segment_directions_2d
    vand = np.vander(t / tf, 4, increasing=True)                     # (T, 4)
    coef = np.stack([init.q0, init.qd0 * tf, init.z[:nq], init.z[nq:2 * nq]])

    def evaluate(c, jac=True):
        return _direction_residuals(vand, c, dirs, dfun, jac)

    r, jmat = evaluate(coef)
    cost = float(r @ r)
    # positions are in metres: a misfit at rounding level (1e-12 m) means an exact fit
    floor = 1e-24 * max(r.size, 1)
    mu = 1e-6
    for _ in range(max_iter):
        if cost <= floor:
            break
        jtj = jmat.T @ jmat
        grad = jmat.T @ r
        scale = np.diag(jtj).copy()
        scale[scale <= 0.0] = 1.0
        improved = False
        for _ in range(12):
            step = np.linalg.solve(jtj + mu * np.diag(scale), -grad)
            trial = coef + step.reshape(4, nq)
            r_t, _ = evaluate(trial, jac=False)
            cost_t = float(r_t @ r_t)
            if cost_t < cost:
                improved = True
                break
            mu *= 10.0
        if not improved:
            break
        rel = (cost - cost_t) / max(cost, 1e-300)
        coef, cost = trial, cost_t
        mu = max(mu / 10.0, 1e-12)
        r, jmat = evaluate(coef)
        if rel < tol:
            break
    rms = []
    q = vand @ coef
    n_u, n_f, _, _ = dfun(q)
    for n_obs, length, which in dirs:
        model = n_u if which == 'upper' else n_f
        ok = np.all(np.isfinite(n_obs), axis=1)
        rms.append(float(np.sqrt(np.mean(np.sum((length * (model - n_obs))[ok] ** 2,
                                                axis=1)))))
    return _coef_to_fit(coef, tf, np.array(rms))


class CubicIOC:
    """
    Inverse optimal control consistent with the cubic forward parameterisation.

    Parameters
    ----------
    arm : Arm3D or Arm2D
        Arm model.
    action : {'reach', 'punch'}
        Cost structure, eq. (2.7)/(3.11) or (2.8)/(3.12).
    n_points : int
        Grid size M on which the torques and the energy of eq. (2.3) are evaluated (must
        match the forward solver's).
    compile_mode : {'auto', True, False}
        Compile the per-grid-point derivatives to C (as the forward solver does, cached on
        disk); 'auto' falls back to CasADi's virtual machine without a compiler.

    """

    def __init__(self, arm, action, n_points=101, compile_mode='auto'):
        self.arm = arm
        self.action = action
        self.cost = cost_class(action)
        self.n_points = m = int(n_points)
        self.compiled = False
        nq = arm.nq
        nw = 4 * nq + 1
        ncart = int(arm.f_fk.size1_out(0))
        # w = (q0, qd0, b2, b3, t_f): start state and the forward decision vector z
        w = ca.SX.sym('w', nw)
        c = ca.SX.sym('c', ncart)
        q0, qd0 = w[:nq], w[nq:2 * nq]
        b2, b3, tf = w[2 * nq:3 * nq], w[3 * nq:4 * nq], w[4 * nq]
        # energy of eq. (2.3) per grid point: wk t_f |u_k|^2, wk = c_k / (2 (M - 1))
        sk = ca.SX.sym('s')
        wk = ca.SX.sym('wk')
        q = q0 + qd0 * tf * sk + b2 * sk ** 2 + b3 * sk ** 3
        qd = qd0 + (2.0 * b2 * sk + 3.0 * b3 * sk ** 2) / tf
        qdd = (2.0 * b2 + 6.0 * b3 * sk) / tf ** 2
        e_k = wk * tf * ca.sumsqr(arm.f_id(q, qd, qdd))
        hess_k, grad_k = ca.hessian(e_k, w)
        point = ca.Function('ocr_ioc_point_%s_%d' % (action, nq), [w, sk, wk],
                            [e_k, grad_k, hess_k])
        x_f = ca.vertcat(q0 + qd0 * tf + b2 + b3, qd0 + (2.0 * b2 + 3.0 * b3) / tf)
        h = ca.vertcat(*self.cost.features(arm, x_f, c))
        jac_h = ca.jacobian(h, w)
        hess_hp = ca.hessian(h[0], w)[0]
        hess_hv = ca.hessian(h[1], w)[0]
        terminal = ca.Function('ioc_terminal', [w, c], [h, jac_h, hess_hp, hess_hv])
        compiled = None
        if compile_mode:
            try:
                from ocr_nodes.core.ocp.cubic import compile_function
            except ImportError:           # pragma: no cover - forward.py ships with core
                compile_function = None
            if compile_function is not None:
                compiled = compile_function(point)
            if compiled is None and compile_mode is True:
                raise RuntimeError('could not compile the per-point derivatives')
        self.compiled = compiled is not None
        s_row = ca.DM(np.linspace(0.0, 1.0, m)).T
        w_row = ca.DM(trapezoid_weights(m) / (2.0 * (m - 1))).T
        wm = ca.MX.sym('w', nw)
        cm = ca.MX.sym('c', ncart)
        psi = ca.MX.sym('psi', 2)
        mapped = (compiled or point).map('ioc_points', 'serial', m, [0], [0, 1, 2])
        energy, g_e, h_e = mapped(wm, s_row, w_row)
        hv, jh, hhp, hhv = terminal(wm, cm)
        lag = ca.dot(psi, hv) + energy
        grad = ca.mtimes(jh.T, psi) + g_e
        hess = psi[0] * hhp + psi[1] * hhv + h_e
        #: (w, psi, c) -> L, grad_w L, hess_w L, G = dh/dz (nz x 2), grad_z E, E, h
        self.f_all = ca.Function('cubic_ioc', [wm, psi, cm],
                                 [lag, grad, hess, jh[:, 2 * nq:].T, g_e[2 * nq:], energy, hv])

    @staticmethod
    def _w(q0, qd0, z):
        return np.concatenate([q0, qd0, z])

    def evaluate(self, q0, qd0, z, psi, target):
        """
        Lagrangian J = psi . h + E of the forward problem and its derivatives.

        Parameters
        ----------
        q0, qd0 : array_like
            (nq,) start state.
        z : array_like
            (2 nq + 1,) (b2, b3, t_f).
        psi : array_like
            (2,) weights.
        target : array_like
            Target hand position.

        Returns
        -------
        dict
            'J', 'grad' (4 nq + 1, w.r.t. w = (q0, qd0, z)), 'hess' (4 nq + 1 square), 'G'
            (2 nq + 1, 2), 'grad_energy_z', 'energy', 'features'.

        """
        c = _cart_target(self.arm, target)
        out = self.f_all(self._w(q0, qd0, z), np.asarray(psi, dtype=float), c)
        keys = ('J', 'grad', 'hess', 'G', 'grad_energy_z', 'energy', 'features')
        vals = [np.asarray(v) for v in out]
        res = dict(zip(keys, vals))
        res['J'] = float(res['J'].ravel()[0])
        res['energy'] = float(res['energy'].ravel()[0])
        res['grad'] = res['grad'].ravel()
        res['grad_energy_z'] = res['grad_energy_z'].ravel()
        res['features'] = res['features'].ravel()
        return res

    def system(self, fit, target):
        """
        Reduced system G psi = r of the stationarity conditions at a cubic.

        Parameters
        ----------
        fit : CubicFit
            The cubic (start state and z).
        target : array_like
            Target hand position.

        Returns
        -------
        g : numpy.ndarray
            (2 nq + 1, 2) gradients of h_p, h_v with respect to z.
        r : numpy.ndarray
            (2 nq + 1,) minus the energy gradient.
        energy : float
            Energy term of eq. (2.3).
        features : numpy.ndarray
            (2,) unweighted terminal features (h_p, h_v).

        """
        ev = self.evaluate(fit.q0, fit.qd0, fit.z, np.zeros(2), target)
        return ev['G'], -ev['grad_energy_z'], ev['energy'], ev['features']

    def active_constraints(self, fit, tol=1e-4):
        """
        Gradients of the forward solver's bounds that are active on a cubic.

        The forward solver (:class:`ocr_nodes.core.ocp.cubic.CubicOCP`) bounds the final
        posture and joint velocities (a box on its decision vector), t_f, and the joint
        angles and velocities at the interior grid points ("loose lower and upper bounds on
        the value of state", sec. 2.1.1). A solution with an active bound is stationary only
        up to that bound's multiplier.

        Parameters
        ----------
        fit : CubicFit
            The cubic.
        tol : float
            A constraint c >= 0 counts as active below this value (rad, rad/s, log s).

        Returns
        -------
        numpy.ndarray
            (2 nq + 1, n_active) columns -grad_z c_i of the active constraints (with their
            multipliers mu_i >= 0 the stationarity reads G psi - sum mu_i grad c_i = -grad E).
        list of str
            Their descriptions.

        """
        ocp = self.forward_solver()
        nq = self.arm.nq
        nz = 2 * nq + 1
        b2, b3, tf = fit.z[:nq], fit.z[nq:2 * nq], fit.z[2 * nq]
        q0, qd0 = fit.q0, fit.qd0
        lo_p, hi_p, vmax = ocp.path_bounds_for(np.concatenate([q0, qd0]))
        s = ocp.s_grid[1:, None]                                       # (K, 1), k = 2..M
        final = np.zeros((s.shape[0], 1), dtype=bool)
        final[-1] = True
        lo = np.where(final, ocp.z_lower[:nq], lo_p)
        hi = np.where(final, ocp.z_upper[:nq], hi_p)
        vhi = np.where(final, ocp.z_upper[nq:2 * nq], vmax)
        q = q0 + qd0 * tf * s + b2 * s ** 2 + b3 * s ** 3              # (K, nq)
        qd = qd0 + (2.0 * b2 * s + 3.0 * b3 * s ** 2) / tf
        # gradients w.r.t. (b2_j, b3_j, tf) of q_j(s) and qd_j(s): (K, nq, 3)
        dq = np.stack(np.broadcast_arrays(s ** 2, s ** 3, qd0 * s), axis=-1)
        dv = np.stack(np.broadcast_arrays(2.0 * s / tf, 3.0 * s ** 2 / tf,
                                          -(2.0 * b2 * s + 3.0 * b3 * s ** 2) / tf ** 2),
                      axis=-1)
        values = np.stack([q - lo, hi - q, qd + vhi, vhi - qd])       # (4, K, nq)
        grads = np.stack([dq, -dq, dv, -dv])                           # (4, K, nq, 3)
        labels = ('q >= lo', 'q <= hi', 'qd >= -vmax', 'qd <= vmax')
        cols, names = [], []
        for c_i, k, j in zip(*np.nonzero(values < tol)):
            col = np.zeros(nz)
            col[[j, nq + j, 2 * nq]] = -grads[c_i, k, j]
            cols.append(col)
            names.append(f'{labels[c_i]}, joint {j}, s = {float(s[k, 0]):.2f}')
        dt = np.zeros(2 * nq + 1)
        dt[2 * nq] = 1.0
        for value, grad, label in ((tf - ocp.tf_bounds[0], dt, 'tf >= tf_min'),
                                   (ocp.tf_bounds[1] - tf, -dt, 'tf <= tf_max')):
            if value < tol * tf:
                cols.append(-grad)
                names.append(label)
        mat = np.stack(cols, axis=1) if cols else np.zeros((2 * nq + 1, 0))
        return mat, names

    def estimate(self, fit, target, bounds=True):
        """
        Estimate (w_p, w_v) from a cubic trajectory.

        Parameters
        ----------
        fit : CubicFit
            From :func:`fit_cubic` (or the forward solver's own start state and z).
        target : array_like
            Target hand position.
        bounds : bool
            Account for the forward solver's active bounds (:meth:`active_constraints`)
            with non-negative multipliers.

        Returns
        -------
        IOCEstimate
            Weights and diagnostics; ``residuals`` is left empty here (see
            :meth:`KKTIOC.residuals_at` for the thesis's blocks at this estimate);
            ``extra['active_bounds']`` lists the active bounds used.

        """
        t0 = time.perf_counter()
        g, r, energy, h = self.system(fit, target)
        g = _drop_negligible(g, r)
        active, names = self.active_constraints(fit) if bounds else (np.zeros((g.shape[0], 0)),
                                                                     [])
        g_aug = np.concatenate([g, active], axis=1)
        if g_aug.shape[1] <= 6:
            sol = nnls_small(g_aug, r)
        else:
            from scipy.optimize import nnls
            sol = nnls(g_aug, r)[0]
        psi = np.minimum(sol[:2], W_MAX)
        diag = diagnostics(g, r - active @ sol[2:], psi)
        if names:
            # the weights are identifiable only if the bound multipliers do not take over
            # their effect: judge on the augmented system
            diag_aug = diagnostics(g_aug, r, sol)
            diag['identifiable'] = tuple(a and b for a, b in zip(diag['identifiable'],
                                                                 diag_aug['identifiable'][:2]))
            diag['condition_number'] = max(diag['condition_number'],
                                           diag_aug['condition_number'])
            diag['relative_residual'] = diag_aug['relative_residual']
        return _make_estimate(psi, {}, diag, 'cubic', (time.perf_counter() - t0) * 1e3,
                              extra={'energy': energy, 'features': h.tolist(),
                                     'active_bounds': names,
                                     'multipliers': sol[2:].tolist()})

    def forward_solver(self):
        """Return the forward solver (:class:`ocr_nodes.core.ocp.cubic.CubicOCP`), built once."""
        if getattr(self, '_ocp', None) is None:
            from ocr_nodes.core.ocp.cubic import CubicOCP
            self._ocp = CubicOCP(self.arm, self.action, M=self.n_points)
        return self._ocp

    def coarse_solver(self):
        """Return the 21-point forward problem of :meth:`_cold_solve` (built once)."""
        if getattr(self, '_coarse', None) is None:
            from ocr_nodes.core.ocp.cubic import CubicOCP
            fine = self.forward_solver()
            self._coarse = (fine if self.n_points <= 21 else
                            CubicOCP(self.arm, self.action, M=21, tf_bounds=fine.tf_bounds))
        return self._coarse

    def _cold_solve(self, x0, target, w_p, w_v):
        """
        Multi-start forward solve, its starts run on a coarse grid, polished on the fine one.

        The solver's starting guesses are solved on a 21-point grid
        (a fifth of the work; the competing local optima of the punch are the same there),
        the best converged one is then solved warm on this estimator's grid.

        Returns
        -------
        tuple
            (z in the solver's form, J, success).

        """
        z, _, ok = self.coarse_solver().solve_z(x0, target, w_p, w_v)[:3]
        if not ok:
            return z, math.nan, False
        return self.forward_solver().solve_z(x0, target, w_p, w_v, warm=z)[:3]

    def _to_solver_z(self, q0, qd0, z):
        """(b2, b3, t_f) -> the solver's endpoint form (q_f, qd_f, log t_f)."""
        nq = self.arm.nq
        b2, b3, tf = z[:nq], z[nq:2 * nq], z[2 * nq]
        return np.concatenate([q0 + qd0 * tf + b2 + b3, qd0 + (2.0 * b2 + 3.0 * b3) / tf,
                               [math.log(tf)]])

    def _from_solver_z(self, q0, qd0, zs):
        from ocr_nodes.core.ocp.cubic import cubic_coefficients
        _, v0, b2, b3, tf = cubic_coefficients(np.concatenate([q0, qd0]), zs, self.arm.nq)
        return np.concatenate([b2, b3, [float(tf)]])

    def _scan(self, fit, target, grid_log10, forward, residual, cold=False):
        """
        Misfit of forward solutions on a coarse weight grid; best (theta, z) or None.

        The forward solves are warm-started along the grid (continuation, one branch of
        solutions), or with ``cold`` solved from the solver's own starting guesses at every
        grid point (its best local optimum: the motion the forward model predicts).
        """
        best, z_prev = None, None
        for i, lwv in enumerate(grid_log10[1]):
            row = grid_log10[0] if i % 2 == 0 else grid_log10[0][::-1]   # snake order
            for lwp in row:
                theta = math.log(10.0) * np.array([lwp, lwv])
                out = forward(fit.q0, fit.qd0, None if cold else z_prev, theta)
                if out is None:
                    z_prev = None
                    continue
                z_prev = out[0]
                r, _ = residual(fit.q0, fit.qd0, out[0], jac=False)
                cost = float(r @ r)
                if best is None or cost < best[2]:
                    best = (theta, out[0], cost)
        return None if best is None else best[:2]

    def _globally_optimal(self, cand, target):
        """
        Whether a fitted trajectory is the forward model's best solution at its weights.

        The forward problem is solved from the solver's own starting guesses (multi-start)
        at the candidate's weights and start state; the fitted trajectory is globally
        optimal when no start converges to a lower cost. None when the check failed.
        """
        ocp = self.forward_solver()
        x0 = np.concatenate([cand['q0'], cand['qd0']])
        psi = np.exp(cand['theta'])
        try:
            _, j_cold, ok = self._cold_solve(x0, target, psi[0], psi[1])
            here = ocp.objective(self._to_solver_z(cand['q0'], cand['qd0'], cand['z']),
                                 x0, target, psi[0], psi[1])
        except (ValueError, FloatingPointError):
            return None
        return bool(not ok or j_cold >= here - 1e-6 * max(abs(here), 1.0))

    def refine(self, t, dirs, fit, target, psi0, max_iter=15, log10_bounds=(-3.0, 6.0),
               tol=None, max_solves=60, max_time_s=1.0,
               grid_log10=((0.0, 1.0, 2.0, 3.0, 4.0), (0.0, 1.5, 3.0)), global_check=False,
               global_max_time_s=10.0):
        """
        Maximum-likelihood weights: the optimal trajectory that best fits the tracked arm.

        Solves

            min_{theta, q0, qd0}  1/2 sum_t sum_s L_s^2 |n_s(q(t)) - n_obs_s(t)|^2,
            q(t) = cubic (q0, qd0, z*),  z* = the forward solution for psi = exp(theta)
            from the start state (q0, qd0) (sec. 2.1.1, :class:`CubicOCP`),

        i.e. the weight pair (and start state) whose optimal trajectory explains the
        observed segment directions best; tracker noise enters through positions only, so
        this is the maximum-likelihood estimate under isotropic position noise. The forward
        solutions are warm-started Newton solves of the project's forward solver; their
        sensitivities follow from the implicit-function theorem,
        dz*/dp = -H_zz^-1 d(grad_z J)/dp, so the outer problem is a 2 + 2 nq parameter
        Levenberg-Marquardt fit. It starts from ``psi0`` (the linear estimate); for data on
        the optimal family that is already the solution. The optimal cubic cannot fit
        better than the unconstrained cubic ``fit``: when the solution misfits clearly more
        (20 %), the misfit is scanned on the coarse weight grid ``grid_log10`` (forward
        solves warm-started along the grid) and the local fit restarted from the best grid
        point; the better of the two is kept.

        Parameters
        ----------
        t : array_like
            (T,) frame times from the segment start, s.
        dirs : list of tuple
            Observed segment directions, as for :func:`fit_cubic_directions`.
        fit : CubicFit
            The unconstrained cubic fit of the directions (start point, misfit floor).
        target : array_like
            Target hand position.
        psi0 : array_like
            (2,) starting weights (a zero weight starts at 10^2 for w_p, 10 for w_v).
        max_iter : int
            Outer iterations per start.
        log10_bounds : tuple of float
            Box for log10 w; a weight at the upper bound is reported as such (the trajectory
            no longer changes with it: e.g. any large w_v stops the hand).
        tol : float, optional
            Relative decrease of the misfit (sum of squares) at which to stop. Default: the
            decrease worth 1 % of one residual variance, 0.01 / (n - p) for n residuals and
            p = 2 + 2 nq parameters (Delta chi^2 < 0.01: the estimate moves by ~0.1 of its
            standard error at most), which also holds for noise-free data, where the
            misfit falls by orders of magnitude per iteration until it reaches rounding.
        max_solves : int
            Budget of forward solves.
        max_time_s : float
            Wall-clock budget, s (checked before each forward solve).
        grid_log10 : tuple of sequence
            log10 w_p and log10 w_v values of the coarse scan.
        global_check : bool
            Also solve the forward problem at the estimate from scratch (multi-start): the
            fitted trajectory is only a local optimum for the estimated weights when the
            global one costs less (the weights then do not explain the motion as the forward
            model would produce it). The fit is then restarted from the best point of the
            weight grid scanned with cold-started forward solves (the model's own
            predictions) and the restart's result is kept when it passes the same check;
            ``info['globally_optimal']`` reports the check of the returned estimate.
        global_max_time_s : float
            Wall-clock budget of that restart, s (a cold punch solve costs 0.1-0.3 s).

        Returns
        -------
        fit : CubicFit
            The optimal cubic found (its t_f is the model's).
        psi : numpy.ndarray
            (2,) weights.
        info : dict
            'iterations', 'solves', 'restarts', 'converged', 'failed', 'misfit_rms' (m),
            'misfit_floor' (m, of ``fit``), 'at_bound' ('lower'/'upper'/'' per weight),
            'jacobian' (d residual / d (theta, q0, qd0) at the solution), 'residual',
            'globally_optimal' (None without ``global_check``).

        """
        nq = self.arm.nq
        c = _cart_target(self.arm, target)
        ocp = self.forward_solver()
        self.coarse_solver()   # built (compiled) before the clock of the budget starts
        dfun = _dir_fun(nq)
        t = np.asarray(t, dtype=float)
        lo, hi = (math.log(10.0) * b for b in log10_bounds)
        solves = [0]
        budget = [max_solves, time.perf_counter() + float(max_time_s)]   # solves, deadline

        def exhausted():
            return solves[0] >= budget[0] or time.perf_counter() > budget[1]

        def forward(q0_, qd0_, z_guess, th_):
            """Forward solution (my z) and a function of its derivatives, or None."""
            if exhausted():
                return None
            solves[0] += 1
            x0 = np.concatenate([q0_, qd0_])
            psi_ = np.exp(th_)
            try:
                warm = None if z_guess is None else self._to_solver_z(q0_, qd0_, z_guess)
                if warm is not None and np.all(np.isfinite(warm)):
                    zs, _, success = ocp.solve_z(x0, c, psi_[0], psi_[1], warm=warm)[:3]
                else:
                    zs, _, success = self._cold_solve(x0, c, psi_[0], psi_[1])
            except (ValueError, FloatingPointError):
                return None
            if not success:
                return None
            z_ = self._from_solver_z(q0_, qd0_, np.asarray(zs, dtype=float))
            return z_, lambda: self.evaluate(q0_, qd0_, z_, psi_, c)

        def residual(q0_, qd0_, z_, jac=True):
            tf_ = z_[-1]
            s_ = t / tf_
            b2, b3 = z_[:nq], z_[nq:2 * nq]
            q = q0_ + qd0_ * t[:, None] + b2 * s_[:, None] ** 2 + b3 * s_[:, None] ** 3
            n_u, n_f, dn_u, dn_f = dfun(q)
            factors = np.stack([np.ones_like(t), t, s_ ** 2, s_ ** 3], axis=1)
            dq_dtf = -(2.0 * b2 * s_[:, None] ** 2 + 3.0 * b3 * s_[:, None] ** 3) / tf_
            res, jacs = [], []
            for n_obs, length, which in dirs:
                model, dmod = (n_u, dn_u) if which == 'upper' else (n_f, dn_f)
                ok = np.all(np.isfinite(n_obs), axis=1)
                res.append((length * (model - n_obs))[ok].ravel())
                if jac:    # columns: q0, qd0, b2, b3 (nq each), tf
                    dm = length * dmod[ok]                                      # (T, d, nq)
                    blocks = dm[:, :, None, :] * factors[ok][:, None, :, None]  # (T,d,4,nq)
                    d_tf = np.einsum('tdj,tj->td', dm, dq_dtf[ok])
                    jacs.append(np.concatenate(
                        [blocks.reshape(dm.shape[0], dm.shape[1], -1), d_tf[:, :, None]],
                        axis=2).reshape(-1, 4 * nq + 1))
            r = np.concatenate(res)
            return r, (np.concatenate(jacs) if jac else None)

        def run(theta, z_guess, share=None):
            limit = budget[0] if share is None else solves[0] + share
            q0, qd0 = fit.q0.copy(), fit.qd0.copy()
            out = forward(q0, qd0, z_guess, theta)
            if out is None and z_guess is not None:
                out = forward(q0, qd0, None, theta)
            if out is None:
                return None
            z, ev = out[0], out[1]()
            r, jr = residual(q0, qd0, z)
            cost = float(r @ r)
            mu, it, converged = 1e-3, 0, False
            rel_tol = (0.01 / max(r.size - 2 - 2 * nq, 1)) if tol is None else float(tol)

            def outer_jacobian(ev_, theta_, jr_):
                hzz = ev_['hess'][2 * nq:, 2 * nq:]
                ds_dp = np.concatenate([ev_['G'] * np.exp(theta_)[None, :],
                                        ev_['hess'][2 * nq:, :2 * nq]], axis=1)
                dz_dp_ = -np.linalg.solve(hzz, ds_dp)                       # (nz, 2 + 2nq)
                jp_ = jr_[:, 2 * nq:] @ dz_dp_
                jp_[:, 2:] += jr_[:, :2 * nq]
                return jp_, dz_dp_

            for it in range(1, max_iter + 1):
                try:
                    jp, dz_dp = outer_jacobian(ev, theta, jr)
                except np.linalg.LinAlgError:
                    break
                jtj = jp.T @ jp
                grad_p = jp.T @ r
                dscale = np.maximum(np.diag(jtj), 1e-12 * max(float(np.max(np.diag(jtj))),
                                                              1e-300))
                accepted = False
                while not exhausted() and solves[0] < limit and mu <= 1e8:
                    step = -np.linalg.solve(jtj + mu * np.diag(dscale), grad_p)
                    th_t = np.clip(theta + step[:2], lo, hi)
                    p_step = np.concatenate([th_t - theta, step[2:]])
                    q0_t, qd0_t = q0 + step[2:2 + nq], qd0 + step[2 + nq:]
                    z_guess = z + dz_dp @ p_step
                    if not z_guess[-1] > 0.05 * z[-1]:
                        z_guess = z.copy()
                    out = forward(q0_t, qd0_t, z_guess, th_t)
                    if out is not None:
                        r_t, _ = residual(q0_t, qd0_t, out[0], jac=False)
                        cost_t = float(r_t @ r_t)
                        if cost_t < cost:
                            accepted = True
                            break
                    mu *= 10.0
                if not accepted:
                    converged = mu > 1e8
                    break
                rel = (cost - cost_t) / max(cost, 1e-300)
                theta, q0, qd0 = th_t, q0_t, qd0_t
                z, ev = out[0], out[1]()
                r, jr = residual(q0, qd0, z)
                cost = cost_t
                mu = max(mu / 10.0, 1e-9)
                if rel < rel_tol or cost < 1e-24:
                    converged = True
                    break
            misfit = float(np.sqrt(np.mean(r ** 2))) if r.size else 0.0
            try:
                jp = outer_jacobian(ev, theta, jr)[0]
            except np.linalg.LinAlgError:
                jp = np.full((r.size, 2 + 2 * nq), np.nan)
            return {'q0': q0, 'qd0': qd0, 'z': z, 'theta': theta, 'misfit': misfit,
                    'iterations': it, 'converged': converged, 'jacobian': jp,
                    'residual': r}

        vand = np.vander(t / fit.tf, 4, increasing=True)
        coef = np.stack([fit.q0, fit.qd0 * fit.tf, fit.z[:nq], fit.z[nq:2 * nq]])
        floor = float(np.sqrt(np.mean(_direction_residuals(vand, coef, dirs, dfun,
                                                           jac=False)[0] ** 2)))
        psi0 = np.asarray(psi0, dtype=float)
        start = np.where(psi0 > 0.0, psi0, np.array([1e2, 1e1]))
        best = run(np.clip(np.log(start), lo, hi), fit.z.copy(), share=max_solves // 3)
        n_restart = 0
        if best is None or best['misfit'] > 1.2 * floor + 1e-9:
            # coarse scan of the weight grid (warm-started continuation along it) for a
            # start in the right basin, then the local fit from the best grid point
            scan = self._scan(fit, c, grid_log10, forward, residual)
            n_restart = 1
            if scan is not None:
                cand = run(scan[0], scan[1])
                if cand is not None and (best is None or cand['misfit'] < best['misfit']):
                    best = cand
        globally_optimal = None
        if best is not None and global_check:
            globally_optimal = self._globally_optimal(best, c)
            if globally_optimal is False:
                # the fit followed a branch of local optima that the forward model does
                # not predict at these weights: restart from the best grid point of the
                # forward model's own (cold-started) solutions, with a budget of its own
                n_grid = len(grid_log10[0]) * len(grid_log10[1])
                budget[0] = solves[0] + n_grid + max_solves
                budget[1] = time.perf_counter() + float(global_max_time_s)
                n_restart += 1
                scan = self._scan(fit, c, grid_log10, forward, residual, cold=True)
                cand = None if scan is None else run(scan[0], scan[1])
                if cand is not None:
                    cand_global = self._globally_optimal(cand, c)
                    if cand_global is not False:
                        best, globally_optimal = cand, cand_global
        if best is None:
            info = {'iterations': 0, 'solves': solves[0], 'restarts': n_restart,
                    'converged': False, 'failed': True, 'misfit_rms': math.nan,
                    'misfit_floor': floor, 'at_bound': ('', ''), 'globally_optimal': None}
            return fit, start, info
        theta = best['theta']
        info = {'globally_optimal': globally_optimal,
                'iterations': best['iterations'], 'solves': solves[0], 'restarts': n_restart,
                'converged': best['converged'], 'failed': False,
                'jacobian': best['jacobian'], 'residual': best['residual'],
                'misfit_rms': best['misfit'], 'misfit_floor': floor,
                'at_bound': tuple('lower' if v <= lo + 1e-9 else ('upper' if v >= hi - 1e-9
                                                                  else '') for v in theta)}
        out_fit = CubicFit(q0=best['q0'], qd0=best['qd0'], z=best['z'],
                           rms=np.array([best['misfit']]))
        return out_fit, np.exp(theta), info
