"""
Tests of the switch-information oracle (ocr_nodes.core.sim.switch_oracle).

The Monte Carlo error rate against the closed form for two Gaussian hypotheses, the rollout
against the person simulation it copies, and the oracle on a short simulated motion.
"""
import math
import subprocess
import sys

import numpy as np
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.arm3d import Arm3D
from ocr_nodes.core.ocp.cubic import CubicOCP
from ocr_nodes.core.recognition.primitives import load_library
from ocr_nodes.core.sim.demo_data import PersonConfig, sample_motion, simulate_person
from ocr_nodes.core.sim.switch_oracle import map_error_rates, rollout, switch_information
import pytest


def _phi(x):
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def test_two_hypotheses_with_equal_priors_match_the_closed_form():
    # LLR ~ N(D, 2 D) with D = sum |mu_0 - mu_1|^2 / (2 sigma^2): P(wrong) = Phi(-sqrt(D/2))
    sigma = 0.02
    offsets = np.array([[0.0, 0.0, 0.0], [0.005, 0.0, 0.0], [0.01, 0.01, 0.0],
                        [0.02, 0.01, 0.005], [0.04, 0.02, 0.01]])
    means = np.stack([np.zeros_like(offsets), offsets])
    error = map_error_rates(means, 0, sigma, np.zeros(2), 200000, np.random.default_rng(1))
    d = np.cumsum(np.sum(offsets ** 2, axis=1)) / (2.0 * sigma ** 2)
    expected = [0.5 if dk == 0.0 else _phi(-math.sqrt(dk / 2.0)) for dk in d]
    np.testing.assert_allclose(error, expected, atol=4e-3)
    # a prior in favour of the wrong hypothesis delays the decision
    biased = map_error_rates(means, 0, sigma, np.array([0.0, 3.0]), 20000,
                             np.random.default_rng(2))
    assert np.all(biased >= error - 0.01) and biased[-1] > error[-1]


@pytest.fixture(scope='module')
def person_parts():
    library = load_library()
    person = PersonConfig(duration_s=6.0, dwell_s=(2.0, 2.5), weight_scatter_log10=0.0,
                          horizon_points=21)
    arm = Arm3D(arm_params(person.height_m, person.mass_kg))
    ocp = CubicOCP(arm, action='reach', M=person.horizon_points)
    motion = simulate_person(library, person, np.random.default_rng(3), ocp=ocp)
    return library, person, arm, ocp, motion


def test_rollout_reproduces_the_person_simulation(person_parts):
    library, person, _, ocp, motion = person_parts
    # without weight scatter, the rollout in a segment's mode is the simulated motion
    s = 10
    mode = int(motion.modes[s])
    end = s + 1
    while end < motion.modes.size and motion.modes[end] == mode:
        end += 1
    times = np.linspace(motion.control_times[s], motion.control_times[end - 1], 7)
    states = rollout(library, ocp, motion.states[s], motion.control_times[s], mode, times,
                     person.control_rate_hz)
    reference, _ = sample_motion(motion, ocp, times)
    np.testing.assert_allclose(states, reference, atol=1e-6)
    with pytest.raises(ValueError, match='before the start'):
        rollout(library, ocp, motion.states[s], motion.control_times[s], mode,
                times[:1] - 1.0, person.control_rate_hz)


def test_oracle_on_a_short_motion(person_parts):
    library, _, arm, ocp, motion = person_parts
    rows = switch_information(library, motion, ocp, arm, 30.0, 0.015, frames=6, draws=2000)
    switches = np.flatnonzero(motion.modes[1:] != motion.modes[:-1])
    assert len(rows) == switches.size + 1 and rows[0]['old'] == -1 and rows[0]['frame'] == 0
    for r in rows:
        e = np.asarray(r['error'])
        assert e.shape == (6,) and np.all((e >= 0.0) & (e <= 1.0))
        assert r['new'] != r['old'] and r['closest'] != r['new']
        llr = np.asarray(r['expected_llr'][r['closest']])
        assert np.all(np.diff(llr) >= 0.0)   # evidence only accumulates
        # nothing distinguishes the modes at the switch frame; five frames later mostly it
        # does (the start, from rest, is slower)
        assert e[-1] < e[1] and e[-1] < (0.5 if r['old'] < 0 else 0.1)
    assert rows[1]['old'] == rows[0]['new']


def test_report_command_prints_the_oracle(tmp_path):
    out = subprocess.run([sys.executable, '-m', 'ocr_nodes.cli', 'report-recognition',
                          '--switch-information', '--rates', '7', '--draws', '200',
                          '--out', str(tmp_path)], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert 'P(all errors within 2 frames)' in out.stdout
    assert (tmp_path / 'switch_information.json').exists()
    bad = subprocess.run([sys.executable, '-m', 'ocr_nodes.cli', 'report-recognition',
                          '--switch-information', '--noise', '-1', '--out', str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and '--noise' in bad.stderr
