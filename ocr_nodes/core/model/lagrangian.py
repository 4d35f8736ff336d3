"""
Symbolic dynamics helpers in CasADi SX for the small arm chains (appendix A.3, B.3).

Lagrangian route. Given link CoM positions p_i(q), body angular-velocity Jacobians
Jw_i(q), masses and inertia tensors, the manipulator inertia matrix is eq. (A.11)

    M(q) = sum_i  m_i Jv_i^T Jv_i + Jw_i^T I_i Jw_i,         Jv_i = d p_i / d q,

(the body Jacobian of eqs. (A.6)-(A.7) stacks R_i^T Jv_i on Jw_i; m_i I_3 is invariant under
the rotation, so both forms give the same matrix). With the potential V(q) of eq. (A.14),
Lagrange's equations (A.16) take the form (A.17)

    M(q) qdd + C(q, qd) qd + N(q) = u,
    C(q, qd) qd = Mdot qd - 1/2 d/dq (qd^T M qd),      N(q) = dV/dq,

where ``Mdot qd`` is the directional derivative of ``M(q) qd`` along ``qd`` (CasADi
``jtimes``).

Function factory. :func:`make_functions` turns any symbolic inverse-dynamics map
``tau(q, qd, qdd, gravity_on)`` into the Functions of the shared arm API; forward dynamics
solves M qdd = u - (C qd + N) by an explicit Cholesky factorisation (M is symmetric positive
definite), which keeps the SX graph small.
"""
import casadi as ca


def mass_matrix(q, links):
    """
    Assemble the manipulator inertia matrix of eq. (A.11).

    Parameters
    ----------
    q : casadi.SX
        Joint angles (n, 1).
    links : sequence of tuple
        ``(mass, com_position, omega_jacobian, inertia)`` per link: CoM position SX (d, 1),
        body angular-velocity Jacobian SX (k, n) and inertia about the CoM in the same body
        axes (k, k) (k = 3 in space, k = 1 in the plane).

    Returns
    -------
    casadi.SX
        Symmetric (n, n) inertia matrix.

    """
    n = q.shape[0]
    mass = ca.SX.zeros(n, n)
    for m_i, p_i, jw_i, inertia_i in links:
        jv_i = ca.jacobian(p_i, q)
        mass += m_i * ca.mtimes(jv_i.T, jv_i)
        mass += ca.mtimes([jw_i.T, ca.DM(inertia_i), jw_i])
    return mass


def lagrangian_bias(q, qd, mass, potential):
    """
    Coriolis/centrifugal and gravity terms of eq. (A.17) from M(q) and V(q).

    Parameters
    ----------
    q, qd : casadi.SX
        Joint angles and velocities (n, 1).
    mass : casadi.SX
        Inertia matrix M(q), eq. (A.11).
    potential : casadi.SX
        Potential energy V(q), eq. (A.14).

    Returns
    -------
    tuple of casadi.SX
        ``(C(q, qd) qd, N(q))`` with ``C qd = Mdot qd - 1/2 d/dq(qd^T M qd)`` and
        ``N = dV/dq``.

    """
    mqd = ca.mtimes(mass, qd)
    coriolis = ca.jtimes(mqd, q, qd) - 0.5 * ca.gradient(ca.dot(qd, mqd), q)
    return coriolis, ca.gradient(potential, q)


def cholesky_solve(a, b):
    """
    Solve ``a x = b`` for a small symmetric positive definite SX matrix ``a``.

    Parameters
    ----------
    a : casadi.SX
        (n, n) SPD matrix.
    b : casadi.SX
        (n, 1) right-hand side.

    Returns
    -------
    casadi.SX
        (n, 1) solution, through a ``L L^T`` factorisation written out symbolically.

    """
    n = a.shape[0]
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        diag = a[j, j]
        for k in range(j):
            diag = diag - low[j][k] ** 2
        low[j][j] = ca.sqrt(diag)
        for i in range(j + 1, n):
            off = a[i, j]
            for k in range(j):
                off = off - low[i][k] * low[j][k]
            low[i][j] = off / low[j][j]
    y = [None] * n
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc = acc - low[i][k] * y[k]
        y[i] = acc / low[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - low[k][i] * x[k]
        x[i] = acc / low[i][i]
    return ca.vertcat(*x)


def make_functions(q, qd, inverse_dynamics, hand):
    """
    Build the Functions of an arm: kinematics, M, N, C qd + N, inverse/forward dynamics.

    Parameters
    ----------
    q, qd : casadi.SX
        Symbolic joint angles and velocities (n, 1).
    inverse_dynamics : callable
        ``inverse_dynamics(q, qd, qdd, gravity_on) -> SX (n, 1)``: joint torques of
        eq. (A.17) (``gravity_on`` 1.0 or 0.0 switches the N(q) term).
    hand : casadi.SX
        Hand (end-effector) position e(q), eq. (A.5) or (B.1).

    Returns
    -------
    dict of casadi.Function
        ``fk(q)``, ``jac(q)``, ``hand_vel(q, qd)``, ``mass(q)``, ``gravity(q)``,
        ``bias(q, qd)``, ``id(q, qd, qdd)``, ``fd(q, qd, u)`` and ``xdot(x, u)``.

    """
    n = q.shape[0]
    qdd = ca.SX.sym('qdd', n)
    u = ca.SX.sym('u', n)
    zero = ca.SX.zeros(n, 1)
    eye = ca.DM.eye(n)
    # M(q) column j = torques for qdd = e_j at rest without gravity (Walker-Orin method 1)
    mass = ca.horzcat(*[inverse_dynamics(q, zero, eye[:, j], 0.0) for j in range(n)])
    mass = ca.cse(0.5 * (mass + mass.T))
    gravity = ca.cse(inverse_dynamics(q, zero, zero, 1.0))
    bias = ca.cse(inverse_dynamics(q, qd, zero, 1.0))
    tau = ca.cse(inverse_dynamics(q, qd, qdd, 1.0))
    acc = ca.cse(cholesky_solve(mass, u - bias))
    jac = ca.cse(ca.jacobian(hand, q))
    hand_vel = ca.cse(ca.mtimes(jac, qd))
    x_sym = ca.SX.sym('x', 2 * n)
    xdot = ca.cse(ca.substitute(ca.vertcat(qd, acc), ca.vertcat(q, qd), x_sym))
    return {
        'fk': ca.Function('fk', [q], [ca.cse(hand)], ['q'], ['e']),
        'jac': ca.Function('hand_jacobian', [q], [jac], ['q'], ['J']),
        'hand_vel': ca.Function('hand_vel', [q, qd], [hand_vel], ['q', 'qd'], ['v']),
        'mass': ca.Function('mass', [q], [mass], ['q'], ['M']),
        'gravity': ca.Function('gravity', [q], [gravity], ['q'], ['N']),
        'bias': ca.Function('bias', [q, qd], [bias], ['q', 'qd'], ['bias']),
        'id': ca.Function('id', [q, qd, qdd], [tau], ['q', 'qd', 'qdd'], ['u']),
        'fd': ca.Function('fd', [q, qd, u], [acc], ['q', 'qd', 'u'], ['qdd']),
        'xdot': ca.Function('xdot', [x_sym, u], [xdot], ['x', 'u'], ['xdot']),
    }
