"""
Forward-optimal motions of the default problems as cubics: the simulated data of ch. 3.

:func:`optimal_motion` solves the forward problem (:class:`ocr_nodes.core.ocp.cubic.CubicOCP`,
the cubic parameterisation of sec. 2.1.1) from ``ocr sweep``'s default start to its default
target (:func:`ocr_nodes.core.ocp.sweep.default_problem`) at given weights, and returns the
motion as a :class:`ocr_nodes.core.ocp.solution.CubicFit`: the data of Tables 3.1 and 3.6,
which :func:`ocr_nodes.core.sim.tracker.skeleton_track` samples as a tracker would.
"""
import numpy as np

#: subjects (H m, mass kg) of the shipped cluster maps / the thesis's punch simulations
#: (sec. 2.3)
MAP_SUBJECT = {'reach': (1.75, 70.0), 'punch': (1.65, 60.0)}


def solver_for(action, height, mass, cache={}):
    """
    Return the arm and forward solver of an action and subject (cached per process).

    Parameters
    ----------
    action : {'reach', 'punch'}
        Action.
    height, mass : float
        Subject (m, kg).
    cache : dict
        The cache (the default argument, shared by all calls).

    Returns
    -------
    tuple
        (arm, CubicOCP): the arm of the action (:func:`ocr_nodes.core.model.arms.arm_for`).

    """
    key = (action, float(height), float(mass))
    if key not in cache:
        from ocr_nodes.core.ioc.defaults import CUBIC_POINTS, CUBIC_QUADRATURE
        from ocr_nodes.core.model.arms import arm_for
        from ocr_nodes.core.ocp.cubic import CubicOCP
        arm = arm_for(action, height, mass)
        # the estimator's own forward model (its energy quadrature)
        cache[key] = (arm, CubicOCP(arm, action, M=CUBIC_POINTS, quadrature=CUBIC_QUADRATURE))
    return cache[key]


def optimal_motion(action, log_wp, log_wv, height, mass):
    """
    Forward-optimal motion of the default problem as a cubic.

    Parameters
    ----------
    action : {'reach', 'punch'}
        Cost structure, eq. (2.7) or (2.8).
    log_wp, log_wv : float
        log10 of the weights.
    height, mass : float
        Subject (m, kg).

    Returns
    -------
    tuple
        (ForwardSolution, CubicFit, target (3,) in the body frame, arm).

    """
    from ocr_nodes.core.model.arm2d import lift_to_3d
    from ocr_nodes.core.ocp.costs import weights_from_log10
    from ocr_nodes.core.ocp.cubic import cubic_coefficients
    from ocr_nodes.core.ocp.solution import CubicFit
    from ocr_nodes.core.ocp.sweep import default_problem
    arm, ocp = solver_for(action, height, mass)
    x0, target = (np.asarray(v, dtype=float) for v in default_problem(action))
    sol = ocp.solve(x0, target, *weights_from_log10(log_wp, log_wv))
    q0, v0, b2, b3, tf = cubic_coefficients(x0, sol.z, ocp.nq)
    fit = CubicFit(q0=q0, qd0=v0 / tf, z=np.r_[b2, b3, tf], rms=np.zeros(ocp.nq))
    return sol, fit, lift_to_3d(target), arm
