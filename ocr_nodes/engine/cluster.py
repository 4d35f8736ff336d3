"""
Run the rows of a batch fit on Dask distributed, or serially in this process.

:class:`DaskEngine` without a scheduler address starts an embedded ``LocalCluster`` on the
loopback interface: one worker process per core (``--workers`` to choose), one thread each
(the fit uses one BLAS thread, and CasADi's models are not shared between threads), no
dashboard. With an address (``tcp://host:8786``) it connects to a cluster the user started
with ``dask scheduler`` and ``dask worker ... --nthreads 1``; every worker needs this package
installed and must see the bags under the same paths as the client (shared storage).

Each task fits a few rows with :func:`ocr_nodes.core.ioc.batch.fit_row` (:func:`fit_rows`,
:meth:`DaskEngine.rows_per_task`: a task costs the client and scheduler ~5 ms, a fit ~30
ms). Only the rows (small dicts with the bag's path) go through the scheduler; the worker
opens the bags itself.
Before the first row every worker builds what the fits of the manifest's actions need
(:func:`ocr_nodes.core.ioc.batch.warm_up`) and reports its fit version, which must match
the client's. A row whose task is lost (its worker died twice, it was cancelled) comes back
as a failure of kind ``engine``, which a rerun retries; no row is ever dropped.

:class:`SerialEngine` runs the same function in this process (``--workers 0``), for
debugging and small manifests. :meth:`DaskEngine.fit_one` fits a single row and waits (the
estimator node's ``scheduler`` parameter).
"""
import contextlib
import logging
import os
import signal
import threading
import uuid

from ocr_nodes.core.ioc import batch

#: seconds to wait for the workers of an existing cluster
CONNECT_TIMEOUT_S = 60.0
#: most rows in one task, and fewest tasks per worker (:meth:`DaskEngine.rows_per_task`)
MAX_ROWS_PER_TASK = 8
TASKS_PER_WORKER = 8


class EngineError(RuntimeError):
    """The engine cannot run the batch (no scheduler, no workers, mismatched workers)."""


@contextlib.contextmanager
def _children_ignore_sigint():
    """
    Start processes that ignore SIGINT (they inherit it): Ctrl-C reaches the client alone.

    A terminal's Ctrl-C goes to the whole process group; the client then closes the cluster
    itself, instead of every worker dying with a traceback. Only the main thread may change
    signal handlers; elsewhere nothing is changed.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def local_core_count():
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return max(os.cpu_count() or 1, 1)


class SerialEngine:
    """
    Rows fitted one after the other in this process.

    Parameters
    ----------
    actions : iterable of str
        Actions of the manifest (warmed up on entering, as a Dask worker is).
    method : str, optional
        Estimator of the batch (for the warm-up fit).

    """

    def __init__(self, actions=(), method=None):
        self.actions = sorted(set(actions))
        self.method = method
        self.description = 'serial, in this process'
        self.workers = 1

    def __enter__(self):
        batch.warm_up(self.actions, self.method)
        return self

    def __exit__(self, *exc):
        return False

    def run(self, rows, all_movements=False):
        """
        Fit the rows in order.

        Parameters
        ----------
        rows : list of dict
            Manifest rows.
        all_movements : bool
            Passed to :func:`ocr_nodes.core.ioc.batch.fit_row`.

        Yields
        ------
        tuple
            (row, list of result dicts).

        """
        for row in rows:
            yield row, batch.fit_row(row, all_movements)


class DaskEngine:
    """
    Rows fitted as Dask tasks, on an embedded LocalCluster or an existing cluster.

    Parameters
    ----------
    scheduler : str, optional
        Address of an existing scheduler (``tcp://host:8786``); None starts a LocalCluster.
    workers : int, optional
        LocalCluster: worker processes (default one per core). Existing cluster: wait for
        at least this many workers (default 1).
    actions : iterable of str
        Actions of the manifest, whose models the workers build before the first row.
    method : str, optional
        Estimator of the batch (for the warm-up fit).

    """

    def __init__(self, scheduler=None, workers=None, actions=(), method=None):
        self.scheduler = scheduler
        self.requested = workers
        self.actions = sorted(set(actions))
        self.method = method
        self.cluster = None
        self.client = None
        self.futures = {}
        self.description = ''
        self.workers = 0

    def __enter__(self):
        try:
            self._start()
        except BaseException:
            self._close()
            raise
        return self

    def __exit__(self, *exc):
        self._close()
        return False

    def close(self):
        """Cancel what is left, disconnect, and stop the LocalCluster if it is ours."""
        self._close()

    def _start(self):
        import dask
        from distributed import Client, LocalCluster
        if self.scheduler:
            try:
                self.client = Client(self.scheduler, timeout=CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError) as exc:
                raise EngineError(f'cannot connect to the scheduler {self.scheduler}: '
                                  f'{exc}') from None
            try:
                self.client.wait_for_workers(self.requested or 1, timeout=CONNECT_TIMEOUT_S)
            except TimeoutError:
                raise EngineError(
                    f'fewer than {self.requested or 1} workers joined {self.scheduler} in '
                    f'{CONNECT_TIMEOUT_S:g} s (start them with `dask worker '
                    f'{self.scheduler} --nthreads 1`)') from None
            where = f'cluster at {self.scheduler}'
        else:
            n = int(self.requested or local_core_count())
            # a task that kills its worker is tried on one more worker, then reported
            with dask.config.set({'distributed.scheduler.allowed-failures': 1}), \
                    _children_ignore_sigint():
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1,
                                            processes=True, host='127.0.0.1',
                                            scheduler_port=0, dashboard_address=None,
                                            silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
            self.client.wait_for_workers(n, timeout=CONNECT_TIMEOUT_S)
            where = f'LocalCluster at {self.cluster.scheduler_address}'
        info = self.client.scheduler_info(n_workers=-1)['workers']
        self.workers = len(info)
        threads = sorted({w.get('nthreads', 1) for w in info.values()})
        self.description = (f'{where}: {self.workers} workers x '
                            f'{"/".join(map(str, threads))} thread(s)')
        self._warm_up()

    def _warm_up(self):
        try:
            versions = self.client.run(batch.warm_up, self.actions, self.method)
        except ImportError as exc:
            raise EngineError(f'a worker cannot import ocr_nodes ({exc}); install this '
                              'package on every worker') from None
        wrong = {addr: v for addr, v in versions.items() if v != batch.FIT_VERSION}
        if wrong:
            raise EngineError(f'workers with another fit version than this client '
                              f'({batch.FIT_VERSION}): {wrong}; install the same ocr_nodes '
                              'on every worker')

    def _close(self):
        if self.client is not None:
            if self.futures:
                try:
                    self.client.cancel(list(self.futures.values()))
                except Exception:  # the cluster may be gone already
                    pass
            self.futures = {}
            self.client.close()
            self.client = None
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None

    def fit_one(self, row, all_movements=False):
        """
        Fit one row on the cluster and wait for it (callable from several threads at once).

        Parameters
        ----------
        row : dict
            Manifest row (:func:`ocr_nodes.core.ioc.batch.fit_row`).
        all_movements : bool
            Passed to :func:`ocr_nodes.core.ioc.batch.fit_row`.

        Returns
        -------
        list of dict
            The row's result dicts; a failure of kind ``engine`` when the task was lost.

        """
        fut = self.client.submit(batch.fit_row, row, all_movements, pure=False)
        try:
            return fut.result()
        except Exception as exc:  # the task or its worker was lost
            return [batch.failure(row, f'engine: task {fut.status}: {exc!r}', 'engine')]
        finally:
            fut.release()

    def rows_per_task(self, n_rows):
        """
        Rows in one task: enough tasks to keep every worker busy, few enough to be cheap.

        A task costs the client and scheduler ~5 ms here (a fit ~30 ms), a quarter of a
        core at 2 workers; up to ``MAX_ROWS_PER_TASK`` rows share one task, keeping at least
        ``TASKS_PER_WORKER`` tasks per worker so that the last ones end together.
        """
        per_worker = max(self.workers, 1) * TASKS_PER_WORKER
        return max(1, min(MAX_ROWS_PER_TASK, -(-int(n_rows) // per_worker)))

    def run(self, rows, all_movements=False):
        """
        Submit every row and yield the results as they complete.

        Parameters
        ----------
        rows : list of dict
            Manifest rows (they travel as small dicts; the workers open the bags), in
            tasks of :meth:`rows_per_task` rows.
        all_movements : bool
            Passed to :func:`ocr_nodes.core.ioc.batch.fit_row`.

        Yields
        ------
        tuple
            (row, list of result dicts), in completion order. A lost task yields each of
            its rows' :func:`ocr_nodes.core.ioc.batch.failure` of kind ``engine``.

        """
        from distributed import as_completed
        token = uuid.uuid4().hex[:8]
        size = self.rows_per_task(len(rows))
        by_key = {}
        for first in range(0, len(rows), size):
            chunk = rows[first:first + size]
            key = f'ocr-fit-rows-{chunk[0]["row"]}-{token}'
            fut = self.client.submit(fit_rows, chunk, all_movements, key=key, pure=False)
            self.futures[key] = fut
            by_key[key] = chunk
        for fut in as_completed(list(self.futures.values())):
            chunk = by_key.pop(fut.key)
            outs = None
            if fut.status == 'finished':
                try:
                    outs = fut.result()
                    why = None
                except Exception as exc:  # the result could not be fetched
                    why = f'engine: result lost: {exc!r}'
            else:
                exc = fut.exception() if fut.status == 'error' else fut.status
                why = f'engine: task {fut.status}: {exc!r}'
            del self.futures[fut.key]
            fut.release()
            for k, row in enumerate(chunk):
                yield row, (outs[k] if outs is not None else
                            [batch.failure(row, why, 'engine')])


def fit_rows(rows, all_movements=False):
    """
    Fit several rows one after the other (one Dask task).

    Parameters
    ----------
    rows : list of dict
        Manifest rows.
    all_movements : bool
        Passed to :func:`ocr_nodes.core.ioc.batch.fit_row`.

    Returns
    -------
    list of list of dict
        The result dicts of each row, in order.

    """
    return [batch.fit_row(row, all_movements) for row in rows]
