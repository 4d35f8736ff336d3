"""
`ocr fit-batch`: a real LocalCluster over simulated bags, resuming, bad manifest rows.

The bags are `ocr simulate reach ... --bag` motions (a forward-optimal reach between 0.5 s
of rest before and after); the manifest gives each its reach window [0.5, 0.5 + tf] s.
Numbers are compared with ``--method cubic``, which is exact on the forward solver's
motions and deterministic (the default ``ml`` has a wall-clock budget).
"""
import contextlib
import csv
import io
import json
import pathlib
import subprocess
import sys

from ocr_nodes.cli import main
from ocr_nodes.core.batch import manifest, results, summary
from ocr_nodes.core.ioc import batch
from ocr_nodes.engine.progress import Progress
import pytest

#: (log10 w_p, log10 w_v, target, subject, label) of the simulated bags
TRUTH = (
    (2.0, 1.5, (0.35, -0.10, -0.25), 's1', 'first'),
    (3.0, 1.5, (0.35, -0.10, -0.25), 's1', 'first'),
    (2.5, 2.5, (0.40, -0.05, -0.20), 's1', 'second'),
    (3.5, 1.0, (0.35, -0.10, -0.25), 's2', 'first'),
    (1.5, 0.5, (0.30, -0.15, -0.30), 's2', 'second'),
)
HOLD_S = 0.5
HEADER = 'bag,action,target_x,target_y,target_z,start,end,subject,label,movement'


def _simulate(bag, log_wp, log_wv, target):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = main(['simulate', 'reach', '--log-wp', str(log_wp), '--log-wv', str(log_wv),
                       '--target', *map(str, target), '--bag', str(bag), '--json',
                       '--hold', str(HOLD_S)])
    assert status == 0
    return json.loads(out.getvalue())['tf']


@pytest.fixture(scope='module')
def study(tmp_path_factory):
    """Five simulated bags and one corrupt one, with the manifest lines of each."""
    root = tmp_path_factory.mktemp('study')
    (root / 'bags').mkdir()
    lines = []
    for k, (wp, wv, target, subject, label) in enumerate(TRUTH):
        tf = _simulate(root / 'bags' / f'reach{k}', wp, wv, target)
        # cut by hand to the movement: fitted as the window, with its t_f (cubic is exact)
        lines.append(f'bags/reach{k},reach,{target[0]},{target[1]},{target[2]},{HOLD_S},'
                     f'{HOLD_S + tf!r},{subject},{label},window')
    corrupt = root / 'bags' / 'corrupt'
    subprocess.run(['cp', '-r', str(root / 'bags' / 'reach0'), str(corrupt)], check=True)
    db3 = next(corrupt.glob('*.db3'))
    db3.write_bytes(db3.read_bytes()[:len(db3.read_bytes()) // 3])
    lines.append(f'bags/corrupt,reach,0.35,-0.1,-0.25,{HOLD_S},1.2,s2,first,window')
    return root, lines


def _manifest(path, lines):
    path.write_text(HEADER + '\n' + '\n'.join(lines) + '\n')
    return str(path)


def _run(argv, capsys):
    status = main(['fit-batch', *argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _numbers(rows):
    """Every column but the wall-clock time, for comparing runs."""
    return [{k: v for k, v in r.items() if k != 'fit_ms'} for r in rows]


def test_local_cluster_fits_five_bags_and_records_the_corrupt_one(study, tmp_path, capsys):
    root, lines = study
    man = _manifest(root / 'manifest.csv', lines)
    out = tmp_path / 'results.csv'
    status, stdout, stderr = _run([man, '--out', str(out), '--workers', '2', '--method',
                                   'cubic'], capsys)
    assert status == 0, stderr
    assert 'LocalCluster at tcp://127.0.0.1:' in stderr and '2 workers x 1 thread' in stderr
    assert '6/6 bags done, 1 failed' in stderr and 'bags/s' in stderr
    rows = results.read_results(out)
    assert [r['row'] for r in rows] == [1, 2, 3, 4, 5, 6]          # manifest order
    for r, (wp, wv, target, subject, label) in zip(rows[:5], TRUTH):
        assert r['success'] and r['error'] is None and r['method'] == 'cubic'
        assert abs(r['log10_wp'] - wp) < 2e-3 and abs(r['log10_wv'] - wv) < 2e-3
        assert r['segment_start'] == HOLD_S and abs(r['segment_end'] - r['end']) < 1e-9
        assert abs(r['tf'] - (r['end'] - HOLD_S)) < 1e-9
        assert (r['subject'], r['label'], r['movement'], r['movement_index']) == (
            subject, label, 'window', None)
        assert r['residual_terminal'] is not None and r['fit_ms'] > 0.0
        assert r['bag_path'] == str(root / 'bags' / f'reach{r["row"] - 1}')
    bad = rows[5]
    assert not bad['success'] and bad['error'] == 'bag' and bad['log10_wp'] is None
    assert 'malformed' in bad['message'] or 'corrupt' in bad['message']
    # the summary: per subject and label, and the estimates over the cluster map
    assert 's1' in stdout and 'second' in stdout and 'median (IQR)' in stdout
    png = tmp_path / 'results_on_cluster_map.png'
    assert png.read_bytes()[:4] == b'\x89PNG'
    # the same numbers with the rows fitted in this process, one after the other
    serial = tmp_path / 'serial.csv'
    assert _run([man, '--out', str(serial), '--workers', '0', '--method', 'cubic',
                 '--plot', 'none'], capsys)[0] == 0
    assert _numbers(results.read_results(serial)) == _numbers(rows)
    # a rerun finds everything done and starts no cluster
    status, _, stderr = _run([man, '--out', str(out), '--workers', '2', '--method', 'cubic'],
                             capsys)
    assert status == 0 and '6 already in' in stderr and 'engine:' not in stderr
    assert results.read_results(out) == rows


def test_resume_skips_done_rows_and_an_interrupt_leaves_a_whole_file(study, tmp_path, capsys,
                                                                     monkeypatch):
    root, lines = study
    out = tmp_path / 'results.csv'
    # the first three rows, then the whole manifest: only the other three are fitted
    man3 = _manifest(root / 'first3.csv', lines[:3])
    assert _run([man3, '--out', str(out), '--workers', '0', '--method', 'cubic'],
                capsys)[0] == 0
    first = results.read_results(out)
    man = _manifest(root / 'all.csv', lines)
    status, _, stderr = _run([man, '--out', str(out), '--workers', '0', '--method', 'cubic'],
                             capsys)
    assert status == 0 and '3 already in' in stderr and '3 to fit' in stderr
    rows = results.read_results(out)
    assert len(rows) == 6 and rows[:3] == first          # carried over, fit_ms and all
    # another label is metadata: kept rows take it from the manifest without a refit
    relabelled = [lines[0].replace(',first', ',third')] + lines[1:]
    man = _manifest(root / 'relabelled.csv', relabelled)
    status, _, stderr = _run([man, '--out', str(out), '--workers', '0', '--method', 'cubic'],
                             capsys)
    assert status == 0 and '6 already in' in stderr
    assert results.read_results(out)[0]['label'] == 'third'
    # another target is another input: that row is fitted again
    moved = [lines[0].replace('0.35,-0.1,-0.25', '0.36,-0.1,-0.25')] + lines[1:]
    man = _manifest(root / 'moved.csv', moved)
    status, _, stderr = _run([man, '--out', str(out), '--workers', '0', '--method', 'cubic'],
                             capsys)
    assert status == 0 and '5 already in' in stderr and '1 to fit' in stderr
    assert '1 result rows of' in stderr                  # the old row is kept, at the end
    assert len(results.read_results(out)) == 7

    # Ctrl-C during the third fit: two rows in a whole, sorted file; the rerun fits the rest
    fresh = tmp_path / 'interrupted.csv'
    calls = []
    real = batch.fit_row

    def interrupted(row, all_movements=False):
        calls.append(row['row'])
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(row, all_movements)

    monkeypatch.setattr(batch, 'fit_row', interrupted)
    man = _manifest(root / 'all.csv', lines)
    status, _, stderr = _run([man, '--out', str(fresh), '--workers', '0', '--method', 'cubic'],
                             capsys)
    assert status == 130 and 'interrupted' in stderr
    text = fresh.read_text()
    assert text.endswith('\n') and len(list(csv.reader(io.StringIO(text)))) == 3
    assert [r['row'] for r in results.read_results(fresh)] == [1, 2]
    monkeypatch.setattr(batch, 'fit_row', real)
    # a hard kill in the middle of a line: the cut line is dropped and its row refitted
    with open(fresh, 'a') as handle:
        handle.write('bags/reach2,reach,0.4,-0.05')
    # a row lost with its worker is retried
    lost = results.read_results(fresh)
    lost[1] = batch.failure({k: lost[1][k] for k in lost[1] if k not in dict(
        batch.FIT_COLUMNS)}, 'engine: task lost', 'engine')
    cols = results.result_columns()
    results.write_results(tmp_path / 'lost.csv', lost, cols)
    with open(tmp_path / 'lost.csv', 'a') as handle:
        handle.write('bags/reach2,reach,0.4,-0.05')
    status, _, stderr = _run([man, '--out', str(tmp_path / 'lost.csv'), '--workers', '0',
                              '--method', 'cubic'], capsys)
    assert status == 0 and '1 already in' in stderr and '5 to fit' in stderr
    done = results.read_results(tmp_path / 'lost.csv')
    whole = results.read_results(out)[:6]
    assert _numbers(done[1:]) == _numbers(whole[1:]) and done[0]['label'] == 'first'


def test_whole_bags_are_fitted_on_their_detected_movement(study, tmp_path, capsys):
    # no window and no movement: 'auto' finds the reach between the rests; ml, whose t_f
    # is its own, gives the weights of the simulation
    root, lines = study
    whole = [','.join(cells[:5] + ['', ''] + cells[7:9] + ['']) for cells in
             csv.reader(lines[:2])]
    man = _manifest(root / 'whole.csv', whole)
    out = tmp_path / 'whole.csv'
    status, _, stderr = _run([man, '--out', str(out), '--workers', '0', '--method', 'ml',
                              '--plot', 'none'], capsys)
    assert status == 0, stderr
    for r, (wp, wv, *_), line in zip(results.read_results(out), TRUTH, lines):
        assert r['success'] and r['converged'] and r['solves'] > 0, r['message']
        assert abs(r['log10_wp'] - wp) < 0.05 and abs(r['log10_wv'] - wv) < 0.05
        assert (r['movement_index'], r['movements']) == (0, 1) and not r['warnings']
        end = float(next(csv.reader([line]))[6])
        assert abs(r['segment_start'] - HOLD_S) < 0.034 and abs(r['segment_end'] - end) < 0.034


def test_bad_manifest_rows_are_reported_per_row(study, tmp_path, capsys):
    root, lines = study
    good = lines[0]
    bad = [
        'bags/nowhere,reach,0.35,-0.1,-0.25,,,s1,first,',           # missing bag
        'bags/reach0,wave,0.35,-0.1,-0.25,,,s1,first,',             # bad action
        'bags/reach0,reach,nan,-0.1,-0.25,,,s1,first,',             # NaN target
        'bags/reach0,reach,0.35,-0.1,,,,s1,first,',                 # missing target_z
        'bags/reach0,reach,0.35,-0.1,-0.25,1.0,0.5,s1,first,',      # end before start
        'bags/reach0,reach,0.35,-0.1,-0.25,abc,,s1,first,',         # not a number
        'bags/reach0,reach,0.35,-0.1,-0.25,,,s1,first,,extra',      # a cell too many
        'bags/reach0,reach,0.35,-0.1,-0.25,,,s1,first,sideways',    # bad movement
    ]
    man = _manifest(root / 'bad.csv', [good] + bad)
    rows, extra = manifest.read_manifest(man)
    assert extra == [] and rows[0]['problem'] is None
    problems = [batch.check_row(r) for r in rows]
    assert problems[0] is None
    expected = ['bag not found', "unknown action 'wave'", 'target_x is nan',
                'missing target_z', 'not after start', "start 'abc' is not a number",
                '11 cells for 10 columns', 'movement must be "auto", "window" or an index']
    for problem, text in zip(problems[1:], expected):
        assert text in problem
    out = tmp_path / 'results.csv'
    status, _, stderr = _run([man, '--out', str(out), '--workers', '0', '--method', 'cubic',
                              '--plot', 'none'], capsys)
    assert status == 0 and '8 manifest row(s) cannot be fitted' in stderr
    got = results.read_results(out)
    assert got[0]['success'] and abs(got[0]['log10_wp'] - TRUTH[0][0]) < 2e-3
    assert [r['error'] for r in got[1:]] == ['input'] * 8
    for r, text in zip(got[1:], expected):
        assert not r['success'] and text in r['message']
    # fit_row itself never raises on such a row, and reports what the reader found
    assert batch.fit_row(rows[2])[0]['error'] == 'input'
    unreadable = dict(rows[0], bag_path=str(root / 'bags' / 'nowhere'))
    assert batch.fit_row(unreadable)[0]['error'] == 'bag'
    # whole-manifest problems stop before any fit
    (root / 'nocols.csv').write_text('bag,action\nbags/reach0,reach\n')
    status, _, stderr = _run([str(root / 'nocols.csv'), '--out', str(out)], capsys)
    assert status == 2 and 'no column(s) target_x' in stderr
    status, _, stderr = _run([man, '--out', str(tmp_path / 'results.txt')], capsys)
    assert status == 2 and '.csv or .parquet' in stderr


def test_yaml_manifest_and_parquet_results(study, tmp_path, capsys):
    root, lines = study
    cells = next(csv.reader([lines[1]]))
    (root / 'manifest.yaml').write_text(
        f'bags:\n  - bag: {cells[0]}\n    action: reach\n'
        f'    target: [{cells[2]}, {cells[3]}, {cells[4]}]\n    start: {cells[5]}\n'
        f'    end: {cells[6]}\n    movement: window\n    subject: s1\n    repetition: 3\n')
    out = tmp_path / 'results.parquet'
    status, _, stderr = _run([str(root / 'manifest.yaml'), '--out', str(out), '--workers', '0',
                              '--method', 'cubic', '--plot', 'none'], capsys)
    assert status == 0, stderr
    rows = results.read_results(out)
    assert len(rows) == 1 and rows[0]['success'] and rows[0]['repetition'] == '3'
    assert abs(rows[0]['log10_wp'] - TRUTH[1][0]) < 2e-3 and rows[0]['label'] is None
    assert isinstance(rows[0]['row'], int) and isinstance(rows[0]['wp_identifiable'], bool)
    status, _, stderr = _run([str(root / 'manifest.yaml'), '--out', str(out), '--workers', '0',
                              '--method', 'cubic', '--plot', 'none'], capsys)
    assert status == 0 and '1 already in' in stderr


def test_summary_groups_by_subject_and_label():
    rows = [
        {'action': 'reach', 'subject': 'a', 'label': 'x', 'success': True, 'log10_wp': 2.0,
         'log10_wv': 1.0, 'cluster': 3},
        {'action': 'reach', 'subject': 'a', 'label': 'x', 'success': True, 'log10_wp': 3.0,
         'log10_wv': 2.0, 'cluster': 4},
        {'action': 'reach', 'subject': 'a', 'label': 'x', 'success': True, 'log10_wp': 4.0,
         'log10_wv': 2.0, 'cluster': 4},
        {'action': 'reach', 'subject': 'a', 'label': 'x', 'success': False, 'log10_wp': None,
         'log10_wv': None, 'cluster': None},
        {'action': 'reach', 'subject': 'b', 'label': None, 'success': True, 'log10_wp': 1.0,
         'log10_wv': 0.5, 'cluster': None},
    ]
    groups = summary.summarize(rows)
    assert [(g['subject'], g['label'], g['fits'], g['ok']) for g in groups] == [
        ('a', 'x', 4, 3), ('b', '', 1, 1)]
    a = groups[0]
    assert a['median_log10_wp'] == 3.0 and a['iqr_log10_wp'] == 1.0      # 2.5 .. 3.5
    assert a['median_log10_wv'] == 2.0 and a['iqr_log10_wv'] == 0.5
    assert a['clusters'] == {3: 1, 4: 2}
    assert 'a            x' in summary.format_summary(groups)


def test_progress_line():
    now = [0.0]
    stream = io.StringIO()
    progress = Progress(10, stream=stream, clock=lambda: now[0])
    progress.update(2, 2, draw=False)             # rows recorded before the engine started
    now[0] = 100.0
    progress.restart_clock()
    now[0] = 102.0
    progress.update(3, 1)
    assert stream.getvalue() == ('fit-batch: 5/10 bags done, 3 failed, 1.50 bags/s, '
                                 'ETA 0:03\n')
    now[0] = 104.0
    progress.update(5, 0)
    progress.finish()
    assert stream.getvalue().splitlines()[-1] == ('fit-batch: 10/10 bags done, 3 failed, '
                                                  '2.00 bags/s, took 0:04')


def test_neither_the_cli_nor_the_core_loads_dask():
    code = (
        'import sys\n'
        'from ocr_nodes.cli import build_parser\n'
        'build_parser(["fit-batch", "--help"])\n'
        'import ocr_nodes.core.batch.results, ocr_nodes.core.batch.summary\n'
        'import ocr_nodes.core.ioc.batch, ocr_nodes.engine.cluster\n'
        'print(sorted(m for m in sys.modules if m.split(".")[0] in ("dask", "distributed")))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60, cwd=pathlib.Path(__file__).resolve().parents[2])
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '[]'


def test_rows_per_task_keeps_every_worker_busy():
    from ocr_nodes.engine.cluster import DaskEngine, MAX_ROWS_PER_TASK
    engine = DaskEngine()
    engine.workers = 2
    assert [engine.rows_per_task(n) for n in (1, 6, 16, 17, 72, 10000)] == [
        1, 1, 1, 2, 5, MAX_ROWS_PER_TASK]
