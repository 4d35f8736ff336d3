"""
Folded filter steps (several observations in one step) and the particle governor.

References: the one-observation step itself (a fold of one frame), a sharper likelihood
(K copies of one observation are one observation with Sigma_n / K), a Kalman filter over
the sub-intervals of a folded step (closed form for a random walk observed K times), and
the recognizer run frame by frame on the same simulated stream.
"""
from dataclasses import replace as dc_replace

import numpy as np
from ocr_nodes.core.recognition.filter import (FilterConfig, IMMAuxiliaryParticleFilter,
                                               ObservationNoise)
from ocr_nodes.core.recognition.primitives import load_library, switching_matrix
from ocr_nodes.core.recognition.realtime import ParticleGovernor
import pytest


class DriftModel:
    """x(t) = x0 + v_m t + W(t), W Brownian with covariance q t; y = x + n."""

    def __init__(self, drifts, q, dt, tau=10.0):
        self.drifts = np.atleast_2d(np.asarray(drifts, dtype=float))
        self.n_modes, self.state_dim = self.drifts.shape
        self.q = float(q)
        self.dt = float(dt)
        self.tau = tau

    def switching_matrix(self):
        return switching_matrix(self.n_modes, self.tau)

    def process_noise_chol(self):
        return np.sqrt(self.q * self.dt) * np.eye(self.state_dim)

    def predict(self, states, modes, memory):
        return states + self.drifts[modes] * self.dt, memory, {}

    def predict_path(self, states, modes, memory, offsets):
        paths = states[:, None, :] + self.drifts[modes][:, None, :] * offsets[None, :, None]
        return paths, memory, {}

    def observe(self, states):
        return states

    def sample_initial(self, n, rng, y):
        states = np.asarray(y)[None, :] + 0.1 * rng.standard_normal((n, self.state_dim))
        return states, np.arange(n) % self.n_modes, None


def _filter(model, noise, n, seed, states=None):
    config = FilterConfig(n_particles=n, resampling='systematic', gate_mahalanobis2=100.0,
                          max_consecutive_rejections=5)
    pf = IMMAuxiliaryParticleFilter(model, noise, config, np.random.default_rng(seed))
    if states is not None:
        pf.reset(states)
    return pf


def _track(seed, steps, dt, drift=0.5, std_n=0.05):
    rng = np.random.default_rng(seed)
    t = dt * np.arange(1, steps + 1)
    ys = np.c_[drift * t, -drift * t] + std_n * rng.standard_normal((steps, 2))
    ys[7] = np.nan                       # a missing frame
    ys[12] += 5.0                        # an outlier (gated)
    return ys


def test_a_fold_of_one_frame_is_the_step():
    dt = 0.05
    model = DriftModel([[0.5, -0.5], [-0.5, 0.5]], q=0.01, dt=dt)
    noise = ObservationNoise.isotropic(0.05, 2, kind='mixture')
    one, folded = _filter(model, noise, 200, 3), _filter(model, noise, 200, 3)
    for y in _track(0, 20, dt):
        a, b = one.step(y), folded.step_many([dt], [y])
        np.testing.assert_array_equal(a.probabilities, b.probabilities)
        assert (a.prediction_only, a.rejected, a.observations) == (
            b.prediction_only, b.rejected, b.observations)
        np.testing.assert_array_equal(one.states, folded.states)
        np.testing.assert_array_equal(one.log_weights, folded.log_weights)
    assert one.steps == folded.steps == 20


def test_k_copies_of_an_observation_are_one_with_a_k_times_smaller_covariance():
    dt, k = 0.05, 4
    model = DriftModel([[0.5, -0.5], [-0.5, 0.5], [0.0, 0.0]], q=0.0, dt=dt)  # no noise
    rng = np.random.default_rng(1)
    start = 0.2 * rng.standard_normal((300, 2))
    folded = _filter(model, ObservationNoise.isotropic(0.05, 2), 300, 4, start)
    sharp = _filter(model, ObservationNoise.isotropic(0.05 / np.sqrt(k), 2), 300, 4, start)
    for y in _track(2, 14, dt)[:6]:
        a = folded.step_many([dt] * k, [y] * k)
        b = sharp.step(y)
        np.testing.assert_allclose(a.probabilities, b.probabilities, atol=1e-12)
        np.testing.assert_allclose(folded.states, sharp.states, atol=1e-12)
        np.testing.assert_allclose(folded.log_weights, sharp.log_weights, atol=1e-9)
        assert a.observations == k and b.observations == 1


def _kalman_random_walk(mean, var, q, std_n, offsets, ys):
    """Filter x(t) = x0 + W(t), y_j = x(t_j) + n_j in closed form, per axis."""
    t_prev, log_lik = 0.0, 0.0
    for t, y in zip(offsets, ys):
        var = var + q * (t - t_prev)
        s = var + std_n ** 2
        log_lik += np.sum(-0.5 * (np.log(2 * np.pi * s) + (y - mean) ** 2 / s))
        gain = var / s
        mean, var = mean + gain * (y - mean), (1.0 - gain) * var
        t_prev = t
    return mean, var, log_lik


def test_folded_step_is_the_kalman_filter_over_its_sub_intervals():
    # one folded step of 4 observations: the process noise is a Brownian motion along the
    # interval, so the posterior of the end state is the Kalman filter's over 4 sub-steps
    n, q, std_n, var0 = 40000, 0.05, 0.1, 0.09   # sigma_w over the step < Sigma_n, as the arm
    model = DriftModel([[0.0, 0.0]], q=q, dt=0.1)
    rng = np.random.default_rng(0)
    prior = np.sqrt(var0) * rng.standard_normal((n, 2))
    offsets = np.array([0.01, 0.04, 0.07, 0.1])
    ys = np.array([[0.1, -0.05], [0.2, -0.1], [0.15, 0.0], [0.3, -0.2]])
    pf = _filter(model, ObservationNoise.isotropic(std_n, 2), n, 1, prior)
    res = pf.step_many(offsets, list(ys))
    mean, var, log_lik = _kalman_random_walk(np.zeros(2), var0, q, std_n, offsets, ys)
    w = pf.weights
    pf_mean = w @ pf.states
    pf_var = w @ (pf.states - pf_mean) ** 2
    np.testing.assert_allclose(pf_mean, mean, atol=4 * np.sqrt(var / res.ess) + 1e-3)
    np.testing.assert_allclose(pf_var, var, rtol=0.05)
    assert abs(res.log_likelihood - log_lik) < 0.05
    # the same data unfolded (4 steps of 4 sub-intervals) reaches the same posterior
    model_one = DriftModel([[0.0, 0.0]], q=q, dt=0.1)
    pf_one = _filter(model_one, ObservationNoise.isotropic(std_n, 2), n, 2, prior)
    total = 0.0
    for dt, y in zip(np.diff(np.r_[0.0, offsets]), ys):
        model_one.dt = dt
        total += pf_one.step(y).log_likelihood
    np.testing.assert_allclose(pf_one.weights @ pf_one.states, mean,
                               atol=4 * np.sqrt(var / n) + 2e-3)
    assert abs(total - log_lik) < 0.05


def test_each_observation_of_a_fold_is_gated_on_its_own():
    dt = 0.1
    model = DriftModel([[0.0, 0.0]], q=0.01, dt=dt)
    pf = _filter(model, ObservationNoise.isotropic(0.05, 2), 500, 0,
                 0.05 * np.random.default_rng(0).standard_normal((500, 2)))
    res = pf.step_many([0.025, 0.05, 0.075, 0.1],
                       [[0.0, 0.0], None, [3.0, 3.0], [0.01, 0.0]])
    assert (res.observations, res.rejected_observations, res.frames) == (2, 1, 4)
    assert not res.prediction_only and res.rejected
    res = pf.step_many([0.05, 0.1], [[3.0, 3.0], None])
    assert res.prediction_only and res.observations == 0 and res.rejected_observations == 1


def test_step_many_refuses_bad_offsets_and_weights():
    model = DriftModel([[0.0, 0.0]], q=0.01, dt=0.1)
    pf = _filter(model, ObservationNoise.isotropic(0.05, 2), 10, 0, np.zeros((10, 2)))
    for offsets in ([0.0, 0.1], [0.1, 0.05], [0.1]):
        with pytest.raises(ValueError):
            pf.step_many(offsets, [None, None])
    with pytest.raises(ValueError, match='evidence weight'):
        pf.step_many([0.05, 0.1], [None, None], evidence_weights=[1.0, 0.0])


def test_resizing_resamples_the_posterior():
    model = DriftModel([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5]], q=0.01, dt=0.1)
    pf = _filter(model, ObservationNoise.isotropic(0.1, 2), 20000, 0,
                 np.zeros((20000, 2)))
    pf.step([0.04, 0.0])
    probs, mean = pf.mode_probabilities(), pf.state_mean()
    assert probs[0] > 0.4           # the data favour the first mode
    pf.resize(5000)
    assert pf.n_particles == 5000 and pf.states.shape == (5000, 2)
    np.testing.assert_allclose(pf.mode_probabilities(), probs, atol=0.02)
    np.testing.assert_allclose(pf.state_mean(), mean, atol=0.005)
    pf.resize(8000)
    assert pf.n_particles == pf.weights.size == 8000
    np.testing.assert_allclose(pf.mode_probabilities(), probs, atol=0.03)
    assert pf.step([0.08, 0.0]).ess <= 8000 + 1e-9


def test_governor_reduces_while_the_backlog_grows_and_restores_with_hysteresis():
    gov = ParticleGovernor(full=1000, minimum=200, max_fold=4, calm_steps=3)
    interval = 1.0 / 120.0
    assert gov.update(backlog=2, step_s=0.03, frame_interval_s=interval) == 1000
    counts = [gov.update(backlog=b, step_s=0.06, frame_interval_s=interval)
              for b in (5, 7, 9, 12, 15, 20, 30, 40)]
    assert counts[:3] == [700, 490, 343] and counts[-1] == 200   # never below the floor
    assert gov.degraded and gov.reductions == 5
    # the backlog falls: no more cuts; room at the larger count is needed to restore
    assert gov.update(backlog=20, step_s=0.01, frame_interval_s=interval) == 200
    slow = 0.5 * gov.budget_s(interval) * 0.7 * 1.01     # just over the headroom at 285
    assert [gov.update(0, slow, interval) for _ in range(5)] == [200] * 5
    assert [gov.update(3, 0.001, interval) for _ in range(5)] == [200] * 5   # frames wait
    fast = 0.01
    assert [gov.update(0, fast, interval) for _ in range(3)] == [200, 200, 286]
    assert gov.restorations == 1
    for _ in range(60):
        gov.update(0, fast, interval)
    assert gov.particles == 1000 and not gov.degraded


def test_folded_120hz_recognition_follows_the_unfolded_run_and_the_30hz_one():
    from ocr_nodes.core.model.anthropometrics import arm_params
    from ocr_nodes.core.model.arm3d import Arm3D
    from ocr_nodes.core.ocp.cubic import CubicOCP
    from ocr_nodes.core.recognition.metrics import score
    from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
    from ocr_nodes.core.sim.demo_data import PersonConfig, sample_stream, simulate_person
    from ocr_nodes.core.sim.tracker import TrackerConfig
    library = load_library()
    modes, seconds = (1, 3, 0), 6.0
    person = PersonConfig(duration_s=seconds, dwell_s=(seconds / len(modes),) * 2,
                          weight_scatter_log10=0.0)
    arm = Arm3D(arm_params(person.height_m, person.mass_kg))
    ocp = CubicOCP(arm, 'reach', M=41)
    lib = dc_replace(library, primitives=tuple(library.primitives[m] for m in modes))
    motion = simulate_person(lib, person, np.random.default_rng(2), ocp=ocp)
    base = Recognizer(library, RecognizerConfig(n_particles=150), np.random.default_rng(0))

    def run(rate, fold):
        stream = sample_stream(motion, ocp, arm, TrackerConfig(
            rate_hz=rate, hand_dropout_prob=0.0, outlier_prob=0.0), np.random.default_rng(3))
        truth = np.array([library.index(name) for name in stream.labels])
        hand = stream.hand_body + 0.02 * np.random.default_rng(5).standard_normal(
            stream.hand_body.shape)
        rec = Recognizer(library, RecognizerConfig(n_particles=150, nominal_rate_hz=rate),
                         np.random.default_rng(0), arm=base.arm, ocps=base.ocps)
        probs, used = np.zeros((truth.size, rec.n_modes)), 0     # the library's and rest
        groups = [[0]] + [list(range(i, min(i + fold, truth.size)))
                          for i in range(1, truth.size, fold)]
        for g in groups:               # the folded steps end at the 30 Hz instants
            res = rec.step_frames(stream.times[g], list(hand[g]))
            probs[g] = res.probabilities
            used += res.observations
            assert res.frames == len(g)
        assert used == truth.size                     # every observation in a likelihood
        every = rate // 30             # scored at the 30 Hz instants: the same truth
        return probs, score(probs[::every].argmax(axis=1), truth[::every], rec.n_modes,
                            window_frames=2)

    _, at_30 = run(30, 1)
    unfolded, at_120 = run(120, 1)
    folded, at_120_folded = run(120, 4)
    tv = 0.5 * np.abs(folded - unfolded).sum(axis=1)
    assert np.median(tv) < 0.05 and np.mean(tv) < 0.15, (np.median(tv), np.mean(tv))
    # one 6 s clip at 150 particles decides a few frames either way (this one: 2-5 of 180);
    # over six 20 s motions at 500 particles the folded 120 Hz run scored 95.9 % against
    # 95.6 % at 30 Hz (README, Benchmarks)
    assert at_120_folded['accuracy'] >= at_30['accuracy'] - 0.04, (at_120_folded, at_30)
    assert at_120['accuracy'] >= at_30['accuracy'] - 0.04, (at_120, at_30)
    assert at_120_folded['errors_far_from_switch'] <= at_30['errors_far_from_switch'] + 6
