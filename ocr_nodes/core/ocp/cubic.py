"""
Forward optimal control of the arm models (thesis ch. 2).

The free-final-time problem of eq. (2.1) is discretised on M equally spaced points
t_1 = 0 < ... < t_M = tf, Delta = tf/(M-1), with the cost of eq. (2.3)

    J = h_psi(x_M) + Delta/4 u_1^T u_1 + sum_{k=2}^{M-1} Delta/2 u_k^T u_k + Delta/4 u_M^T u_M

and h_psi of eq. (2.7) (reach) or (2.8) (punch), R = I. Two methods are offered.

``CubicOCP`` (the thesis's method, sec. 2.1.1): every joint angle is a cubic polynomial of
normalised time s = t/tf in [0, 1] that starts at the given state. It is written in endpoint
(Hermite) form, which is the same cubic family as q0 + qd0 tf s + b2 s^2 + b3 s^3:

    q(s) = q0 + v0 s + (3 D - 2 v0 - v1) s^2 + (-2 D + v0 + v1) s^3,
    D = q_f - q0,  v0 = qd0 tf,  v1 = qd_f tf,

so the decision vector is z = (q_f, qd_f, log tf) with 2 nq + 1 entries (the final state and
the log duration). States at the grid points follow analytically, the torques come from the
inverse dynamics u_k = M(q_k) qdd_k + C(q_k, qd_k) qd_k + N(q_k) (eq. (A.17)/(B.3)), so the
continuous dynamics (2.2) hold exactly. As in sec. 2.1.1, loose bounds are imposed on the
states: joint ranges and |qd| <= qd_bound, on z itself (final state, and tf_min <= tf <=
tf_max) and at the interior grid points (:class:`PathBounds`). The small problem is solved by
a damped projected Newton method with the exact Hessian (eigenvalue-modified,
Levenberg-type damping, Armijo acceptance; variables at a bound of the box are held), inside
an augmented-Lagrangian loop for the interior-point bounds that costs nothing while they are
inactive. A converged solution satisfies the KKT conditions of the bounded problem.
The endpoint form makes warm starts natural: after a time step dt the rest of a plan is the
cubic with the same final state and tf - dt (:meth:`CubicOCP.shift`), which is what the
receding-horizon solves of eq. (4.3) need.

The per-grid-point energy term (with its gradient and Hessian in z) is one small CasADi
function, mapped over the grid with a summing reduction and added to the terminal term; the
whole derivative graph, and the objective, are generated as C once per arm (``-O3``, cached
on disk under ``$OCR_CACHE_DIR`` or ``~/.cache/ocr_nodes``) and called on preallocated
arrays (:class:`BufferedFunction`): 9 and 1 us a call for the 3D arm at 6 Gauss points,
against 48 and 31 us through CasADi's converting call of the mapped, interpreted graph
(the exact solver's Newton iterations are mostly these calls). Without a C compiler the
same derivatives are evaluated by CasADi's virtual machine.

``TrapezoidalOCP``: the full transcription of eqs. (2.3)-(2.4), NLP variables
(x_1..x_M, u_1..u_M, tf), trapezoidal defects, solved by IPOPT. Without a tight bound on tf it
tends to slow, pendulum-like motions in which gravity does the work (tf at its upper bound,
small torques) -- solutions of the discretised problem that have little to do with reaching;
it is useful as a check of the cubic solutions (started from them) and for benchmarks.
"""
from dataclasses import dataclass, field
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import time

import casadi as ca
import numpy as np

from ocr_nodes.core.ocp.costs import cost_class, energy_term, trapezoid_weights

DEFAULT_TF_BOUNDS = (0.05, 4.0)
#: loose joint-angle bounds (rad) on the final posture, by number of joints: 3D arm
#: (thz, thy, thx, the) around the hanging posture (0, 0, pi/2, 0); planar arm (th1, th2)
#: around hanging (pi/2, 0). They exclude full turns and a hyperextended elbow.
DEFAULT_JOINT_BOUNDS = {
    4: ((-0.5 * np.pi, -np.pi, -0.5 * np.pi, 0.0), (0.5 * np.pi, 1.0, 0.5 * np.pi + 0.8, 2.6)),
    2: ((0.5 * np.pi - 1.0, 0.0), (1.5 * np.pi, 2.6)),
}
#: bound on the joint angular velocities (rad/s), by action. For reaching it is loose (the
#: fastest reaches of the w_p-w_v grid peak near 6 rad/s at the elbow). For punching it is
#: what limits the swinging countermovement at high w_v: the thesis reports a plateau of
#: 5.25-5.54 m/s for every w_p (Table 2.2), the signature of an active state bound whose
#: value it does not give; with |qd_i| <= 5 rad/s the planar arm's fastest forward hand
#: speed (straight arm, both joints at the bound) is 1.145 * 5 = 5.7 m/s for H = 1.65 m.
DEFAULT_QD_BOUND = {'reach': 20.0, 'punch': 5.0}
DEFAULT_TF_GUESS = 0.8
COMPILER_FLAGS = ('-O1', '-fPIC', '-shared')
#: flags of the compiled derivatives and batch maps (:func:`compile_fast`); -march=native
#: code is cached under a key that includes the CPU model
FAST_FLAGS = ('-O3', '-march=native', '-fPIC', '-shared')


# ---------------------------------------------------------------------------- solution
@dataclass(frozen=True)
class ForwardSolution:
    """
    An optimal (or failed) trajectory of the discretised problem (2.3).

    Attributes
    ----------
    t : numpy.ndarray
        (M,) grid times, s.
    q, qd, qdd, u : numpy.ndarray
        (M, nq) joint angles (rad), velocities (rad/s), accelerations (rad/s^2), torques (N m).
    hand : numpy.ndarray
        (M, 3) or (M, 2) hand positions e(q) (eq. (A.5) / (B.1)), m.
    tf : float
        Final time, s.
    cost : float
        Objective J of eq. (2.3) with h of eq. (2.7) or (2.8).
    cost_terms : dict
        Weighted terms {'position', 'velocity', 'energy'}; they add up to ``cost``.
    success : bool
        The solver met its first-order optimality tolerance (never True for an
        unconverged or non-finite result).
    message : str
        Solver status in words.
    solve_ms : float
        Wall-clock solve time, ms.
    z : numpy.ndarray
        Decision vector, usable as a warm start (cubic: (q_f, qd_f, log tf)).
    hand_velocity : numpy.ndarray
        (M, 3) or (M, 2) hand velocities, m/s.
    x0 : numpy.ndarray
        (2 nq,) start state.
    target : numpy.ndarray
        Target c, m.
    action : str
        'reach' or 'punch'.
    w_p, w_v : float
        Weights of eq. (2.7)/(2.8).
    iterations : int
        Solver iterations (of the best start).
    kkt_error : float
        Infinity norm of the projected gradient (cubic) or IPOPT's dual infeasibility.
    method : str
        'cubic' or 'trapezoidal'.
    starts : int
        Number of starts tried.

    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    u: np.ndarray
    hand: np.ndarray
    tf: float
    cost: float
    cost_terms: dict
    success: bool
    message: str
    solve_ms: float
    z: np.ndarray
    hand_velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    x0: np.ndarray = field(default_factory=lambda: np.zeros(0))
    target: np.ndarray = field(default_factory=lambda: np.zeros(0))
    action: str = 'reach'
    w_p: float = float('nan')
    w_v: float = float('nan')
    iterations: int = 0
    kkt_error: float = float('nan')
    method: str = 'cubic'
    starts: int = 1

    @property
    def scaled_position_error(self):
        """Return |e(tf) - c| / |e(0) - c|, the quantity of Fig. 2.2 and Table 2.1."""
        start = np.linalg.norm(self.hand[0] - self.target)
        return float(np.linalg.norm(self.hand[-1] - self.target) / max(start, 1e-12))

    @property
    def final_hand_speed(self):
        """Return the final hand speed |de/dt| at tf, m/s (Fig. 2.3)."""
        return float(np.linalg.norm(self.hand_velocity[-1]))

    @property
    def final_hand_velocity_x(self):
        """Return the final hand velocity along +x, m/s (Table 2.2)."""
        return float(self.hand_velocity[-1, 0])

    @property
    def peak_hand_speed(self):
        """Return the largest hand speed on the grid, m/s."""
        return float(np.max(np.linalg.norm(self.hand_velocity, axis=-1)))

    @property
    def path_length(self):
        """Return the length of the hand path (polyline through the grid points), m."""
        return float(np.sum(np.linalg.norm(np.diff(self.hand, axis=0), axis=-1)))

    def summary(self):
        """Return the scalar figures of the solution as a dict of plain floats."""
        return {
            'success': bool(self.success), 'message': self.message, 'tf': float(self.tf),
            'cost': float(self.cost), 'cost_terms': dict(self.cost_terms),
            'scaled_position_error': self.scaled_position_error,
            'final_hand_speed': self.final_hand_speed,
            'final_hand_velocity_x': self.final_hand_velocity_x,
            'peak_hand_speed': self.peak_hand_speed, 'solve_ms': float(self.solve_ms),
            'iterations': int(self.iterations), 'kkt_error': float(self.kkt_error),
        }


# ---------------------------------------------------------------------------- helpers
def cubic_coefficients(x0, z, nq):
    """
    Power-basis coefficients of the endpoint-form cubic, q(s) = q0 + v0 s + b2 s^2 + b3 s^3.

    Parameters
    ----------
    x0 : array_like
        (..., 2 nq) start state(s) (q0, qd0).
    z : array_like
        (..., 2 nq + 1) decision vector(s) (q_f, qd_f, log tf).
    nq : int
        Number of joints.

    Returns
    -------
    tuple of numpy.ndarray
        q0, v0 = qd0 tf, b2 = 3 D - 2 v0 - v1, b3 = -2 D + v0 + v1 (each (..., nq)),
        with D = q_f - q0 and v1 = qd_f tf, and tf (...,).

    """
    x0 = np.asarray(x0, dtype=float)
    z = np.asarray(z, dtype=float)
    tf = np.exp(z[..., -1])
    q0, qd0 = x0[..., :nq], x0[..., nq:2 * nq]
    v0 = qd0 * tf[..., None]
    v1 = z[..., nq:2 * nq] * tf[..., None]
    d = z[..., :nq] - q0
    return q0, v0, 3.0 * d - 2.0 * v0 - v1, -2.0 * d + v0 + v1, tf


def _evaluate_cubic(q0, v0, b2, b3, tf, s):
    """q, qd, qdd of power-basis coefficients at normalised times s (broadcast)."""
    tf = tf[..., None]
    q = q0 + s * (v0 + s * (b2 + s * b3))
    qd = (v0 + s * (2.0 * b2 + 3.0 * s * b3)) / tf
    qdd = (2.0 * b2 + 6.0 * s * b3) / tf ** 2
    return q, qd, qdd


def cubic_states(x0, z, s, nq):
    """
    Evaluate the endpoint-form cubic of one decision vector on a grid of normalised times.

    Parameters
    ----------
    x0 : array_like
        (2 nq,) start state (q0, qd0).
    z : array_like
        (2 nq + 1,) decision vector (q_f, qd_f, log tf).
    s : array_like
        (K,) normalised times t/tf in [0, 1].
    nq : int
        Number of joints.

    Returns
    -------
    tuple
        q, qd, qdd (K, nq) and tf (float).

    """
    q0, v0, b2, b3, tf = cubic_coefficients(x0, z, nq)
    s = np.asarray(s, dtype=float)[:, None]
    q, qd, qdd = _evaluate_cubic(q0, v0, b2, b3, np.asarray(tf), s)
    return q, qd, qdd, float(tf)


def _cubic_sym(x0, z, s, nq):
    """Symbolic (SX) version of :func:`cubic_states` for one scalar s."""
    tf = ca.exp(z[2 * nq])
    q0, qd0 = x0[:nq], x0[nq:2 * nq]
    v0 = qd0 * tf
    v1 = z[nq:2 * nq] * tf
    d = z[:nq] - q0
    b2 = 3.0 * d - 2.0 * v0 - v1
    b3 = -2.0 * d + v0 + v1
    q = q0 + s * (v0 + s * (b2 + s * b3))
    qd = (v0 + s * (2.0 * b2 + 3.0 * s * b3)) / tf
    qdd = (2.0 * b2 + 6.0 * s * b3) / tf ** 2
    return q, qd, qdd, tf


def cache_dir():
    """Directory of compiled CasADi code: ``$OCR_CACHE_DIR`` or ``~/.cache/ocr_nodes``."""
    path = os.environ.get('OCR_CACHE_DIR')
    if not path:
        base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'),
                                                                '.cache')
        path = os.path.join(base, 'ocr_nodes')
    return path


def compile_function(fun, directory=None, compiler=None, flags=None, key_extra=''):
    """
    Compile a CasADi Function to a shared library (cached by source hash) and load it.

    Parameters
    ----------
    fun : casadi.Function
        Function to generate C code for.
    directory : str, optional
        Cache directory (default :func:`cache_dir`).
    compiler : str, optional
        C compiler executable (default ``$CC`` or ``gcc``/``cc`` found on PATH).
    flags : tuple of str, optional
        Compiler flags (default ``COMPILER_FLAGS``).
    key_extra : str, optional
        Extra text for the cache key (e.g. the CPU model for ``-march=native`` builds).

    Returns
    -------
    casadi.Function or None
        The compiled function (``casadi.external``), or None when no compiler is available
        or compilation failed (the caller keeps the interpreted function).

    """
    gen = ca.CodeGenerator(fun.name() + '.c', {'with_header': False})
    gen.add(fun)
    library = compile_source(fun.name(), gen.dump(), compiler, flags, key_extra, directory)
    if library is None:
        return None
    try:
        return ca.external(fun.name(), library)
    except RuntimeError:
        return None


def compile_source(name, source, compiler=None, flags=None, key_extra='', directory=None):
    """
    Compile C source to a shared library, cached by a hash of source, compiler and flags.

    Parameters
    ----------
    name : str
        Stem of the library's file name.
    source : str
        C source.
    compiler : str, optional
        C compiler executable (default ``$CC`` or ``gcc``/``cc`` found on PATH).
    flags : tuple of str, optional
        Compiler flags (default ``COMPILER_FLAGS``).
    key_extra : str, optional
        Extra text for the cache key (e.g. the CPU model for ``-march=native`` builds).
    directory : str, optional
        Cache directory (default :func:`cache_dir`).

    Returns
    -------
    str or None
        Path of the library, or None when no compiler is available or compilation failed.

    """
    compiler = compiler or os.environ.get('CC') or shutil.which('gcc') or shutil.which('cc')
    if not compiler:
        return None
    flags = COMPILER_FLAGS if flags is None else tuple(flags)
    parts = [source, ca.__version__, compiler, *([key_extra] if key_extra else []), *flags]
    key = hashlib.sha1('\n'.join(parts).encode()).hexdigest()[:20]
    directory = directory or cache_dir()
    library = os.path.join(directory, f'{name}_{key}.so')
    try:
        if not os.path.exists(library):
            os.makedirs(directory, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=directory) as tmp:
                src = os.path.join(tmp, name + '.c')
                with open(src, 'w') as handle:
                    handle.write(source)
                out = os.path.join(tmp, name + '.so')
                subprocess.run([compiler, *flags, src, '-o', out, '-lm'], check=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=300)
                os.replace(out, library)
    except (OSError, subprocess.SubprocessError):
        return None
    return library


def _cpu_model():
    try:
        with open('/proc/cpuinfo') as handle:
            for line in handle:
                if line.startswith('model name') or line.startswith('flags'):
                    return line.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def compile_fast(fun, directory=None, flags=FAST_FLAGS):
    """
    Compile a CasADi Function to C with optimisation flags (cached by source hash) and load it.

    :func:`compile_function` with ``flags`` and the CPU model in the cache key
    (``-march=native`` code must not be reused on another processor).

    Parameters
    ----------
    fun : casadi.Function
        Function to generate code for.
    directory : str, optional
        Cache directory (default :func:`cache_dir`).
    flags : tuple of str
        Compiler flags.

    Returns
    -------
    casadi.Function or None
        The compiled function, or None without a working C compiler.

    """
    return compile_function(fun, directory=directory, flags=flags, key_extra=_cpu_model())


def compile_fast_source(name, source, directory=None):
    """
    Compile C source as :func:`compile_fast` compiles a Function (flags, CPU-model key).

    Parameters
    ----------
    name : str
        Stem of the library's file name.
    source : str
        C source.
    directory : str, optional
        Cache directory (default :func:`cache_dir`).

    Returns
    -------
    str or None
        Path of the library, or None without a working C compiler.

    """
    return compile_source(name, source, flags=FAST_FLAGS, key_extra=_cpu_model(),
                          directory=directory)


class BufferedFunction:
    """
    Numeric calls of a CasADi Function on preallocated arrays (``Function.buffer``).

    CasADi's converting call (numpy -> DM -> numpy) costs ~30 us for the few numbers of one
    cubic problem, more than the compiled derivatives themselves; here the inputs are copied
    into arrays the function reads in place. One set of arrays per thread (the estimator
    node's executor runs service callbacks on several). All inputs and outputs must be dense.

    Parameters
    ----------
    fun : casadi.Function
        The function (compiled, or any other).

    """

    def __init__(self, fun):
        for i in range(fun.n_in()):
            if fun.nnz_in(i) != fun.numel_in(i):
                raise ValueError('input %d of %s is sparse' % (i, fun.name()))
        for i in range(fun.n_out()):
            if fun.nnz_out(i) != fun.numel_out(i):
                raise ValueError('output %d of %s is sparse' % (i, fun.name()))
        self.fun = fun
        self._local = threading.local()

    def _arrays(self):
        arrays = getattr(self._local, 'arrays', None)
        if arrays is None:
            fun = self.fun
            ins = [np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())]
            outs = [np.zeros(fun.nnz_out(i)) for i in range(fun.n_out())]
            buf, trigger = fun.buffer()
            for i, a in enumerate(ins):
                buf.set_arg(i, memoryview(a))
            for i, a in enumerate(outs):
                buf.set_res(i, memoryview(a))
            arrays = self._local.arrays = (ins, outs, trigger, buf)
        return arrays

    def __call__(self, *args):
        """
        Evaluate on flat (column-major) copies of ``args``.

        Parameters
        ----------
        *args : array_like
            One per input, with its number of entries.

        Returns
        -------
        list of numpy.ndarray
            The flat outputs (column-major), overwritten by this thread's next call.

        """
        ins, outs, trigger, _ = self._arrays()
        for a, x in zip(ins, args):
            a[:] = np.ravel(x, order='F')
        trigger()
        return outs


def buffered(fun):
    """Return :class:`BufferedFunction` of ``fun``, or None if this CasADi has no buffers."""
    return BufferedFunction(fun) if hasattr(ca.Function, 'buffer') else None


def _as_rows(a, n, width, name):
    """Broadcast an argument to (n, width) rows."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        if a.shape[0] != width:
            raise ValueError(f'{name} must have {width} entries, got {a.shape[0]}')
        return np.broadcast_to(a, (n, width))
    if a.shape != (n, width):
        raise ValueError(f'{name} must have shape ({n}, {width}), got {a.shape}')
    return a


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

    """

    def __init__(self, s_interior, nq):
        s = np.asarray(s_interior, dtype=float)[:, None]
        self.nq = int(nq)
        self.h1 = 3.0 * s ** 2 - 2.0 * s ** 3
        self.h2 = s - 2.0 * s ** 2 + s ** 3
        self.h3 = s ** 3 - s ** 2
        self.dh1 = 6.0 * s - 6.0 * s ** 2
        self.dh2 = 1.0 - 4.0 * s + 3.0 * s ** 2
        self.dh3 = 3.0 * s ** 2 - 2.0 * s

    def states(self, z, x0):
        """Interior-point joint angles and velocities (K, nq) of a decision vector."""
        nq = self.nq
        tf = np.exp(z[-1])
        q0, qd0 = x0[:nq], x0[nq:2 * nq]
        d = z[:nq] - q0
        qdf = z[nq:2 * nq]
        q = q0 + self.h1 * d + tf * (qd0 * self.h2 + qdf * self.h3)
        qd = self.dh1 * d / tf + qd0 * self.dh2 + qdf * self.dh3
        return q, qd

    def constraints(self, z, x0, lo, hi, vmax):
        """Constraint values (4, K, nq): q - lo, hi - q, vmax - qd, vmax + qd (>= 0)."""
        q, qd = self.states(z, x0)
        return np.stack([q - lo, hi - q, vmax - qd, vmax + qd])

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
        tf = np.exp(z[:, -1])[:, None, None]
        q0, qd0 = x0[:, None, :nq], x0[:, None, nq:2 * nq]
        d, qdf = z[:, None, :nq] - q0, z[:, None, nq:2 * nq]
        q = q0 + self.h1 * d + tf * (qd0 * self.h2 + qdf * self.h3)
        qd = self.dh1 * d / tf + qd0 * self.dh2 + qdf * self.dh3
        lo, hi, vmax = lo[:, None, :], hi[:, None, :], vmax[:, None, :]
        return np.stack([q - lo, hi - q, vmax - qd, vmax + qd], axis=1)

    def constraints_sx(self, z, x0, lo, hi, vmax):
        """Return :meth:`constraints` in CasADi SX: one column, the (4, K, nq) in C order."""
        nq = self.nq
        tf = ca.exp(z[-1])
        q0, qd0, d, qdf = x0[:nq], x0[nq:2 * nq], z[:nq] - x0[:nq], z[nq:2 * nq]
        rows = [[], [], [], []]
        for i in range(self.h1.shape[0]):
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
            nq, k = self.nq, self.h1.shape[0]
            if k <= self.COMPILED_MAX_POINTS:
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
                out = ca.vertcat(value, ca.densify(ca.gradient(value, z)),
                                 ca.vec(ca.densify(ca.hessian(value, z)[0])))
                fun = compile_function(ca.Function('ocr_path_phr_%d_%d' % (k, nq), [col],
                                                   [out]))
                if fun is not None:
                    self._aug_call = buffered(fun)
        return self._aug_call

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
        if call is None:
            return self.augmentation_numpy(z, x0, bounds, lam, rho, derivatives)
        nq = self.nq
        nz = 2 * nq + 1
        res = call(np.concatenate([z, x0, np.ravel(lam), [rho], *bounds]))[0]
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
        c = self.constraints(z, x0, *bounds)
        r = np.maximum(0.0, lam - rho * c)
        value = float(np.sum(r ** 2 - lam ** 2) / (2.0 * rho))
        if not derivatives:
            return value
        nq = self.nq
        nz = 2 * nq + 1
        grad = np.zeros(nz)
        hess = np.zeros((nz, nz))
        if not np.any(r > 0.0):
            return value, grad, hess
        tf = np.exp(z[-1])
        q0, qd0 = x0[:nq], x0[nq:2 * nq]
        d = z[:nq] - q0
        qdf = z[nq:2 * nq]
        # d psi / d q and d psi / d qd per point and joint, and the Gauss-Newton weights
        gq = r[1] - r[0]
        gv = r[2] - r[3]
        wq = rho * ((r[0] > 0.0).astype(float) + (r[1] > 0.0))
        wv = rho * ((r[2] > 0.0).astype(float) + (r[3] > 0.0))
        # gradients of q_j and qd_j with respect to (q_f,j, qd_f,j, log tf), (K, nq, 3)
        dq = np.stack(np.broadcast_arrays(self.h1, tf * self.h3,
                                          tf * (qd0 * self.h2 + qdf * self.h3)), axis=-1)
        dv = np.stack(np.broadcast_arrays(self.dh1 / tf, self.dh3, -self.dh1 * d / tf), axis=-1)
        g3 = np.einsum('kj,kja->ja', gq, dq) + np.einsum('kj,kja->ja', gv, dv)
        h3 = (np.einsum('kj,kja,kjb->jab', wq, dq, dq)
              + np.einsum('kj,kja,kjb->jab', wv, dv, dv))
        # second derivatives of q_j: (qd_f, tau) = tf h3, (tau, tau) = dq[..., 2];
        # of qd_j: (q_f, tau) = -dh1 / tf, (tau, tau) = dh1 D / tf
        cross_q = np.einsum('kj,kj->j', gq, np.broadcast_to(tf * self.h3, gq.shape))
        tt_q = np.einsum('kj,kj->j', gq, dq[..., 2])
        cross_v = np.einsum('kj,kj->j', gv, np.broadcast_to(-self.dh1 / tf, gv.shape))
        tt_v = np.einsum('kj,kj->j', gv, self.dh1 * d / tf)
        h3[:, 1, 2] += cross_q
        h3[:, 2, 1] += cross_q
        h3[:, 0, 2] += cross_v
        h3[:, 2, 0] += cross_v
        h3[:, 2, 2] += tt_q + tt_v
        for j in range(nq):
            idx = (j, nq + j, 2 * nq)
            grad[list(idx)] += g3[j]
            hess[np.ix_(idx, idx)] += h3[j]
        return value, grad, hess


# ---------------------------------------------------------------------------- cubic OCP
class CubicOCP:
    """
    Forward optimal control with cubic joint-angle trajectories (sec. 2.1.1).

    Built once per arm, action and grid size; start state, target and weights are
    parameters of the compiled functions, so :meth:`solve` only evaluates them.

    Parameters
    ----------
    arm : Arm3D or Arm2D
        Arm model (uses ``nq``, ``f_fk``, ``f_hand_vel``, ``f_id`` and the numpy ``fk``,
        ``hand_velocity``).
    action : str
        'reach' (eq. (2.7)) or 'punch' (eq. (2.8)).
    M : int
        Number of grid points of eq. (2.3) (101 in the thesis).
    quadrature : str
        'trapezoid' (the thesis's rule on M uniform points, default) or 'gauss': the
        energy integral of eq. (2.3) by M-point Gauss-Legendre quadrature (exact for
        polynomials of degree 2M - 1; for the smooth torques of a cubic path, 6 points are
        closer to the 101-point trapezoid than 11 trapezoid points), the path bounds at
        the same M interior nodes.
    tf_bounds : tuple of float
        Bounds (tf_min, tf_max) on the final time, s.
    joint_bounds : tuple of array_like, optional
        (lower, upper) bounds on the final joint angles q_f, rad (default
        ``DEFAULT_JOINT_BOUNDS[nq]``); None entries mean unbounded.
    qd_bound : float, optional
        Bound on the joint angular velocities |qd| at the grid points (final state included),
        rad/s (default ``DEFAULT_QD_BOUND[action]``).
    use_compiler : str or bool
        'auto' (compile the per-point derivatives to C when a compiler is available),
        True (same, but raise when compilation fails) or False (CasADi virtual machine).
    max_iter : int
        Newton iterations per start.
    gtol : float
        Convergence tolerance on the projected gradient, relative to max(1, |J|).

    Attributes
    ----------
    nz : int
        Length of the decision vector z = (q_f, qd_f, log tf), 2 nq + 1.
    compiled : bool
        Whether the compiled derivatives and objective are in use.

    """

    def __init__(self, arm, action='reach', M=101, tf_bounds=DEFAULT_TF_BOUNDS,
                 joint_bounds=None, qd_bound=None, use_compiler='auto',
                 max_iter=100, gtol=1e-8, quadrature='trapezoid'):
        if M < 3:
            raise ValueError('M must be at least 3')
        if quadrature not in ('trapezoid', 'gauss'):
            raise ValueError("quadrature must be 'trapezoid' or 'gauss', not %r" % (quadrature,))
        self.quadrature = quadrature
        if not 0.0 < tf_bounds[0] < tf_bounds[1]:
            raise ValueError('tf bounds must satisfy 0 < tf_min < tf_max')
        self.arm = arm
        self.action = action
        self.cost_cls = cost_class(action)
        self.M = int(M)
        self.nq = int(arm.nq)
        self.nz = 2 * self.nq + 1
        self.tf_bounds = (float(tf_bounds[0]), float(tf_bounds[1]))
        if joint_bounds is None:
            joint_bounds = DEFAULT_JOINT_BOUNDS.get(self.nq, (None, None))
        q_lo = np.full(self.nq, -np.inf) if joint_bounds[0] is None else np.asarray(
            joint_bounds[0], dtype=float)
        q_hi = np.full(self.nq, np.inf) if joint_bounds[1] is None else np.asarray(
            joint_bounds[1], dtype=float)
        if q_lo.shape != (self.nq,) or q_hi.shape != (self.nq,) or np.any(q_lo >= q_hi):
            raise ValueError('joint bounds must be two increasing vectors of length nq')
        self.qd_bound = float(DEFAULT_QD_BOUND[action] if qd_bound is None else qd_bound)
        #: box on z = (q_f, qd_f, log tf)
        self.z_lower = np.concatenate([q_lo, np.full(self.nq, -self.qd_bound),
                                       [np.log(self.tf_bounds[0])]])
        self.z_upper = np.concatenate([q_hi, np.full(self.nq, self.qd_bound),
                                       [np.log(self.tf_bounds[1])]])
        self.max_iter = int(max_iter)
        self.gtol = float(gtol)
        #: augmented-Lagrangian outer iterations, constraint tolerance (rad, rad/s) and
        #: penalty parameter (initial, relative to max(1, |J|), and largest)
        self.max_outer = 12
        self.ctol = 1e-5
        self.rho0 = 100.0
        self.rho_max = 1e9
        #: projected-gradient level accepted when rounding stops any further decrease
        self.gtol_floor = 1e-5
        if quadrature == 'gauss':
            nodes, weights = np.polynomial.legendre.leggauss(self.M)
            self.s_grid = 0.5 * (nodes + 1.0)
            # the same normalisation as the trapezoid's (eq. (2.3): 1/2 int |u|^2 dt)
            self._energy_w = 0.25 * weights
            self.path = PathBounds(self.s_grid, self.nq)
        else:
            self.s_grid = np.linspace(0.0, 1.0, self.M)
            self._energy_w = trapezoid_weights(self.M) / (2.0 * (self.M - 1))
            self.path = PathBounds(self.s_grid[1:-1], self.nq)
        self.nc = int(arm.f_fk.size1_out(0))
        self.n_params = 2 * self.nq + self.nc + 2
        self.compiled = False
        self._build(use_compiler)

    # ------------------------------------------------------------------ construction
    def _build(self, compile_mode):
        nq, nz = self.nq, self.nz
        z = ca.SX.sym('z', nz)
        p = ca.SX.sym('p', self.n_params)
        x0 = p[:2 * nq]
        target = p[2 * nq:2 * nq + self.nc]
        w_p, w_v = p[2 * nq + self.nc], p[2 * nq + self.nc + 1]
        # terminal cost h(x_M): x_M = (q_f, qd_f) = z[:2 nq]
        phi = self.cost_cls.features(self.arm, z[:2 * nq], target)
        h = w_p * phi[0] + w_v * phi[1]
        # energy of eq. (2.3), written per grid point: w_k tf |u_k|^2, w_k = c_k / (2 (M-1))
        s = ca.SX.sym('s')
        wk = ca.SX.sym('wk')
        q, qd, qdd, tf = _cubic_sym(x0, z, s, nq)
        e_k = wk * tf * ca.sumsqr(self.arm.f_id(q, qd, qdd))
        point = ca.Function('ocr_cubic_point', [z, x0, s, wk],
                            [e_k, ca.gradient(e_k, z), ca.densify(ca.hessian(e_k, z)[0])])
        # the whole objective as one SX graph (objective-only evaluations, VM fallback)
        energy = 0
        for k in range(self.M):
            energy += point(z, x0, float(self.s_grid[k]), float(self._energy_w[k]))[0]
        objective = energy + h
        self.f_objective = ca.Function('cubic_objective', [z, p], [objective], ['z', 'p'], ['J'])
        self.f_terms = ca.Function('cubic_terms', [z, p], [w_p * phi[0], w_v * phi[1], energy],
                                   ['z', 'p'], ['position', 'velocity', 'energy'])
        terminal = ca.Function('cubic_terminal', [z, p],
                               [h, ca.gradient(h, z), ca.densify(ca.hessian(h, z)[0])])
        # derivatives: the per-point function mapped over the grid (a loop in the generated
        # C, so its size does not grow with M) plus the terminal term
        mapped = point.map('ocr_cubic_points', 'serial', self.M, [0, 1], [0, 1, 2])
        zm = ca.MX.sym('z', nz)
        pm = ca.MX.sym('p', self.n_params)
        e_sum, g_sum, h_sum = mapped(zm, pm[:2 * nq], ca.DM(self.s_grid).T,
                                     ca.DM(self._energy_w).T)
        ht, gt, hht = terminal(zm, pm)
        #: (J, g, H) of (z, p) as a graph of SX functions, for mapped and compiled copies
        self.derivatives_graph = ca.Function('ocr_cubic_derivatives', [zm, pm],
                                             [e_sum + ht, g_sum + gt, h_sum + hht])
        # the objective alone the same way (its C stays small for M = 101 too)
        point_value = ca.Function('ocr_cubic_point_value', [z, x0, s, wk], [e_k])
        e_val = point_value.map('ocr_cubic_point_values', 'serial', self.M, [0, 1], [0])(
            zm, pm[:2 * nq], ca.DM(self.s_grid).T, ca.DM(self._energy_w).T)
        value_graph = ca.Function('ocr_cubic_objective', [zm, pm],
                                  [e_val + ca.Function('h', [z, p], [h])(zm, pm)])
        self.f_derivatives = self.derivatives_graph
        self._objective_call = self._derivatives_call = None
        if compile_mode:
            derivatives = compile_fast(self.derivatives_graph)
            value = compile_fast(value_graph)
            if (derivatives is None or value is None) and compile_mode is True:
                raise RuntimeError('could not compile the derivatives (no C compiler?)')
            if derivatives is not None and value is not None:
                self.compiled = True
                self.f_derivatives = derivatives
                self._derivatives_call = buffered(derivatives)
                self._objective_call = buffered(value)
                # the path term too, now rather than in the first constrained solve (a
                # timed loop, e.g. the inverse fit's budget, must not pay for a compile)
                self.path._compiled_augmentation()
        qs = ca.SX.sym('q', nq)
        self._f_fk_jac = ca.Function('fk_jac', [qs], [self.arm.f_fk(qs),
                                                      ca.jacobian(self.arm.f_fk(qs), qs)])

    # ------------------------------------------------------------------ parameters
    def params_vector(self, x0, target, w_p, w_v):
        """
        Stack the parameters of the compiled functions.

        Parameters
        ----------
        x0 : array_like
            (2 nq,) start state.
        target : array_like
            Target hand position c, m.
        w_p, w_v : float
            Weights of eq. (2.7)/(2.8).

        Returns
        -------
        numpy.ndarray
            (2 nq + nc + 2,) vector p = (x0, c, w_p, w_v).

        """
        x0 = np.asarray(x0, dtype=float).ravel()
        target = np.asarray(target, dtype=float).ravel()
        if x0.shape[0] != 2 * self.nq:
            raise ValueError(f'x0 must have {2 * self.nq} entries, got {x0.shape[0]}')
        if target.shape[0] != self.nc:
            raise ValueError(f'target must have {self.nc} entries, got {target.shape[0]}')
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(target))):
            raise ValueError('start state and target must be finite')
        if not (np.isfinite(w_p) and np.isfinite(w_v)) or w_p < 0 or w_v < 0:
            raise ValueError('weights must be finite and non-negative')
        return np.concatenate([x0, target, [float(w_p), float(w_v)]])

    # ------------------------------------------------------------------ evaluation
    def objective(self, z, x0, target, w_p, w_v):
        """Objective J(z) of eq. (2.3) for a decision vector (float)."""
        return self._objective(np.asarray(z, dtype=float),
                               self.params_vector(x0, target, w_p, w_v))

    def derivatives(self, z, x0, target, w_p, w_v):
        """
        Objective, gradient and Hessian with respect to z.

        Returns
        -------
        tuple
            (J float, g (nz,), H (nz, nz)).

        """
        return self._derivatives(np.asarray(z, dtype=float),
                                 self.params_vector(x0, target, w_p, w_v))

    def _derivatives(self, z, p):
        if self._derivatives_call is not None:
            j, g, h = self._derivatives_call(z, p)
            return float(j[0]), g.copy(), h.reshape(self.nz, self.nz).T.copy()
        j, g, h = self.f_derivatives(z, p)
        return float(j), np.asarray(g).ravel(), np.asarray(h)

    def _objective(self, z, p):
        if self._objective_call is not None:
            return float(self._objective_call(z, p)[0][0])
        return float(self.f_objective(z, p))

    def derivatives_rows(self, z, p):
        """
        Objectives, gradients and Hessians of many problems, one compiled call each.

        Parameters
        ----------
        z : numpy.ndarray, shape (N, nz)
            Decision vectors.
        p : numpy.ndarray, shape (N, n_params)
            Parameter rows (:meth:`params_vector`).

        Returns
        -------
        (numpy.ndarray, numpy.ndarray, numpy.ndarray)
            J (N,), g (N, nz), H (N, nz, nz).

        """
        n = z.shape[0]
        j, g, h = np.empty(n), np.empty((n, self.nz)), np.empty((n, self.nz, self.nz))
        for i in range(n):
            j[i], g[i], h[i] = self._derivatives(z[i], p[i])
        return j, g, h

    def objective_rows(self, z, p):
        """
        Objectives of many problems (see :meth:`derivatives_rows`).

        Parameters
        ----------
        z : numpy.ndarray, shape (N, nz)
            Decision vectors.
        p : numpy.ndarray, shape (N, n_params)
            Parameter rows.

        Returns
        -------
        numpy.ndarray, shape (N,)

        """
        return np.array([self._objective(z[i], p[i]) for i in range(z.shape[0])], dtype=float)

    def kkt_error(self, z, x0, target, w_p, w_v):
        """
        First-order optimality measure of the box-constrained problem.

        The infinity norm of the projected gradient: components of the gradient of J that
        push a variable sitting at a bound of the box on z further out are dropped (their
        negatives are the bound multipliers). Path-bound multipliers are not included: where
        interior-point bounds are active, ``ForwardSolution.kkt_error`` (the projected
        gradient of the Lagrangian) is the measure.
        """
        z = np.asarray(z, dtype=float)
        _, g, _ = self.derivatives(z, x0, target, w_p, w_v)
        return float(np.max(np.abs(self._project(z, g))))

    def _project(self, z, g):
        """Projected gradient: zero where z sits at a bound and g points out of the box."""
        tol = 1e-12 * np.maximum(1.0, np.abs(z))
        at_lo = (z <= self.z_lower + tol) & (g > 0.0)
        at_hi = (z >= self.z_upper - tol) & (g < 0.0)
        return np.where(at_lo | at_hi, 0.0, g)

    def clip(self, z):
        """Project decision vector(s) onto the box of bounds."""
        return np.clip(z, self.z_lower, self.z_upper)

    # ------------------------------------------------------------------ initial guesses
    def inverse_kinematics(self, target, q_near):
        """
        Closed-form joint angles that put the hand at a target (elbow flexed).

        3D arm: the elbow angle follows from |c|^2 = L1^2 + L2^2 + 2 L1 L2 cos(the)
        (the in [0, pi), the target pulled inside the reachable shell); the elbow is put
        at the lowest point of its circle (the swivel nearest the hanging arm's plane),
        R1 = Rz Ry Rx is fixed by the upper-arm direction -R1 e_y and the elbow axis
        R1 e_z (eq. (A.4)), and its z-y-x Euler angles are taken on the branch, and
        2 pi shift, nearest ``q_near``. Planar arm: th2 in [0, pi) from the same cosine
        rule and th1 from eq. (B.1).

        Parameters
        ----------
        target : array_like
            Hand position, m.
        q_near : array_like
            (nq,) configuration the answer should be near (angles are unwrapped to it).

        Returns
        -------
        numpy.ndarray
            (nq,) configuration, clipped to the joint bounds.

        """
        par = self.arm.params
        l1, l2 = float(par.L1), float(par.L2)
        target = np.asarray(target, dtype=float)
        q_near = np.asarray(q_near, dtype=float)
        dist = float(np.linalg.norm(target))
        direction = target / dist if dist > 1e-9 else -np.eye(self.nc)[-1]
        dist = min(max(dist, abs(l1 - l2) + 1e-3), (l1 + l2) * (1.0 - 1e-4))
        cos_e = np.clip((dist ** 2 - l1 ** 2 - l2 ** 2) / (2.0 * l1 * l2), -1.0, 1.0)
        the = float(np.arccos(cos_e))
        if self.nq == 2:
            th1 = np.arctan2(-direction[1], -direction[0]) - np.arctan2(
                l2 * np.sin(the), l1 + l2 * np.cos(the))
            q = np.array([th1, the])
        else:
            hand = dist * direction
            along = (l1 ** 2 - l2 ** 2 + dist ** 2) / (2.0 * dist)
            radius = np.sqrt(max(l1 ** 2 - along ** 2, 0.0))
            down = np.array([0.0, 0.0, -1.0]) + direction[2] * direction
            if np.linalg.norm(down) < 1e-9:
                down = np.array([1.0, 0.0, 0.0]) - direction[0] * direction
            down = down / np.linalg.norm(down)
            elbow = along * direction + radius * down
            n_u = elbow / np.linalg.norm(elbow)
            n_f = (hand - elbow) / np.linalg.norm(hand - elbow)
            axis = np.cross(n_u, n_f)
            if np.linalg.norm(axis) < 1e-9:
                axis = np.cross(n_u, [1.0, 0.0, 0.0])
            axis = axis / np.linalg.norm(axis)
            rot = np.stack([np.cross(-n_u, axis), -n_u, axis], axis=1)
            thy = np.arcsin(np.clip(-rot[2, 0], -1.0, 1.0))
            thz = np.arctan2(rot[1, 0], rot[0, 0])
            thx = np.arctan2(rot[2, 1], rot[2, 2])
            branches = [np.array([thz, thy, thx, the]),
                        np.array([thz + np.pi, np.pi - thy, thx + np.pi, the])]
            best = None
            for cand in branches:
                cand = cand.copy()
                cand[:3] = q_near[:3] + np.mod(cand[:3] - q_near[:3] + np.pi, 2 * np.pi) - np.pi
                dist_q = np.linalg.norm(cand - q_near)
                if best is None or dist_q < best[0]:
                    best = (dist_q, cand)
            q = best[1]
        q[:-1] = q_near[:-1] + np.mod(q[:-1] - q_near[:-1] + np.pi, 2 * np.pi) - np.pi
        return np.clip(q, self.z_lower[:self.nq], self.z_upper[:self.nq])

    def initial_guesses(self, x0, target):
        """
        Return the starting decision vectors of the multi-start solve.

        Final postures a fraction (1, 0.6, 0.25) of the way to an inverse-kinematics
        posture at the target, at rest, with durations 0.8 s and 0.5 s; for punching also
        final postures at the target with forward hand velocities of 1.5 and 5 m/s, and
        swings: the arm hanging at the end with the fastest forward hand velocity the
        velocity bound allows, in 0.3 s and in 0.8 s (the cubic then swings the arm back
        first: a countermovement).

        Parameters
        ----------
        x0 : array_like
            (2 nq,) start state.
        target : array_like
            Target c.

        Returns
        -------
        numpy.ndarray
            (n, nz) decision vectors.

        """
        x0 = np.asarray(x0, dtype=float)
        q0 = x0[:self.nq]
        q_goal = self.inverse_kinematics(target, q0)
        zeros = np.zeros(self.nq)
        guesses = []
        for frac, tf in ((1.0, DEFAULT_TF_GUESS), (0.6, DEFAULT_TF_GUESS), (1.0, 0.5),
                         (0.25, DEFAULT_TF_GUESS)):
            guesses.append(np.concatenate([q0 + frac * (q_goal - q0), zeros, [np.log(tf)]]))
        guesses = [self.clip(g) for g in guesses]
        if self.action == 'punch':
            _, jac = self._f_fk_jac(q_goal)
            jac = np.asarray(jac)
            for speed in (1.5, 5.0):
                v = np.zeros(self.nc)
                v[0] = speed
                qd_f = np.linalg.lstsq(jac, v, rcond=None)[0]
                guesses.append(self.clip(np.concatenate([q_goal, qd_f,
                                                         [np.log(DEFAULT_TF_GUESS)]])))
            reach = float(self.arm.params.L1 + self.arm.params.L2)
            below = np.zeros(self.nc)
            below[-1] = -0.98 * reach
            q_hang = self.inverse_kinematics(below, q0)
            _, jac = self._f_fk_jac(q_hang)
            v = np.zeros(self.nc)
            v[0] = 1.0
            qd_dir = np.linalg.lstsq(np.asarray(jac), v, rcond=None)[0]
            qd_f = 0.95 * self.qd_bound * qd_dir / max(np.max(np.abs(qd_dir)), 1e-9)
            for tf in (0.3, DEFAULT_TF_GUESS):
                guesses.append(self.clip(np.concatenate([q_hang, qd_f, [np.log(tf)]])))
        return np.array(guesses)

    def shift(self, z, dt):
        """
        Warm start for a solve started ``dt`` later on the same plan (receding horizon).

        The rest of the cubic of ``z`` after ``dt`` is the cubic with the same final state
        and duration tf - dt, i.e. the same z with log(tf - dt) (kept >= tf_min).

        Parameters
        ----------
        z : array_like
            (nz,) or (N, nz) decision vectors.
        dt : float
            Time advanced along the plan, s.

        Returns
        -------
        numpy.ndarray
            Shifted decision vectors, same shape.

        """
        z = np.array(z, dtype=float, copy=True)
        tf = np.exp(z[..., -1])
        z[..., -1] = np.log(np.maximum(tf - float(dt), self.tf_bounds[0]))
        return self.clip(z)

    # ------------------------------------------------------------------ Newton solver
    def _minimise_rows(self, z, p, max_iter, aug=None):
        """
        Projected damped Newton on J(z) (+ an augmentation term) over the box on z, per row.

        Variables at a bound whose gradient points outwards are held fixed (Bertsekas'
        projected Newton); the step on the free variables uses the exact Hessian with its
        eigenvalues replaced by their absolute values (floored), plus a Levenberg damping
        mu raised on rejected steps; trial points are projected onto the box and accepted
        by an Armijo test. Each row is its own problem and follows its own iteration; the
        rows are only evaluated together (numpy on the batch, one compiled call per row).

        Parameters
        ----------
        z : numpy.ndarray
            (N, nz) starting points (projected onto the box).
        p : numpy.ndarray
            (N, n_params) parameter rows (:meth:`params_vector`).
        max_iter : int
            Iteration limit.
        aug : callable, optional
            ``aug(rows, z, derivatives)`` -> values (n,) or (values, gradients (n, nz),
            Hessians (n, nz, nz)) for the problems ``rows`` (indices into the N) at the
            points ``z`` (n, nz), added to J (the path-bound term of :class:`PathBounds`).

        Returns
        -------
        tuple
            (z (N, nz), kkt (N,), iterations (N,), status (N,) of str); status
            'converged' when the projected gradient is below ``gtol * max(1, |J|)`` and
            the reduced Hessian has no negative curvature.

        """
        n, nz = z.shape[0], self.nz

        def evaluate(rows, zz):
            if rows.size == 0:
                return (np.zeros(0), np.zeros((0, nz)), np.zeros((0, nz, nz)),
                        np.zeros(0, dtype=bool))
            j, g, h = self.derivatives_rows(zz, p[rows])
            if aug is not None:
                ja, ga, ha = aug(rows, zz, True)
                j, g, h = j + ja, g + ga, h + ha
            finite = (np.isfinite(j) & np.all(np.isfinite(g), axis=1)
                      & np.all(np.isfinite(h), axis=(1, 2)))
            return j, g, h, finite

        def value(rows, zz):
            j = self.objective_rows(zz, p[rows])
            return j + aug(rows, zz, False) if aug is not None else j

        z = self.clip(np.array(z, dtype=float, copy=True))
        kkt = np.full(n, np.inf)
        iters = np.zeros(n, dtype=int)
        status = np.full(n, f'iteration limit ({max_iter}) reached', dtype=object)
        rows = np.arange(n)
        j, g, h, finite = evaluate(rows, z)
        status[~finite] = 'non-finite objective at the initial guess'
        active = rows[finite]
        j, g, h = j[finite], g[finite], h[finite]
        mu = np.zeros(active.size)
        for it in range(1, max_iter + 1):
            if active.size == 0:
                break
            za = z[active]
            gp = self._project(za, g)
            kkt[active] = np.max(np.abs(gp), axis=1)
            iters[active] = it - 1
            free = (gp != 0.0) | (g == 0.0)
            # the free block: fixed rows and columns zeroed (their eigenvalues are 0, which
            # changes neither the scale nor the negative-curvature test)
            mask = free.astype(float)
            hf = 0.5 * (h + np.swapaxes(h, 1, 2)) * mask[:, :, None] * mask[:, None, :]
            eig, vec = np.linalg.eigh(hf)
            scale = np.maximum(np.max(np.abs(eig), axis=1), 1e-12)
            small = kkt[active] <= self.gtol * np.maximum(1.0, np.abs(j))
            saddle = small & (eig[:, 0] < -1e-6 * scale)
            stop = ~np.any(free, axis=1) | small
            status[active[stop]] = 'converged'
            status[active[saddle]] = 'saddle point (negative curvature)'
            go = ~stop
            active, za, j, g, h, gp, free = (active[go], za[go], j[go], g[go], h[go], gp[go],
                                             free[go])
            eig, vec, scale, mu = eig[go], vec[go], scale[go], mu[go]
            proj = np.einsum('nij,ni->nj', vec, gp)
            trial_z = za.copy()
            pending = np.ones(active.size, dtype=bool)
            ended = np.zeros(active.size, dtype=bool)   # left the iteration (no step)
            while np.any(pending):
                k = np.flatnonzero(pending)
                modified = np.maximum(np.abs(eig[k]), 1e-10 * scale[k, None]) + mu[k, None]
                d = -np.einsum('nij,nj->ni', vec[k], proj[k] / modified)
                d[~free[k]] = 0.0
                trial = self.clip(za[k] + d)
                step = trial - za[k]
                slope = np.sum(g[k] * step, axis=1)
                predicted = -(slope + 0.5 * np.einsum('ni,nij,nj->n', step, h[k], step))
                j_trial = value(active[k], trial)
                ok = np.isfinite(j_trial) & (j_trial < j[k] + 1e-4 * np.minimum(slope, 0.0))
                trial_z[k[ok]] = trial[ok]
                pending[k[ok]] = False
                k, predicted = k[~ok], predicted[~ok]
                # no decrease is resolvable in floating point any more
                stuck = ((np.abs(predicted) <= 1e-13 * np.maximum(1.0, np.abs(j[k])))
                         | (mu[k] > 1e10 * scale[k]))
                done = k[stuck]
                flat = kkt[active[done]] <= self.gtol_floor * np.maximum(1.0, np.abs(j[done]))
                status[active[done]] = np.where(flat, 'converged', 'line search failed')
                iters[active[done]] = it
                pending[done] = False
                ended[done] = True
                grow = k[~stuck]
                mu[grow] = np.maximum(4.0 * mu[grow], 1e-4 * scale[grow])
            moved = ~ended
            active, mu, scale = active[moved], mu[moved], scale[moved]
            z[active] = trial_z[moved]
            iters[active] = it
            j, g, h, finite = evaluate(active, z[active])
            status[active[~finite]] = 'non-finite objective'
            kkt[active[~finite]] = np.inf
            active, j, g, h = active[finite], j[finite], g[finite], h[finite]
            mu, scale = mu[finite], scale[finite]
            mu = np.where(mu < 1e-6 * scale, 0.0, mu / 8.0)
        if active.size:
            kkt[active] = np.max(np.abs(self._project(z[active], g)), axis=1)
            iters[active] = max_iter
        return z, kkt, iters, status

    def _solve_rows(self, z0, p, max_iter):
        """
        Augmented-Lagrangian outer loop around :meth:`_minimise_rows` for the path bounds.

        Every row is its own problem with its own multipliers and penalty parameter (the
        PHR method: multipliers updated after each converged inner solve, the penalty
        multiplied by 10 when the violation has not fallen to a quarter); only the
        evaluations are batched.

        Parameters
        ----------
        z0 : numpy.ndarray
            (N, nz) starting points.
        p : numpy.ndarray
            (N, n_params) parameter rows.
        max_iter : int
            Newton iterations per inner solve.

        Returns
        -------
        tuple
            (z (N, nz), J (N,), kkt (N,), iterations (N,), status (N,) of str,
            violation (N,)); J is the objective of eq. (2.3) without the augmentation, kkt
            the projected gradient of the Lagrangian and violation the largest bound
            violation on the grid (rad or rad/s).

        """
        nq = self.nq
        p = np.atleast_2d(np.asarray(p, dtype=float))
        n = p.shape[0]
        x0 = p[:, :2 * nq]
        bounds = self.path_bounds_for(x0)
        lam = np.zeros((n, 4, self.path.h1.shape[0], nq))
        z = self.clip(np.array(z0, dtype=float).reshape(n, self.nz))
        rho = self.rho0 * np.maximum(1.0, np.abs(self.objective_rows(z, p)))
        iters = np.zeros(n, dtype=int)
        kkt = np.full(n, np.inf)
        status = np.full(n, f'path bounds not met after {self.max_outer} outer iterations',
                         dtype=object)
        prev = np.full(n, np.inf)
        open_ = np.arange(n)
        for _ in range(self.max_outer):
            if open_.size == 0:
                break

            def aug(rows, zz, derivatives, sub=open_):
                out = [self.path.augmentation(zz[i], x0[r], [b[r] for b in bounds], lam[r],
                                              rho[r], derivatives)
                       for i, r in enumerate(sub[rows])]
                if not derivatives:
                    return np.array(out, dtype=float)
                return tuple(np.array(a) for a in zip(*out))

            zo, kkt[open_], it, st = self._minimise_rows(z[open_], p[open_], max_iter, aug)
            z[open_] = zo
            iters[open_] += it
            status[open_] = st
            open_ = open_[st == 'converged']
            if open_.size == 0:
                break
            c = self.path.constraints_rows(z[open_], x0[open_], *(b[open_] for b in bounds))
            violation = np.maximum(0.0, -np.min(c, axis=(1, 2, 3)))
            measure = np.max(np.abs(np.minimum(c, lam[open_] / rho[open_, None, None, None])),
                             axis=(1, 2, 3))
            lam[open_] = np.maximum(0.0, lam[open_] - rho[open_, None, None, None] * c)
            met = measure <= self.ctol
            grow = ~met & (violation > 0.25 * prev[open_]) & (rho[open_] < self.rho_max)
            rho[open_[grow]] *= 10.0
            prev[open_] = violation
            open_ = open_[~met]
        status[open_] = f'path bounds not met after {self.max_outer} outer iterations'
        c = self.path.constraints_rows(z, x0, *bounds)
        violation = np.maximum(0.0, -np.min(c, axis=(1, 2, 3)))
        for i in np.flatnonzero((status == 'converged') & (violation > self.ctol)):
            status[i] = f'path bounds violated by {violation[i]:.2e}'
        return z, self.objective_rows(z, p), kkt, iters, status, violation

    def path_bounds_for(self, x0):
        """
        Interior-point state bounds of a solve, relaxed to contain the start state.

        Parameters
        ----------
        x0 : numpy.ndarray
            (2 nq,) start state, or (N, 2 nq) start states.

        Returns
        -------
        tuple
            (lo, hi, vmax), each (nq,) (or (N, nq)): the joint bounds widened by 0.05 rad
            beyond a start angle outside them, and qd_bound widened beyond a faster start
            velocity.

        """
        nq = self.nq
        x0 = np.asarray(x0, dtype=float)
        q0, qd0 = x0[..., :nq], x0[..., nq:2 * nq]
        lo = np.minimum(self.z_lower[:nq], q0 - 0.05)
        hi = np.maximum(self.z_upper[:nq], q0 + 0.05)
        vmax = np.maximum(self.qd_bound, np.abs(qd0) + 0.05)
        return lo, hi, vmax

    # ------------------------------------------------------------------ public solves
    def random_starts(self, n, rng):
        """
        Random decision vectors (the thesis's random initialisations, sec. 2.1.1).

        Parameters
        ----------
        n : int
            Number of vectors.
        rng : numpy.random.Generator
            Source of randomness.

        Returns
        -------
        numpy.ndarray
            (n, nz): final angles uniform within the joint bounds (within +-pi where a
            bound is infinite), final velocities N(0, 1) rad/s clipped to the bound, tf
            log-uniform in [0.3, 1.5] s.

        """
        lo = np.where(np.isfinite(self.z_lower[:self.nq]), self.z_lower[:self.nq], -np.pi)
        hi = np.where(np.isfinite(self.z_upper[:self.nq]), self.z_upper[:self.nq], np.pi)
        q_f = rng.uniform(lo, hi, size=(n, self.nq))
        qd_f = rng.standard_normal((n, self.nq))
        tau = rng.uniform(np.log(0.3), np.log(1.5), size=(n, 1))
        return self.clip(np.concatenate([q_f, qd_f, tau], axis=1))

    def solve(self, x0, target, w_p, w_v, warm=None, starts=None, n_random=0, rng=None):
        """
        Solve the forward problem from a start state.

        Parameters
        ----------
        x0 : array_like
            (2 nq,) start state (q0, qd0).
        target : array_like
            Target hand position c, m.
        w_p, w_v : float
            Weights of eq. (2.7) or (2.8).
        warm : array_like, optional
            (nz,) decision vector to start from (only this start is used).
        starts : array_like, optional
            (n, nz) decision vectors to start from (default :meth:`initial_guesses`).
        n_random : int
            Extra random starts (:meth:`random_starts`), as the thesis's 20-40 random
            initialisations; needs ``rng``.
        rng : numpy.random.Generator, optional
            Source of the random starts.

        Returns
        -------
        ForwardSolution
            The converged solution with the lowest cost; if no start converged,
            ``success`` is False and ``message`` says why (the arrays then show the best
            unconverged iterate, which must not be used as a result).

        """
        t_start = time.perf_counter()
        z, _, ok, status, iters, kkt, n_starts = self.solve_z(x0, target, w_p, w_v, warm,
                                                              starts, n_random, rng)
        solve_ms = 1e3 * (time.perf_counter() - t_start)
        return self.solution(x0, target, w_p, w_v, z, success=ok, message=status,
                             solve_ms=solve_ms, iterations=iters, kkt=kkt, starts=n_starts)

    def solve_z(self, x0, target, w_p, w_v, warm=None, starts=None, n_random=0, rng=None):
        """
        Solve as :meth:`solve` but return only the decision vector and the solver report.

        For callers that solve many times and need z only (the inverse fit of ch. 3): no
        grid trajectory, hand path or cost terms are built.

        Parameters
        ----------
        x0, target, w_p, w_v, warm, starts, n_random, rng
            As for :meth:`solve`.

        Returns
        -------
        tuple
            (z (nz,), J, success, message, iterations, kkt, starts).

        """
        p = self.params_vector(x0, target, w_p, w_v)
        if warm is not None:
            candidates = np.asarray(warm, dtype=float).reshape(1, self.nz)
        elif starts is not None:
            candidates = np.atleast_2d(np.asarray(starts, dtype=float))
        else:
            candidates = self.initial_guesses(x0, target)
        if n_random:
            if rng is None:
                raise ValueError('random starts need a numpy Generator (rng)')
            candidates = np.concatenate([candidates, self.random_starts(int(n_random), rng)])
        zs, js, kkts, iters, statuses, _ = self._solve_rows(
            candidates, np.repeat(p[None, :], len(candidates), axis=0), self.max_iter)
        best = None
        for i in range(len(candidates)):
            key = (statuses[i] != 'converged', js[i] if np.isfinite(js[i]) else np.inf)
            if best is None or key < best[0]:
                best = (key, i)
        i = best[1]
        return (zs[i], float(js[i]), statuses[i] == 'converged', statuses[i], int(iters[i]),
                float(kkts[i]), len(candidates))

    def solve_batch(self, X0, target, w_p, w_v, warm=None, max_iter=None):
        """
        Receding-horizon solves (eq. (4.3)) from many start states.

        Parameters
        ----------
        X0 : array_like
            (N, 2 nq) start states (any velocities).
        target : array_like
            (nc,) common target or (N, nc) one per start.
        w_p, w_v : float or array_like
            Weights, scalars or (N,).
        warm : array_like, optional
            (N, nz) warm starts (e.g. the previous plans, or :meth:`shift` of them);
            rows with non-finite entries, and all rows when None, start from the first
            guess of :meth:`initial_guesses`.
        max_iter : int, optional
            Newton iterations per solve (default ``self.max_iter``).

        Returns
        -------
        tuple
            Z (N, nz) solutions and success (N,) bool. A failed row holds the last
            iterate (finite when the evaluation was finite).

        """
        X0 = np.atleast_2d(np.asarray(X0, dtype=float))
        n = X0.shape[0]
        targets = _as_rows(target, n, self.nc, 'target')
        wp = np.broadcast_to(np.asarray(w_p, dtype=float), (n,))
        wv = np.broadcast_to(np.asarray(w_v, dtype=float), (n,))
        if warm is None:
            warm = np.full((n, self.nz), np.nan)
        warm = _as_rows(warm, n, self.nz, 'warm')
        max_iter = self.max_iter if max_iter is None else int(max_iter)
        if n == 0:
            return np.zeros((0, self.nz)), np.zeros(0, dtype=bool)
        P = np.stack([self.params_vector(X0[i], targets[i], wp[i], wv[i]) for i in range(n)])
        has_warm = np.all(np.isfinite(warm), axis=1)
        Z0 = warm.copy()
        for i in np.flatnonzero(~has_warm):
            Z0[i] = self.initial_guesses(X0[i], targets[i])[0]
        Z, J, _, _, status, _ = self._solve_rows(Z0, P, max_iter)
        success = status == 'converged'
        retry = np.flatnonzero(~success & has_warm)
        if retry.size:
            # one cold retry from the standard guess
            cold = np.stack([self.initial_guesses(X0[i], targets[i])[0] for i in retry])
            Z2, J2, _, _, status2, _ = self._solve_rows(cold, P[retry], max_iter)
            take = (status2 == 'converged') | (np.isfinite(J2) & ~np.isfinite(J[retry]))
            Z[retry[take]] = Z2[take]
            success[retry[take]] = status2[take] == 'converged'
        return Z, success.astype(bool)

    def state_at(self, x0, z, t):
        """
        State on the planned trajectory at time t (clipped to [0, tf]).

        Parameters
        ----------
        x0 : array_like
            (2 nq,) or (N, 2 nq) start state(s).
        z : array_like
            (nz,) or (N, nz) decision vector(s).
        t : float
            Time after the start, s.

        Returns
        -------
        numpy.ndarray
            (2 nq,) or (N, 2 nq) states (q, qd).

        """
        z = np.asarray(z, dtype=float)
        x0 = np.broadcast_to(np.asarray(x0, dtype=float), z.shape[:-1] + (2 * self.nq,))
        q0, v0, b2, b3, tf = cubic_coefficients(x0, z, self.nq)
        s = np.clip(float(t) / tf, 0.0, 1.0)[..., None]
        q, qd, _ = _evaluate_cubic(q0, v0, b2, b3, tf, s)
        return np.concatenate([q, qd], axis=-1)

    def trajectory(self, x0, z, n_points=None):
        """
        Grid trajectory of a decision vector.

        Parameters
        ----------
        x0 : array_like
            (2 nq,) start state.
        z : array_like
            (nz,) decision vector.
        n_points : int, optional
            Number of equally spaced points (default M).

        Returns
        -------
        dict
            t, q, qd, qdd, u (n, nq) and tf.

        """
        n_points = self.M if n_points is None else int(n_points)
        s = np.linspace(0.0, 1.0, n_points)
        q, qd, qdd, tf = cubic_states(x0, z, s, self.nq)
        tf = float(tf)
        u = np.asarray(self.arm.f_id_map(n_points)(q.T, qd.T, qdd.T)).T
        u = u.reshape(n_points, self.nq)
        return {'t': s * tf, 'q': q, 'qd': qd, 'qdd': qdd, 'u': u, 'tf': tf}

    def solution(self, x0, target, w_p, w_v, z, success=True, message='', solve_ms=0.0,
                 iterations=0, kkt=float('nan'), starts=1):
        """
        Build the :class:`ForwardSolution` of a decision vector.

        Parameters
        ----------
        x0, target, w_p, w_v
            Problem data as in :meth:`solve`.
        z : array_like
            (nz,) decision vector.
        success, message, solve_ms, iterations, kkt, starts
            Solver report.

        Returns
        -------
        ForwardSolution
            Grid trajectory, hand path, cost and its named terms.

        """
        x0 = np.asarray(x0, dtype=float)
        target = np.asarray(target, dtype=float)
        z = np.asarray(z, dtype=float)
        traj = self.trajectory(x0, z)
        hand = self.arm.fk(traj['q'])
        hand_vel = self.arm.hand_velocity(traj['q'], traj['qd'])
        cost_fn = self.cost_cls(w_p=float(w_p), w_v=float(w_v))
        x_f = np.concatenate([traj['q'][-1], traj['qd'][-1]])
        if self.quadrature == 'gauss':   # the problem's own quadrature, not the grid's
            values = self.f_terms(z, self.params_vector(x0, target, w_p, w_v))
            names = ('position', 'velocity', 'energy')
            terms = {name: float(v) for name, v in zip(names, values)}
        else:
            terms = cost_fn.terms(self.arm, x_f, target, traj['u'], traj['tf'])
        cost = float(sum(terms.values()))
        finite = bool(np.isfinite(cost) and np.all(np.isfinite(traj['u'])))
        if success and not finite:
            success, message = False, 'non-finite solution'
        return ForwardSolution(
            t=traj['t'], q=traj['q'], qd=traj['qd'], qdd=traj['qdd'], u=traj['u'], hand=hand,
            tf=traj['tf'], cost=cost, cost_terms=terms, success=bool(success),
            message=message, solve_ms=float(solve_ms), z=z.copy(), hand_velocity=hand_vel,
            x0=x0.copy(), target=target.copy(), action=self.action, w_p=float(w_p),
            w_v=float(w_v), iterations=int(iterations), kkt_error=float(kkt), method='cubic',
            starts=int(starts))


# ---------------------------------------------------------------------------- trapezoidal
class TrapezoidalOCP:
    """
    Full transcription of eqs. (2.3)-(2.4) solved with IPOPT.

    NLP variables w = (x_1..x_M (2 nq x M), u_1..u_M (nq x M), tf); constraints
    x_1 = x0 and the trapezoidal defects
    x_k - x_{k-1} - Delta/2 (f(x_k, u_k) + f(x_{k-1}, u_{k-1})) = 0, k = 2..M (eq. (2.4)),
    with f the forward dynamics of the arm (``f_xdot``) and Delta = tf/(M-1).

    Parameters
    ----------
    arm : Arm3D or Arm2D
        Arm model.
    action : str
        'reach' or 'punch'.
    M : int
        Number of grid points.
    tf_max : float
        Upper bound on tf, s (the lower bound is ``tf_min``).
    tf_min : float
        Lower bound on tf, s.
    q_bound, qd_bound, u_bound : float
        Loose symmetric bounds |q| <= q_bound (rad, about q0), |qd| <= qd_bound (rad/s),
        |u| <= u_bound (N m), as in sec. 2.1.1.
    ipopt_options : dict, optional
        Extra IPOPT options.

    """

    def __init__(self, arm, action='reach', M=101, tf_max=DEFAULT_TF_BOUNDS[1],
                 tf_min=DEFAULT_TF_BOUNDS[0], q_bound=2 * np.pi, qd_bound=50.0,
                 u_bound=500.0, ipopt_options=None):
        self.arm = arm
        self.action = action
        self.cost_cls = cost_class(action)
        self.M = int(M)
        self.nq = int(arm.nq)
        self.nx = 2 * self.nq
        self.nc = int(arm.f_fk.size1_out(0))
        self.tf_bounds = (float(tf_min), float(tf_max))
        self.bounds = (float(q_bound), float(qd_bound), float(u_bound))
        self._build(ipopt_options or {})

    def _build(self, extra):
        nq, nx, M = self.nq, self.nx, self.M
        X = ca.MX.sym('X', nx, M)
        U = ca.MX.sym('U', nq, M)
        tf = ca.MX.sym('tf')
        p = ca.MX.sym('p', nx + self.nc + 2)
        x0 = p[:nx]
        target = p[nx:nx + self.nc]
        w_p, w_v = p[nx + self.nc], p[nx + self.nc + 1]
        delta = tf / (M - 1)
        xdot = self.arm.f_xdot.map(M)(X, U)
        defects = X[:, 1:] - X[:, :-1] - delta / 2 * (xdot[:, 1:] + xdot[:, :-1])
        phi = self.cost_cls.features(self.arm, X[:, -1], target)
        c = ca.DM(trapezoid_weights(M)).T
        energy = delta / 2 * ca.sum2(c * ca.sum1(U ** 2))
        objective = w_p * phi[0] + w_v * phi[1] + energy
        w = ca.vertcat(ca.vec(X), ca.vec(U), tf)
        g = ca.vertcat(X[:, 0] - x0, ca.vec(defects))
        opts = {'print_time': False, 'ipopt.print_level': 0, 'ipopt.sb': 'yes',
                'ipopt.max_iter': 3000, 'ipopt.tol': 1e-8}
        opts.update(extra)
        problem = {'x': w, 'p': p, 'f': objective, 'g': g}
        self.solver = ca.nlpsol('trapezoidal', 'ipopt', problem, opts)
        self.f_defects = ca.Function('defects', [w, p], [g])
        self.n_w = w.shape[0]
        self.n_g = g.shape[0]

    def _bounds(self, x0):
        q_b, qd_b, u_b = self.bounds
        nq, M = self.nq, self.M
        xlo = np.concatenate([x0[:nq] - q_b, -qd_b * np.ones(nq)])
        xhi = np.concatenate([x0[:nq] + q_b, qd_b * np.ones(nq)])
        lbw = np.concatenate([np.tile(xlo, M), -u_b * np.ones(nq * M), [self.tf_bounds[0]]])
        ubw = np.concatenate([np.tile(xhi, M), u_b * np.ones(nq * M), [self.tf_bounds[1]]])
        return lbw, ubw

    def pack(self, q, qd, u, tf):
        """Pack (M, nq) arrays and tf into the NLP vector (e.g. a cubic solution)."""
        X = np.concatenate([q, qd], axis=1).T
        return np.concatenate([X.ravel(order='F'), np.asarray(u).T.ravel(order='F'), [tf]])

    def unpack(self, w):
        """Split an NLP vector into X (M, 2 nq), U (M, nq) and tf."""
        w = np.asarray(w, dtype=float).ravel()
        nx, nq, M = self.nx, self.nq, self.M
        X = w[:nx * M].reshape(M, nx)
        U = w[nx * M:nx * M + nq * M].reshape(M, nq)
        return X, U, float(w[-1])

    def defects(self, w, x0, target, w_p, w_v):
        """Constraint values (x_1 - x0 and the defects of eq. (2.4)), (n_g,)."""
        p = np.concatenate([x0, target, [w_p, w_v]])
        return np.asarray(self.f_defects(w, p)).ravel()

    def solve(self, x0, target, w_p, w_v, warm=None):
        """
        Solve the transcribed problem with IPOPT.

        Parameters
        ----------
        x0 : array_like
            (2 nq,) start state.
        target : array_like
            Target c.
        w_p, w_v : float
            Weights.
        warm : ForwardSolution or array_like, optional
            Initial guess: a solution (e.g. the cubic one) or an NLP vector; default the
            resting start state with zero torques and tf = 0.8 s.

        Returns
        -------
        ForwardSolution
            ``success`` from IPOPT's return status; ``z`` is the NLP vector.

        """
        t_start = time.perf_counter()
        x0 = np.asarray(x0, dtype=float).ravel()
        target = np.asarray(target, dtype=float).ravel()
        p = np.concatenate([x0, target, [float(w_p), float(w_v)]])
        if isinstance(warm, ForwardSolution):
            w0 = self.pack(warm.q, warm.qd, warm.u, warm.tf)
        elif warm is not None:
            w0 = np.asarray(warm, dtype=float).ravel()
        else:
            X0 = np.tile(x0, (self.M, 1))
            U0 = np.asarray(self.arm.f_id_map(self.M)(
                X0[:, :self.nq].T, X0[:, self.nq:].T, np.zeros((self.nq, self.M)))).T
            w0 = self.pack(X0[:, :self.nq], X0[:, self.nq:], U0, DEFAULT_TF_GUESS)
        lbw, ubw = self._bounds(x0)
        w0 = np.clip(w0, lbw, ubw)
        res = self.solver(x0=w0, p=p, lbx=lbw, ubx=ubw, lbg=0.0, ubg=0.0)
        stats = self.solver.stats()
        w = np.asarray(res['x']).ravel()
        X, U, tf = self.unpack(w)
        q, qd = X[:, :self.nq], X[:, self.nq:]
        qdd = np.asarray(self.arm.f_fd_map(self.M)(q.T, qd.T, U.T)).T
        hand = self.arm.fk(q)
        hand_vel = self.arm.hand_velocity(q, qd)
        cost_fn = self.cost_cls(w_p=float(w_p), w_v=float(w_v))
        terms = cost_fn.terms(self.arm, X[-1], target, U, tf)
        iters = stats.get('iter_count', 0)
        it_stats = stats.get('iterations', {}) or {}
        inf_du = it_stats.get('inf_du', [float('nan')])
        return ForwardSolution(
            t=np.linspace(0.0, tf, self.M), q=q, qd=qd, qdd=qdd, u=U, hand=hand, tf=tf,
            cost=float(res['f']), cost_terms=terms, success=bool(stats.get('success', False)),
            message=str(stats.get('return_status', '')),
            solve_ms=1e3 * (time.perf_counter() - t_start), z=w, hand_velocity=hand_vel,
            x0=x0, target=target, action=self.action, w_p=float(w_p), w_v=float(w_v),
            iterations=int(iters), kkt_error=float(inf_du[-1]) if len(inf_du) else np.nan,
            method='trapezoidal')


def energy_of(solution):
    """Control energy of a solution by eq. (2.3) (convenience for reports), N^2 m^2 s."""
    return float(energy_term(solution.u, solution.tf))
