"""
Simulated skeleton streams of a person switching between reaching primitives (ch. 4 data).

The person is the generative model of sec. 4.1 run forward: a mode sequence (each mode held
for a random dwell time, then a switch to a different mode) and the receding-horizon
control of eqs. (4.3)-(4.4): every ``1 / control_rate_hz`` seconds the person solves the
free-final-time problem of the current primitive from the current state (warm-started from
the previous plan) and follows that plan until the next re-plan. Between re-plans the arm
state is the planned trajectory, so the motion can be sampled at any rate (the thesis's
tele-immersion rate, 7 fps, and 30 fps). The person's body (height, mass) differs from the
recognizer's defaults, and each reach scatters the primitive's weights a little
(log-normal), as a real person's preferences vary between repetitions (ch. 3).

The tracker (:mod:`ocr_nodes.core.sim.tracker`, :class:`TrackerConfig`) sees the right arm
(shoulder, elbow, wrist, hand), the left shoulder, the neck and the torso in a world frame
rotated about the vertical and translated from the body frame, with independent Gaussian
noise per joint and axis; optionally some frames lose the hand and some carry an outlier.
A ground-truth mode label is recorded with every frame.
"""
from dataclasses import dataclass
import math

import numpy as np
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.ocp import THESIS_GRID_POINTS
from ocr_nodes.core.sim.tracker import body_points, tracker_frames


@dataclass(frozen=True)
class PersonConfig:
    """
    The simulated person.

    Attributes
    ----------
    height_m, mass_kg : float
        Body of the person (differs from the recognizer's 1.75 m / 70 kg defaults).
    duration_s : float
        Length of the motion.
    control_rate_hz : float
        Re-planning rate of the receding-horizon control (eq. (4.3)).
    dwell_s : tuple of float
        (min, max) of the uniformly drawn time spent in each mode.
    weight_scatter_log10 : float
        Standard deviation of log10 w_p and log10 w_v around the primitive's, per reach.
    initial_q : tuple of float
        Starting posture (the arm hanging, elbow slightly flexed).
    horizon_points : int
        M of the person's optimal control problem.

    """

    height_m: float = 1.82
    mass_kg: float = 80.0
    duration_s: float = 30.0
    control_rate_hz: float = 30.0
    dwell_s: tuple = (2.2, 3.6)
    weight_scatter_log10: float = 0.1
    initial_q: tuple = (0.0, 0.0, 0.5 * math.pi, 0.1)
    horizon_points: int = THESIS_GRID_POINTS


@dataclass(frozen=True)
class PersonMotion:
    """
    A simulated motion: one plan per control interval.

    Attributes
    ----------
    control_times : numpy.ndarray, shape (J,)
        Start of each control interval (s).
    states : numpy.ndarray, shape (J, 2 nq)
        State at the start of each interval (where the plan starts).
    plans : numpy.ndarray, shape (J, nz)
        Decision vector of each interval's plan.
    modes : numpy.ndarray of int, shape (J,)
        Mode index in force in each interval.
    success : numpy.ndarray of bool, shape (J,)
        Solver success of each plan.
    weights : numpy.ndarray, shape (J, 2)
        (w_p, w_v) used in each interval.
    duration_s : float
        End of the motion.
    mode_names : tuple of str
        Names of the modes.

    """

    control_times: np.ndarray
    states: np.ndarray
    plans: np.ndarray
    modes: np.ndarray
    success: np.ndarray
    weights: np.ndarray
    duration_s: float
    mode_names: tuple


def mode_schedule(n_modes, duration_s, dwell_s, rng):
    """
    Random mode sequence: dwell times uniform in ``dwell_s``, each switch to another mode.

    Parameters
    ----------
    n_modes : int
        Number of modes K (>= 1).
    duration_s : float
        Total length (s).
    dwell_s : tuple of float
        (min, max) dwell time (s).
    rng : numpy.random.Generator
        Source of randomness.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        Switch times (S,) starting with 0, and the mode entered at each (S,). Every mode
        appears before any repeats when the duration allows (a shuffled cycle); no switch
        happens later than ``duration_s - dwell_s[0]`` (the last segment is a full one).

    """
    times, modes = [], []
    t = 0.0
    order = list(rng.permutation(n_modes))
    previous = -1
    while t < duration_s and (not times or t <= duration_s - dwell_s[0]):
        if not order:
            order = list(rng.permutation(n_modes))
            if n_modes > 1 and order[0] == previous:
                order.append(order.pop(0))
        mode = int(order.pop(0))
        times.append(t)
        modes.append(mode)
        previous = mode
        t += float(rng.uniform(dwell_s[0], dwell_s[1]))
    return np.array(times), np.array(modes, dtype=int)


def simulate_person(library, person, rng, ocp=None):
    """
    Run the receding-horizon model of a person switching between the library's primitives.

    Parameters
    ----------
    library : PrimitiveLibrary
        Primitives (targets, weights, action).
    person : PersonConfig
        Body, duration, re-planning rate and dwell times.
    rng : numpy.random.Generator
        Source of the mode schedule and of the weight scatter.
    ocp : CubicOCP, optional
        Prebuilt forward problem for the person's arm (built here otherwise).

    Returns
    -------
    PersonMotion

    """
    if ocp is None:
        from ocr_nodes.core.model.arm3d import Arm3D
        from ocr_nodes.core.ocp.cubic import CubicOCP
        ocp = CubicOCP(Arm3D(arm_params(person.height_m, person.mass_kg)),
                       action=library.primitives[0].action, M=int(person.horizon_points))
    switch_times, switch_modes = mode_schedule(library.n_modes, person.duration_s,
                                               person.dwell_s, rng)
    scatter = 10.0 ** (float(person.weight_scatter_log10)
                       * rng.standard_normal((len(switch_times), 2)))
    dt = 1.0 / float(person.control_rate_hz)
    n_steps = int(math.ceil(person.duration_s / dt - 1e-9))
    nq = len(person.initial_q)
    x = np.r_[np.asarray(person.initial_q, dtype=float), np.zeros(nq)]
    warm = {}
    times, states, plans, modes, success, weights = [], [], [], [], [], []
    for k in range(n_steps):
        t = k * dt
        segment = int(np.searchsorted(switch_times, t + 1e-9, side='right') - 1)
        mode = int(switch_modes[segment])
        prim = library.primitives[mode]
        w_p, w_v = prim.w_p * scatter[segment, 0], prim.w_v * scatter[segment, 1]
        sol = ocp.solve(x, prim.target_array, w_p, w_v, warm=warm.get(mode))
        z = np.asarray(sol.z, dtype=float)
        if not np.all(np.isfinite(z)):
            raise RuntimeError('person simulation: the solver returned a non-finite plan at '
                               't = %.3f s (%s)' % (t, sol.message))
        times.append(t)
        states.append(x.copy())
        plans.append(z)
        modes.append(mode)
        success.append(bool(sol.success))
        weights.append((w_p, w_v))
        warm[mode] = z
        x = np.asarray(ocp.state_at(x[None, :], z[None, :], dt), dtype=float)[0]
    return PersonMotion(control_times=np.array(times), states=np.array(states),
                        plans=np.array(plans), modes=np.array(modes, dtype=int),
                        success=np.array(success), weights=np.array(weights),
                        duration_s=float(person.duration_s), mode_names=library.mode_names)


def sample_motion(motion, ocp, times):
    """
    Arm states and ground-truth modes of a motion at arbitrary times.

    Parameters
    ----------
    motion : PersonMotion
        A simulated motion.
    ocp : CubicOCP
        The problem the plans belong to (its ``state_at`` evaluates them).
    times : array_like, shape (T,)
        Sample times in [0, duration] (s).

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        States (T, 2 nq) and mode indices (T,). A sample exactly at a re-plan instant
        belongs to the interval that ends there (the mode that brought the arm there).

    """
    times = np.asarray(times, dtype=float)
    index = np.clip(np.searchsorted(motion.control_times, times, side='left') - 1, 0,
                    len(motion.control_times) - 1)
    states = np.empty((times.size, motion.states.shape[1]))
    for s, j in enumerate(index):
        tau = float(times[s] - motion.control_times[j])
        states[s] = np.asarray(ocp.state_at(motion.states[j][None, :],
                                            motion.plans[j][None, :], tau))[0]
    return states, motion.modes[index]


@dataclass(frozen=True)
class DemoStream:
    """
    One sampled stream of a motion.

    Attributes
    ----------
    times : numpy.ndarray, shape (T,)
        Frame times (s).
    joints : dict
        Joint name -> (T, 3) world-frame tracker output.
    labels : tuple of str
        Ground-truth mode name per frame.
    states : numpy.ndarray, shape (T, 2 nq)
        True arm states.
    hand_body : numpy.ndarray, shape (T, 3)
        True hand relative to the shoulder, body frame.
    dropped, outlier : numpy.ndarray of bool
        Frames with a lost hand and with an outlier hand.

    """

    times: np.ndarray
    joints: dict
    labels: tuple
    states: np.ndarray
    hand_body: np.ndarray
    dropped: np.ndarray
    outlier: np.ndarray


def sample_stream(motion, ocp, arm, tracker, rng):
    """
    Sample a motion at the tracker's rate and pass it through the tracker model.

    Parameters
    ----------
    motion : PersonMotion
        The simulated motion.
    ocp : CubicOCP
        The person's forward problem (evaluates the plans).
    arm : Arm3D
        The person's arm.
    tracker : TrackerConfig
        Rate, noise and world frame.
    rng : numpy.random.Generator
        Source of the tracker noise.

    Returns
    -------
    DemoStream

    """
    dt = 1.0 / float(tracker.rate_hz)
    times = np.arange(0.0, motion.duration_s - 1e-9, dt)
    states, modes = sample_motion(motion, ocp, times)
    points = body_points(arm, states)
    joints, dropped, outlier = tracker_frames(points, tracker, rng)
    labels = tuple(motion.mode_names[m] for m in modes)
    return DemoStream(times=times, joints=joints, labels=labels, states=states,
                      hand_body=points['r_hand'], dropped=dropped, outlier=outlier)


def write_stream_bag(path, stream, storage='sqlite3', body_id='0'):
    """
    Write a stream as a Skeleton3D bag with a ground-truth ModeLabel topic.

    Parameters
    ----------
    path : str
        New bag directory (must not exist).
    stream : DemoStream
        The stream.
    storage : str
        'sqlite3' or 'mcap'.
    body_id : str
        Body id of the messages.

    """
    from ocr_nodes.core.files.bags import write_skeleton_bag
    write_skeleton_bag(str(path), stream.times, stream.joints, body_id=body_id,
                       frame_id='world', topic='/skeleton', storage=storage,
                       labels=list(stream.labels))
