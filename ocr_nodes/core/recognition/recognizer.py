"""
Online recognition of cost-function primitives from the hand trajectory, thesis ch. 4.

:class:`Recognizer` runs the IMM-style auxiliary particle filter of sec. 4.2
(:mod:`ocr_nodes.core.recognition.filter`) on the hybrid model of eqs. (4.5)-(4.7):

* modes: the primitives of a
  :class:`~ocr_nodes.core.recognition.primitives.PrimitiveLibrary`, switching by the Markov
  chain of eq. (4.2);
* state x = (q, qd) of the arm of appendix A (or B), evolving by the receding-horizon
  transition x_k+1 = F(x_k, m_k+1) of eq. (4.4)
  (:mod:`ocr_nodes.core.recognition.transition`) plus
  Gaussian noise Sigma_w (eq. (4.6)); Sigma_w = diag(sigma_q^2, sigma_qd^2) * dt, i.e. the
  configured standard deviations are per square root of a second;
* observation y = g(x) + n, eq. (4.1): g is the forward kinematics e(q) of eq. (A.5), the
  hand relative to the shoulder in the body frame; n is Gaussian with an outlier component
  (Gaussian + uniform mixture) so that a tracker glitch does not collapse the filter. With
  ``velocity_window_s`` the observation also holds the hand's mean velocity over the last
  window of tracked frames, and g the state's hand velocity J(q) qd (see
  :class:`RecognizerConfig`).

The subject model follows sec. 4.3: the body height (hence the segment lengths used by g and
the dynamics) from the track or the library's default, the mass fixed (70 kg by default).
Particles are initialised (and re-initialised when the weights vanish) from the hand point
by inverse kinematics with a plausible elbow: the elbow circle of the two-link arm sampled
around its lowest, slightly outward point; velocities drawn around zero.
"""
from dataclasses import dataclass, replace
import math
import time

import numpy as np
from ocr_nodes.core.model.arm2d import lift_to_3d
from ocr_nodes.core.model.arms import arm_model
from ocr_nodes.core.recognition.filter import (FilterConfig, IMMAuxiliaryParticleFilter,
                                               LIKELIHOODS, ObservationNoise)
from ocr_nodes.core.recognition.primitives import with_rest_mode
from ocr_nodes.core.recognition.transition import (build_tiers, check_tier_names,
                                                   RecedingHorizonTransition)


#: hanging arm, elbow slightly flexed: the posture the nominal plans start from
REST_Q_3D = (0.0, 0.0, 0.5 * math.pi, 0.1)
REST_Q_2D = (0.5 * math.pi, 0.1)
#: relaxed stance, upper arm vertical and elbow flexed 20 degrees: the rest mode's target
#: is the hand there (:func:`~ocr_nodes.core.recognition.primitives.with_rest_mode`)
REST_POSE_Q_3D = (0.0, 0.0, 0.5 * math.pi, math.radians(20.0))
REST_POSE_Q_2D = (0.5 * math.pi, math.radians(20.0))
#: ``RecognizerConfig.plan_path``: a family of plans (``CubicOCP(path=...)``) for every
#: mode; 'auto', each mode the family of its cheaper optimal plan from rest; or 'both',
#: each mode on both families where its hand plan from rest is an interior optimum
PLAN_PATHS = ('joint', 'hand', 'auto', 'both')
#: the plan_paths that plan on both families, the hand plans under ``HAND_KEY``
MIXED_PLAN_PATHS = ('auto', 'both')
#: 'auto' takes hand plans for a mode whose optimal plan from rest is cheaper by this share
AUTO_MARGIN = 0.01
#: 'both' drops a mode's hand plans when its optimal hand plan from rest runs to within this
#: share of tf's upper bound (no interior optimum: the straight line is not a way to go there)
BOTH_TF_MARGIN = 0.05
#: problem key of an action's hand plans beside its joint plans ('auto', 'both'), and the
#: filter's name of a mode's hand plans ('both')
HAND_KEY = '%s:hand'


@dataclass(frozen=True)
class RecognizerConfig:
    """
    Settings of :class:`Recognizer`, with the recognizer's defaults.

    The recognizer node, ``ocr recognize``, ``ocr report-recognition`` and ``ocr bench``
    take their defaults from here; the shipped config/recognizer.yaml repeats them (a test
    holds the two equal).

    Attributes
    ----------
    n_particles : int
        Particles N_s (1000 in sec. 4.3).
    resampling : str
        'systematic', 'stratified' or 'multinomial'.
    mode_proposal : str
        'prior' (each particle's next mode drawn from the chain (4.5), sec. 4.2) or 'all'
        (every particle predicted under every mode, the pairs resampled with the
        observation: a switch needs no lucky draw; K times the receding-horizon solves).
    height_m, mass_kg : float or None
        Subject model; None = the library's defaults (sec. 4.3 fixes the mass at 70 kg).
    mean_dwell_steps : float or None
        tau of eq. (4.2); None = the library's value.
    nominal_rate_hz : float
        Frame rate assumed for the first step and for duplicate time stamps.
    obs_std_m : float
        Standard deviation of the hand observation noise per axis (Sigma_n), m.
    velocity_window_s : float
        0 (default): the observation is the hand position, as in sec. 4.3. Above 0: it is
        the hand position and the hand's mean velocity since the latest earlier frame at
        least this long before (the tracked positions' difference quotient; none when
        that frame is more than twice the window back or missing, and the frame is then
        scored on its position alone), and g(x) = (e(q), J(q) qd), eq. (4.1) with the
        velocity of the state (the window's mean lags it by about half the window). The
        velocity's noise per axis is that of a difference of two positions,
        sqrt(2) obs_std_m / velocity_window_s, and its outliers are spread over the
        position's volume (numerically, in (m/s)^3).
    likelihood : str
        'mixture' (Gaussian + uniform outliers), 'student_t' or 'gaussian' (eq. (4.7)).
    outlier_prob : float
        Weight of the uniform outlier component.
    outlier_volume_m3 : float
        Volume the outliers are spread over (m^3).
    gate_mahalanobis2 : float
        Observations farther than this (squared Mahalanobis, Sigma_n) from every particle are
        rejected (prediction-only step).
    max_consecutive_rejections : int
        Re-initialise from the observation after this many rejected frames in a row.
    process_std_q : float
        sigma_q, joint-angle noise, rad per sqrt(s).
    process_std_qd : float
        sigma_qd, joint-velocity noise, rad/s per sqrt(s).
    init_std_qd : float
        Spread of the joint velocities at (re-)initialisation, rad/s.
    init_swivel_std : float
        Spread of the elbow swivel angle about its lowest point at initialisation, rad.
    init_angle_std : float
        Extra joint-angle spread at initialisation, rad.
    horizon_points : int
        M, points of the energy quadrature of the free-final-time problem (4.3), with
        ``quadrature`` 'gauss': far fewer than the 101 of ch. 2, because the
        receding-horizon step only uses the plan's first ``dt``. Along the default
        primitives' plans the state at dt of these plans differs from the M = 101
        trapezoid ones by about 1e-4 rad/s (median), 100-1000 times below the process
        noise of one step (sigma_qd sqrt(dt)).
    quadrature : str
        'gauss' (Gauss-Legendre nodes and weights, the path bounds at the same nodes) or
        'trapezoid' (the thesis's rule on M uniform points); see ``CubicOCP``.
    plan_path : str
        The family of the receding-horizon plans (``CubicOCP(path=...)``): 'joint' (the
        joints' cubics of sec. 2.1.1; from rest the hand moves on an arc) or 'hand' (the
        hand's and the elbow swivel's cubics, the joints by inverse kinematics: straight hand
        paths from rest; 3D arm only). 'hand' is about 10 times the cost of a step and
        compiles for about 2.5 minutes per subject height on first use (cached); its chord
        step is the generated one, not the hand-written lane step. 'auto' (3D arm): each
        mode plans on the family whose optimal plan from the rest pose
        (``REST_POSE_Q_3D``) costs less (eq. (2.3)/(2.7); a failed solve counts as
        infinite; hand plans only when cheaper by ``AUTO_MARGIN``, 1 %, not for a tie): a
        straight line where it is cheap, the joints' arc for a reach around the shoulder
        (behind and overhead, where the straight line passes the shoulder at the elbow's
        flexion bound); ``Recognizer.mode_families`` lists the choice. 'both' (3D arm):
        the family as a second discrete state beside the mode: each mode plans on both
        families, except where its optimal hand plan from rest fails or runs to within
        ``BOTH_TF_MARGIN`` of tf's upper bound (no interior optimum), and the published
        posterior of a mode is the sum over its families; a switch into a mode draws its
        family uniformly, and a mode keeps its family while it lasts (eq. (4.2) over
        modes, :func:`family_switching`).
    tf_min_s : float
        Lower bound on the planned duration tf. Near the target the free-final-time
        optimum runs into this bound; 0.1 s (rather than the 0.05 s of ch. 2) keeps the
        Newton systems well conditioned there.
    solver_tiers : tuple of str
        The solver tiers of the receding-horizon transition, in the order they run
        (:mod:`ocr_nodes.core.recognition.transition`): ``'chord'`` (chord-Newton steps
        from inherited Newton matrices), ``'newton'`` (a few batched Newton iterations),
        ``'exact'`` (the forward solver to full tolerance; must be last). ``('exact',)``
        solves every particle exactly.
    chord_steps : int
        Gradient evaluations per chord solve of the ``'chord'`` tier (at least 2).
    newton_iterations : int
        Newton iterations per solve of the ``'newton'`` tier (at least 1), which also
        solves the chord tier's representatives: enough that at 7 Hz, where plans change
        most between frames, the exact tier is left a small share of the solves
        (``exact_fallback_share``, ``ocr bench recognizer``).
    solver_threads : int
        Threads of the chord tier's solves (at least 1). More than 1 lowers the step's wall
        time for one body per process on otherwise free cores, not its CPU time: where
        several recognizers share the cores (one process per body), keep 1.
    path_points : int
        Points of the predicted hand path under the MAP mode.
    path_horizon_s : float
        Look-ahead of the predicted hand path (s; clipped to the plan's tf).
    rest_mode : bool
        Append the rest mode (``primitives.REST_MODE``: a reach to the hand of the relaxed
        stance ``REST_POSE_Q_3D``) to the library's modes, so that rest and the returns to
        it are modelled; the library's modes keep their names and indices.
    rest_target_m : tuple of float or None
        The rest mode's target, hand relative to the shoulder in the body frame (m);
        None = the hand of ``REST_POSE_Q_3D`` on the subject's arm.
    evidence_rate_hz : float or None
        Optional tempering for trackers whose residuals are correlated from frame to frame
        (heavy smoothing): a frame ``dt`` after the previous one enters the likelihood with
        the exponent ``min(1, evidence_rate_hz * dt)``, so that a second of fast frames
        carries the evidence of a second at this rate. None (default) = every frame at full
        weight, eq. (4.7) as it is: on simulated 120 Hz streams with white noise, tempering
        at 30 Hz lowered the accuracy (6 motions, 500 particles, scored at the 30 Hz
        instants: 95.4 % tempered, 95.9 % not, 95.6 % at 30 Hz).
    max_fold_frames : int
        Real time: the most frames of a body folded into one filter step
        (:meth:`Recognizer.step_frames`) when frames arrive while the previous step runs;
        1 = one step per frame (frames wait in the queue).
    min_particles : int
        Real time: when even folded steps cannot keep up, the particles of a body are
        reduced down to this (:class:`~ocr_nodes.core.recognition.realtime.ParticleGovernor`),
        and restored when there is room again; ``n_particles`` or more = never reduced.

    """

    n_particles: int = 1000
    resampling: str = 'systematic'
    mode_proposal: str = 'prior'
    height_m: float = None
    mass_kg: float = None
    mean_dwell_steps: float = None
    nominal_rate_hz: float = 30.0
    obs_std_m: float = 0.025
    velocity_window_s: float = 0.0
    likelihood: str = 'mixture'
    outlier_prob: float = 0.01
    outlier_volume_m3: float = 8.0
    gate_mahalanobis2: float = 100.0
    max_consecutive_rejections: int = 5
    process_std_q: float = 0.05
    process_std_qd: float = 0.6
    init_std_qd: float = 0.3
    init_swivel_std: float = 0.35
    init_angle_std: float = 0.02
    horizon_points: int = 6
    quadrature: str = 'gauss'
    plan_path: str = 'joint'
    tf_min_s: float = 0.1
    solver_tiers: tuple = ('chord', 'newton', 'exact')
    chord_steps: int = 16
    newton_iterations: int = 20
    solver_threads: int = 1
    path_points: int = 20
    path_horizon_s: float = 1.5
    rest_mode: bool = True
    rest_target_m: tuple = None
    evidence_rate_hz: float = None
    max_fold_frames: int = 8
    min_particles: int = 200

    def __post_init__(self):
        """Check the solver tiers', the plan family's and the likelihood's names."""
        check_tier_names(self.solver_tiers)
        if self.likelihood not in LIKELIHOODS:
            raise ValueError('likelihood must be one of %s, not %r'
                             % (', '.join(LIKELIHOODS), self.likelihood))
        if self.plan_path not in PLAN_PATHS:
            raise ValueError('plan_path must be one of %s, not %r'
                             % (', '.join(PLAN_PATHS), self.plan_path))
        if not (math.isfinite(self.velocity_window_s) and self.velocity_window_s >= 0.0):
            raise ValueError('velocity_window_s must be >= 0 (0 = positions only), not %r'
                             % (self.velocity_window_s,))


@dataclass(frozen=True)
class StepResult:
    """
    Output of :meth:`Recognizer.step`.

    Attributes
    ----------
    t : float
        Time of the observation (s).
    probabilities : numpy.ndarray, shape (K,)
        Posterior mode probabilities, eq. (4.11).
    map_index : int
        Most probable mode.
    ess : float
        Effective sample size after the step.
    log_likelihood : float
        log p(y_k | y_1:k-1) (NaN on prediction-only steps).
    step_time_ms : float
        Wall-clock time of the step.
    prediction_only : bool
        The observation was missing, non-finite or rejected (or a duplicate time stamp).
    reinitialised : bool
        Particles were re-drawn from this observation (all weights vanished or the track
        jumped).
    exact_fallback_share : float
        Share of the receding-horizon solves of this step that the fast tiers (chord and
        Newton, :mod:`ocr_nodes.core.recognition.transition`) did not accept and the exact
        tier (``CubicOCP.solve_batch``) had to do (0..1).
    state_estimate : numpy.ndarray, shape (2 nq,)
        State estimate, eq. (4.10) (joint angles and velocities).
    predicted_hand_path : numpy.ndarray, shape (n, 3)
        Hand positions (body frame, shoulder origin) along the plan of the most probable
        particle of the MAP mode; empty (0, 3) before a plan exists and while the
        recognizer's ``hand_paths`` is off.
    rejected : bool
        The observation was present but gated out as an outlier (in a folded step: one of
        them was).
    initialised : bool
        This step initialised the filter (first observation).
    frames : int
        Frames this step consumed (more than one for a folded step,
        :meth:`Recognizer.step_frames`).
    observations : int
        Observations in its likelihood (missing, gated-out and repeated frames are not).
    particles : int
        Particles N_s after the step.

    """

    t: float
    probabilities: np.ndarray
    map_index: int
    ess: float
    log_likelihood: float
    step_time_ms: float
    prediction_only: bool
    reinitialised: bool
    exact_fallback_share: float
    state_estimate: np.ndarray
    predicted_hand_path: np.ndarray
    rejected: bool = False
    initialised: bool = False
    frames: int = 1
    observations: int = 0
    particles: int = 0


def _unit(v):
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(norm, 1e-12)


def sample_postures_3d(params, hand, n, rng, swivel_std=0.35, angle_std=0.0):
    """
    Arm postures q of the 3D arm (appendix A) that put the hand at ``hand``.

    The elbow lies on the circle of points at L1 from the shoulder and L2 from the hand; its
    swivel angle is drawn around the circle's point nearest the direction down, slightly
    back and out (-z, -x, -y; for a hanging hand: behind and outward). The
    shoulder angles are the z-y-x Euler angles of R1 = [R1 e_x, -n_u, R1 e_x x -n_u] with
    n_u the upper-arm direction and R1 e_x the forearm-plane axis, so that eq. (A.4) holds;
    the elbow angle is in [0, pi) (flexion).

    Parameters
    ----------
    params : ArmParams
        Segment lengths L1, L2.
    hand : array_like, shape (3,)
        Hand relative to the shoulder, body frame (m); pulled inside the reachable shell.
    n : int
        Number of postures.
    rng : numpy.random.Generator
        Source of the swivel angles.
    swivel_std : float
        Standard deviation of the swivel angle (rad).
    angle_std : float
        Extra Gaussian spread added to all four angles (rad).

    Returns
    -------
    numpy.ndarray, shape (n, 4)
        (thz, thy, thx, the).

    """
    l1, l2 = float(params.L1), float(params.L2)
    hand = np.asarray(hand, dtype=float).reshape(3)
    dist = float(np.linalg.norm(hand))
    direction = hand / dist if dist > 1e-6 else np.array([0.0, 0.0, -1.0])
    dist = min(max(dist, abs(l1 - l2) + 0.02), l1 + l2 - 0.005)
    hand = dist * direction
    along = (l1 ** 2 - l2 ** 2 + dist ** 2) / (2.0 * dist)
    radius = math.sqrt(max(l1 ** 2 - along ** 2, 0.0))
    down = np.array([-0.3, -0.3, -1.0])
    u = down - (down @ direction) * direction
    if np.linalg.norm(u) < 1e-6:
        u = np.array([1.0, 0.0, 0.0]) - direction[0] * direction
    u = _unit(u)
    v = np.cross(direction, u)
    phi = swivel_std * rng.standard_normal(n)
    elbow = along * direction + radius * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)
    n_u = _unit(elbow)
    n_f = _unit(hand[None, :] - elbow)
    cos_e = np.clip(np.sum(n_u * n_f, axis=1), -1.0, 1.0)
    perp = n_f - cos_e[:, None] * n_u
    sin_e = np.linalg.norm(perp, axis=1)
    the = np.arctan2(sin_e, cos_e)
    fallback = np.cross(n_u, np.array([0.0, 0.0, 1.0]))
    fallback = np.where(np.linalg.norm(fallback, axis=1, keepdims=True) < 1e-6,
                        np.array([1.0, 0.0, 0.0]), fallback)
    rx = np.where(sin_e[:, None] > 1e-6, perp / np.maximum(sin_e, 1e-12)[:, None],
                  _unit(fallback))
    ry = -n_u
    rz = np.cross(rx, ry)
    rot = np.stack([rx, ry, rz], axis=-1)
    thy = np.arctan2(-rot[:, 2, 0], np.hypot(rot[:, 0, 0], rot[:, 1, 0]))
    thz = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    thx = np.arctan2(rot[:, 2, 1], rot[:, 2, 2])
    q = np.stack([thz, thy, thx, the], axis=1)
    if angle_std > 0.0:
        q = q + angle_std * rng.standard_normal(q.shape)
    return q


def sample_postures_2d(params, hand, n, rng, angle_std=0.0):
    """
    Postures (th1, th2) of the planar arm (eq. (B.1)) with the hand at ``hand`` = (x, z).

    The elbow-flexed branch (th2 >= 0) is used.

    Parameters
    ----------
    params : ArmParams
        Segment lengths L1, L2.
    hand : array_like, shape (2,)
        Hand (x, z) relative to the shoulder (m); pulled inside the reachable annulus.
    n : int
        Number of postures.
    rng : numpy.random.Generator
        Source of the angle spread.
    angle_std : float
        Gaussian spread added to both angles (rad).

    Returns
    -------
    numpy.ndarray, shape (n, 2)

    """
    l1, l2 = float(params.L1), float(params.L2)
    hand = np.asarray(hand, dtype=float).reshape(2)
    dist = float(np.linalg.norm(hand))
    direction = hand / dist if dist > 1e-6 else np.array([0.0, -1.0])
    dist = min(max(dist, abs(l1 - l2) + 0.02), l1 + l2 - 0.005)
    cos2 = np.clip((dist ** 2 - l1 ** 2 - l2 ** 2) / (2.0 * l1 * l2), -1.0, 1.0)
    th2 = math.acos(cos2)
    th1 = (math.atan2(-direction[1], -direction[0])
           - math.atan2(l2 * math.sin(th2), l1 + l2 * math.cos(th2)))
    q = np.tile([th1, th2], (n, 1))
    if angle_std > 0.0:
        q = q + angle_std * rng.standard_normal(q.shape)
    return q


class ArmSwitchingModel:
    """
    The hybrid arm model of eqs. (4.5)-(4.7) in the interface of the generic filter.

    Parameters
    ----------
    arm : Arm3D or Arm2D
        Arm model (numpy ``fk`` for g).
    transition : RecedingHorizonTransition
        F(x, m) of eq. (4.4).
    switching : callable
        ``switching(dt) -> (K, K)`` row-stochastic mode transition matrix of eq. (4.2) for
        an interval dt (s) between frames.
    config : RecognizerConfig
        Noise and initialisation settings.
    initial_modes : sequence of int, optional
        The modes (re-)initialised particles take in turn; default every mode in turn
        (``Recognizer`` passes one family at a time of each mode, so that a mode planned on
        two families starts with the prior of a mode planned on one).

    """

    def __init__(self, arm, transition, switching, config, initial_modes=None):
        self.arm = arm
        self.transition = transition
        self.config = config
        self.nq = int(arm.nq)
        self.state_dim = 2 * self.nq
        self.n_modes = int(transition.n_modes)
        self.initial_modes = (np.arange(self.n_modes) if initial_modes is None
                              else np.asarray(initial_modes, dtype=int))
        self._switching = switching
        self._switching_cache = (None, None)
        self.dt = 1.0 / float(config.nominal_rate_hz)
        self._noise_std = np.r_[np.full(self.nq, float(config.process_std_q)),
                                np.full(self.nq, float(config.process_std_qd))]

    def switching_matrix(self):
        """Return P[j, i] = P(m_k+1 = i | m_k = j), eq. (4.2), for the current interval dt."""
        if self._switching_cache[0] != self.dt:
            self._switching_cache = (self.dt, np.asarray(self._switching(self.dt), dtype=float))
        return self._switching_cache[1]

    def process_noise_chol(self):
        """Return the Cholesky factor of Sigma_w = diag(sigma^2) dt, eq. (4.6)."""
        return np.diag(self._noise_std * math.sqrt(max(self.dt, 0.0)))

    def predict(self, states, modes, memory):
        """Conditional expected states F(x, m) (eq. (4.12)), memory and solver info."""
        return self.transition(states, modes, memory, self.dt)

    def predict_path(self, states, modes, memory, offsets):
        """
        Conditional expected states at several times within one interval (eq. (4.12)).

        One receding-horizon solve per particle for the interval ``dt`` (the last offset),
        then its plan evaluated at every offset: the prediction of a folded step
        (:meth:`IMMAuxiliaryParticleFilter.step_many`).

        Parameters
        ----------
        states : numpy.ndarray, shape (N, 2 nq)
            x_k.
        modes : numpy.ndarray of int, shape (N,)
            m_k+1.
        memory : dict or None
            Per-particle memory of the transition.
        offsets : numpy.ndarray, shape (K,)
            Times after the step's start (s); the last is ``self.dt``.

        Returns
        -------
        (numpy.ndarray (N, K, 2 nq), dict, dict)
            Paths (NaN rows where the transition failed), memory and solver info.

        """
        x_next, memory, info = self.transition(states, modes, memory, self.dt)
        paths = self.transition.plan_states(memory, offsets)
        paths[:, -1] = x_next
        paths[~np.all(np.isfinite(x_next), axis=1)] = np.nan
        return paths, memory, info

    def observe(self, states):
        """
        Return g(x): the hand relative to the shoulder (eq. (4.1), (A.5)).

        With ``velocity_window_s`` also the hand's velocity J(q) qd, after the position.
        """
        states = np.asarray(states)
        q = states[:, :self.nq]
        if not self.config.velocity_window_s:
            return self.arm.fk(q)
        return np.hstack(self.arm.hand_and_velocity(q, states[:, self.nq:]))

    def sample_initial(self, n, rng, y):
        """Particles from the observation: IK with a plausible elbow, velocities near 0."""
        cfg = self.config
        y = np.asarray(y, dtype=float)[:2 if self.nq == 2 else 3]     # the hand position
        if self.nq == 4:
            q = sample_postures_3d(self.arm.params, y, n, rng, cfg.init_swivel_std,
                                   cfg.init_angle_std)
        else:
            q = sample_postures_2d(self.arm.params, y, n, rng, cfg.init_angle_std)
        qd = float(cfg.init_std_qd) * rng.standard_normal((n, self.nq))
        modes = self.initial_modes[np.arange(n) % self.initial_modes.size]
        return np.hstack([q, qd]), modes, self.transition.initial_memory(n)


def rest_target(arm):
    """
    Hand of the relaxed stance (``REST_POSE_Q_3D`` / ``_2D``), the rest mode's target.

    Parameters
    ----------
    arm : Arm3D or Arm2D
        Arm model (its segment lengths scale the pose).

    Returns
    -------
    numpy.ndarray, shape (3,) or (2,)
        Hand relative to the shoulder, body frame (m).

    """
    pose = REST_POSE_Q_3D if arm.nq == 4 else REST_POSE_Q_2D
    return np.asarray(arm.fk(np.asarray([pose], dtype=float)), dtype=float).reshape(-1)


def family_switching(matrix, mode_of):
    """
    Switching matrix over (mode, family) pairs from the modes' matrix of eq. (4.2).

    A switch into mode i draws one of its families uniformly; staying in a mode keeps the
    family (a person does not change how they move to a goal halfway there). With
    ``P`` the modes' matrix over the interval, the pair (j, f) goes to (i, g) with
    probability ``P[j, i] / n_i`` for i != j, to itself with ``P[j, j]``, and never to
    (j, g != f); rows sum to one. (Over an interval of several steps this is not the power
    of the one-step pair matrix, which would let a switch away and back change the family;
    it keeps the modes' marginal chain exactly eq. (4.2)'s.)

    Parameters
    ----------
    matrix : numpy.ndarray, shape (K, K)
        ``P[j, i] = P(m_k = i | m_k-1 = j)`` of the modes.
    mode_of : numpy.ndarray of int, shape (K2,)
        The mode of each pair, every mode at least once.

    Returns
    -------
    numpy.ndarray, shape (K2, K2)
        Row-stochastic matrix over the pairs.

    """
    matrix = np.asarray(matrix, dtype=float)
    mode_of = np.asarray(mode_of, dtype=int)
    counts = np.bincount(mode_of, minlength=matrix.shape[0]).astype(float)
    out = matrix[np.ix_(mode_of, mode_of)] / counts[mode_of][None, :]
    same = mode_of[:, None] == mode_of[None, :]
    out[same] = 0.0
    out[np.diag_indices_from(out)] = matrix[mode_of, mode_of]
    return out


def build_ocps(arm, library, horizon_points=RecognizerConfig.horizon_points,
               tf_min_s=RecognizerConfig.tf_min_s, tf_max_s=4.0,
               quadrature=RecognizerConfig.quadrature, path=RecognizerConfig.plan_path):
    """
    Build the forward optimal control problems of a library's actions (once).

    Parameters
    ----------
    arm : Arm3D or Arm2D
        Arm model.
    library : PrimitiveLibrary
        Its actions select the cost structures.
    horizon_points : int
        M of eq. (4.3).
    tf_min_s, tf_max_s : float
        Bounds of the planned duration tf (s).
    quadrature : str
        Quadrature of the energy integral ('gauss' or 'trapezoid', see ``CubicOCP``).
    path : str
        Family of the plans ('joint' or 'hand', see ``CubicOCP``).

    Returns
    -------
    dict
        action -> CubicOCP.

    """
    from ocr_nodes.core.ocp.cubic import CubicOCP
    return {action: CubicOCP(arm, action=action, M=int(horizon_points),
                             tf_bounds=(float(tf_min_s), float(tf_max_s)),
                             quadrature=quadrature, path=path)
            for action in sorted({p.action for p in library.primitives})}


def observation_noise(config, hand_dim):
    """
    Build the observation noise of eq. (4.1) for a recognizer's settings.

    Parameters
    ----------
    config : RecognizerConfig
        ``obs_std_m``, ``likelihood``, ``outlier_prob``, ``outlier_volume_m3`` and
        ``velocity_window_s``.
    hand_dim : int
        3 (3D arm) or 2 (planar arm).

    Returns
    -------
    ObservationNoise
        Isotropic on the hand position; with ``velocity_window_s`` on the position and the
        window's velocity, whose noise is that of a difference of two positions.

    """
    std = float(config.obs_std_m)
    kwargs = {'kind': config.likelihood, 'outlier_prob': config.outlier_prob}
    window = float(config.velocity_window_s)
    if not window:
        return ObservationNoise.isotropic(std, hand_dim, outlier_volume=config.outlier_volume_m3,
                                          **kwargs)
    variances = [std ** 2] * hand_dim + [2.0 * (std / window) ** 2] * hand_dim
    return ObservationNoise(cov=tuple(tuple(row) for row in np.diag(variances).tolist()),
                            outlier_volume=float(config.outlier_volume_m3) ** 2, **kwargs)


class Recognizer:
    """
    Online mode recognizer: the particle filter of sec. 4.2 on the arm model.

    Parameters
    ----------
    library : PrimitiveLibrary
        The primitives (modes).
    config : RecognizerConfig, optional
        Settings.
    rng : numpy.random.Generator, optional
        Source of all randomness (default: seed 0).
    arm : Arm3D or Arm2D, optional
        Prebuilt arm (must match the subject settings); built from the config otherwise.
    ocps : dict, optional
        Prebuilt action -> CubicOCP for ``arm`` (building is the slow part; share them).
    mode_families : tuple, optional
        Each mode's families of plans, as :attr:`mode_families` of a recognizer of the same
        library, config and arm (choosing them for 'auto' and 'both' solves each mode's
        plans from rest); chosen here otherwise.

    Attributes
    ----------
    hand_paths : bool
        Whether each step's result carries ``predicted_hand_path`` (True; ~0.15 ms a step
        at 1000 particles): the recognizer node turns it off while no one subscribes to its
        markers.

    Notes
    -----
    Call :meth:`step` once per frame with the frame's time and the hand position relative
    to the shoulder in the body frame (3,), or ``None`` when the frame is missing.

    """

    def __init__(self, library, config=None, rng=None, arm=None, ocps=None,
                 mode_families=None):
        self.hand_paths = True
        self.config = RecognizerConfig() if config is None else config
        cfg = self.config
        self.rng = np.random.default_rng(0) if rng is None else rng
        self.height_m = float(cfg.height_m or library.subject.height_m)
        self.mass_kg = float(cfg.mass_kg or library.subject.mass_kg)
        self.arm = arm_model(library.arm, self.height_m, self.mass_kg) if arm is None else arm
        if cfg.rest_mode:
            library = with_rest_mode(library, rest_target(self.arm) if cfg.rest_target_m is None
                                     else cfg.rest_target_m)
        self.library = library
        if cfg.plan_path in MIXED_PLAN_PATHS and self.arm.nq != 4:
            raise ValueError('plan_path=%r needs the 3D arm (hand plans are 3D only)'
                             % cfg.plan_path)
        self.ocps = self._problems(library, ocps)
        self.mode_families = (self._mode_families(library) if mode_families is None
                              else tuple(tuple(f) for f in mode_families))
        if len(self.mode_families) != library.n_modes or not all(self.mode_families):
            raise ValueError('mode_families must give the families of each of the %d modes, '
                             'got %r' % (library.n_modes, self.mode_families))
        # the filter's modes: every mode on its first family, then the modes' second ones
        pairs = ([(i, fams[0]) for i, fams in enumerate(self.mode_families)]
                 + [(i, f) for i, fams in enumerate(self.mode_families) for f in fams[1:]])
        #: the library mode of each of the filter's modes (more than one per mode: 'both')
        self.filter_modes = np.array([i for i, _ in pairs], dtype=int)
        filter_library = replace(library, primitives=tuple(
            replace(library.primitives[i], name=HAND_KEY % library.primitives[i].name)
            if k >= library.n_modes else library.primitives[i]
            for k, (i, _) in enumerate(pairs)))
        keys = [self._key(library.primitives[i].action, f) for i, f in pairs]
        rest = REST_Q_3D if self.arm.nq == 4 else REST_Q_2D
        reference = np.r_[np.asarray(rest, dtype=float), np.zeros(self.arm.nq)]
        # every action's own key too: the tiers and the transition expect one per action
        used = {k: self.ocps[k]
                for k in dict.fromkeys([p.action for p in library.primitives] + keys)}
        tiers = build_tiers(cfg.solver_tiers, used, filter_library,
                            chord_steps=cfg.chord_steps,
                            newton_iterations=cfg.newton_iterations,
                            threads=cfg.solver_threads)
        self.transition = RecedingHorizonTransition(used, filter_library, reference, tiers,
                                                    mode_keys=keys)
        tau = cfg.mean_dwell_steps or library.mean_dwell_steps
        if len(pairs) == library.n_modes:
            switching = lambda dt: library.switching_matrix(tau, dt)  # noqa: E731
        else:
            switching = lambda dt: family_switching(  # noqa: E731
                library.switching_matrix(tau, dt), self.filter_modes)
        rounds = max(len(fams) for fams in self.mode_families)
        initial = [pairs.index((i, fams[r % len(fams)]))
                   for r in range(rounds) for i, fams in enumerate(self.mode_families)]
        self.model = ArmSwitchingModel(self.arm, self.transition, switching, cfg,
                                       initial_modes=initial)
        noise = observation_noise(cfg, 3 if self.arm.nq == 4 else 2)
        self.filter = IMMAuxiliaryParticleFilter(
            self.model, noise,
            FilterConfig(n_particles=cfg.n_particles, resampling=cfg.resampling,
                         mode_proposal=cfg.mode_proposal,
                         gate_mahalanobis2=cfg.gate_mahalanobis2,
                         max_consecutive_rejections=cfg.max_consecutive_rejections),
            self.rng)
        self.reset()

    def _key(self, action, family):
        """
        Return the key of an action's problem on a family of plans.

        The action itself, except the hand plans beside the joint plans of 'auto' and
        'both' (``HAND_KEY % action``).
        """
        if self.config.plan_path in MIXED_PLAN_PATHS and family == 'hand':
            return HAND_KEY % action
        return action

    def _problems(self, library, ocps):
        """Return the problems by key: the caller's and those it lacks (the rest mode's)."""
        cfg = self.config
        ocps = dict(ocps or {})
        families = ('joint', 'hand') if cfg.plan_path in MIXED_PLAN_PATHS else (cfg.plan_path,)
        for family in families:
            missing = tuple(p for p in library.primitives
                            if self._key(p.action, family) not in ocps)
            if missing:
                built = build_ocps(self.arm, replace(library, primitives=missing),
                                   cfg.horizon_points, cfg.tf_min_s, quadrature=cfg.quadrature,
                                   path=family)
                ocps.update({self._key(a, family): o for a, o in built.items()})
            other = sorted({k for k in (self._key(p.action, family) for p in library.primitives)
                            if getattr(ocps[k], 'path_family', 'joint') != family})
            if other:
                raise ValueError('the problems given for %s plan on another family than '
                                 'plan_path=%r' % (', '.join(other), cfg.plan_path))
        return ocps

    def _mode_families(self, library):
        """
        Each mode's families of plans, a tuple per mode.

        ``(plan_path,)``; for 'auto' the one whose optimal plan from rest costs less; for
        'both' the joints' and, where the optimal hand plan from rest is an interior
        optimum (solved, tf short of its bound by ``BOTH_TF_MARGIN``), the hand's.
        """
        cfg = self.config
        if cfg.plan_path not in MIXED_PLAN_PATHS:
            return tuple((cfg.plan_path,) for _ in library.primitives)
        rest = np.r_[np.asarray(REST_POSE_Q_3D, dtype=float), np.zeros(4)]
        families = ('hand',) if cfg.plan_path == 'both' else ('joint', 'hand')
        out = []
        for p in library.primitives:
            sols = {}
            for family in families:
                ocp = self.ocps[self._key(p.action, family)]
                sols[family] = ocp.solve(rest, np.asarray(p.target, dtype=float), p.w_p, p.w_v)
            hand = sols['hand']
            if cfg.plan_path == 'both':
                tf_max = self.ocps[self._key(p.action, 'hand')].tf_bounds[1]
                interior = bool(hand.success) and hand.tf < (1.0 - BOTH_TF_MARGIN) * tf_max
                out.append(('joint', 'hand') if interior else ('joint',))
                continue
            costs = [float(s.cost) if s.success else np.inf for s in (sols['joint'], hand)]
            # hand plans cost ~10x the compute: only where clearly cheaper (not for rest)
            out.append(('hand',) if costs[1] < (1.0 - AUTO_MARGIN) * costs[0] else ('joint',))
        return tuple(out)

    def _library_probabilities(self, probabilities):
        """Posterior of the library's modes: the filter's summed over each mode's families."""
        k = self.library.n_modes
        if self.filter_modes.size == k:
            return probabilities
        if self.filter.modes is None:
            return np.full(k, 1.0 / k)
        return np.bincount(self.filter_modes, weights=probabilities, minlength=k)

    @property
    def mode_names(self):
        """Mode names in index order."""
        return self.library.mode_names

    @property
    def n_modes(self):
        """Return the number of modes K."""
        return self.library.n_modes

    def reset(self):
        """Forget the track: the next observation re-initialises the particles."""
        self.filter.reset()
        self.t_prev = None
        self.last = None
        self._positions = []    # (t, hand) of the frames within the velocity's reach

    def _observation(self, t, y):
        """Return the filter's observation of a frame at time t (None when the hand is missing)."""
        if y is None:
            return None
        y = np.asarray(y, dtype=float).reshape(-1)
        if self.arm.nq == 2 and y.size == 3:
            y = y[[0, 2]]
        window = float(self.config.velocity_window_s)
        if not window:
            return y
        if not np.all(np.isfinite(y)):
            return None
        velocity = np.full(y.size, np.nan)
        # the latest earlier frame at least a window back, if it lies within two windows
        for t_j, y_j in reversed(self._positions):
            if t - t_j >= window * (1.0 - 1e-9):
                if t - t_j <= 2.0 * window:
                    velocity = (y - y_j) / (t - t_j)
                break
        self._positions = [(t_j, y_j) for t_j, y_j in self._positions
                           if 0.0 < t - t_j <= 2.0 * window] + [(t, y)]
        return np.concatenate([y, velocity])

    def _hand_path(self, probabilities):
        """Hand path of the best particle of the MAP mode (of ``probabilities``) along its plan."""
        empty = np.zeros((0, 3))
        memory = self.filter.memory
        if memory is None or self.filter.modes is None:
            return empty
        members = np.flatnonzero(
            self.filter_modes[self.filter.modes] == int(np.argmax(probabilities)))
        if members.size == 0:
            return empty
        best = members[np.argmax(self.filter.log_weights[members])]
        mode = int(self.filter.modes[best])
        origin = memory['origin'][best]
        z = memory['z'][best, mode]
        if memory['plan_mode'][best] != mode or not np.all(np.isfinite(origin)) \
                or not np.all(np.isfinite(z)):
            return empty
        times = self.model.dt + np.linspace(0.0, float(self.config.path_horizon_s),
                                            int(self.config.path_points))
        states = self.transition.planned_states(mode, origin, z, times)
        return lift_to_3d(self.arm.fk(states[:, :self.arm.nq]))

    def step(self, t, y):
        """
        Consume one frame.

        Parameters
        ----------
        t : float
            Time of the frame (s); must increase (a repeated time stamp returns the previous
            estimate, marked prediction-only).
        y : array_like, shape (3,), or None
            Hand relative to the shoulder in the body frame (m); ``None`` or NaN = missing.

        Returns
        -------
        StepResult

        """
        start = time.perf_counter()
        t = float(t)
        if self.t_prev is not None and not t > self.t_prev:
            if self.last is None:
                raise ValueError('time stamps must increase')
            return replace(self.last, t=t, prediction_only=True, reinitialised=False,
                           initialised=False, rejected=False, log_likelihood=math.nan,
                           step_time_ms=1e3 * (time.perf_counter() - start))
        dt = (1.0 / float(self.config.nominal_rate_hz) if self.t_prev is None
              else t - self.t_prev)
        self.model.dt = dt
        result = self.filter.step(self._observation(t, y), self._evidence_weights([dt])[0])
        if self.filter.initialised:
            self.t_prev = t
        return self._finish(t, result, start)

    def _finish(self, t, result, start, frames=1, observations=None, initialised=False):
        probabilities = self._library_probabilities(result.probabilities)
        out = StepResult(
            t=t, probabilities=probabilities, map_index=int(np.argmax(probabilities)),
            ess=result.ess, log_likelihood=result.log_likelihood,
            step_time_ms=1e3 * (time.perf_counter() - start),
            prediction_only=result.prediction_only, reinitialised=result.reinitialised,
            exact_fallback_share=float(result.info.get('fallback_share', 0.0)),
            state_estimate=result.state_mean,
            predicted_hand_path=(self._hand_path(probabilities) if self.hand_paths
                                 else np.zeros((0, 3))),
            rejected=result.rejected, initialised=result.initialised or initialised,
            frames=int(frames),
            observations=int(result.observations if observations is None else observations),
            particles=self.filter.n_particles)
        self.last = out
        return out

    def step_frames(self, times, observations):
        """
        Consume several frames in one filter step (a folded step).

        The frames after the previous step are folded into one step of the filter
        (:meth:`IMMAuxiliaryParticleFilter.step_many`): one receding-horizon solve per
        particle over the whole interval, every observation in the likelihood at its own
        time. A single frame is :meth:`step`. Frames before the filter is initialised are
        stepped one by one until one initialises it; frames whose time stamp does not
        increase are repeats (not observations).

        Parameters
        ----------
        times : array_like, shape (K,)
            Frame times (s), in arrival order.
        observations : sequence of K array_like (3,) or None
            Hand relative to the shoulder per frame (``None`` or NaN = missing).

        Returns
        -------
        StepResult
            The posterior after the last frame; ``frames`` = K, ``observations`` those in the
            likelihoods of the steps taken.

        """
        start = time.perf_counter()
        times = [float(t) for t in np.atleast_1d(np.asarray(times, dtype=float))]
        observations = list(observations)
        if len(times) != len(observations) or not times:
            raise ValueError('need one time per observation')
        if len(times) == 1:
            return self.step(times[0], observations[0])
        used, initialised, i = 0, False, 0
        while i < len(times) and not self.filter.initialised:
            res = self.step(times[i], observations[i])
            used, initialised, i = used + res.observations, initialised or res.initialised, i + 1
        kept_t, kept_y = [], []
        for t, y in zip(times[i:], observations[i:]):
            if t > (kept_t[-1] if kept_t else self.t_prev):
                kept_t.append(t)
                kept_y.append(self._observation(t, y))
        if not kept_t:
            if self.last is None:
                raise ValueError('time stamps must increase')
            return replace(self.last, t=times[-1], frames=len(times), observations=used,
                           initialised=initialised,
                           step_time_ms=1e3 * (time.perf_counter() - start))
        offsets = np.asarray(kept_t) - self.t_prev
        self.model.dt = float(offsets[-1])
        result = self.filter.step_many(offsets, kept_y,
                                       self._evidence_weights(np.diff(np.r_[0.0, offsets])))
        self.t_prev = kept_t[-1]
        return self._finish(kept_t[-1], result, start, frames=len(times),
                            observations=used + result.observations, initialised=initialised)

    def _evidence_weights(self, intervals):
        """Exponents min(1, evidence_rate_hz * interval) of the frames' likelihoods."""
        rate = self.config.evidence_rate_hz
        intervals = np.asarray(intervals, dtype=float)
        if not rate:
            return np.ones(intervals.size)
        return np.clip(float(rate) * intervals, 1e-3, 1.0)

    @property
    def n_particles(self):
        """Return the current number of particles N_s."""
        return self.filter.n_particles

    def resize(self, n_particles):
        """
        Change the number of particles, resampling the posterior (see ``filter.resize``).

        Parameters
        ----------
        n_particles : int
            New N_s.

        """
        self.filter.resize(n_particles)

    def run(self, times, observations):
        """
        Filter a whole track offline.

        Parameters
        ----------
        times : array_like, shape (T,)
            Frame times (s).
        observations : array_like, shape (T, 3)
            Hand relative to the shoulder per frame (NaN rows = missing).

        Returns
        -------
        list of StepResult

        """
        return [self.step(t, y) for t, y in zip(times, np.asarray(observations, dtype=float))]
