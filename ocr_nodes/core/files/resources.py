"""
Where the shipped files are: config/, bags/ and msg_defs/ of the checkout or the install.

In a source checkout (the editable install of ``make setup``) they sit beside the
``ocr_nodes`` package; after ``colcon build`` they are installed under the ROS package's
share directory (``share/ocr_nodes/config``, ``share/ocr_nodes/bags``), found through the
ament index.
"""
import os
import pathlib

#: root of the source checkout (holds config/, bags/, msg_defs/ when run from one)
SOURCE_ROOT = pathlib.Path(__file__).resolve().parents[3]


def share_directory():
    """Return the installed share directory of the ROS package, or None when not installed."""
    try:
        from ament_index_python.packages import get_package_share_directory
        return get_package_share_directory('ocr_nodes')
    except Exception:  # noqa: B902 - any lookup failure means "not installed"
        return None


def shipped_candidates(*parts):
    """
    Return the places a shipped file may be, source checkout first.

    Parameters
    ----------
    *parts : str
        Path below the package root, e.g. ``('config', 'primitives.yaml')``.

    Returns
    -------
    list of str
        The source-tree path, then the installed share-directory path (if installed).

    """
    paths = [str(SOURCE_ROOT.joinpath(*parts))]
    share = share_directory()
    if share:
        paths.append(os.path.join(share, *parts))
    return paths


def shipped_file(*parts):
    """
    Return the path of a shipped file: the first of :func:`shipped_candidates` that exists.

    Parameters
    ----------
    *parts : str
        Path below the package root.

    Returns
    -------
    str
        The existing path, or the source-tree path when none exists (the caller's error
        message then names the expected place).

    """
    paths = shipped_candidates(*parts)
    for path in paths:
        if os.path.exists(path):
            return path
    return paths[0]
