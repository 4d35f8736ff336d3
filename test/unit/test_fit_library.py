"""
``ocr fit-library``: the library's weights from labelled recordings (thesis ch. 3 -> ch. 4).

A person simulated with other weights than the library's, recorded without tracker noise:
every labelled run is fitted, each mode's weights become its fits' medians, and the written
library loads and recognises.
"""
import numpy as np
from ocr_nodes.core.ioc.library import fit_library, labelled_runs, LabelledTrack
from ocr_nodes.core.recognition.primitives import load_library
import pytest

#: the simulated person's weights (the shipped library has 3.5 / 2.5)
PERSON_LOG_W = (3.0, 2.0)


def test_labelled_runs_split_at_every_change_and_skip_other_labels():
    times = np.arange(9) * 0.5
    labels = ['a', 'a', 'rest', 'b', 'b', 'b', 'a', 'x', 'a']
    assert labelled_runs(times, labels, ('a', 'b')) == [
        ('a', 0.0, 0.5), ('b', 1.5, 2.5), ('a', 3.0, 3.0), ('a', 4.0, 4.0)]
    assert labelled_runs([], [], ('a',)) == []


@pytest.fixture(scope='module')
def labelled_bag(tmp_path_factory):
    """Two reaches of the person (one-shot optimal, 0.5 s rest each side) in one folder."""
    import contextlib
    import io

    from ocr_nodes.cli import main
    library = load_library()
    folder = tmp_path_factory.mktemp('fit_library')
    paths = []
    for prim in library.primitives[:2]:
        path = str(folder / prim.name)
        with contextlib.redirect_stdout(io.StringIO()):
            assert main(['simulate', 'reach', '--log-wp', str(PERSON_LOG_W[0]), '--log-wv',
                         str(PERSON_LOG_W[1]), '--target', *map(str, prim.target),
                         '--bag', path, '--label', prim.name]) == 0
        paths.append(path)
    return paths


def test_fit_library_recovers_the_persons_weights(labelled_bag):
    from ocr_nodes.core.files.bags import read_labels, read_skeleton_bag
    library = load_library()
    recordings = []
    for path in labelled_bag:
        times, modes = read_labels(path)
        recordings.append(LabelledTrack(name=path, track=read_skeleton_bag(path),
                                        label_times=times, label_modes=tuple(modes)))
    fitted, rows, summary = fit_library(recordings, library)
    assert [r['mode'] for r in rows] == list(library.mode_names[:2])
    assert all(r['success'] for r in rows), [r['message'] for r in rows]
    for r in rows:
        assert abs(r['log10_wp'] - PERSON_LOG_W[0]) < 0.05, r
        assert abs(r['log10_wv'] - PERSON_LOG_W[1]) < 0.05, r
    assert fitted.mode_names == library.mode_names
    np.testing.assert_array_equal(fitted.targets, library.targets)
    for entry, prim, old in zip(summary, fitted.primitives, library.primitives):
        if entry['successful']:
            assert entry['changed']
            assert abs(np.log10(prim.w_p) - PERSON_LOG_W[0]) < 0.05
        else:                            # a mode the person never did keeps its weights
            assert not entry['changed'] and prim == old
    with pytest.raises(ValueError, match='min_fits'):
        fit_library(recordings, library, min_fits=0)


def test_fit_library_command_writes_a_library_the_recognizer_reads(
        labelled_bag, tmp_path, capsys):
    import json

    from ocr_nodes.cli import main
    out = tmp_path / 'fitted.yaml'
    assert main(['fit-library', *labelled_bag, '-o', str(out), '--json']) == 0
    report = json.loads(capsys.readouterr().out)
    assert [m['changed'] for m in report['modes']] == [True, True, False, False]
    fitted = load_library(str(out))
    assert fitted.mode_names == load_library().mode_names
    assert main(['recognize', labelled_bag[0], '--primitives', str(out), '--particles', '30',
                 '--end', '1', '--json']) == 0
    assert json.loads(capsys.readouterr().out)['n_frames'] == 31     # 0 to 1 s at 30 Hz
    assert main(['fit-library', labelled_bag[0], '--min-fits', '0']) == 2
    assert 'min-fits' in capsys.readouterr().err
    # labels that are no library mode: nothing to fit, exit status 1 with the reason
    assert main(['fit-library', labelled_bag[0], '--primitives', str(_renamed(tmp_path))]) == 1
    assert 'no labelled run' in capsys.readouterr().err


def _renamed(tmp_path):
    import yaml

    from ocr_nodes.core.recognition.primitives import library_to_dict
    data = library_to_dict(load_library())
    for k, mode in enumerate(data['library']['modes']):
        mode['name'] = 'other_%d' % k
    path = tmp_path / 'other.yaml'
    path.write_text(yaml.safe_dump(data))
    return path
