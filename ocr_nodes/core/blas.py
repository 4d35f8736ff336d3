"""
One BLAS thread for the numerical core.

The core works on batches of tiny matrices (9 x 9 Newton systems, 3-vectors), where BLAS
threads only cost time, and the recognizer is sized for one core (the other stays free for
the ingest node and DDS). OpenBLAS otherwise starts one thread per core for the larger
products (e.g. the donor distances of 10000 particles), and a recognizer step then burns
two cores' CPU time. ``threadpoolctl`` (a dependency of scikit-learn) sets the limit; without
it nothing is changed.
"""
import contextlib

try:
    from threadpoolctl import ThreadpoolController
except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
    ThreadpoolController = None

_CONTROLLER = []
_PROCESS_LIMIT = []


def _controller():
    if ThreadpoolController is None:
        return None
    if not _CONTROLLER:
        _CONTROLLER.append(ThreadpoolController())
    return _CONTROLLER[0]


def single_thread():
    """
    Return a context in which BLAS uses one thread.

    Returns
    -------
    contextlib.AbstractContextManager
        ``threadpoolctl``'s limit, or a no-op context without threadpoolctl.

    """
    controller = _controller()
    if controller is None:
        return contextlib.nullcontext()
    return controller.limit(limits=1, user_api='blas')


def limit_process():
    """
    Limit BLAS to one thread for the rest of the process (entry points of nodes and tools).

    Returns
    -------
    bool
        Whether a limit is in place (False without threadpoolctl).

    """
    if not _PROCESS_LIMIT:
        # threadpoolctl limits the BLAS libraries loaded when it looks: numpy's and scipy's
        # (scipy wheels bring their own OpenBLAS, which the filter loads with
        # scipy.special), so both are loaded first
        import numpy  # noqa: F401
        try:
            import scipy.linalg  # noqa: F401
        except ImportError:  # pragma: no cover - scipy is a dependency
            pass
        if ThreadpoolController is None:
            return False
        _PROCESS_LIMIT.append(ThreadpoolController().limit(limits=1, user_api='blas'))
    return True
