"""
The thesis's estimator (sec. 3.1): the discrete KKT conditions (3.8)-(3.10) as least squares.

The observed states and torques on the grid of eq. (3.1) must satisfy the first-order
conditions of the trapezoidal transcription (3.1)-(3.3); the unknowns (psi, lambda) enter
linearly, block banded in lambda plus the dense free-final-time row (3.10). lambda is
eliminated exactly (banded normal equations, sparse LU, a Sherman-Morrison update for the
dense row), leaving a two-column non-negative least squares in psi.
"""
from dataclasses import dataclass
import time

import casadi as ca
import numpy as np
from ocr_nodes.core.ioc.defaults import N_POINTS
from ocr_nodes.core.ioc.diagnostics import (cartesian_target, diagnostics, drop_negligible,
                                            make_estimate, nnls_small, W_MAX)
from ocr_nodes.core.ocp.costs import cost_class, trapezoid_weights
import scipy.sparse as sp
from scipy.sparse.linalg import splu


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

    def __init__(self, arm, action, n_points=N_POINTS):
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
        c = cartesian_target(self.arm, target)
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
        psi = np.minimum(nnls_small(drop_negligible(g, r), r), W_MAX)
        res = self.block_residuals(system, psi, lam_of(psi))
        diag = diagnostics(g, r, psi)
        return make_estimate(psi, res, diag, 'kkt', (time.perf_counter() - t0) * 1e3)
