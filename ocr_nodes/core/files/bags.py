"""
rosbag2 input/output of skeleton tracks and mode labels, without ROS.

Bags are read and written with the pure-Python ``rosbags`` package, so the offline tools
(``ocr fit``, ``ocr recognize``) and the estimator service work on any machine, with or
without a ROS installation. Both rosbag2 storage formats are supported: sqlite3 (``.db3``)
and mcap. The custom message definitions are read from the interface package's ``.msg``
files (``msg_defs/msg`` in a source checkout, ``share/ocr_msgs/msg`` once installed) and
registered in a Jazzy typestore, so they are never duplicated here.
"""
from dataclasses import dataclass
import os
import pathlib
import sys

import numpy as np
from ocr_nodes.core.files.resources import SOURCE_ROOT

SKELETON_TYPE = 'ocr_msgs/msg/Skeleton3D'
LABEL_TYPE = 'ocr_msgs/msg/ModeLabel'
_CUSTOM = ('Skeleton3D', 'ModePosterior', 'ModeLabel')
DEFAULT_START_NS = 1_700_000_000_000_000_000


class BagError(ValueError):
    """A bag could not be read or does not hold what was asked for."""


@dataclass(frozen=True)
class SkeletonTrack:
    """
    One body's skeleton stream read from a bag.

    Attributes
    ----------
    times
        (T,) seconds from the start of the bag (receive/record time)
    stamps
        (T,) header stamps in seconds (measurement time)
    joint_names
        names of the J joints (union over frames, first-seen order)
    positions
        (T, J, 3) metres in ``frame_id``; NaN where a joint is absent in a frame
    confidences
        (T, J) in [0, 1]; NaN where unknown
    body_id
        body of the track
    frame_id
        frame of ``positions``
    topic
        topic read
    dropped
        number of malformed messages skipped (mismatched array lengths)
    body_ids
        every body id seen on the topic

    """

    times: np.ndarray
    stamps: np.ndarray
    joint_names: tuple
    positions: np.ndarray
    confidences: np.ndarray
    body_id: str
    frame_id: str
    topic: str
    dropped: int = 0
    body_ids: tuple = ()

    def joint(self, name):
        """Return the (T, 3) positions of joint ``name`` (KeyError if never tracked)."""
        try:
            return self.positions[:, self.joint_names.index(name), :]
        except ValueError:
            raise KeyError(f'joint {name!r} not in track (has {list(self.joint_names)})')

    def __len__(self):
        return len(self.times)


def msg_definition_dir():
    """
    Find the directory holding the ``ocr_msgs`` ``.msg`` files.

    Looks in the source checkout (``msg_defs/msg`` beside this package), then in every
    prefix of ``AMENT_PREFIX_PATH`` and the running interpreter's prefix
    (``share/ocr_msgs/msg``).
    """
    candidates = [SOURCE_ROOT / 'msg_defs' / 'msg']
    prefixes = os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) + [sys.prefix]
    candidates += [pathlib.Path(p) / 'share' / 'ocr_msgs' / 'msg' for p in prefixes if p]
    for c in candidates:
        if (c / 'Skeleton3D.msg').is_file():
            return c
    raise BagError('cannot find the ocr_msgs message definitions (Skeleton3D.msg); '
                   'looked in: ' + ', '.join(str(c) for c in candidates))


_TYPESTORE = None


def typestore():
    """Jazzy typestore with the ``ocr_msgs`` types registered (built once)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import get_types_from_msg, get_typestore, Stores
        store = get_typestore(Stores.ROS2_JAZZY)
        folder = msg_definition_dir()
        types = {}
        for name in _CUSTOM:
            text = (folder / f'{name}.msg').read_text()
            types.update(get_types_from_msg(text, f'ocr_msgs/msg/{name}'))
        store.register(types)
        _TYPESTORE = store
    return _TYPESTORE


def _storage(storage):
    from rosbags.rosbag2 import StoragePlugin
    try:
        return {'sqlite3': StoragePlugin.SQLITE3, 'mcap': StoragePlugin.MCAP}[storage]
    except KeyError:
        raise ValueError(f'storage must be "sqlite3" or "mcap", not {storage!r}')


def _stamp(store, ns):
    time_cls = store.types['builtin_interfaces/msg/Time']
    return time_cls(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def _header(store, ns, frame_id):
    return store.types['std_msgs/msg/Header'](stamp=_stamp(store, ns), frame_id=frame_id)


def write_skeleton_bag(path, times_s, joints, body_id='0', frame_id='world',
                       topic='/skeleton', storage='sqlite3', labels=None,
                       label_topic='/skeleton/ground_truth', confidences=None,
                       start_ns=DEFAULT_START_NS):
    """
    Write a Skeleton3D stream (and optional ground-truth ModeLabel stream) to a new bag.

    Parameters
    ----------
    path
        directory of the new bag (must not exist)
    times_s
        (T,) seconds from the start of the recording, non-decreasing
    joints
        dict joint name -> (T, 3) positions in metres (NaN rows are left out of the
        message of that frame, as a tracker that lost the joint would do)
    body_id
        the message's body_id
    frame_id
        frame of the positions (header.frame_id)
    topic
        Skeleton3D topic name
    storage
        'sqlite3' or 'mcap'
    labels
        optional sequence of T mode names, written as ModeLabel on ``label_topic``
    label_topic
        topic of the ground-truth ModeLabel stream
    confidences
        optional dict joint name -> (T,) confidences in [0, 1]
    start_ns
        bag time (ns since the epoch) of t = 0

    """
    from rosbags.rosbag2 import Writer
    store = typestore()
    times_s = np.asarray(times_s, dtype=float)
    names = list(joints)
    arrays = {n: np.asarray(joints[n], dtype=float) for n in names}
    for n, a in arrays.items():
        if a.shape != (len(times_s), 3):
            raise ValueError(f'joint {n!r}: expected shape {(len(times_s), 3)}, got {a.shape}')
    if labels is not None and len(labels) != len(times_s):
        raise ValueError('labels must have one entry per frame')
    skel_cls = store.types[SKELETON_TYPE]
    point_cls = store.types['geometry_msgs/msg/Point']
    label_cls = store.types[LABEL_TYPE]
    with Writer(pathlib.Path(path), version=9, storage_plugin=_storage(storage)) as writer:
        conn = writer.add_connection(topic, SKELETON_TYPE, typestore=store)
        lconn = (writer.add_connection(label_topic, LABEL_TYPE, typestore=store)
                 if labels is not None else None)
        for k, t in enumerate(times_s):
            ns = int(start_ns + round(t * 1e9))
            present = [n for n in names if np.all(np.isfinite(arrays[n][k]))]
            conf = (np.array([confidences[n][k] for n in present], dtype=np.float32)
                    if confidences is not None else np.zeros(0, dtype=np.float32))
            msg = skel_cls(
                header=_header(store, ns, frame_id), body_id=str(body_id),
                joint_names=present,
                positions=[point_cls(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                           for p in (arrays[n][k] for n in present)],
                confidences=conf)
            writer.write(conn, ns, store.serialize_cdr(msg, SKELETON_TYPE))
            if lconn is not None:
                lab = label_cls(header=_header(store, ns, frame_id), body_id=str(body_id),
                                mode=str(labels[k]))
                writer.write(lconn, ns, store.serialize_cdr(lab, LABEL_TYPE))


def _open(path):
    from rosbags.rosbag2 import Reader
    p = pathlib.Path(path)
    if not p.exists():
        raise BagError(f'bag not found: {p}')
    try:
        reader = Reader(p)
        reader.open()
    except Exception as exc:  # rosbags raises several types for unreadable bags
        raise BagError(f'cannot open bag {p}: {exc}') from None
    return reader


def _pick(reader, topic, msgtype, what):
    conns = [c for c in reader.connections if c.msgtype == msgtype]
    if topic:
        named = [c for c in reader.connections if c.topic == topic]
        if not named:
            raise BagError(f'topic {topic!r} not in bag (topics: '
                           f'{sorted({c.topic for c in reader.connections})})')
        if named[0].msgtype != msgtype:
            raise BagError(f'topic {topic!r} has type {named[0].msgtype}, expected {msgtype}')
        return named
    if not conns:
        raise BagError(f'no {what} topic ({msgtype}) in bag')
    topics = sorted({c.topic for c in conns})
    if len(topics) > 1:
        raise BagError(f'several {msgtype} topics in bag {topics}; choose one with topic=')
    return conns


def read_skeleton_bag(path, topic=None, body_id=None, start=0.0, end=0.0):
    """
    Read one body's Skeleton3D stream from a bag (sqlite3 or mcap).

    Parameters
    ----------
    path
        bag directory (or its .db3/.mcap file's directory)
    topic
        Skeleton3D topic; None/'' = the only one in the bag
    body_id
        body to read; None/'' = the first body seen
    start
        segment start in seconds from the bag's start
    end
        segment end in seconds from the bag's start; start = end = 0 reads the whole bag

    Raises
    ------
    BagError
        missing or corrupt bag, topic absent or of the wrong type, no frames in the segment.

    """
    if end and end < start:
        raise BagError(f'segment end {end} s is before its start {start} s')
    reader = _open(path)
    try:
        conns = _pick(reader, topic, SKELETON_TYPE, 'Skeleton3D')
        store = typestore()
        t0 = reader.start_time
        names, rows, times, stamps, confs = [], [], [], [], []
        bodies, dropped, frame_id, chosen = [], 0, '', body_id or None
        try:
            for conn, ns, raw in reader.messages(connections=conns):
                t = (ns - t0) * 1e-9
                if (start or end) and (t < start or (end and t > end)):
                    continue
                msg = store.deserialize_cdr(raw, conn.msgtype)
                if msg.body_id not in bodies:
                    bodies.append(msg.body_id)
                if chosen is None:
                    chosen = msg.body_id
                if msg.body_id != chosen:
                    continue
                n = len(msg.joint_names)
                if len(msg.positions) != n or len(msg.confidences) not in (0, n):
                    dropped += 1
                    continue
                for name in msg.joint_names:
                    if name not in names:
                        names.append(name)
                frame_id = msg.header.frame_id
                rows.append({jn: (p.x, p.y, p.z)
                             for jn, p in zip(msg.joint_names, msg.positions)})
                confs.append(dict(zip(msg.joint_names, msg.confidences))
                             if len(msg.confidences) else {})
                times.append(t)
                stamps.append(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec)
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f'corrupt bag {path}: {exc}') from None
    finally:
        reader.close()
    if body_id and body_id not in bodies:
        raise BagError(f'body {body_id!r} not on the topic (bodies: {bodies})')
    if not times:
        raise BagError('no Skeleton3D frames in the selected segment')
    pos = np.full((len(times), len(names), 3), np.nan)
    conf = np.full((len(times), len(names)), np.nan)
    for k, (row, crow) in enumerate(zip(rows, confs)):
        for j, name in enumerate(names):
            if name in row:
                pos[k, j] = row[name]
            if name in crow:
                conf[k, j] = crow[name]
    return SkeletonTrack(times=np.asarray(times), stamps=np.asarray(stamps),
                         joint_names=tuple(names), positions=pos, confidences=conf,
                         body_id=chosen, frame_id=frame_id, topic=conns[0].topic,
                         dropped=dropped, body_ids=tuple(bodies))


def read_labels(path, topic=None, body_id=None):
    """
    Read a ModeLabel (ground truth) stream: returns (times (T,) s from bag start, modes).

    Raises BagError when the bag has no ModeLabel topic.
    """
    reader = _open(path)
    try:
        conns = _pick(reader, topic, LABEL_TYPE, 'ModeLabel')
        store = typestore()
        times, modes = [], []
        for conn, ns, raw in reader.messages(connections=conns):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if body_id and msg.body_id != body_id:
                continue
            times.append((ns - reader.start_time) * 1e-9)
            modes.append(msg.mode)
    finally:
        reader.close()
    return np.asarray(times), modes


def bag_topics(path):
    """Return {topic: msgtype} of a bag."""
    reader = _open(path)
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()


def iter_messages(path, topics=None):
    """
    Yield (topic, msgtype, bag_time_ns, raw_cdr_bytes) in bag order.

    Used by the rosbags-based player, which republishes the raw CDR bytes unchanged.
    """
    reader = _open(path)
    try:
        conns = [c for c in reader.connections if not topics or c.topic in topics]
        for conn, ns, raw in reader.messages(connections=conns):
            yield conn.topic, conn.msgtype, ns, bytes(raw)
    finally:
        reader.close()


def resolve_inside(root, requested):
    """
    Resolve a requested bag path and refuse anything outside ``root``.

    Parameters
    ----------
    root
        directory the caller may read bags from
    requested
        path relative to ``root``, or absolute inside it

    Returns
    -------
    pathlib.Path
        the resolved path (symbolic links followed), inside ``root``

    Raises
    ------
    BagError
        empty path, a ``..`` component, or a path (after following symbolic links) that
        leaves ``root``.

    """
    if not requested:
        raise BagError('bag_path is empty')
    req = pathlib.PurePath(requested)
    if '..' in req.parts:
        raise BagError(f'bag_path {requested!r} contains ".."; refused')
    real_root = pathlib.Path(os.path.realpath(root))
    candidate = req if req.is_absolute() else real_root / req
    real = pathlib.Path(os.path.realpath(candidate))
    if real != real_root and real_root not in real.parents:
        raise BagError(f'bag_path {requested!r} is outside bag_root {str(real_root)!r}; refused')
    return real
