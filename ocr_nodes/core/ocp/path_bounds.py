"""
Loose state bounds at the interior grid points of the cubic problem (sec. 2.1.1).

:class:`PathBounds` writes them in closed form in z and adds them to the objective by an
augmented Lagrangian (the exact solver's); :func:`path_violation` checks many plans at once
(compiled, :class:`PathCheck`), which the recognizer's fast tiers use to accept only
feasible plans.
"""
import casadi as ca
import numpy as np
from ocr_nodes.core.codegen import buffered, compile_fast, compile_function


class PathBounds:
    """
    Loose bounds on the states at the interior grid points, by an augmented Lagrangian.

    Constraints c >= 0 at the grid points k = 2..M-1 (the endpoint is bounded through the
    box on z): q_lo <= q_k <= q_hi and |qd_k| <= qd_max (sec. 2.1.1: "loose lower and upper
    bounds on the value of state"). With the endpoint-form cubic written as

        q(s) = q0 + h1(s) D + tf (qd0 h2(s) + qd_f h3(s)),
        h1 = 3 s^2 - 2 s^3,  h2 = s - 2 s^2 + s^3,  h3 = s^3 - s^2,

    each constraint depends on three entries of z (q_f,j, qd_f,j, log tf), so values,
    gradients and Hessians are cheap closed forms (numpy). The Powell-Hestenes-Rockafellar
    term psi(c) = (max(0, lam - rho c)^2 - lam^2) / (2 rho) is added to J; it is zero for
    inactive constraints with zero multiplier, so unconstrained solutions cost nothing extra.
    Multipliers follow lam <- max(0, lam - rho c) between inner Newton solves.

    Parameters
    ----------
    s_interior : numpy.ndarray
        (K,) normalised times of the interior grid points.
    nq : int
        Number of joints.
    family : HandPath, optional
        Another family of plans than the joints' cubics
        (:class:`~ocr_nodes.core.ocp.hand_path.HandPath`): the interior states are then its
        ``states`` / ``evaluate``, and the PHR term and its derivatives the CasADi function
        of :meth:`constraints_sx` (compiled, or CasADi's virtual machine above
        ``COMPILED_MAX_POINTS``), instead of the closed forms above.
    use_compiler : bool
        Whether :meth:`augmentation` may compile its term (``CubicOCP(use_compiler=False)``
        keeps everything in numpy and CasADi's virtual machine).

    """

    def __init__(self, s_interior, nq, family=None, use_compiler=True):
        s = np.asarray(s_interior, dtype=float)[:, None]
        self.nq = int(nq)
        self.family = family
        self.s = s[:, 0]
        self.use_compiler = bool(use_compiler)
        self.h1 = 3.0 * s ** 2 - 2.0 * s ** 3
        self.h2 = s - 2.0 * s ** 2 + s ** 3
        self.h3 = s ** 3 - s ** 2
        self.dh1 = 6.0 * s - 6.0 * s ** 2
        self.dh2 = 1.0 - 4.0 * s + 3.0 * s ** 2
        self.dh3 = 3.0 * s ** 2 - 2.0 * s

    def states(self, z, x0):
        """Interior-point joint angles and velocities (K, nq) of a decision vector."""
        nq = self.nq
        if self.family is not None:
            q, qd, _ = self.family.evaluate(x0, z, self.s)
            return q, qd
        tf = np.exp(z[-1])
        q0, qd0 = x0[:nq], x0[nq:2 * nq]
        d = z[:nq] - q0
        qdf = z[nq:2 * nq]
        q = q0 + self.h1 * d + tf * (qd0 * self.h2 + qdf * self.h3)
        qd = self.dh1 * d / tf + qd0 * self.dh2 + qdf * self.dh3
        return q, qd

    def constraints(self, z, x0, lo, hi, vmax):
        """Constraint values (4, K, nq): q - lo, hi - q, vmax - qd, vmax + qd (>= 0)."""
        return _stacked(*self.states(z, x0), lo, hi, vmax)

    def constraints_rows(self, z, x0, lo, hi, vmax):
        """
        Return :meth:`constraints` of many problems, shape (N, 4, K, nq).

        Parameters
        ----------
        z : numpy.ndarray
            (N, nz) decision vectors.
        x0 : numpy.ndarray
            (N, 2 nq) start states.
        lo, hi, vmax : numpy.ndarray
            (N, nq) bounds (:meth:`CubicOCP.path_bounds_for`).

        Returns
        -------
        numpy.ndarray

        """
        nq = self.nq
        if self.family is not None:
            q, qd, _ = self.family.evaluate(x0[:, None, :], z[:, None, :], self.s[None, :])
        else:
            tf = np.exp(z[:, -1])[:, None, None]
            q0, qd0 = x0[:, None, :nq], x0[:, None, nq:2 * nq]
            d, qdf = z[:, None, :nq] - q0, z[:, None, nq:2 * nq]
            q = q0 + self.h1 * d + tf * (qd0 * self.h2 + qdf * self.h3)
            qd = self.dh1 * d / tf + qd0 * self.dh2 + qdf * self.dh3
        return _stacked(q, qd, lo[:, None, :], hi[:, None, :], vmax[:, None, :], axis=1)

    def constraints_sx(self, z, x0, lo, hi, vmax):
        """Return :meth:`constraints` in CasADi SX: one column, the (4, K, nq) in C order."""
        nq = self.nq
        tf = ca.exp(z[-1])
        q0, qd0, d, qdf = x0[:nq], x0[nq:2 * nq], z[:nq] - x0[:nq], z[nq:2 * nq]
        rows = [[], [], [], []]
        for i in range(self.h1.shape[0]):
            if self.family is not None:
                q, qd, _, _ = self.family.states(x0, z, float(self.s[i]))
            else:
                q = q0 + self.h1[i, 0] * d + tf * (qd0 * self.h2[i, 0] + qdf * self.h3[i, 0])
                qd = self.dh1[i, 0] * d / tf + qd0 * self.dh2[i, 0] + qdf * self.dh3[i, 0]
            for r, c in zip(rows, (q - lo, hi - q, vmax - qd, vmax + qd)):
                r.append(c)
        return ca.vertcat(*[ca.vertcat(*r) for r in rows])

    #: largest number of interior points with a compiled PHR term (its C code grows with
    #: the points: 0.5 s to compile for 6, 14 s for the 99 of M = 101, where numpy is kept)
    COMPILED_MAX_POINTS = 24

    def _compiled_augmentation(self):
        """
        Return the PHR term with its gradient and Hessian as one compiled call (or None).

        Built on the first call for up to ``COMPILED_MAX_POINTS`` interior points
        (generated C, cached on disk by source hash), called through
        ``casadi.Function.buffer`` on one packed input and output array: ~5 us against the
        ~150 us of the numpy version's small array operations, which were half the time of
        an augmented-Lagrangian solve (the recognizer's exact fallback).
        """
        if not hasattr(self, '_aug_call'):
            self._aug_call = None
            if self.use_compiler and self.h1.shape[0] <= self.COMPILED_MAX_POINTS:
                fun = compile_function(self._augmentation_function())
                if fun is not None:
                    self._aug_call = buffered(fun)
        return self._aug_call

    def _augmentation_function(self):
        """Return the PHR term, its gradient and Hessian in z: one SX function of a column."""
        nq, k = self.nq, self.h1.shape[0]
        nz = 2 * nq + 1
        n_in = nz + 2 * nq + 4 * k * nq + 1 + 3 * nq
        col = ca.SX.sym('col', n_in)
        z, x0 = col[:nz], col[nz:nz + 2 * nq]
        lam = col[nz + 2 * nq:nz + 2 * nq + 4 * k * nq]
        rest = col[nz + 2 * nq + 4 * k * nq:]
        rho = rest[0]
        lo, hi, vmax = (rest[1 + i * nq:1 + (i + 1) * nq] for i in range(3))
        # the (4, K, nq) C-order layout of the multipliers
        c = self.constraints_sx(z, x0, lo, hi, vmax)
        r = ca.fmax(0.0, lam - rho * c)
        value = (ca.sumsqr(r) - ca.sumsqr(lam)) / (2.0 * rho)
        name = 'ocr_path_phr_%d_%d' % (k, nq)
        if self.family is None:
            hess = ca.hessian(value, z)[0]
        else:
            # Gauss-Newton: rho J^T J over the active constraints, without the curvature
            # of the constraints themselves, whose exact second derivatives through the
            # inverse kinematics are a graph of 340,000 nodes (77 s to compile)
            jac = ca.jacobian(c, z)
            active = r > 0.0
            hess = rho * ca.mtimes(jac.T, ca.mtimes(ca.diag(active), jac))
            name += '_' + self.family.name
        out = ca.vertcat(value, ca.densify(ca.gradient(value, z)), ca.vec(ca.densify(hess)))
        return ca.Function(name, [col], [out])

    def augmentation(self, z, x0, bounds, lam, rho, derivatives=True):
        """
        PHR term value (and gradient, Hessian with respect to z).

        The compiled version (:meth:`_compiled_augmentation`) where there is one, else
        :meth:`augmentation_numpy`; the tests compare the two.

        Parameters
        ----------
        z, x0 : numpy.ndarray
            Decision vector and start state.
        bounds : tuple
            (lo (nq,), hi (nq,), vmax (nq,)).
        lam : numpy.ndarray
            (4, K, nq) multipliers.
        rho : float
            Penalty parameter.
        derivatives : bool
            Also return the gradient (nz,) and Hessian (nz, nz).

        Returns
        -------
        float or tuple
            Value, or (value, gradient, Hessian).

        """
        call = self._compiled_augmentation()
        nq = self.nq
        nz = 2 * nq + 1
        packed = np.concatenate([z, x0, np.ravel(lam), [rho], *bounds])
        if call is not None:
            res = call(packed)[0]
        elif self.family is not None:   # no closed form: the function in CasADi's VM
            if getattr(self, '_aug_vm', None) is None:
                self._aug_vm = self._augmentation_function()
            res = np.asarray(self._aug_vm(packed)).ravel()
        else:
            return self.augmentation_numpy(z, x0, bounds, lam, rho, derivatives)
        if not derivatives:
            return float(res[0])
        return float(res[0]), res[1:1 + nz].copy(), res[1 + nz:].reshape(nz, nz).copy()

    def augmentation_numpy(self, z, x0, bounds, lam, rho, derivatives=True):
        """
        PHR term value (and gradient, Hessian with respect to z), in numpy.

        Parameters
        ----------
        z, x0 : numpy.ndarray
            Decision vector and start state.
        bounds : tuple
            (lo (nq,), hi (nq,), vmax (nq,)).
        lam : numpy.ndarray
            (4, K, nq) multipliers.
        rho : float
            Penalty parameter.
        derivatives : bool
            Also return the gradient (nz,) and Hessian (nz, nz).

        Returns
        -------
        float or tuple
            Value, or (value, gradient, Hessian).

        """
        if self.family is not None:
            raise ValueError("the closed forms are those of the joints' cubics; use "
                             'augmentation() for another family of plans')
        nq = self.nq
        nz = 2 * nq + 1
        q, qd = self.states(z, x0)
        lo, hi, vmax = bounds
        if (not lam.any() and not (q < lo).any() and not (q > hi).any()
                and not (np.abs(qd) > vmax).any()):
            # no multiplier and every bound met: the term and its derivatives are zero
            # (the common case, decided without the (4, K, nq) constraint array)
            return (0.0, np.zeros(nz), np.zeros((nz, nz))) if derivatives else 0.0
        c = _stacked(q, qd, lo, hi, vmax)
        r = np.maximum(0.0, lam - rho * c)
        value = float(np.sum(r ** 2 - lam ** 2) / (2.0 * rho))
        if not derivatives:
            return value
        grad = np.zeros(nz)
        hess = np.zeros((nz, nz))
        # only the constraints with r > 0 contribute (few: the active ones)
        a, k, j = np.nonzero(r > 0.0)
        if a.size == 0:
            return value, grad, hess
        tf = np.exp(z[-1])
        d = z[:nq] - x0[:nq]
        qd0, qdf = x0[nq:2 * nq][j], z[nq:2 * nq][j]
        h1, h2, h3 = self.h1[k, 0], self.h2[k, 0], self.h3[k, 0]
        dh1, dh3 = self.dh1[k, 0], self.dh3[k, 0]
        # each c is +-q_j or +-qd_j at one point; its gradient in (q_f,j, qd_f,j, log tf)
        # and its second derivatives: of q_j (qd_f, tau) = tf h3, (tau, tau) = dq/dtau;
        # of qd_j (q_f, tau) = -dh1 / tf, (tau, tau) = dh1 D / tf
        is_q = a < 2
        sign = np.where((a == 0) | (a == 3), 1.0, -1.0)
        dq_tau = tf * (qd0 * h2 + qdf * h3)
        dv_tau = -dh1 * d[j] / tf
        dc = sign[:, None] * np.where(is_q[:, None],
                                      np.stack([h1, tf * h3, dq_tau], axis=1),
                                      np.stack([dh1 / tf, dh3, dv_tau], axis=1))
        re = r[a, k, j]
        # psi'(c) = -r, psi''(c) = rho on the active constraints
        g3 = np.zeros((nq, 3))
        np.add.at(g3, j, -re[:, None] * dc)
        h3e = rho * dc[:, :, None] * dc[:, None, :]
        w = -re * sign
        cross = np.where(is_q, tf * h3, -dh1 / tf) * w
        rows = np.arange(a.size)
        other = np.where(is_q, 1, 0)
        h3e[rows, other, 2] += cross
        h3e[rows, 2, other] += cross
        h3e[:, 2, 2] += w * np.where(is_q, dq_tau, -dv_tau)
        hj = np.zeros((nq, 3, 3))
        np.add.at(hj, j, h3e)
        jj = np.arange(nq)
        grad[:nq], grad[nq:2 * nq], grad[2 * nq] = g3[:, 0], g3[:, 1], np.sum(g3[:, 2])
        blocks = (jj, nq + jj)
        for u in range(2):
            for v in range(2):
                hess[blocks[u], blocks[v]] = hj[:, u, v]
            hess[blocks[u], 2 * nq] = hj[:, u, 2]
            hess[2 * nq, blocks[u]] = hj[:, 2, u]
        hess[2 * nq, 2 * nq] = np.sum(hj[:, 2, 2])
        return value, grad, hess


def _stacked(q, qd, lo, hi, vmax, axis=0):
    """Stack the four constraint families q - lo, hi - q, vmax - qd, vmax + qd (>= 0)."""
    return np.stack([q - lo, hi - q, vmax - qd, vmax + qd], axis=axis)


def path_violation(ocp, z, x0):
    """
    Largest violation of a problem's interior path bounds, for many plans at once.

    Parameters
    ----------
    ocp : CubicOCP
        The problem (its ``path`` basis and ``path_bounds_for``).
    z : numpy.ndarray, shape (N, nz)
        Decision vectors.
    x0 : numpy.ndarray, shape (N, 2 nq)
        Start states.

    Returns
    -------
    numpy.ndarray, shape (N,)
        ``max(0, -min c)`` over the constraints ``c >= 0`` of ``CubicOCP.path`` (joint-angle
        and joint-speed bounds at the interior grid points, relaxed to contain the start
        state by ``CubicOCP.path_bounds_for``); zeros when the problem has no path bounds.

    """
    check = path_check(ocp)
    if check is None:
        return np.zeros(z.shape[0])
    if check.compiled:
        return check(z, x0)
    return path_violation_numpy(ocp, z, x0)


def path_check(ocp):
    """
    Return the problem's :class:`PathCheck`, built on the first call (None: no path bounds).

    Parameters
    ----------
    ocp : CubicOCP
        The problem.

    Returns
    -------
    PathCheck or None

    """
    if getattr(ocp, 'path', None) is None or not hasattr(ocp, 'path_bounds_for'):
        return None
    check = getattr(ocp, '_ocr_path_check', None)
    if check is None:
        check = PathCheck(ocp)
        ocp._ocr_path_check = check   # one compiled check per problem, built once
    return check


def path_violation_numpy(ocp, z, x0):
    """
    Run :func:`path_violation` in numpy (the reference of :class:`PathCheck`).

    Parameters
    ----------
    ocp : CubicOCP
        The problem (with path bounds).
    z : numpy.ndarray, shape (N, nz)
        Decision vectors.
    x0 : numpy.ndarray, shape (N, 2 nq)
        Start states.

    Returns
    -------
    numpy.ndarray, shape (N,)

    """
    worst = np.min(ocp.path.constraints_rows(z, x0, *ocp.path_bounds_for(x0)), axis=(1, 2, 3))
    return np.maximum(0.0, -worst)


class PathCheck:
    """
    :func:`path_violation` as one compiled function mapped over plans (zero-copy calls).

    The interior-point states of the cubic (``CubicOCP.path``), the bounds relaxed to
    contain the start state (``CubicOCP.path_bounds_for``) and the largest violation, in
    generated C: about a tenth of the cost of :func:`path_violation_numpy`, whose cost is
    that of a gradient of the problem per accepted plan.

    Parameters
    ----------
    ocp : CubicOCP
        The problem (``path``, ``z_lower``, ``z_upper``, ``qd_bound``).
    width : int
        Plans per call of the mapped function.

    """

    def __init__(self, ocp, width=256):
        path, nq = ocp.path, int(ocp.nq)
        nz = 2 * nq + 1
        col = ca.SX.sym('col', nz + 2 * nq)
        const = ca.SX.sym('const', 3 * nq)
        z, x0 = col[:nz], col[nz:]
        box_lo, box_hi, vbound = const[:nq], const[nq:2 * nq], const[2 * nq:]
        q0, qd0 = x0[:nq], x0[nq:]
        lo = ca.fmin(box_lo, q0 - 0.05)
        hi = ca.fmax(box_hi, q0 + 0.05)
        vmax = ca.fmax(vbound, ca.fabs(qd0) + 0.05)
        worst = ca.mmin(path.constraints_sx(z, x0, lo, hi, vmax))
        name = 'ocr_path_check_%s_%d_%d' % (ocp.action, ocp.M, nq)
        if path.family is not None:
            name += '_' + path.family.name
        fun = ca.Function(name, [col, const],
                          [ca.fmax(0.0, -worst)])
        #: (z | x0, const) -> largest violation of one plan (SX; the chord driver's C too)
        self.function = fun
        self.width = int(width)
        mapped = fun.map(self.width, 'serial')
        cols, cst = ca.MX.sym('col', nz + 2 * nq, self.width), ca.MX.sym('const', 3 * nq)
        wrapped = ca.Function('%s_x%d' % (fun.name(), self.width), [cols, cst],
                              [mapped(cols, ca.repmat(cst, 1, self.width))])
        compiled = compile_fast(wrapped)
        self._call = buffered(compiled) if compiled is not None else None
        self.compiled = self._call is not None
        self.const = np.r_[np.asarray(ocp.z_lower, dtype=float)[:nq],
                           np.asarray(ocp.z_upper, dtype=float)[:nq],
                           np.broadcast_to(np.asarray(ocp.qd_bound, dtype=float), (nq,))]

    def __call__(self, z, x0):
        """
        Largest violation per plan (as :func:`path_violation`).

        Parameters
        ----------
        z : numpy.ndarray, shape (N, nz)
            Decision vectors.
        x0 : numpy.ndarray, shape (N, 2 nq)
            Start states.

        Returns
        -------
        numpy.ndarray, shape (N,)

        """
        rows = np.hstack([z, x0])
        out = np.empty(rows.shape[0])
        ins, outs, trigger = self._call.arrays()
        cols = ins[0].reshape(self.width, rows.shape[1])
        ins[1][:] = self.const
        for a in range(0, rows.shape[0], self.width):
            b = min(rows.shape[0], a + self.width)
            cols[:b - a] = rows[a:b]
            cols[b - a:] = rows[b - 1]
            trigger()
            out[a:b] = outs[0][:b - a]
        return out
