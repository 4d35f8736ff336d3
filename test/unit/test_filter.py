"""
Tests of the generic IMM auxiliary particle filter, without an arm model.

The filter of ocr_nodes.core.recognition.filter on small linear-Gaussian models.

References: a Kalman filter (closed form) for a linear-Gaussian model, an exact grid filter
for a scalar two-mode switching model, and closed forms for the noise-free case and for the
resampling schemes.
"""
import math

import numpy as np
from ocr_nodes.core.recognition.filter import (effective_sample_size, FilterConfig,
                                               IMMAuxiliaryParticleFilter, multinomial_resample,
                                               normalise_log_weights, ObservationNoise, resample,
                                               sample_modes, stratified_resample,
                                               systematic_resample, take_memory)
from ocr_nodes.core.recognition.primitives import switching_matrix
import pytest
from scipy import stats


class LinearSwitchingModel:
    """x_k+1 = A x_k + b[m] + w, y = C x + n; the test double of the arm model."""

    def __init__(self, a, q, c, offsets=None, tau=10.0):
        self.a = np.atleast_2d(np.asarray(a, dtype=float))
        self.q = np.atleast_2d(np.asarray(q, dtype=float))
        self.c = np.atleast_2d(np.asarray(c, dtype=float))
        self.offsets = (np.zeros((1, self.a.shape[0])) if offsets is None
                        else np.atleast_2d(np.asarray(offsets, dtype=float)))
        self.n_modes = self.offsets.shape[0]
        self.state_dim = self.a.shape[0]
        self.tau = tau
        self.predict_calls = 0

    def switching_matrix(self):
        return switching_matrix(self.n_modes, self.tau)

    def process_noise_chol(self):
        return np.linalg.cholesky(self.q) if np.any(self.q) else np.zeros_like(self.q)

    def predict(self, states, modes, memory):
        self.predict_calls += 1
        if memory is not None:
            memory = memory + 1  # counts steps along each particle's ancestry
        return states @ self.a.T + self.offsets[modes], memory, {'calls': self.predict_calls}

    def observe(self, states):
        return states @ self.c.T

    def sample_initial(self, n, rng, y):
        states = np.zeros((n, self.state_dim))
        states[:, 0] = np.asarray(y)[0] + 0.05 * rng.standard_normal(n)
        return states, np.arange(n) % self.n_modes, np.zeros(n)


def kalman_filter(a, q, c, r, mean0, cov0, observations):
    """Closed-form Kalman filter; a missing observation (None) is a prediction step."""
    mean, cov = mean0.copy(), cov0.copy()
    means, covs, log_liks = [], [], []
    for y in observations:
        mean, cov = a @ mean, a @ cov @ a.T + q
        if y is None:
            log_liks.append(np.nan)
        else:
            s = c @ cov @ c.T + r
            gain = cov @ c.T @ np.linalg.inv(s)
            resid = y - c @ mean
            log_liks.append(stats.multivariate_normal(np.zeros(len(y)), s).logpdf(resid))
            mean, cov = mean + gain @ resid, cov - gain @ c @ cov
        means.append(mean)
        covs.append(cov)
    return np.array(means), np.array(covs), np.array(log_liks)


DT = 0.1
A_CV = np.array([[1.0, DT], [0.0, 1.0]])
Q_CV = 0.3 * np.array([[DT ** 3 / 3, DT ** 2 / 2], [DT ** 2 / 2, DT]])
C_CV = np.array([[1.0, 0.0]])
STD_N = 0.1


def constant_velocity_data(seed, steps=50):
    rng = np.random.default_rng(seed)
    x = np.array([0.0, 1.0])
    ys = []
    chol = np.linalg.cholesky(Q_CV)
    for _ in range(steps):
        x = A_CV @ x + chol @ rng.standard_normal(2)
        ys.append(C_CV @ x + STD_N * rng.standard_normal(1))
    return ys


def filter_config(n_particles, **changes):
    """Return the filter settings of the tests: systematic resampling, gate 100, 5 rejections."""
    settings = {'n_particles': n_particles, 'resampling': 'systematic',
                'gate_mahalanobis2': 100.0, 'max_consecutive_rejections': 5}
    settings.update(changes)
    return FilterConfig(**settings)


def run_pf(model, noise, ys, n, seed, init=None, **config):
    rng = np.random.default_rng(seed)
    pf = IMMAuxiliaryParticleFilter(model, noise, filter_config(n, **config), rng)
    if init is not None:
        pf.reset(init(rng, n))
    return pf, [pf.step(y) for y in ys]


def prior_sampler(rng, n):
    return rng.multivariate_normal(np.zeros(2), np.eye(2), n)


def test_single_mode_linear_gaussian_matches_kalman():
    ys = constant_velocity_data(seed=0)
    km, kcov, kll = kalman_filter(A_CV, Q_CV, C_CV, np.array([[STD_N ** 2]]), np.zeros(2),
                                  np.eye(2), ys)
    model = LinearSwitchingModel(A_CV, Q_CV, C_CV)
    noise = ObservationNoise.isotropic(STD_N, 1)
    n = 5000
    _, steps = run_pf(model, noise, ys, n, seed=11, init=prior_sampler,
                      gate_mahalanobis2=math.inf)
    means = np.array([s.state_mean for s in steps])
    sd = np.sqrt(np.diagonal(kcov, axis1=1, axis2=2))
    err = np.abs(means - km) / sd
    # Monte Carlo error (30 seeds measured): max over steps <= 0.16 sd, mean <= 0.03 sd
    assert err.max() < 0.25
    assert err.mean() < 0.05
    ll = np.array([s.log_likelihood for s in steps])
    assert np.all(np.isfinite(ll))
    # sum of 50 log-evidence estimates: measured MC sd ~ 0.13 at N = 5000
    assert abs(ll.sum() - kll.sum()) < 0.6
    assert np.max(np.abs(ll - kll)) < 0.2
    assert all(0.5 * n < s.ess <= n + 1e-6 for s in steps)
    probs = np.array([s.probabilities for s in steps])
    np.testing.assert_allclose(probs, 1.0)


def test_posterior_variance_matches_kalman():
    ys = constant_velocity_data(seed=3, steps=30)
    _, kcov, _ = kalman_filter(A_CV, Q_CV, C_CV, np.array([[STD_N ** 2]]), np.zeros(2),
                               np.eye(2), ys)
    model = LinearSwitchingModel(A_CV, Q_CV, C_CV)
    pf = IMMAuxiliaryParticleFilter(model, ObservationNoise.isotropic(STD_N, 1),
                                    filter_config(5000, gate_mahalanobis2=math.inf),
                                    np.random.default_rng(5))
    pf.reset(prior_sampler(np.random.default_rng(6), 5000))
    for y in ys:
        pf.step(y)
    w = pf.weights
    mean = w @ pf.states
    cov = (pf.states - mean).T @ ((pf.states - mean) * w[:, None])
    np.testing.assert_allclose(np.diag(cov), np.diag(kcov[-1]), rtol=0.12)


def test_missing_frames_are_prediction_steps_like_kalman():
    ys = constant_velocity_data(seed=1, steps=40)
    for k in (10, 11, 12, 25):
        ys[k] = None
    ys[30] = np.array([np.nan])
    kys = [None if (y is None or not np.all(np.isfinite(y))) else y for y in ys]
    km, kcov, kll = kalman_filter(A_CV, Q_CV, C_CV, np.array([[STD_N ** 2]]), np.zeros(2),
                                  np.eye(2), kys)
    model = LinearSwitchingModel(A_CV, Q_CV, C_CV)
    _, steps = run_pf(model, ObservationNoise.isotropic(STD_N, 1), ys, 4000, seed=2,
                      init=prior_sampler, gate_mahalanobis2=math.inf)
    flags = [s.prediction_only for s in steps]
    assert [k for k, f in enumerate(flags) if f] == [10, 11, 12, 25, 30]
    assert all(np.isnan(steps[k].log_likelihood) for k in (10, 11, 12, 25, 30))
    means = np.array([s.state_mean for s in steps])
    sd = np.sqrt(np.diagonal(kcov, axis1=1, axis2=2))
    err = np.abs(means - km) / sd
    assert err.max() < 0.3 and err.mean() < 0.06
    assert abs(np.nansum([s.log_likelihood for s in steps]) - np.nansum(kll)) < 0.6
    # ESS unchanged across a prediction-only step
    assert steps[11].ess == pytest.approx(steps[9].ess)


def test_noise_off_gives_the_deterministic_answer():
    model = LinearSwitchingModel(A_CV, np.zeros((2, 2)), C_CV)
    x0 = np.array([0.3, -0.7])
    noise_rng = np.random.default_rng(7)
    ys = [np.array([0.3 - 0.07 * (k + 1)]) + STD_N * noise_rng.standard_normal(1)
          for k in range(15)]
    for seed in (0, 1):
        pf, steps = run_pf(model, ObservationNoise.isotropic(STD_N, 1), ys, 64, seed=seed,
                           init=lambda rng, n: np.tile(x0, (n, 1)))
        x = x0.copy()
        for y, s in zip(ys, steps):
            x = A_CV @ x
            np.testing.assert_allclose(s.state_mean, x, rtol=0, atol=1e-12)
            expected = stats.norm(x[0], STD_N).logpdf(y[0])
            assert s.log_likelihood == pytest.approx(expected, abs=1e-10)
            assert s.ess == pytest.approx(64.0)


def two_mode_data(seed, drift=0.1, std_w=0.03, std_n=0.1):
    rng = np.random.default_rng(seed)
    truth = np.r_[np.zeros(25), np.ones(25), np.zeros(25)].astype(int)
    offsets = np.array([[drift], [-drift]])
    x, ys = np.zeros(1), []
    for m in truth:
        x = x + offsets[m] + std_w * rng.standard_normal(1)
        ys.append(x + std_n * rng.standard_normal(1))
    return truth, ys, offsets


def grid_filter(ys, offsets, std_w, std_n, transition, grid):
    """Exact (to the grid) filter of the scalar two-mode model; returns P(m_k | y_1:k)."""
    dx = grid[1] - grid[0]
    k = offsets.shape[0]
    belief = np.zeros((k, grid.size))
    belief[:, np.argmin(np.abs(grid))] = 1.0 / k  # x_0 = 0 exactly, modes equally likely
    kernels = [stats.norm.pdf(grid[:, None], grid[None, :] + offsets[i, 0], std_w) * dx
               for i in range(k)]
    posteriors = []
    for y in ys:
        new = np.zeros_like(belief)
        for i in range(k):
            mixed = transition[:, i] @ belief  # sum_j P[j, i] p(x, m=j)
            new[i] = kernels[i] @ mixed
        new *= stats.norm.pdf(y[0], grid, std_n)[None, :]
        belief = new / new.sum()
        posteriors.append(belief.sum(axis=1))
    return np.array(posteriors)


def test_two_mode_posterior_identifies_mode_and_matches_grid_filter():
    std_w, std_n = 0.03, 0.1
    truth, ys, offsets = two_mode_data(seed=4, std_w=std_w, std_n=std_n)
    model = LinearSwitchingModel(np.eye(1), [[std_w ** 2]], np.eye(1), offsets=offsets)
    _, steps = run_pf(model, ObservationNoise.isotropic(std_n, 1), ys, 2000, seed=8,
                      init=lambda rng, n: np.zeros((n, 1)), gate_mahalanobis2=math.inf)
    probs = np.array([s.probabilities for s in steps])
    exact = grid_filter(ys, offsets, std_w, std_n, model.switching_matrix(),
                        np.linspace(-2.0, 4.5, 1301))
    assert np.max(np.abs(probs - exact)) < 0.1
    assert np.mean(np.abs(probs - exact)) < 0.02
    maps = probs.argmax(axis=1)
    confident = exact.max(axis=1) > 0.75
    assert confident.mean() > 0.8
    np.testing.assert_array_equal(maps[confident], exact.argmax(axis=1)[confident])
    assert np.mean(maps == truth) > 0.9
    # after each switch the right mode wins within 3 frames and holds for the next 10
    switches = np.nonzero(np.diff(truth))[0] + 1
    for s in switches:
        assert np.all(maps[s + 3:s + 13] == truth[s + 3:s + 13])


def test_all_modes_proposal_keeps_the_posterior_and_the_evidence():
    """
    mode_proposal='all' targets the same posterior: against the grid filter, and log p(y).

    Every particle is predicted under both modes and the pairs are resampled with the
    observation; the mode posterior must still be the exact filter's and the evidence
    estimate that of the grid (sum of its per-frame normalisers).
    """
    std_w, std_n = 0.03, 0.1
    truth, ys, offsets = two_mode_data(seed=4, std_w=std_w, std_n=std_n)
    model = LinearSwitchingModel(np.eye(1), [[std_w ** 2]], np.eye(1), offsets=offsets)
    grid = np.linspace(-2.0, 4.5, 1301)
    exact = grid_filter(ys, offsets, std_w, std_n, model.switching_matrix(), grid)
    # the grid's log p(y_2:T | y_1): its normalisers, the same recursion as grid_filter
    dx, belief, evidence = grid[1] - grid[0], np.zeros((2, grid.size)), 0.0
    belief[:, np.argmin(np.abs(grid))] = 0.5
    kernels = [stats.norm.pdf(grid[:, None], grid[None, :] + offsets[i, 0], std_w) * dx
               for i in range(2)]
    for t, y in enumerate(ys):
        new = np.stack([kernels[i] @ (model.switching_matrix()[:, i] @ belief)
                        for i in range(2)])
        new *= stats.norm.pdf(y[0], grid, std_n)[None, :]
        evidence += math.log(new.sum()) if t else 0.0
        belief = new / new.sum()
    errors, totals = [], []
    for seed in range(4):
        _, steps = run_pf(model, ObservationNoise.isotropic(std_n, 1), ys, 200, seed=seed,
                          init=lambda rng, n: np.zeros((n, 1)), gate_mahalanobis2=math.inf,
                          mode_proposal='all')
        probs = np.array([s.probabilities for s in steps])
        errors.append(np.mean(np.abs(probs - exact)))
        totals.append(sum(s.log_likelihood for s in steps[1:]))
        maps = probs.argmax(axis=1)
        for s in np.nonzero(np.diff(truth))[0] + 1:
            assert np.all(maps[s + 3:s + 13] == truth[s + 3:s + 13])
    assert max(errors) < 0.025
    assert abs(np.mean(totals) - evidence) < 1.5
    with pytest.raises(ValueError, match='mode proposal'):
        filter_config(10, mode_proposal='best')


def test_same_seed_same_output_and_other_seed_differs():
    truth, ys, offsets = two_mode_data(seed=2)
    ys[7] = None

    def run(seed):
        model = LinearSwitchingModel(np.eye(1), [[0.03 ** 2]], np.eye(1), offsets=offsets)
        return run_pf(model, ObservationNoise.isotropic(0.1, 1, kind='mixture'), ys, 300,
                      seed=seed)[1]

    a, b, c = run(42), run(42), run(43)
    for sa, sb in zip(a, b):
        np.testing.assert_array_equal(sa.probabilities, sb.probabilities)
        np.testing.assert_array_equal(sa.state_mean, sb.state_mean)
        assert sa.ess == sb.ess
        assert (sa.log_likelihood == sb.log_likelihood
                or (np.isnan(sa.log_likelihood) and np.isnan(sb.log_likelihood)))
    assert any(not np.array_equal(sa.state_mean, sc.state_mean) for sa, sc in zip(a, c))


def test_first_observation_initialises_and_memory_follows_ancestors():
    model = LinearSwitchingModel(np.eye(1), [[0.01]], np.eye(1))
    pf = IMMAuxiliaryParticleFilter(model, ObservationNoise.isotropic(0.1, 1),
                                    filter_config(50), np.random.default_rng(0))
    first = pf.step(None)
    assert first.prediction_only and not pf.initialised
    np.testing.assert_allclose(first.probabilities, 1.0)
    s = pf.step(np.array([2.0]))
    assert s.initialised and pf.initialised
    assert abs(s.state_mean[0] - 2.0) < 0.05
    for _ in range(5):
        pf.step(np.array([2.0]))
    # the model counts steps in its memory; every surviving lineage has seen all 5
    np.testing.assert_array_equal(pf.memory, 5.0)
    assert pf.ancestors.shape == (50,)


def test_outlier_is_gated_and_does_not_collapse_the_filter():
    ys = constant_velocity_data(seed=5, steps=40)
    clean = list(ys)
    ys[20] = ys[20] + 50 * STD_N
    kys = list(clean)
    kys[20] = None
    km, kcov, _ = kalman_filter(A_CV, Q_CV, C_CV, np.array([[STD_N ** 2]]), np.zeros(2),
                                np.eye(2), kys)
    model = LinearSwitchingModel(A_CV, Q_CV, C_CV)
    _, steps = run_pf(model, ObservationNoise.isotropic(STD_N, 1), ys, 3000, seed=9,
                      init=prior_sampler)
    assert steps[20].rejected and steps[20].prediction_only
    assert not any(s.rejected for k, s in enumerate(steps) if k != 20)
    means = np.array([s.state_mean for s in steps])
    sd = np.sqrt(np.diagonal(kcov, axis1=1, axis2=2))
    err = np.abs(means - km) / sd
    # 30 seeds measured: max <= 0.39 sd (the step after the rejected frame), mean <= 0.04
    assert err.max() < 0.5 and err.mean() < 0.07
    assert min(s.ess for s in steps) > 1000


@pytest.mark.parametrize('kind', ['mixture', 'student_t'])
def test_heavy_tailed_likelihood_absorbs_outlier_without_gate(kind):
    ys = constant_velocity_data(seed=6, steps=40)
    ys[15] = ys[15] + 30 * STD_N
    model = LinearSwitchingModel(A_CV, Q_CV, C_CV)
    noise = ObservationNoise.isotropic(STD_N, 1, kind=kind, outlier_volume=10.0)
    _, steps = run_pf(model, noise, ys, 2000, seed=3, init=prior_sampler,
                      gate_mahalanobis2=math.inf)
    assert not steps[15].prediction_only
    # the estimate barely moves towards the outlier (a Gaussian filter would jump ~ 2.7 m)
    clean_ys = constant_velocity_data(seed=6, steps=40)
    _, ref = run_pf(model, noise, clean_ys, 2000, seed=3, init=prior_sampler,
                    gate_mahalanobis2=math.inf)
    jump = abs(steps[15].state_mean[0] - ref[15].state_mean[0])
    limit = 0.05 if kind == 'mixture' else 0.25
    assert jump < limit
    assert min(s.ess for s in steps) > 100


def test_track_jump_triggers_reinitialisation():
    model = LinearSwitchingModel(np.eye(1), [[0.01 ** 2]], np.eye(1))
    ys = [np.array([0.0])] * 10 + [np.array([5.0])] * 10
    _, steps = run_pf(model, ObservationNoise.isotropic(0.05, 1), ys, 200, seed=1,
                      max_consecutive_rejections=3)
    flags = [(s.rejected, s.reinitialised) for s in steps]
    assert flags[10:13] == [(True, False), (True, False), (False, True)]
    assert not any(r for r, _ in flags[13:])
    assert abs(steps[-1].state_mean[0] - 5.0) < 0.05


class FailingModel(LinearSwitchingModel):
    """Predictions of mode 1 fail (NaN), and from step ``fail_all_at`` all of them do."""

    fail_all_at = 6

    def predict(self, states, modes, memory):
        x_hat, memory, info = super().predict(states, modes, memory)
        x_hat[modes == 1] = np.nan
        if self.predict_calls >= self.fail_all_at:
            x_hat[:] = np.nan
        return x_hat, memory, info


def test_failed_predictions_die_and_vanishing_weights_reinitialise():
    model = FailingModel(np.eye(1), [[0.01 ** 2]], np.eye(1), offsets=[[0.0], [0.0]])
    ys = [np.array([0.0])] * 8
    _, steps = run_pf(model, ObservationNoise.isotropic(0.05, 1), ys, 100, seed=1)
    # steps 1..5: particles that switched to mode 1 got NaN predictions and weight 0
    for s in steps[1:6]:
        assert not s.reinitialised
        assert s.probabilities[1] == 0.0
        assert np.all(np.isfinite(s.state_mean)) and np.isfinite(s.log_likelihood)
    assert steps[6].reinitialised
    assert np.isfinite(steps[6].log_likelihood)
    assert abs(steps[6].state_mean[0]) < 0.05


@pytest.mark.parametrize('scheme', ['systematic', 'stratified', 'multinomial'])
def test_resampling_schemes_are_unbiased(scheme):
    rng = np.random.default_rng(0)
    w = np.array([0.5, 0.25, 0.125, 0.0625, 0.0625, 0.0])
    n, reps = 64, 400
    counts = np.zeros(w.size)
    for _ in range(reps):
        idx = resample(w, n, rng, scheme)
        assert idx.shape == (n,) and idx.min() >= 0 and idx.max() < w.size
        counts += np.bincount(idx, minlength=w.size)
    freq = counts / (n * reps)
    np.testing.assert_allclose(freq, w, atol=0.01)
    assert counts[-1] == 0


def test_systematic_counts_are_floor_or_ceil():
    rng = np.random.default_rng(1)
    w = rng.random(37)
    w /= w.sum()
    n = 100
    for _ in range(50):
        counts = np.bincount(systematic_resample(w, n, rng), minlength=w.size)
        assert np.all(counts >= np.floor(n * w) - 1e-9)
        assert np.all(counts <= np.ceil(n * w) + 1e-9)
        assert counts.sum() == n


def test_stratified_and_multinomial_shapes_and_errors():
    rng = np.random.default_rng(2)
    assert np.all(np.diff(stratified_resample([1, 2, 3], 10, rng)) >= 0)
    assert multinomial_resample([0, 1, 0], 5, rng).tolist() == [1] * 5
    with pytest.raises(ValueError, match='unknown resampling'):
        resample([1.0], 1, rng, 'bogus')
    with pytest.raises(ValueError, match='unknown resampling'):
        filter_config(10, resampling='bogus')


def test_sample_modes_follows_markov_chain():
    rng = np.random.default_rng(3)
    transition = switching_matrix(4, 5.0)
    modes = np.repeat(np.arange(4), 5000)
    new = sample_modes(modes, transition, rng)
    for j in range(4):
        freq = np.bincount(new[modes == j], minlength=4) / 5000
        np.testing.assert_allclose(freq, transition[j], atol=0.015)


def test_log_weight_helpers():
    lw = np.log([1.0, 1.0, 2.0]) - 800.0  # would underflow on the linear scale
    normed, total = normalise_log_weights(lw)
    np.testing.assert_allclose(np.exp(normed), [0.25, 0.25, 0.5])
    assert total == pytest.approx(math.log(4.0) - 800.0)
    assert effective_sample_size(lw) == pytest.approx(1.0 / (0.25 ** 2 * 2 + 0.25))
    assert effective_sample_size(np.zeros(10)) == pytest.approx(10.0)
    normed, total = normalise_log_weights(np.full(3, -np.inf))
    assert total == -np.inf and np.all(np.isnan(normed))
    mem = {'z': np.arange(4) * 10, 'pair': (np.arange(4), np.arange(4) + 1)}
    taken = take_memory(mem, np.array([3, 3, 0, 1]))
    assert taken['z'].tolist() == [30, 30, 0, 10]
    assert taken['pair'][1].tolist() == [4, 4, 1, 2]


def test_observation_noise_densities():
    r = np.array([[0.1, -0.2, 0.05], [0.0, 0.0, 0.0]])
    cov = np.diag([0.04, 0.09, 0.01])
    cov_t = tuple(tuple(row) for row in cov)
    g = ObservationNoise(cov=cov_t)
    np.testing.assert_allclose(g.logpdf(r), stats.multivariate_normal(np.zeros(3), cov)
                               .logpdf(r))
    t = ObservationNoise(cov=cov_t, kind='student_t', dof=3.0)
    np.testing.assert_allclose(t.logpdf(r), stats.multivariate_t(np.zeros(3), cov, df=3.0)
                               .logpdf(r))
    m = ObservationNoise(cov=cov_t, kind='mixture', outlier_prob=0.05, outlier_volume=8.0)
    expected = np.log(0.95 * stats.multivariate_normal(np.zeros(3), cov).pdf(r) + 0.05 / 8)
    np.testing.assert_allclose(m.logpdf(r), expected)
    with pytest.raises(ValueError):
        ObservationNoise(cov=((1.0, 0.0), (0.0, -1.0)))
    with pytest.raises(ValueError, match='unknown likelihood'):
        ObservationNoise(cov=((1.0,),), kind='cauchy')


def test_marginal_noise_is_the_density_of_the_present_components():
    cov = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.02], [0.0, 0.02, 0.01]])
    cov_t = tuple(tuple(row) for row in cov)
    present = np.array([True, False, True])
    sub = cov[np.ix_(present, present)]
    r = np.array([[0.1, 0.05], [0.0, 0.0], [-0.3, 0.2]])
    g = ObservationNoise(cov=cov_t).marginal(present)
    np.testing.assert_allclose(g.logpdf(r), stats.multivariate_normal(np.zeros(2), sub)
                               .logpdf(r))
    t = ObservationNoise(cov=cov_t, kind='student_t', dof=3.0).marginal(present)
    np.testing.assert_allclose(t.logpdf(r), stats.multivariate_t(np.zeros(2), sub, df=3.0)
                               .logpdf(r))
    # the uniform outliers of a cube of volume 8 (side 2): 1 / 4 on a face
    m = ObservationNoise(cov=cov_t, kind='mixture', outlier_prob=0.05,
                         outlier_volume=8.0).marginal(present)
    expected = np.log(0.95 * stats.multivariate_normal(np.zeros(2), sub).pdf(r) + 0.05 / 4)
    np.testing.assert_allclose(m.logpdf(r), expected)
    for bad in ([False, False, False], [True, True]):
        with pytest.raises(ValueError, match='one present'):
            ObservationNoise(cov=cov_t).marginal(bad)


def kalman_filter_partial(a, q, c, r, mean0, cov0, observations):
    """Kalman filter whose update uses only the finite components of each observation."""
    mean, cov = mean0.copy(), cov0.copy()
    means, log_liks = [], []
    for y in observations:
        mean, cov = a @ mean, a @ cov @ a.T + q
        seen = np.isfinite(y)
        cs, rs = c[seen], r[np.ix_(seen, seen)]
        s = cs @ cov @ cs.T + rs
        gain = cov @ cs.T @ np.linalg.inv(s)
        resid = y[seen] - cs @ mean
        log_liks.append(stats.multivariate_normal(np.zeros(seen.sum()), s).logpdf(resid))
        mean, cov = mean + gain @ resid, cov - gain @ cs @ cov
        means.append(mean)
    return np.array(means), np.array(log_liks)


def test_partly_missing_observations_use_the_marginal_like_kalman():
    # position and velocity observed; on some frames the velocity (or the position) is missing
    rng = np.random.default_rng(7)
    x, ys = np.array([0.0, 1.0]), []
    std = np.array([STD_N, 0.3])
    for k in range(40):
        x = A_CV @ x + np.linalg.cholesky(Q_CV) @ rng.standard_normal(2)
        y = x + std * rng.standard_normal(2)
        if k in (0, 5, 6, 20):
            y[1] = np.nan
        if k == 30:
            y[0] = np.nan
        ys.append(y)
    r = np.diag(std ** 2)
    km, kll = kalman_filter_partial(A_CV, Q_CV, np.eye(2), r, np.zeros(2), np.eye(2), ys)
    model = LinearSwitchingModel(A_CV, Q_CV, np.eye(2))
    noise = ObservationNoise(cov=tuple(tuple(row) for row in r))
    _, steps = run_pf(model, noise, ys, 5000, seed=3, init=prior_sampler,
                      gate_mahalanobis2=math.inf)
    assert not any(s.prediction_only for s in steps)
    means = np.array([s.state_mean for s in steps])
    # 0.02-0.035 over seeds 3-5; leaving the partial frames out entirely is off by 0.32
    assert np.max(np.abs(means - km)) < 0.06
    ll = np.array([s.log_likelihood for s in steps])
    assert np.max(np.abs(ll - kll)) < 0.2
    assert abs(ll.sum() - kll.sum()) < 0.6
