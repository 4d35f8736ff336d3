"""
Weight sweeps and K-means cluster maps (thesis sec. 2.2.3) on a tiny grid.

The sweep runs the real forward solver (CubicOCP) on 2 x 2 weights x 2 subjects; the tests
check resuming from the cache, the shapes of the labels, that the same weights for a
different subject fall into the same cluster, and the parallel path.
"""
import json
import math
import pathlib

import numpy as np
from ocr_nodes.core.ocp import clusters, sweep
import pytest

TINY_WP = (0.0, 3.0)
TINY_WV = (0.0, 2.0)
SUBJECTS = ((1.75, 70.0), (1.60, 85.0))

_CALLS = {'solves': 0}


class _CountingSolver:
    """Real solver, counting its solves (to see what a resumed sweep recomputes)."""

    def __init__(self, inner):
        self.inner = inner

    def solve(self, *args, **kwargs):
        _CALLS['solves'] += 1
        return self.inner.solve(*args, **kwargs)


def _counting_factory(action, height, mass, n_points):
    return _CountingSolver(sweep._default_solver_factory(action, height, mass, n_points))


def _tiny_spec(subjects=SUBJECTS):
    start, target = sweep.default_problem('reach')
    return sweep.SweepSpec(action='reach', log_wp=TINY_WP, log_wv=TINY_WV, subjects=subjects,
                           start=start, target=target, n_points=41)


@pytest.fixture(scope='module')
def tiny_run(tmp_path_factory):
    spec = _tiny_spec()
    cache = tmp_path_factory.mktemp('sweep') / 'reach.jsonl'
    _CALLS['solves'] = 0
    run = sweep.run_sweep(spec, cache, jobs=1, resume=False, progress=None,
                          solver_factory=_counting_factory, passes=1)
    assert _CALLS['solves'] == len(spec.cells()) == 8
    return spec, cache, run


def test_grid_axis():
    assert sweep.grid_axis(0.0, 4.0, 0.5) == tuple(0.5 * i for i in range(9))
    assert sweep.grid_axis(-1.0, 6.0, 0.25)[-1] == 6.0
    assert len(sweep.grid_axis(-1.0, 6.0, 0.25)) == 29
    assert sweep.grid_axis(0.0, 1.0, 0.3) == (0.0, 0.3, 0.6, 0.9)
    with pytest.raises(ValueError):
        sweep.grid_axis(0.0, 1.0, 0.0)


def test_trajectory_features_closed_form():
    """Straight-line path with s(tau) = tau^2: features are tau_k^2 (c - e0)/|c - e0|."""
    start = np.array([0.1, -0.2, -0.7])
    target = np.array([0.4, -0.1, -0.2])
    t = np.linspace(0.0, 0.8, 81)
    s = (t / 0.8) ** 2
    record = {'t': t.tolist(), 'hand': (start + np.outer(0.5 * s, target - start)).tolist(),
              'tf': 0.8}
    feats = clusters.trajectory_features(record, start, target, n_samples=5, duration_weight=2.0)
    tau = np.linspace(0.0, 1.0, 5)
    unit = (target - start) / np.linalg.norm(target - start)
    expected = np.outer(0.5 * tau ** 2, unit)
    np.testing.assert_allclose(feats[:-1], expected.ravel(), rtol=0, atol=2e-4)
    assert feats[-1] == pytest.approx(1.6)


def test_load_cache_skips_broken_lines(tmp_path):
    path = tmp_path / 'c.jsonl'
    path.write_text(json.dumps({'key': 'a', 'v': 1}) + '\n\n' + '{"key": "b", "v"'
                    + '\n' + json.dumps({'key': 'a', 'v': 2}) + '\n')
    assert sweep.load_cache(path) == {'a': {'key': 'a', 'v': 2}}
    assert sweep.load_cache(tmp_path / 'missing.jsonl') == {}


def test_tiny_sweep_solves_and_is_physical(tiny_run):
    spec, _, run = tiny_run
    assert [r['key'] for r in run.records] == [spec.key(c) for c in spec.cells()]
    assert all(r['success'] for r in run.records), [r['message'] for r in run.records]
    target = np.array(spec.target)
    for rec, cell in zip(run.records, spec.cells()):
        start_hand = clusters.start_hand_position('reach', cell.height, cell.mass, spec.start)
        hand = np.array(rec['hand'])
        np.testing.assert_allclose(hand[0], start_hand, atol=1e-6)
        scaled_error = np.linalg.norm(hand[-1] - target) / np.linalg.norm(target - start_hand)
        # sec. 2.2.3: 80-90 % of the distance left at w_p = 1, a few % at w_p = 10^3
        if cell.log_wp == 0.0:
            assert scaled_error > 0.5
        else:
            assert scaled_error < 0.25
        assert 0.0 < rec['tf'] < 5.0


def test_resume_skips_done_cells(tiny_run, tmp_path):
    spec, cache, run = tiny_run
    lines = cache.read_text().splitlines()
    partial = tmp_path / 'partial.jsonl'
    # keep 5 cells and an interrupted half line
    partial.write_text('\n'.join(lines[:5]) + '\n' + lines[5][:40])
    _CALLS['solves'] = 0
    again = sweep.run_sweep(spec, partial, jobs=1, resume=True, progress=None,
                            solver_factory=_counting_factory, passes=1)
    assert _CALLS['solves'] == 3
    assert (again.solved, again.reused) == (3, 5)
    for old, new in zip(run.records, again.records):
        assert old['key'] == new['key']
        assert new['tf'] == pytest.approx(old['tf'], rel=1e-6)
    # a second resume solves nothing
    _CALLS['solves'] = 0
    third = sweep.run_sweep(spec, partial, jobs=1, resume=True, progress=None,
                            solver_factory=_counting_factory, passes=1)
    assert _CALLS['solves'] == 0 and third.solved == 0
    # a different problem (other target) does not reuse the cache
    other = sweep.SweepSpec(action='reach', log_wp=TINY_WP, log_wv=TINY_WV, subjects=SUBJECTS,
                            start=spec.start, target=(0.3, -0.1, -0.3), n_points=41)
    assert other.fingerprint != spec.fingerprint
    assert all(other.key(c) not in sweep.load_cache(partial) for c in other.cells())


def test_cluster_labels_shape_and_subject_invariance(tiny_run, tmp_path):
    spec, _, run = tiny_run
    clustering = clusters.cluster_sweep(run, spec, k=2, k_max=4)
    assert clustering.labels.shape == (2, 2, 2)
    assert set(np.unique(clustering.labels)) == {0, 1}
    # same weights, different subject: same cluster (thesis sec. 2.2.3)
    np.testing.assert_array_equal(clustering.labels[0], clustering.labels[1])
    assert clustering.subject_agreement == 1.0
    # no movement (w_p = 1) and a full reach (w_p = 10^3) are different clusters; labels
    # are ordered by log10 w_p
    assert list(clustering.labels[0][:, 0]) == [0, 1]
    curve = clustering.variance_curve
    assert curve[0] == pytest.approx(1.0)
    assert all(b <= a + 1e-12 for a, b in zip(curve, curve[1:]))
    cmap = clusters.cluster_map(spec, clustering)
    assert np.array(cmap['labels']).shape == (len(TINY_WP), len(TINY_WV))
    for key in ('action', 'log_wp', 'log_wv', 'labels', 'k', 'subject', 'target', 'start',
                'features'):
        assert key in cmap
    path = tmp_path / 'map.json'
    clusters.write_cluster_map(path, cmap)
    assert json.loads(path.read_text())['labels'] == cmap['labels']
    png = tmp_path / 'map.png'
    clusters.plot_cluster_map(cmap, png, records=run.records[:4])
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_parallel_sweep_matches_serial(tiny_run, tmp_path):
    spec, _, run = tiny_run
    one = _tiny_spec(subjects=SUBJECTS[:1])
    par = sweep.run_sweep(one, tmp_path / 'par.jsonl', jobs=2, resume=False, progress=None,
                          passes=1)
    assert par.jobs == 2 and par.solved == 4
    serial = {r['key']: r for r in run.records}
    for rec in par.records:
        ref = serial[rec['key']]
        assert rec['success'] == ref['success']
        assert rec['tf'] == pytest.approx(ref['tf'], rel=1e-6)
        np.testing.assert_allclose(rec['hand'], ref['hand'], rtol=0, atol=1e-6)
    assert not math.isnan(par.wall_s)


def test_continuation_passes_never_increase_cost(tiny_run, tmp_path):
    spec, cache, run = tiny_run
    copy = tmp_path / 'polish.jsonl'
    copy.write_text(cache.read_text())
    _CALLS['solves'] = 0
    polished = sweep.run_sweep(spec, copy, jobs=1, resume=True, progress=None,
                               solver_factory=_counting_factory, passes=3)
    assert polished.reused >= len(spec.cells())  # pass 0 came from the cache
    n_warm = sum(len(sweep._neighbour_starts(spec, spec.cells(), run.records, n))
                 for n in range(len(spec.cells())))
    assert _CALLS['solves'] >= n_warm > 0  # pass 1 tried every neighbour's solution
    for cold, final in zip(run.records, polished.records):
        assert final['success']
        assert final['cost'] <= cold['cost'] * (1 + 1e-12)
        assert final['pass'] >= 1
    # the last pass improved nothing (or the pass limit was hit), and a rerun solves nothing
    _CALLS['solves'] = 0
    again = sweep.run_sweep(spec, copy, jobs=1, resume=True, progress=None,
                            solver_factory=_counting_factory, passes=3)
    assert _CALLS['solves'] == 0
    assert [r['cost'] for r in again.records] == [r['cost'] for r in polished.records]


@pytest.mark.parametrize('action, different', [
    # reach: no movement (w_p = 1) vs the most accurate reach (largest w_p), sec. 2.2.3
    ('reach', ((0, 0), (-1, 0))),
    # punch: the underarm swing (largest w_v, w_p = 1) vs reach-like punches (low w_v,
    # largest w_p), sec. 2.3 / Table 2.1
    ('punch', ((0, -1), (-1, 0))),
])
def test_shipped_cluster_maps(action, different):
    path = pathlib.Path(__file__).resolve().parents[2] / 'config' / f'cluster_map_{action}.json'
    cmap = json.loads(path.read_text())
    assert cmap['action'] == action
    labels = np.array(cmap['labels'])
    assert labels.shape == (len(cmap['log_wp']), len(cmap['log_wv']))
    assert labels.min() >= -1 and labels.max() < cmap['k']
    assert set(range(cmap['k'])) <= set(np.unique(np.array(cmap['labels_by_subject'])))
    assert cmap['subject'] == {'height_m': 1.75, 'mass_kg': 70.0}
    start, target = sweep.default_problem(action)
    assert cmap['start'] == pytest.approx(list(start)) and cmap['target'] == list(target)
    assert len(cmap['variance_curve']) >= cmap['k']
    # B's look-up reads the same cells
    for i, a in enumerate(cmap['log_wp']):
        for j, b in enumerate(cmap['log_wv']):
            expected = None if labels[i, j] < 0 else int(labels[i, j])
            assert clusters.lookup_cluster(action, a + 0.01, b - 0.01, path=str(path)) == expected
    assert labels[different[0]] != labels[different[1]]
