"""
The manifest of a batch fit: one row per bag, read from CSV or YAML.

Columns (``MANIFEST_COLUMNS``): ``bag, action, target_x, target_y, target_z`` are required;
``topic, body_id, height, mass, start, end, movement, subject, label`` are optional (empty =
the default: the only Skeleton3D topic, the first body, the subject of the tracked arm
length, the whole bag, the outward movement ending nearest the target, no subject or
label). ``movement`` is ``auto``, ``window`` (the window as one movement) or the index of a
movement of the window (:func:`ocr_nodes.core.ioc.track.parse_movement`). The target is in
the body frame (x forward, y left, z up, m from the shoulder); a punch's ``target_y`` may be
empty (the planar arm of appendix B). Start and end are seconds from the bag start. A
relative bag path is relative to the manifest's folder. Columns the reader does not know are
kept (as text) and copied into the results.

CSV: a header line, then one line per bag; lines whose first cell starts with ``#`` are
comments. YAML: a list of mappings with the same keys (or ``{bags: [...]}``); ``target: [x,
y, z]`` may stand for the three target keys.

A row whose values cannot be used (an empty required cell, a number that is not one, a
non-finite target, a bag that does not exist) keeps its place with a ``problem`` saying
what is wrong, so that the batch reports it as a failed row instead of stopping.
"""
import csv
import hashlib
import math
import os
import pathlib

MANIFEST_COLUMNS = ('bag', 'action', 'target_x', 'target_y', 'target_z', 'topic', 'body_id',
                    'height', 'mass', 'start', 'end', 'movement', 'subject', 'label')
REQUIRED = ('bag', 'action', 'target_x', 'target_y', 'target_z')
FLOAT_COLUMNS = ('target_x', 'target_y', 'target_z', 'height', 'mass', 'start', 'end')
#: what the reader adds to every row: its 1-based number in the manifest, the bag as the
#: workers open it (absolute), a fingerprint of the bag's files (None: not found) and the
#: problem found (None: none)
ROW_KEYS = ('row', 'bag_path', 'bag_fingerprint', 'problem')


class ManifestError(ValueError):
    """The manifest as a whole cannot be read (missing file, no header, bad format)."""


def bag_fingerprint(path):
    """
    Fingerprint of a bag's files: names, sizes and modification times, hashed.

    Parameters
    ----------
    path : str or os.PathLike
        Bag directory (or a single bag file).

    Returns
    -------
    str or None
        16 hex digits; None when the path does not exist. A re-recorded or edited bag gets
        another fingerprint; reading it does not change it.

    """
    p = pathlib.Path(path)
    try:
        if p.is_dir():
            files = sorted(f for f in p.rglob('*') if f.is_file())
        elif p.exists():
            files = [p]
        else:
            return None
        parts = []
        for f in files:
            st = f.stat()
            parts.append(f'{f.relative_to(p) if f != p else f.name}:{st.st_size}:'
                         f'{st.st_mtime_ns}')
    except OSError:
        return None
    return hashlib.sha256('\n'.join(parts).encode()).hexdigest()[:16]


def _cell(value):
    """Manifest cell as stripped text; None when empty."""
    if value is None:
        return None
    text = str(value).strip()
    return text or None


def _parse_row(raw, number, folder, check_bags):
    """Typed row of raw cells (text or YAML values); problems are collected, not raised."""
    row = {}
    problems = []
    for key, value in raw.items():
        if key in FLOAT_COLUMNS:
            text = _cell(value)
            if text is None:
                row[key] = None
                continue
            try:
                row[key] = float(text)
            except ValueError:
                row[key] = None
                problems.append(f'{key} {text!r} is not a number')
                continue
            if not math.isfinite(row[key]):
                problems.append(f'{key} is {text}, not a finite number')
        else:
            row[key] = _cell(value)
    for key in MANIFEST_COLUMNS:
        row.setdefault(key, None)
    if row['action']:
        row['action'] = row['action'].lower()
    missing = [k for k in REQUIRED if row[k] is None
               and not (k == 'target_y' and row['action'] == 'punch')
               and not any(p.startswith(k + ' ') for p in problems)]
    if missing:
        problems.insert(0, 'missing ' + ', '.join(missing))
    for key in ('height', 'mass'):
        if row[key] is not None and math.isfinite(row[key]) and row[key] <= 0.0:
            problems.append(f'{key} must be positive (or empty for the default), got {row[key]}')
    for key in ('start', 'end'):
        if row[key] is not None and math.isfinite(row[key]) and row[key] < 0.0:
            problems.append(f'{key} must be >= 0 s from the bag start, got {row[key]}')
    if row['movement'] is not None:
        from ocr_nodes.core.ioc.track import parse_movement
        try:
            row['movement'] = parse_movement(row['movement'])
        except ValueError as exc:
            problems.append(str(exc))
    if (row['start'] is not None and row['end'] and math.isfinite(row['start'])
            and math.isfinite(row['end']) and row['end'] <= row['start']):
        problems.append(f'end {row["end"]} s is not after start {row["start"]} s')
    bag_path = None
    fingerprint = None
    if row['bag']:
        bag_path = os.path.normpath(os.path.join(folder, os.path.expanduser(row['bag'])))
        fingerprint = bag_fingerprint(bag_path) if check_bags else None
        if check_bags and fingerprint is None:
            problems.append(f'bag not found: {bag_path}')
    row.update({'row': number, 'bag_path': bag_path, 'bag_fingerprint': fingerprint,
                'problem': '; '.join(problems) or None})
    return row


def _csv_rows(path):
    with open(path, newline='', encoding='utf-8-sig') as handle:
        lines = [line for line in handle if line.strip()
                 and not line.lstrip().startswith('#')]
    reader = csv.reader(lines)
    header = next(reader, None)
    if not header:
        raise ManifestError(f'{path}: empty manifest (no header line)')
    header = [h.strip().lower() for h in header]
    if len(set(header)) != len(header):
        raise ManifestError(f'{path}: repeated column names in the header {header}')
    rows = []
    for cells in reader:
        if len(cells) > len(header) and any(c.strip() for c in cells[len(header):]):
            rows.append((dict(zip(header, cells)),
                         f'{len(cells)} cells for {len(header)} columns'))
            continue
        rows.append(({h: (cells[i] if i < len(cells) else '') for i, h in enumerate(header)},
                     None))
    return header, rows


def _yaml_rows(path):
    import yaml
    try:
        with open(path, encoding='utf-8') as handle:
            data = yaml.safe_load(handle)
    except yaml.YAMLError as exc:
        raise ManifestError(f'{path}: not valid YAML ({exc})') from None
    if isinstance(data, dict):
        data = data.get('bags', data.get('rows'))
    if not isinstance(data, list):
        raise ManifestError(f'{path}: expected a list of rows (or {{bags: [...]}})')
    header, rows = [], []
    for item in data:
        if not isinstance(item, dict):
            rows.append(({}, f'row is {type(item).__name__}, not a mapping'))
            continue
        item = {str(k).strip().lower(): v for k, v in item.items()}
        problem = None
        if 'target' in item:
            target = item.pop('target')
            if isinstance(target, (list, tuple)) and len(target) in (2, 3):
                xyz = list(target) if len(target) == 3 else [target[0], None, target[1]]
                item.update(dict(zip(('target_x', 'target_y', 'target_z'), xyz)))
            else:
                problem = f'target must be [x, y, z], got {target!r}'
        for key in item:
            if key not in header:
                header.append(key)
        rows.append(({k: '' if v is None else v for k, v in item.items()}, problem))
    return header, rows


def read_manifest(path, check_bags=True):
    """
    Read a batch manifest (CSV, or YAML by the extension ``.yaml``/``.yml``).

    Parameters
    ----------
    path : str or os.PathLike
        Manifest file.
    check_bags : bool
        Check that every bag exists (and fingerprint it); False when the reader cannot see
        the workers' storage.

    Returns
    -------
    tuple
        (rows, extra_columns): rows are dicts with ``MANIFEST_COLUMNS`` (typed: floats or
        None, text or None), the extra columns (text) and ``ROW_KEYS``; extra_columns are
        the names of the columns the reader does not know, in manifest order.

    Raises
    ------
    ManifestError
        Missing or unreadable file, no header, a required column absent from the header.

    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ManifestError(f'manifest not found: {path}')
    try:
        if path.suffix.lower() in ('.yaml', '.yml'):
            header, raw_rows = _yaml_rows(path)
        else:
            header, raw_rows = _csv_rows(path)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ManifestError(f'{path}: cannot read the manifest ({exc})') from None
    absent = [c for c in REQUIRED if c not in header
              and not (c.startswith('target_') and 'target' in header)]
    if absent and raw_rows:
        raise ManifestError(f'{path}: the manifest has no column(s) {", ".join(absent)} '
                            f'(columns: {", ".join(header)})')
    extra = [h for h in header if h not in MANIFEST_COLUMNS and h != 'target'
             and h not in ROW_KEYS]
    folder = str(path.resolve().parent)
    rows = []
    for number, (raw, problem) in enumerate(raw_rows, start=1):
        row = _parse_row({k: v for k, v in raw.items() if k not in ROW_KEYS}, number,
                         folder, check_bags)
        if problem:
            row['problem'] = problem + ('; ' + row['problem'] if row['problem'] else '')
        for key in extra:
            row.setdefault(key, None)
        rows.append(row)
    return rows, extra
