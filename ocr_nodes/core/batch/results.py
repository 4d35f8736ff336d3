"""
The results table of a batch fit: one row per fitted movement, CSV or Parquet, resumable.

Columns (:func:`result_columns`): the manifest's (:mod:`ocr_nodes.core.batch.manifest`),
then ``row`` (the manifest row, 1-based), ``bag_path``, ``bag_fingerprint``, ``input_key``,
then the fit's (``FIT_COLUMNS`` of :mod:`ocr_nodes.core.ioc.batch`). The format is chosen
by the extension: ``.csv``, or ``.parquet`` / ``.pq`` (pyarrow).

Resuming: every manifest row gets an input key (:func:`assign_keys`), a hash of what its fit
depends on: the bag path and fingerprint, action, target, topic, body, subject, window,
method, ``--all-movements`` and the fit's version (``FIT_VERSION``). Rows of an existing
results file whose key is in the manifest are kept and not fitted again, except those lost
with their worker (``error`` ``engine``), which are retried (:func:`plan_resume`).

Consistency: the file is always a whole table. :class:`ResultsWriter` first rewrites it
atomically (a temporary file renamed over it) with the rows kept; a CSV then gets each new
row appended and flushed as it arrives, a Parquet file is rewritten atomically every few
seconds; at the end (and after Ctrl-C) the table is rewritten sorted by manifest row. A CSV
line cut off by a hard kill is dropped on reading, so that row is fitted again.
"""
import csv
import hashlib
import io
import json
import os
import pathlib
import time

from ocr_nodes.core.batch.manifest import FLOAT_COLUMNS, MANIFEST_COLUMNS
from ocr_nodes.core.ioc.batch import FIT_COLUMNS, FIT_VERSION

#: columns the batch adds between the manifest's and the fit's
ROW_COLUMNS = (('row', int), ('bag_path', str), ('bag_fingerprint', str), ('input_key', str))
#: manifest columns that do not change a fit (metadata, refreshed from the manifest on
#: resume) -- everything else of the row is part of the input key
METADATA_COLUMNS = ('subject', 'label')
#: seconds between the atomic rewrites of a Parquet file during a run
PARQUET_CHECKPOINT_S = 2.0


class ResultsError(ValueError):
    """A results file cannot be used (unknown extension, unreadable, not a results table)."""


def results_format(path):
    """
    Format of a results path by its extension.

    Parameters
    ----------
    path : str or os.PathLike
        Results file.

    Returns
    -------
    str
        'csv' or 'parquet'.

    Raises
    ------
    ResultsError
        Any other extension.

    """
    suffix = pathlib.Path(path).suffix.lower()
    if suffix == '.csv':
        return 'csv'
    if suffix in ('.parquet', '.pq'):
        return 'parquet'
    raise ResultsError(f'results file {str(path)!r}: use a .csv or .parquet extension')


def result_columns(extra=()):
    """
    (name, type) of every results column, in file order.

    Parameters
    ----------
    extra : sequence of str
        Manifest columns beyond ``MANIFEST_COLUMNS`` (text), placed after them.

    Returns
    -------
    tuple of (str, type)

    """
    manifest = tuple((c, float if c in FLOAT_COLUMNS else str) for c in MANIFEST_COLUMNS)
    return manifest + tuple((c, str) for c in extra) + ROW_COLUMNS + tuple(FIT_COLUMNS)


def assign_keys(rows, method, all_movements):
    """
    Set ``method`` and ``input_key`` of every manifest row (in place).

    Parameters
    ----------
    rows : list of dict
        Manifest rows (:func:`ocr_nodes.core.batch.manifest.read_manifest`).
    method : str or None
        Estimator of the batch (None: the fit's default).
    all_movements : bool
        Whether every movement of a window is fitted.

    Returns
    -------
    list of dict
        The same rows. Identical rows get keys that differ by their occurrence, so that
        each is fitted and reordering the manifest keeps every key.

    """
    seen = {}
    for row in rows:
        row['method'] = method
        inputs = {k: row.get(k) for k in MANIFEST_COLUMNS if k not in METADATA_COLUMNS
                  and k != 'bag'}
        inputs.update({'bag_path': row.get('bag_path'),
                       'bag_fingerprint': row.get('bag_fingerprint'),
                       'problem': row.get('problem'), 'method': method,
                       'all_movements': bool(all_movements), 'fit_version': FIT_VERSION})
        digest = hashlib.sha256(json.dumps(inputs, sort_keys=True, default=repr)
                                .encode()).hexdigest()[:16]
        seen[digest] = seen.get(digest, -1) + 1
        row['input_key'] = f'{digest}-{seen[digest]}'
    return rows


def plan_resume(rows, existing):
    """
    Split the manifest into the rows to fit and the existing results to keep.

    Parameters
    ----------
    rows : list of dict
        Manifest rows with input keys (:func:`assign_keys`).
    existing : list of dict
        Rows of the results file (:func:`read_results`; empty for a new file).

    Returns
    -------
    tuple
        (todo, kept, stale): the manifest rows to fit; the existing result rows of the
        other manifest rows, their manifest columns refreshed from the manifest (row
        number, subject, label, extra columns); and the existing rows that belong to no row
        of this manifest (kept in the file, after the others).

    """
    by_key = {r['input_key']: r for r in rows}
    done = {}
    stale = []
    for res in existing:
        key = res.get('input_key')
        if key in by_key:
            done.setdefault(key, []).append(res)
        else:
            stale.append(res)
    kept = []
    todo = []
    for row in rows:
        results = done.get(row['input_key'], [])
        if results and not any(r.get('error') == 'engine' for r in results):
            fit_only = {name for name, _ in FIT_COLUMNS}
            for res in results:
                kept.append({**res, **{k: v for k, v in row.items() if k not in fit_only}})
        else:
            todo.append(row)
    return todo, kept, stale


def _text(value):
    if value is None:
        return ''
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)
    return str(value).replace('\r', ' ').replace('\n', ' ')


def _typed(text, kind):
    if text is None or text == '':
        return None
    if kind is bool:
        return text.strip().lower() in ('true', '1', 'yes')
    if kind is int:
        return int(float(text))
    if kind is float:
        return float(text)
    return text


def _number(value, kind):
    """Convert a value to the column's Python type (None stays None)."""
    if value is None:
        return None
    if kind is float:
        return float(value)
    if kind is int:
        return int(value)
    if kind is bool:
        return bool(value)
    return str(value)


def read_results(path):
    """
    Read a results file (CSV or Parquet).

    Parameters
    ----------
    path : str or os.PathLike
        Results file; a missing file is an empty table.

    Returns
    -------
    list of dict
        One dict per row, typed by :func:`result_columns` (other columns as text). A last
        CSV line without its newline (a write cut off by a hard kill) and lines with the
        wrong number of cells are left out.

    Raises
    ------
    ResultsError
        Unknown extension, unreadable file, or a file without ``input_key`` (not a results
        table of ``ocr fit-batch``).

    """
    kind = results_format(path)
    path = pathlib.Path(path)
    if not path.exists():
        return []
    types = dict(result_columns())
    try:
        if kind == 'parquet':
            import pyarrow.parquet as pq
            table = pq.read_table(path)
            names = table.column_names
            rows = [{k: _number(v, types.get(k, str)) for k, v in r.items()}
                    for r in table.to_pylist()]
        else:
            text = path.read_text(encoding='utf-8')
            lines = text.splitlines(keepends=True)
            if lines and not lines[-1].endswith('\n'):
                lines = lines[:-1]
            reader = csv.reader(lines)
            names = next(reader, [])
            rows = [{k: _typed(v, types.get(k, str)) for k, v in zip(names, cells)}
                    for cells in reader if len(cells) == len(names)]
    except ResultsError:
        raise
    except Exception as exc:  # pyarrow and csv raise several types
        raise ResultsError(f'cannot read the results file {str(path)!r}: {exc}') from None
    if names and 'input_key' not in names:
        raise ResultsError(f'{str(path)!r} is not a results table of ocr fit-batch (no '
                           'input_key column); choose another --out')
    return rows


def _replace(path, write):
    """Write through ``write(tmp_path)`` and rename the temporary file over ``path``."""
    path = pathlib.Path(path)
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _csv_text(rows, columns, header=True):
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator='\n')
    if header:
        writer.writerow([name for name, _ in columns])
    for r in rows:
        writer.writerow([_text(r.get(name)) for name, _ in columns])
    return buf.getvalue()


def write_results(path, rows, columns):
    """
    Write a whole results table atomically (a temporary file renamed over ``path``).

    Parameters
    ----------
    path : str or os.PathLike
        Results file (.csv or .parquet).
    rows : list of dict
        Rows; keys not among the columns are left out, missing ones are empty.
    columns : sequence of (str, type)
        :func:`result_columns`.

    """
    kind = results_format(path)
    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    if kind == 'parquet':
        import pyarrow as pa
        import pyarrow.parquet as pq
        arrow = {str: pa.string(), float: pa.float64(), int: pa.int64(), bool: pa.bool_()}
        schema = pa.schema([(name, arrow[t]) for name, t in columns])
        clean = [{name: _number(r.get(name), t) for name, t in columns} for r in rows]
        table = pa.Table.from_pylist(clean, schema=schema)
        _replace(path, lambda tmp: pq.write_table(table, tmp))
    else:
        def write(tmp):
            with open(tmp, 'w', encoding='utf-8', newline='') as handle:
                handle.write(_csv_text(rows, columns))
                handle.flush()
                os.fsync(handle.fileno())
        _replace(path, write)


def order_rows(rows, current_keys):
    """
    Rows in file order: this manifest's by row and movement, then the others'.

    Parameters
    ----------
    rows : list of dict
        Result rows.
    current_keys : set of str
        Input keys of this manifest's rows.

    Returns
    -------
    list of dict

    """
    def key(r):
        return (r.get('input_key') not in current_keys, r.get('row') or 0,
                r.get('movement_index') or 0)
    return sorted(rows, key=key)


class ResultsWriter:
    """
    Results file kept whole while rows arrive (see the module docstring).

    Parameters
    ----------
    path : str or os.PathLike
        Results file (.csv or .parquet).
    columns : sequence of (str, type)
        :func:`result_columns`.
    kept : list of dict
        Rows carried over from an earlier run (written first).
    current_keys : set of str
        Input keys of this manifest's rows (for the final order).

    """

    def __init__(self, path, columns, kept=(), current_keys=()):
        self.path = pathlib.Path(path)
        self.kind = results_format(path)
        self.columns = tuple(columns)
        self.current_keys = set(current_keys)
        self.rows = list(kept)
        self._last_checkpoint = time.monotonic()
        write_results(self.path, order_rows(self.rows, self.current_keys), self.columns)
        self._handle = (open(self.path, 'a', encoding='utf-8', newline='')
                        if self.kind == 'csv' else None)

    def add(self, rows):
        """Add result rows (appended to a CSV at once; a Parquet file at the checkpoint)."""
        rows = list(rows)
        self.rows.extend(rows)
        if self._handle is not None:
            self._handle.write(_csv_text(rows, self.columns, header=False))
            self._handle.flush()
        elif time.monotonic() - self._last_checkpoint > PARQUET_CHECKPOINT_S:
            self.checkpoint()

    def checkpoint(self):
        """Rewrite the whole file atomically with the rows so far."""
        write_results(self.path, order_rows(self.rows, self.current_keys), self.columns)
        self._last_checkpoint = time.monotonic()

    def close(self):
        """Rewrite the file sorted by manifest row (atomically) and close it."""
        if self._handle is not None:
            self._handle.close()
            self._handle = None
        self.checkpoint()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
