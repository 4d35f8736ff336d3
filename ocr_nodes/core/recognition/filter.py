"""
IMM-style auxiliary particle filter for switching state-space models, thesis sec. 4.2.

Model (eqs. (4.5)-(4.7)), with modes ``m`` in 0..K-1 and states ``x``:

    P(m_k = i | m_k-1 = j) = P[j, i]                      (4.5), (4.2)
    x_k ~ N(F(x_k-1, m_k), Sigma_w)                       (4.6), (4.4)
    y_k ~ p(y | g(x_k))   (Gaussian, eq. (4.7), or heavy-tailed, see ObservationNoise)

One step, given weighted particles ``{x_k^p, m_k^p, w_k^p}`` and ``y_k+1``:

Prediction stage
    1. sample ``m_hat^p ~ P[m_k^p, :]`` (mode-switching Markov chain);
    2. ``x_hat^p = F(x_k^p, m_hat^p)``, the conditional expected state (4.12).  The sets
       ``{x_k^p | m_hat^p = i}`` are the merged priors of eqs. (4.9), (4.14).

Update / resampling stage (auxiliary particle filter of Pitt and Shephard)
    1. resample ancestors ``a^r`` with ``gamma^p ~ w_k^p p(y | x_hat^p)`` (4.15);
    2. ``x_k+1^r ~ N(x_hat^(a^r), Sigma_w)``;
    3. ``w_k+1^r ~ p(y | x_k+1^r) / p(y | x_hat^(a^r))`` (4.16).

With ``mode_proposal='all'`` the prediction stage does not sample the mode: every particle
is predicted under every mode, ``x_hat^(p,i) = F(x_k^p, i)`` (N K solves), and stage 1
resamples the N K pairs with ``gamma^(p,i) ~ w_k^p P[m_k^p, i] p(y | x_hat^(p,i))``; stages 2
and 3 are as above. The target posterior is the same (the chain's probability moves from the
proposal into the weights); what changes is that a switch needs no lucky draw: the pairs
whose mode explains the observation are the ones kept, whatever the prior's share of them,
so the mode posterior has less Monte Carlo noise and follows a switch sooner, at K times the
predictions.

Estimates: state ``sum_p w^p x^p`` (4.10), mode posterior
``sum_{p: m^p = i} w^p`` (4.11), effective sample size ``1 / sum_p (w^p)^2`` and the
predictive log-likelihood ``log p(y_k | y_1:k-1)``, estimated without bias (on the linear
scale) by ``log sum_p w_k^p p(y | x_hat^p) + log mean_r w~^r`` with ``w~`` the unnormalised
second-stage weights (4.16).

Robustness: a missing (``None``, or no finite component) observation is a prediction-only
step (particles propagated through (4.6), weights kept); one with some components missing
is scored by the marginal likelihood of the others; an observation farther than a gate from
every particle's prediction is rejected the same way (and flagged); after
``max_consecutive_rejections`` rejections in a row, or if all weights vanish, the filter is
re-initialised from the observation by the model's ``sample_initial``.

The filter knows nothing about arms: it works with any model object that has

``n_modes``, ``state_dim``, ``switching_matrix() -> (K, K)`` and ``process_noise_chol() ->
(nx, nx)`` (a Cholesky factor of Sigma_w; both asked at every step), ``predict(states (N, nx),
modes (N,), memory) -> (x_hat (N, nx), memory, info dict)``, ``observe(states (N, nx)) ->
(N, ny)`` and ``sample_initial(n, rng, y) -> (states, modes, memory)``. ``memory`` is
``None``, an array with leading dimension N, or a tuple/dict of such arrays (e.g. warm
starts); the filter reorders it with the ancestors.

Folded steps (:meth:`IMMAuxiliaryParticleFilter.step_many`): when frames arrive faster
than a step can run, the K observations of one interval are folded into one step: one mode
draw and one prediction over the interval, the states at the K observation times from
``predict_path(states, modes, memory, offsets (K,)) -> (paths (N, K, nx), memory, info)``
(the model's conditional expected path; its last column is ``predict``'s state), the
process noise a Brownian motion along that path, and the likelihood of (4.15), (4.16) the
product of the K observation likelihoods. Every observation enters the likelihood; the
step costs one prediction.
"""
from dataclasses import dataclass, field, replace
from functools import cached_property
import math

import numpy as np
from scipy.special import gammaln

RESAMPLING_SCHEMES = ('systematic', 'multinomial', 'stratified')
#: ``FilterConfig.mode_proposal``: the next mode drawn from the chain (4.5) alone, or every
#: mode of every particle predicted and the pairs chosen with the observation (4.15)
MODE_PROPOSALS = ('prior', 'all')
LIKELIHOODS = ('gaussian', 'mixture', 'student_t')


def logsumexp(values):
    """
    Return log(sum(exp(values))) of a 1-D array, shifted by its maximum (float).

    ``scipy.special.logsumexp`` computes the same; its array-API dispatch costs ~150 us a
    call on 1000 weights, this ~7 us (four calls a filter step).

    Parameters
    ----------
    values : numpy.ndarray, shape (N,)
        Log values (N >= 1).

    Returns
    -------
    float
        ``-inf`` when every value is ``-inf``; ``inf`` / ``nan`` when one is.

    """
    top = np.max(values)
    if not np.isfinite(top):
        return float(top)
    return float(top + np.log(np.sum(np.exp(values - top))))


def normalise_log_weights(log_weights):
    """
    Normalise log weights with logsumexp.

    Parameters
    ----------
    log_weights : array_like, shape (N,)
        Unnormalised log weights.

    Returns
    -------
    (numpy.ndarray, float)
        Normalised log weights (``logsumexp == 0``) and the log of the normaliser
        (``-inf`` when all weights vanish, in which case the first output is all ``nan``).

    """
    log_weights = np.asarray(log_weights, dtype=float)
    total = logsumexp(log_weights) if log_weights.size else -np.inf
    if not np.isfinite(total):
        return np.full_like(log_weights, np.nan), float(total) if total == total else -np.inf
    return log_weights - total, float(total)


def effective_sample_size(log_weights):
    """
    Effective sample size ``1 / sum w^2`` of normalised log weights (Kong's estimate).

    Parameters
    ----------
    log_weights : array_like, shape (N,)
        Log weights (normalised or not).

    Returns
    -------
    float
        ESS in [1, N].

    """
    normed, _ = normalise_log_weights(log_weights)
    return float(np.exp(-logsumexp(2.0 * normed)))


def _uniform_positions(offsets, n):
    return (np.arange(n) + offsets) / n


def _search(weights, positions):
    cdf = np.cumsum(np.asarray(weights, dtype=float))
    cdf /= cdf[-1]
    cdf[-1] = 1.0
    return np.minimum(np.searchsorted(cdf, positions, side='right'), len(cdf) - 1)


def multinomial_resample(weights, n, rng):
    """
    Multinomial resampling: ``n`` i.i.d. draws from the categorical ``weights``.

    Parameters
    ----------
    weights : array_like, shape (M,)
        Non-negative weights (need not sum to one).
    n : int
        Number of ancestors to draw.
    rng : numpy.random.Generator
        Source of the uniforms.

    Returns
    -------
    numpy.ndarray
        Ancestor indices, shape (n,), int.

    """
    return _search(weights, np.sort(rng.random(n)))


def stratified_resample(weights, n, rng):
    """
    Stratified resampling: one uniform draw in each of the ``n`` strata [i/n, (i+1)/n).

    Parameters
    ----------
    weights : array_like, shape (M,)
        Non-negative weights (need not sum to one).
    n : int
        Number of ancestors to draw.
    rng : numpy.random.Generator
        Source of the uniforms.

    Returns
    -------
    numpy.ndarray
        Ancestor indices, shape (n,), int, non-decreasing.

    """
    return _search(weights, _uniform_positions(rng.random(n), n))


def systematic_resample(weights, n, rng):
    """
    Systematic resampling: one uniform offset shared by ``n`` equally spaced positions.

    Each index ``p`` is drawn ``floor(n w_p)`` or ``ceil(n w_p)`` times.

    Parameters
    ----------
    weights : array_like, shape (M,)
        Non-negative weights (need not sum to one).
    n : int
        Number of ancestors to draw.
    rng : numpy.random.Generator
        Source of the single uniform offset.

    Returns
    -------
    numpy.ndarray
        Ancestor indices, shape (n,), int, non-decreasing.

    """
    return _search(weights, _uniform_positions(rng.random(), n))


_RESAMPLERS = {'systematic': systematic_resample, 'multinomial': multinomial_resample,
               'stratified': stratified_resample}


def resample(weights, n, rng, scheme='systematic'):
    """
    Draw ``n`` ancestor indices with the named scheme (see the ``*_resample`` functions).

    Parameters
    ----------
    weights : array_like, shape (M,)
        Non-negative weights (need not sum to one).
    n : int
        Number of ancestors to draw.
    rng : numpy.random.Generator
        Source of randomness.
    scheme : str
        One of ``RESAMPLING_SCHEMES``.

    Returns
    -------
    numpy.ndarray

    """
    try:
        return _RESAMPLERS[scheme](weights, n, rng)
    except KeyError:
        raise ValueError('unknown resampling scheme %r (use one of %s)'
                         % (scheme, ', '.join(RESAMPLING_SCHEMES))) from None


def sample_modes(modes, transition, rng):
    """
    Draw the next mode of each particle from the Markov chain, step 1 of sec. 4.2.

    Parameters
    ----------
    modes : array_like of int, shape (N,)
        Current modes ``m_k``.
    transition : array_like, shape (K, K)
        Row-stochastic ``P[j, i] = P(m_k+1 = i | m_k = j)`` (eq. (4.2)).
    rng : numpy.random.Generator
        Source of the uniforms.

    Returns
    -------
    numpy.ndarray
        ``m_hat_k+1``, shape (N,), int.

    """
    modes = np.asarray(modes, dtype=int)
    cdf = np.cumsum(np.asarray(transition, dtype=float), axis=1)[modes]
    u = rng.random(modes.shape[0]) * cdf[:, -1]
    return np.minimum((u[:, None] >= cdf).sum(axis=1), cdf.shape[1] - 1)


@dataclass(frozen=True)
class ObservationNoise:
    """
    Observation noise ``y = g(x) + n``, eq. (4.1), with an optional heavy tail.

    Attributes
    ----------
    cov : tuple of tuples
        Covariance Sigma_n of the Gaussian part (ny x ny), e.g. m^2.
    kind : str
        ``'gaussian'`` (eq. (4.7)); ``'mixture'``: ``(1 - eps) N(g(x), Sigma_n) + eps U``
        with ``U`` a uniform density ``1 / outlier_volume`` (an outlier model for tracker
        glitches); ``'student_t'``: multivariate t with ``dof`` degrees of freedom and scale
        Sigma_n.
    outlier_prob : float
        eps of the mixture.
    outlier_volume : float
        Volume of the region outliers fall in (m^3 for a 3D hand point).
    dof : float
        Degrees of freedom of the Student-t.

    An observation with some components missing (NaN) is scored by the marginal of the
    others (:meth:`marginal`).

    """

    cov: tuple
    kind: str = 'gaussian'
    outlier_prob: float = 0.01
    outlier_volume: float = 8.0
    dof: float = 4.0

    def __post_init__(self):
        """Validate the parameters."""
        cov = np.atleast_2d(np.asarray(self.cov, dtype=float))
        if cov.shape[0] != cov.shape[1]:
            raise ValueError('observation covariance must be square, got %s' % (cov.shape,))
        if self.kind not in LIKELIHOODS:
            raise ValueError('unknown likelihood %r (use one of %s)'
                             % (self.kind, ', '.join(LIKELIHOODS)))
        np.linalg.cholesky(cov)  # raises if not positive definite
        if self.kind == 'mixture' and not 0.0 < self.outlier_prob < 1.0:
            raise ValueError('outlier_prob must be in (0, 1)')
        if self.kind == 'student_t' and not self.dof > 0.0:
            raise ValueError('dof must be > 0')

    @classmethod
    def isotropic(cls, std, dim, **kwargs):
        """
        Build an isotropic noise model ``Sigma_n = std^2 I``.

        Parameters
        ----------
        std : float
            Standard deviation per axis.
        dim : int
            Observation dimension.
        **kwargs
            Other attributes (kind, outlier_prob, ...).

        Returns
        -------
        ObservationNoise

        """
        cov = (float(std) ** 2 * np.eye(int(dim))).tolist()
        return cls(cov=tuple(tuple(row) for row in cov), **kwargs)

    @cached_property
    def dim(self):
        """Observation dimension ny."""
        return int(np.atleast_2d(np.asarray(self.cov)).shape[0])

    @cached_property
    def _factors(self):
        """L^-T and log det Sigma_n for L L^T = Sigma_n, once (asked at every step)."""
        chol = np.linalg.cholesky(np.atleast_2d(np.asarray(self.cov, dtype=float)))
        return np.linalg.inv(chol).T, 2.0 * np.sum(np.log(np.diag(chol)))

    def marginal(self, present):
        """
        Noise of the present components of an observation (the others missing).

        The Gaussian's and the Student t's marginals keep the sub-block of Sigma_n (and the
        degrees of freedom); the mixture's uniform outliers, spread over a cube of
        ``outlier_volume`` in ny dimensions, have the marginal density over the cube's
        k-dimensional face, ``1 / outlier_volume^(k / ny)``.

        Parameters
        ----------
        present : array_like of bool, shape (ny,)
            The components observed.

        Returns
        -------
        ObservationNoise
            Over the k present components.

        Raises
        ------
        ValueError
            When no component is present, or ``present`` has not ny entries.

        """
        present = np.asarray(present, dtype=bool).reshape(-1)
        if present.size != self.dim or not np.any(present):
            raise ValueError('need a mask of %d components with one present at least, got %s'
                             % (self.dim, present.tolist()))
        cov = np.atleast_2d(np.asarray(self.cov, dtype=float))[np.ix_(present, present)]
        return replace(self, cov=tuple(tuple(row) for row in cov.tolist()),
                       outlier_volume=float(self.outlier_volume) ** (
                           np.count_nonzero(present) / present.size))

    def mahalanobis2(self, residuals):
        """
        Squared Mahalanobis distances ``r^T Sigma_n^-1 r``.

        Parameters
        ----------
        residuals : array_like, shape (N, ny)
            ``y - g(x)``.

        Returns
        -------
        numpy.ndarray, shape (N,)

        """
        residuals = np.atleast_2d(np.asarray(residuals, dtype=float))
        # L^-1 r for every row, as one (N, ny) @ (ny, ny) product (np.linalg.solve on the
        # transposed residuals takes ~120 us for 1000 particles, this ~10 us)
        solved = residuals @ self._factors[0]
        return np.sum(solved * solved, axis=1)

    def logpdf(self, residuals):
        """
        Log density of the residuals ``y - g(x)``, eq. (4.7) or its heavy-tailed variant.

        Parameters
        ----------
        residuals : array_like, shape (N, ny)
            ``y - g(x)``.

        Returns
        -------
        numpy.ndarray, shape (N,)

        """
        return self.logpdf_mahalanobis2(self.mahalanobis2(residuals))

    def logpdf_mahalanobis2(self, d2):
        """
        Log density of residuals given their squared Mahalanobis distances (:meth:`logpdf`).

        Parameters
        ----------
        d2 : numpy.ndarray, shape (N,)
            ``r^T Sigma_n^-1 r`` (:meth:`mahalanobis2`).

        Returns
        -------
        numpy.ndarray, shape (N,)

        """
        ny = self.dim
        log_det = self._factors[1]
        if self.kind == 'student_t':
            nu = float(self.dof)
            return (gammaln(0.5 * (nu + ny)) - gammaln(0.5 * nu)
                    - 0.5 * ny * math.log(nu * math.pi) - 0.5 * log_det
                    - 0.5 * (nu + ny) * np.log1p(d2 / nu))
        gauss = -0.5 * (d2 + ny * math.log(2.0 * math.pi) + log_det)
        if self.kind == 'gaussian':
            return gauss
        eps = float(self.outlier_prob)
        return np.logaddexp(math.log1p(-eps) + gauss,
                            math.log(eps) - math.log(self.outlier_volume))


@dataclass(frozen=True)
class FilterConfig:
    """
    Settings of :class:`IMMAuxiliaryParticleFilter`.

    No defaults: the caller chooses (the recognizer passes those of its
    :class:`~ocr_nodes.core.recognition.recognizer.RecognizerConfig`).

    Attributes
    ----------
    n_particles : int
        Number of particles N_s.
    resampling : str
        Resampling scheme of step 1 of the update stage (eq. (4.15)).
    gate_mahalanobis2 : float
        An observation whose squared Mahalanobis distance (under Sigma_n) to every
        particle's prediction exceeds this is rejected as an outlier (prediction-only step).
        ``inf`` disables gating.
    max_consecutive_rejections : int
        Re-initialise from the observation after this many rejected frames in a row.
    mode_proposal : str
        'prior' (the next mode sampled from the chain, sec. 4.2; the default) or 'all' (every
        mode predicted for every particle, the pairs resampled with the observation; see the
        module docstring).

    """

    n_particles: int
    resampling: str
    gate_mahalanobis2: float
    max_consecutive_rejections: int
    mode_proposal: str = 'prior'

    def __post_init__(self):
        """Validate the settings."""
        if int(self.n_particles) < 1:
            raise ValueError('n_particles must be >= 1')
        if self.resampling not in RESAMPLING_SCHEMES:
            raise ValueError('unknown resampling scheme %r (use one of %s)'
                             % (self.resampling, ', '.join(RESAMPLING_SCHEMES)))
        if not self.gate_mahalanobis2 > 0.0:
            raise ValueError('gate_mahalanobis2 must be > 0')
        if int(self.max_consecutive_rejections) < 1:
            raise ValueError('max_consecutive_rejections must be >= 1')
        if self.mode_proposal not in MODE_PROPOSALS:
            raise ValueError('unknown mode proposal %r (use one of %s)'
                             % (self.mode_proposal, ', '.join(MODE_PROPOSALS)))


@dataclass(frozen=True)
class FilterStep:
    """
    Result of one :meth:`IMMAuxiliaryParticleFilter.step`.

    Attributes
    ----------
    probabilities : numpy.ndarray, shape (K,)
        Posterior mode probabilities, eq. (4.11).
    map_index : int
        Index of the most probable mode.
    state_mean : numpy.ndarray, shape (nx,)
        State estimate, eq. (4.10) (``nan`` before the first observation).
    ess : float
        Effective sample size after the step.
    log_likelihood : float
        ``log p(y_k | y_1:k-1)`` (``nan`` on prediction-only steps).
    prediction_only : bool
        The observation was missing, non-finite or rejected.
    rejected : bool
        The observation was present but gated out as an outlier.
    reinitialised : bool
        The particles were re-drawn from this observation (weights vanished or too many
        rejections in a row).
    initialised : bool
        This step initialised the filter from its first observation.
    info : dict
        Model diagnostics from ``predict`` (e.g. solver statistics).
    observations : int
        Observations in the likelihood of this step (0 on prediction-only steps; up to K
        for :meth:`IMMAuxiliaryParticleFilter.step_many`; 1 when it (re-)initialised).
    frames : int
        Frames (observations, missing ones included) this step consumed.
    rejected_observations : int
        Observations of this step gated out as outliers.

    """

    probabilities: np.ndarray
    map_index: int
    state_mean: np.ndarray
    ess: float
    log_likelihood: float
    prediction_only: bool
    rejected: bool = False
    reinitialised: bool = False
    initialised: bool = False
    info: dict = field(default_factory=dict)
    observations: int = 0
    frames: int = 1
    rejected_observations: int = 0


def take_memory(memory, index):
    """
    Reorder per-particle memory (array, tuple/list or dict of arrays) by ``index``.

    Parameters
    ----------
    memory : None, numpy.ndarray, tuple, list or dict
        Per-particle memory; arrays have the particle index first.
    index : array_like of int
        Ancestor indices.

    Returns
    -------
    Same structure with every array indexed along its first axis.

    """
    if memory is None:
        return None
    if isinstance(memory, dict):
        return {key: take_memory(value, index) for key, value in memory.items()}
    if isinstance(memory, (tuple, list)):
        return type(memory)(take_memory(value, index) for value in memory)
    return np.asarray(memory)[index]


def _finite_or_minus_inf(log_values):
    log_values = np.asarray(log_values, dtype=float)
    return np.where(np.isnan(log_values), -np.inf, log_values)


def _missing(y):
    """Whether an observation is missing: None, empty, or without a finite component."""
    if y is None:
        return True
    y = np.asarray(y, dtype=float)
    return y.size == 0 or not np.any(np.isfinite(y))


def _complete(y):
    """Whether every component of a present observation is finite."""
    return bool(np.all(np.isfinite(y)))


class IMMAuxiliaryParticleFilter:
    """
    IMM-style auxiliary particle filter of sec. 4.2 (see the module docstring).

    Parameters
    ----------
    model : object
        Switching state-space model (interface in the module docstring).
    noise : ObservationNoise
        Observation likelihood p(y | x).
    config : FilterConfig
    rng : numpy.random.Generator
        The only source of randomness: the same seed gives the same output.

    """

    def __init__(self, model, noise, config, rng):
        self.model = model
        self.noise = noise
        self._marginals = {}
        self._checked = None            # the switching matrix last checked (_switching)
        self.config = config
        self.rng = rng
        self._switching()
        self.reset()

    def _switching(self):
        """Return the model's mode transition matrix for this step, checked."""
        raw = self.model.switching_matrix()
        if raw is self._checked:        # the model's cached array, checked before
            return raw
        matrix = np.asarray(raw, dtype=float)
        k = int(self.model.n_modes)
        if matrix.shape != (k, k):
            raise ValueError('switching matrix has shape %s, expected (%d, %d)'
                             % (matrix.shape, k, k))
        if not np.allclose(matrix.sum(axis=1), 1.0, atol=1e-9):
            raise ValueError('switching matrix rows must sum to 1')
        if matrix is raw:
            self._checked = raw
        return matrix

    # ---------------------------------------------------------------- state access
    @property
    def n_particles(self):
        """Return the number of particles."""
        return int(self.config.n_particles)

    @property
    def initialised(self):
        """Tell whether particles exist (first observation seen, or reset with states)."""
        return self.states is not None

    @property
    def weights(self):
        """Normalised weights, shape (N,)."""
        return np.exp(self.log_weights)

    def reset(self, states=None, modes=None, memory=None):
        """
        Forget everything; optionally start from given particles (equal weights).

        Parameters
        ----------
        states : array_like, shape (N, nx), optional
            Initial particles; without them the first observation initialises the filter
            through ``model.sample_initial``.
        modes : array_like of int, shape (N,), optional
            Their modes (default: spread evenly over the K modes).
        memory : optional
            Per-particle model memory.

        """
        self.rejections = 0
        self.steps = 0
        n = self.n_particles
        self.log_weights = np.full(n, -math.log(n))
        self.ancestors = np.arange(n)
        if states is None:
            self.states, self.modes, self.memory = None, None, None
            return
        states = np.asarray(states, dtype=float)
        if states.shape != (n, int(self.model.state_dim)):
            raise ValueError('states must have shape (%d, %d), got %s'
                             % (n, int(self.model.state_dim), states.shape))
        self.states = states.copy()
        self.modes = (np.arange(n) % int(self.model.n_modes) if modes is None
                      else np.asarray(modes, dtype=int).copy())
        self.memory = memory

    # ---------------------------------------------------------------- estimates
    def mode_probabilities(self):
        """Posterior mode probabilities, eq. (4.11), shape (K,)."""
        k = int(self.model.n_modes)
        if self.modes is None:
            return np.full(k, 1.0 / k)
        probs = np.bincount(self.modes, weights=self.weights, minlength=k)
        return probs / probs.sum()

    def state_mean(self):
        """State estimate, eq. (4.10), shape (nx,)."""
        if self.states is None:
            return np.full(int(self.model.state_dim), np.nan)
        return self.weights @ self.states

    def _result(self, log_likelihood, prediction_only, rejected=False, reinitialised=False,
                initialised=False, info=None, observations=0, frames=1,
                rejected_observations=None):
        probs = self.mode_probabilities()
        ess = (effective_sample_size(self.log_weights) if self.states is not None
               else float(self.n_particles))
        return FilterStep(probabilities=probs, map_index=int(np.argmax(probs)),
                          state_mean=self.state_mean(), ess=ess,
                          log_likelihood=float(log_likelihood),
                          prediction_only=bool(prediction_only), rejected=bool(rejected),
                          reinitialised=bool(reinitialised), initialised=bool(initialised),
                          info=dict(info or {}), observations=int(observations),
                          frames=int(frames),
                          rejected_observations=int(rejected if rejected_observations is None
                                                    else rejected_observations))

    # ---------------------------------------------------------------- stages
    def _initialise_from(self, y):
        n = self.n_particles
        states, modes, memory = self.model.sample_initial(n, self.rng, y)
        self.states = np.asarray(states, dtype=float)
        self.modes = np.asarray(modes, dtype=int)
        self.memory = memory
        self.ancestors = np.arange(n)
        self.rejections = 0
        y = np.asarray(y, dtype=float).reshape(-1)
        present = np.isfinite(y)
        predicted = np.asarray(self.model.observe(self.states), dtype=float)
        log_lik = _finite_or_minus_inf(self._noise_of(y).logpdf(
            y[present][None, :] - predicted[:, present]))
        self.log_weights, total = normalise_log_weights(log_lik)
        if not np.all(np.isfinite(self.log_weights)):
            self.log_weights = np.full(n, -math.log(n))
            return -np.inf
        return total - math.log(n)

    def _propagate_noise(self, means):
        # asked every step: the model may scale Sigma_w with a varying sampling interval
        chol = np.atleast_2d(np.asarray(self.model.process_noise_chol(), dtype=float))
        if not np.any(chol):
            return means.copy()
        eps = self.rng.standard_normal(means.shape)
        return means + eps @ chol.T

    def step(self, y, evidence_weight=1.0):
        """
        Consume one observation (or ``None`` / NaN for a missing frame).

        Parameters
        ----------
        y : array_like, shape (ny,), or None
            Observation ``y_k``; ``None`` or all NaN means missing; NaN components are
            missing components (the likelihood of the others, :meth:`ObservationNoise.marginal`).
        evidence_weight : float
            Exponent lambda in (0, 1] of the observation likelihood, ``p(y | x)^lambda``
            (1: eq. (4.7) as it is; below 1 for frames closer than the time over which
            the residuals are independent, see ``RecognizerConfig.evidence_rate_hz``).

        Returns
        -------
        FilterStep

        """
        return self._step(None, [y], [float(evidence_weight)])

    def step_many(self, offsets, observations, evidence_weights=None):
        """
        Fold K observations at times within one interval into one step.

        The particles are predicted once over the whole interval: ``model.predict_path``
        gives each particle's conditional expected state at every offset (for the arm, its
        receding-horizon plan evaluated there, eq. (4.12)). The process noise of the
        interval is a Brownian motion W along the path, ``W(t_j) - W(t_j-1) ~ N(0, Sigma_w
        (t_j - t_j-1) / T)`` with ``Sigma_w`` the model's for the interval ``T = t_K``
        (so the state at ``T`` has the law of eq. (4.6) for a step of ``T``). The
        likelihood of eqs. (4.15), (4.16) is the product of the K observation likelihoods,
        each at its particle's noisy state at its time. With K = 1 and ``t_1 = T`` this is
        :meth:`step`.

        Each observation is gated on its own: one farther than the gate from every
        particle's prediction at its time is left out of the likelihood (and counted in
        ``rejected_observations``); when every present observation is missing or gated
        out, the step is prediction-only.

        Parameters
        ----------
        offsets : array_like, shape (K,)
            Times of the observations after the previous step (s), non-decreasing, > 0;
            the last is the step's interval (the model's ``dt``).
        observations : sequence of K array_like (ny,) or None
            ``y_1..y_K``; ``None`` or all NaN = missing, NaN components as in :meth:`step`.
        evidence_weights : array_like, shape (K,), optional
            Exponents of the K likelihoods (see :meth:`step`; default all 1).

        Returns
        -------
        FilterStep

        """
        offsets = np.asarray(offsets, dtype=float).reshape(-1)
        if offsets.size != len(observations) or offsets.size == 0:
            raise ValueError('need one offset per observation, got %d offsets for %d '
                             'observations' % (offsets.size, len(observations)))
        if not (offsets[0] > 0.0 and np.all(np.diff(offsets) >= 0.0)):
            raise ValueError('offsets must be positive and non-decreasing')
        weights = (np.ones(offsets.size) if evidence_weights is None
                   else np.asarray(evidence_weights, dtype=float).reshape(-1))
        if weights.size != offsets.size or not np.all((weights > 0.0) & (weights <= 1.0)):
            raise ValueError('need one evidence weight in (0, 1] per observation')
        return self._step(offsets, list(observations), list(weights))

    def _predict(self, offsets, m_hat, parents=None):
        """
        Return the expected states at the observation times (M, K, nx), memory, info.

        For the particles ``parents`` (M,; default all, in order) under the modes ``m_hat``.
        """
        states, memory = self.states, self.memory
        if parents is not None:
            states, memory = states[parents], take_memory(memory, parents)
        if offsets is None:
            x_hat, memory, info = self.model.predict(states, m_hat, memory)
            return np.asarray(x_hat, dtype=float)[:, None, :], memory, info
        paths, memory, info = self.model.predict_path(states, m_hat, memory, offsets)
        return np.asarray(paths, dtype=float), memory, info

    def _candidates(self, offsets, present):
        """
        Run the prediction stage: the candidates and their predictions.

        Returns their parents, modes and log prior weights, and their paths, memory and
        info. 'prior': one candidate per particle, its mode drawn from the chain (4.5). 'all' (with
        an observation): every particle under every mode, weighted by P[m^p, i].
        """
        n = self.n_particles
        matrix = self._switching()
        if self.config.mode_proposal == 'all' and present:
            k = int(self.model.n_modes)
            parents = np.repeat(np.arange(n), k)
            modes = np.tile(np.arange(k), n)
            with np.errstate(divide='ignore'):
                log_prior = np.log(matrix[self.modes]).reshape(-1)
            paths, memory, info = self._predict(offsets, modes, parents)
            return parents, modes, self.log_weights[parents] + log_prior, paths, memory, info
        m_hat = sample_modes(self.modes, matrix, self.rng)
        paths, memory, info = self._predict(offsets, m_hat)
        return np.arange(n), m_hat, self.log_weights, paths, memory, info

    def _path_noise(self, paths, offsets):
        """Add the Brownian process noise of the interval to the paths (N, K, nx)."""
        if offsets is None:
            return self._propagate_noise(paths[:, 0, :])[:, None, :]
        chol = np.atleast_2d(np.asarray(self.model.process_noise_chol(), dtype=float))
        if not np.any(chol):
            return paths.copy()
        scale = np.sqrt(np.diff(np.r_[0.0, offsets]) / offsets[-1])
        eps = self.rng.standard_normal(paths.shape) * scale[None, :, None]
        return paths + np.cumsum(eps, axis=1) @ chol.T

    def _noise_of(self, y):
        """Return the noise of the present components of ``y`` (``self.noise`` when all are)."""
        present = np.isfinite(y)
        if present.all():
            return self.noise
        key = present.tobytes()
        if key not in self._marginals:
            self._marginals[key] = self.noise.marginal(present)
        return self._marginals[key]

    def _distances(self, ys, index, paths):
        """
        Squared Mahalanobis distances of the observations ``index`` at the paths.

        Shape (len(index), N); an observation with missing components by the marginal of
        the present ones (:meth:`ObservationNoise.marginal`).
        """
        n = paths.shape[0]
        if all(_complete(ys[j]) for j in index):
            return self.noise.mahalanobis2(self._residuals(ys, index, paths)).reshape(
                len(index), n)
        rows = []
        for j in index:
            present = np.isfinite(ys[j])
            predicted = np.asarray(self.model.observe(paths[:, j, :]), dtype=float)
            rows.append(self._noise_of(ys[j]).mahalanobis2(
                ys[j][present][None, :] - predicted[:, present]))
        return np.stack(rows)

    def _residuals(self, ys, index, paths):
        """Return y_j - g(x(t_j)) for the observations ``index``, shape (len(index) N, ny)."""
        n, _, nx = paths.shape
        predicted = self.model.observe(paths[:, index, :].reshape(-1, nx))
        predicted = np.asarray(predicted, dtype=float).reshape(n, len(index), -1)
        observed = np.stack([ys[j] for j in index])
        return (observed[None, :, :] - predicted).transpose(1, 0, 2).reshape(
            len(index) * n, -1)

    def _log_likelihoods(self, ys, used, paths, weights, d2=None):
        """
        Sum over the used observations of lambda_j log p(y_j | g(x(t_j))), shape (N,).

        ``d2`` (len(used), N): the squared Mahalanobis distances of these residuals where
        they are known already (the gate's).
        """
        n = paths.shape[0]
        d2 = np.reshape(self._distances(ys, used, paths) if d2 is None else d2, (len(used), n))
        if all(_complete(ys[j]) for j in used):
            log_lik = _finite_or_minus_inf(self.noise.logpdf_mahalanobis2(
                d2.reshape(-1))).reshape(len(used), n)
        else:
            log_lik = np.stack([_finite_or_minus_inf(self._noise_of(ys[j]).logpdf_mahalanobis2(
                d2[row])) for row, j in enumerate(used)])
        lam = np.asarray([weights[j] for j in used])
        if np.all(lam == 1.0):
            return log_lik[0] if len(used) == 1 else log_lik.sum(axis=0)
        return lam @ log_lik

    def _step(self, offsets, observations, weights):
        self.steps += 1
        k = len(observations)
        ys = [None if _missing(y) else np.asarray(y, dtype=float).reshape(-1)
              for y in observations]
        present = [j for j in range(k) if ys[j] is not None]
        if self.states is None:
            if not present:
                return self._result(np.nan, True, frames=k)
            if offsets is not None and k > 1:
                raise ValueError('the first observation initialises the filter: step it '
                                 'alone')
            log_lik = self._initialise_from(ys[present[-1]])
            return self._result(log_lik, False, initialised=True, observations=1)
        # prediction stage: mode sampling (4.5) and conditional expected states (4.12)
        parents, m_hat, log_prior, paths, memory, info = self._candidates(offsets, present)
        used, rejected = [], []
        d2_all = self._distances(ys, present, paths) if present else None
        pairs = parents.size != self.n_particles       # 'all': every mode of every particle
        # the pairs the chain rules out (a zero P[m^p, i]) do not count for the gate
        possible = np.isfinite(log_prior) if pairs else np.ones(parents.size, dtype=bool)
        for row, j in enumerate(present):
            d2 = d2_all[row]
            finite = np.isfinite(d2) & possible
            if not np.any(finite):
                # every prediction failed or is infinitely far: the weights vanish
                log_lik = self._initialise_from(ys[present[-1]])
                return self._result(log_lik, False, reinitialised=True, info=info,
                                    observations=1, frames=k)
            (rejected if float(np.min(d2[finite])) > self.config.gate_mahalanobis2
             else used).append(j)
        if not used:
            self.rejections = self.rejections + len(rejected) if rejected else 0
            if rejected and self.rejections >= self.config.max_consecutive_rejections:
                log_lik = self._initialise_from(ys[rejected[-1]])
                return self._result(log_lik, False, reinitialised=True, info=info,
                                    observations=1, frames=k)
            # prediction-only step: x ~ N(F(x, m_hat), Sigma_w) (4.6), weights unchanged
            pick = np.arange(self.n_particles)
            if pairs:                          # each particle's pair: its mode from the chain
                pick = pick * int(self.model.n_modes) + sample_modes(
                    self.modes, self._switching(), self.rng)
            self.states = self._path_noise(paths[pick], offsets)[:, -1, :]
            self.modes = m_hat[pick]
            self.memory = take_memory(memory, pick) if pairs else memory
            self.ancestors = np.arange(self.n_particles)
            return self._result(np.nan, True, rejected=bool(rejected), info=info, frames=k,
                                rejected_observations=len(rejected))
        self.rejections = 0
        # update stage 1: auxiliary resampling, gamma ~ w prod_j p(y_j | x_hat_j) (4.15)
        log_first = self._log_likelihoods(ys, used, paths, weights,
                                          d2=d2_all[[present.index(j) for j in used]])
        log_gamma, log_first_total = normalise_log_weights(log_prior + log_first)
        if not np.isfinite(log_first_total):
            log_lik = self._initialise_from(ys[used[-1]])
            return self._result(log_lik, False, reinitialised=True, info=info,
                                observations=1, frames=k)
        ancestors = resample(np.exp(log_gamma), self.n_particles, self.rng,
                             self.config.resampling)
        # update stage 2: x ~ N(x_hat^a, Sigma_w) along the interval
        noisy = self._path_noise(paths[ancestors], offsets)
        # update stage 3: w ~ prod_j p(y_j | x_j) / p(y_j | x_hat_j^a) (4.16)
        log_second = (self._log_likelihoods(ys, used, noisy, weights)
                      - log_first[ancestors])
        log_weights, log_second_total = normalise_log_weights(log_second)
        if not np.isfinite(log_second_total):
            log_lik = self._initialise_from(ys[used[-1]])
            return self._result(log_lik, False, reinitialised=True, info=info,
                                observations=1, frames=k)
        self.states = noisy[:, -1, :]
        self.modes = m_hat[ancestors]
        self.memory = take_memory(memory, ancestors)
        self.ancestors = parents[ancestors]
        self.log_weights = log_weights
        log_lik = log_first_total + log_second_total - math.log(self.n_particles)
        return self._result(log_lik, False, rejected=bool(rejected), info=info,
                            observations=len(used), frames=k,
                            rejected_observations=len(rejected))

    def resize(self, n_particles):
        """
        Change the number of particles by resampling the current posterior.

        ``n_particles`` ancestors are drawn from the weights with the configured scheme and
        given equal weights, so the weighted particle approximation of the posterior (the
        mode probabilities (4.11) and the state (4.10)) is kept in expectation: the way the
        recognizer sheds particles when it cannot keep up, and takes them back.

        Parameters
        ----------
        n_particles : int
            New number of particles N_s (>= 1).

        """
        n_particles = int(n_particles)
        if n_particles < 1:
            raise ValueError('n_particles must be >= 1')
        if n_particles == self.n_particles:
            return
        self.config = replace(self.config, n_particles=n_particles)
        if self.states is None:
            self.log_weights = np.full(n_particles, -math.log(n_particles))
            self.ancestors = np.arange(n_particles)
            return
        ancestors = resample(self.weights, n_particles, self.rng, self.config.resampling)
        self.states = self.states[ancestors]
        self.modes = self.modes[ancestors]
        self.memory = take_memory(self.memory, ancestors)
        self.ancestors = ancestors
        self.log_weights = np.full(n_particles, -math.log(n_particles))
