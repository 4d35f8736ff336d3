"""rosbag2 round trips of the ocr_msgs types with rosbags (sqlite3 and mcap)."""
import pathlib

import numpy as np
from ocr_nodes.core.files import bags
import pytest

MSG_DIR = pathlib.Path(__file__).resolve().parents[2] / 'msg_defs' / 'msg'


def _track(T=40, seed=0):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.02, 0.05, T))
    t -= t[0]
    joints = {n: rng.normal(size=(T, 3)) for n in ('r_shoulder', 'r_elbow', 'r_hand')}
    joints['r_elbow'][3] = np.nan     # a frame where the tracker lost the elbow
    conf = {n: rng.uniform(0, 1, T) for n in joints}
    labels = [f'reach_{k // 10}' for k in range(T)]
    return t, joints, conf, labels


def test_definitions_come_from_msg_files():
    assert bags.msg_definition_dir() == MSG_DIR
    store = bags.typestore()
    fields = [f[0] for f in store.fielddefs[bags.SKELETON_TYPE][1]]
    text = (MSG_DIR / 'Skeleton3D.msg').read_text()
    declared = [ln.split()[1] for ln in text.splitlines() if ln.strip() and ln[0] != '#']
    assert fields == declared


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_round_trip_equal(tmp_path, storage):
    t, joints, conf, labels = _track()
    path = tmp_path / f'bag_{storage}'
    bags.write_skeleton_bag(path, t, joints, body_id='bob', frame_id='mocap',
                            storage=storage, labels=labels, confidences=conf)
    suffix = {'sqlite3': '.db3', 'mcap': '.mcap'}[storage]
    assert any(p.suffix == suffix for p in path.iterdir())
    tr = bags.read_skeleton_bag(path)
    assert tr.body_id == 'bob' and tr.frame_id == 'mocap' and tr.topic == '/skeleton'
    assert tr.joint_names == ('r_shoulder', 'r_elbow', 'r_hand')
    np.testing.assert_allclose(tr.times, t, atol=1e-9)
    np.testing.assert_allclose(tr.stamps - tr.stamps[0], t, atol=1e-6)  # float64 epoch s
    for j, name in enumerate(tr.joint_names):
        np.testing.assert_array_equal(tr.joint(name), joints[name])  # NaN where absent
        present = np.isfinite(joints[name][:, 0])
        np.testing.assert_allclose(tr.confidences[present, j],
                                   conf[name][present].astype(np.float32))
    lt, modes = bags.read_labels(path)
    assert modes == labels
    np.testing.assert_allclose(lt, t, atol=1e-9)


def test_segment_and_body_selection(tmp_path):
    t, joints, _, _ = _track()
    bags.write_skeleton_bag(tmp_path / 'b', t, joints)
    seg = bags.read_skeleton_bag(tmp_path / 'b', start=t[10], end=t[20])
    np.testing.assert_allclose(seg.times, t[10:21], atol=1e-9)
    with pytest.raises(bags.BagError, match='body'):
        bags.read_skeleton_bag(tmp_path / 'b', body_id='nobody')
    with pytest.raises(bags.BagError, match='no Skeleton3D frames'):
        bags.read_skeleton_bag(tmp_path / 'b', start=1e3, end=2e3)


def test_bad_bags_give_clear_errors(tmp_path):
    with pytest.raises(bags.BagError, match='not found'):
        bags.read_skeleton_bag(tmp_path / 'missing')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(bags.BagError, match='cannot open'):
        bags.read_skeleton_bag(tmp_path / 'empty')
    t, joints, _, labels = _track()
    bags.write_skeleton_bag(tmp_path / 'ok', t, joints, labels=labels)
    with pytest.raises(bags.BagError, match='not in bag'):
        bags.read_skeleton_bag(tmp_path / 'ok', topic='/other')
    with pytest.raises(bags.BagError, match='has type'):
        bags.read_skeleton_bag(tmp_path / 'ok', topic='/skeleton/ground_truth')
    db = next((tmp_path / 'ok').glob('*.db3'))
    db.write_bytes(db.read_bytes()[:200])     # truncated file
    with pytest.raises(bags.BagError):
        bags.read_skeleton_bag(tmp_path / 'ok')


def test_resolve_inside_refuses_escapes(tmp_path):
    root = tmp_path / 'root'
    (root / 'bags' / 'a').mkdir(parents=True)
    (tmp_path / 'secret').mkdir()
    assert bags.resolve_inside(root, 'bags/a') == (root / 'bags' / 'a').resolve()
    assert bags.resolve_inside(root, str(root / 'bags' / 'a')) == (root / 'bags/a').resolve()
    (root / 'link').symlink_to(tmp_path / 'secret')
    (root / 'inner').symlink_to(root / 'bags')
    assert bags.resolve_inside(root, 'inner/a') == (root / 'bags' / 'a').resolve()
    for bad, why in [('', 'empty'), ('bags/../../secret', r'\.\.'),
                     (str(tmp_path / 'secret'), 'outside'), ('link', 'outside'),
                     ('/etc/passwd', 'outside')]:
        with pytest.raises(bags.BagError, match=why):
            bags.resolve_inside(root, bad)
