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
(:class:`ocr_nodes.core.ioc.ml.MLRefinement`): the weights and start state whose
forward-optimal trajectory fits the tracked segment directions best, by Levenberg-Marquardt
over (log w, start state) with warm-started forward solves and implicit-function
sensitivities, started from the 'cubic' estimate (and from a coarse weight-grid scan when
that start fits clearly worse than the best cubic). On data of the forward model it returns
the 'cubic' estimate (exact); with tracker noise it is far more accurate, because the linear
stationarity conditions are evaluated on a noisy cubic and amplify its errors (they are also
sensitive to t_f: one 30 Hz frame of error in the segment end moves log10 w_p by ~0.5; 'ml'
lets the model choose t_f and is insensitive). It costs 10-100 forward solves with noise
(see ``ocr bench ioc``).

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

Modules: :mod:`~ocr_nodes.core.ioc.kkt` ('kkt'), :mod:`~ocr_nodes.core.ioc.cubic`
('cubic', and the forward solvers it builds once), :mod:`~ocr_nodes.core.ioc.cubic_fit`
(the projection of a segment onto the cubic family), :mod:`~ocr_nodes.core.ioc.ml` ('ml'),
:mod:`~ocr_nodes.core.ioc.diagnostics` (the estimate and its diagnostics),
:mod:`~ocr_nodes.core.ioc.defaults` (subject, method, grid size) and
:mod:`~ocr_nodes.core.ioc.fit` (the data path from a skeleton track to an estimate).
"""
