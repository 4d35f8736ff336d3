"""
Motion capture exported as CSV: one row a frame, a time column and x, y, z per joint.

The layout of ``shared/data/mocap`` (and what ``ocr report-ioc --real`` reads): a column
``t`` (s) and ``<joint>_x``, ``<joint>_y``, ``<joint>_z`` (m) per joint, z up. Joint names
follow REP-155 (``r_shoulder``, ``l_elbow``, ...); an arm's joints without a side prefix
(``shoulder``, ``elbow``, ``wrist``, ``hand``) are the arm given as ``side``. A folder of
clips may carry ``segments.json`` with annotations per clip.
"""
import csv
import json
import math
import pathlib

import numpy as np
from ocr_nodes.core.files.bags import BagError, SkeletonTrack

#: joints of one arm that may appear without their side prefix
ARM_JOINTS = ('shoulder', 'elbow', 'wrist', 'hand')


def read_mocap_csv(path, side='r', body_id='0'):
    """
    Read a motion-capture CSV file as a skeleton track.

    Parameters
    ----------
    path : str or pathlib.Path
        The CSV file.
    side : {'r', 'l'}
        Side of the unprefixed arm joints.
    body_id : str
        Body id of the track.

    Returns
    -------
    SkeletonTrack
        Times and stamps from the ``t`` column, joints in column order.

    Raises
    ------
    BagError
        A missing file, no ``t`` column, a joint without all of x, y, z, non-numeric
        values, times that do not increase.

    """
    path = pathlib.Path(path)
    try:
        with open(path, newline='') as handle:
            rows = list(csv.reader(handle))
    except OSError as exc:
        raise BagError(f'cannot read {path}: {exc}') from None
    if len(rows) < 2 or 't' not in rows[0]:
        raise BagError(f'{path}: needs a header with a "t" column and at least one frame')
    header = rows[0]
    joints = []
    for name in header:
        if name != 't' and name[-2:] in ('_x', '_y', '_z') and name[:-2] not in joints:
            joints.append(name[:-2])
    try:
        cols = [[header.index(f'{j}_{a}') for a in 'xyz'] for j in joints]
    except ValueError:
        raise BagError(f'{path}: every joint needs _x, _y and _z columns') from None
    try:
        data = np.array([[float(v) for v in row] for row in rows[1:] if row], dtype=float)
    except ValueError as exc:
        raise BagError(f'{path}: {exc}') from None
    t = data[:, header.index('t')]
    if not np.all(np.diff(t) > 0.0):
        raise BagError(f'{path}: times do not increase')
    positions = np.stack([data[:, c] for c in cols], axis=1)            # (T, J, 3)
    names = tuple(f'{side}_{j}' if j in ARM_JOINTS else j for j in joints)
    return SkeletonTrack(times=t - t[0], stamps=t, joint_names=names, positions=positions,
                         confidences=np.full(positions.shape[:2], math.nan),
                         body_id=body_id, frame_id='mocap', topic=str(path))


def read_segments(folder):
    """
    Read the annotations of a folder of clips (``segments.json``), or None without them.

    Parameters
    ----------
    folder : str or pathlib.Path
        The folder.

    Returns
    -------
    object or None
        The parsed JSON.

    """
    path = pathlib.Path(folder) / 'segments.json'
    if not path.is_file():
        return None
    return json.loads(path.read_text())
