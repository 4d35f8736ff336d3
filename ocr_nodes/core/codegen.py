"""
CasADi functions as compiled C: code generation, the on-disk compile cache, zero-copy calls.

:func:`compile_function` generates C for a CasADi Function, compiles it with the system C
compiler and loads it (``casadi.external``), cached on disk by a hash of the source,
compiler and flags (``$OCR_CACHE_DIR`` or ``~/.cache/ocr_nodes``); :func:`compile_fast`
does so with ``-O3 -march=native`` and the CPU model in the cache key. Without a compiler
the callers keep CasADi's virtual machine. :class:`BufferedFunction` calls a function on
preallocated numpy arrays (``casadi.Function.buffer``), which avoids the ~30 us of the
converting call for small problems.
"""
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading

import casadi as ca
import numpy as np


COMPILER_FLAGS = ('-O1', '-fPIC', '-shared')
#: flags of the compiled derivatives and batch maps (:func:`compile_fast`); -march=native
#: code is cached under a key that includes the CPU model
FAST_FLAGS = ('-O3', '-march=native', '-fPIC', '-shared')


def cache_dir():
    """Directory of compiled CasADi code: ``$OCR_CACHE_DIR`` or ``~/.cache/ocr_nodes``."""
    path = os.environ.get('OCR_CACHE_DIR')
    if not path:
        base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'),
                                                                '.cache')
        path = os.path.join(base, 'ocr_nodes')
    return path


def compile_function(fun, directory=None, compiler=None, flags=None, key_extra=''):
    """
    Compile a CasADi Function to a shared library (cached by source hash) and load it.

    Parameters
    ----------
    fun : casadi.Function
        Function to generate C code for.
    directory : str, optional
        Cache directory (default :func:`cache_dir`).
    compiler : str, optional
        C compiler executable (default ``$CC`` or ``gcc``/``cc`` found on PATH).
    flags : tuple of str, optional
        Compiler flags (default ``COMPILER_FLAGS``).
    key_extra : str, optional
        Extra text for the cache key (e.g. the CPU model for ``-march=native`` builds).

    Returns
    -------
    casadi.Function or None
        The compiled function (``casadi.external``), or None when no compiler is available
        or compilation failed (the caller keeps the interpreted function).

    """
    library = compile_library(fun, directory, compiler, flags, key_extra)
    return load_function(fun.name(), library)


def compile_library(fun, directory=None, compiler=None, flags=None, key_extra=''):
    """
    Generate C for a CasADi Function and compile it to a shared library (cached).

    The library :func:`compile_function` loads; its path lets other generated code call the
    same compiled function (``<name>`` and ``<name>_work`` are exported).

    Parameters
    ----------
    fun : casadi.Function
        Function to generate C code for.
    directory, compiler, flags, key_extra
        As :func:`compile_function`.

    Returns
    -------
    str or None
        Path of the library, or None when no compiler is available or compilation failed.

    """
    gen = ca.CodeGenerator(fun.name() + '.c', {'with_header': False})
    gen.add(fun)
    return compile_source(fun.name(), gen.dump(), compiler, flags, key_extra, directory)


def load_function(name, library):
    """
    Load a compiled CasADi Function from a library (``casadi.external``).

    Parameters
    ----------
    name : str
        The function's name.
    library : str or None
        Path of the library (None: nothing to load).

    Returns
    -------
    casadi.Function or None

    """
    if library is None:
        return None
    try:
        return ca.external(name, library)
    except RuntimeError:
        return None


def compile_source(name, source, compiler=None, flags=None, key_extra='', directory=None):
    """
    Compile C source to a shared library, cached by a hash of source, compiler and flags.

    Parameters
    ----------
    name : str
        Stem of the library's file name.
    source : str
        C source.
    compiler : str, optional
        C compiler executable (default ``$CC`` or ``gcc``/``cc`` found on PATH).
    flags : tuple of str, optional
        Compiler flags (default ``COMPILER_FLAGS``).
    key_extra : str, optional
        Extra text for the cache key (e.g. the CPU model for ``-march=native`` builds).
    directory : str, optional
        Cache directory (default :func:`cache_dir`).

    Returns
    -------
    str or None
        Path of the library, or None when no compiler is available or compilation failed.

    """
    compiler = compiler or os.environ.get('CC') or shutil.which('gcc') or shutil.which('cc')
    if not compiler:
        return None
    flags = COMPILER_FLAGS if flags is None else tuple(flags)
    parts = [source, ca.__version__, compiler, *([key_extra] if key_extra else []), *flags]
    key = hashlib.sha1('\n'.join(parts).encode()).hexdigest()[:20]
    directory = directory or cache_dir()
    library = os.path.join(directory, f'{name}_{key}.so')
    try:
        if not os.path.exists(library):
            os.makedirs(directory, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=directory) as tmp:
                src = os.path.join(tmp, name + '.c')
                with open(src, 'w') as handle:
                    handle.write(source)
                out = os.path.join(tmp, name + '.so')
                subprocess.run([compiler, *flags, src, '-o', out, '-lm'], check=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=300)
                os.replace(out, library)
    except (OSError, subprocess.SubprocessError):
        return None
    return library


def _cpu_model():
    try:
        with open('/proc/cpuinfo') as handle:
            for line in handle:
                if line.startswith('model name') or line.startswith('flags'):
                    return line.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def compile_fast(fun, directory=None, flags=FAST_FLAGS):
    """
    Compile a CasADi Function to C with optimisation flags (cached by source hash) and load it.

    :func:`compile_function` with ``flags`` and the CPU model in the cache key
    (``-march=native`` code must not be reused on another processor).

    Parameters
    ----------
    fun : casadi.Function
        Function to generate code for.
    directory : str, optional
        Cache directory (default :func:`cache_dir`).
    flags : tuple of str
        Compiler flags.

    Returns
    -------
    casadi.Function or None
        The compiled function, or None without a working C compiler.

    """
    return compile_function(fun, directory=directory, flags=flags, key_extra=_cpu_model())


def compile_fast_library(fun, directory=None, flags=FAST_FLAGS):
    """
    Compile a CasADi Function as :func:`compile_fast` does; return the library's path.

    Parameters
    ----------
    fun : casadi.Function
        Function to generate code for.
    directory : str, optional
        Cache directory (default :func:`cache_dir`).
    flags : tuple of str
        Compiler flags.

    Returns
    -------
    str or None
        Path of the (cached) library, or None without a working C compiler.

    """
    return compile_library(fun, directory=directory, flags=flags, key_extra=_cpu_model())


def compile_fast_source(name, source, directory=None):
    """
    Compile C source as :func:`compile_fast` compiles a Function (flags, CPU-model key).

    Parameters
    ----------
    name : str
        Stem of the library's file name.
    source : str
        C source.
    directory : str, optional
        Cache directory (default :func:`cache_dir`).

    Returns
    -------
    str or None
        Path of the library, or None without a working C compiler.

    """
    return compile_source(name, source, flags=FAST_FLAGS, key_extra=_cpu_model(),
                          directory=directory)


class BufferedFunction:
    """
    Numeric calls of a CasADi Function on preallocated arrays (``Function.buffer``).

    CasADi's converting call (numpy -> DM -> numpy) costs ~30 us for the few numbers of one
    cubic problem (about 55 ns per number), more than the compiled derivatives themselves;
    here the inputs are copied into arrays the function reads in place. One set of arrays
    per thread (the estimator node's executor runs service callbacks on several). All
    inputs and outputs must be dense. A mapped function over a batch of w problems reads a
    (rows, w) input column-major, which is a row-major (w, rows) view of its flat array:
    :meth:`arrays` gives the arrays for such views.

    Parameters
    ----------
    fun : casadi.Function
        The function (compiled, or any other).

    """

    def __init__(self, fun):
        for i in range(fun.n_in()):
            if fun.nnz_in(i) != fun.numel_in(i):
                raise ValueError('input %d of %s is sparse' % (i, fun.name()))
        for i in range(fun.n_out()):
            if fun.nnz_out(i) != fun.numel_out(i):
                raise ValueError('output %d of %s is sparse' % (i, fun.name()))
        self.fun = fun
        self._local = threading.local()

    def arrays(self):
        """
        Return this thread's buffers: flat inputs, flat outputs and the trigger.

        Returns
        -------
        tuple
            (inputs (list of numpy.ndarray), outputs (list of numpy.ndarray), trigger):
            write the inputs in place (column-major), call ``trigger()``, read the outputs.

        """
        arrays = getattr(self._local, 'arrays', None)
        if arrays is None:
            fun = self.fun
            ins = [np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())]
            outs = [np.zeros(fun.nnz_out(i)) for i in range(fun.n_out())]
            buf, trigger = fun.buffer()
            for i, a in enumerate(ins):
                buf.set_arg(i, memoryview(a))
            for i, a in enumerate(outs):
                buf.set_res(i, memoryview(a))
            # the buffer object must live as long as its trigger
            self._local.buffer = buf
            arrays = self._local.arrays = (ins, outs, trigger)
        return arrays

    def __call__(self, *args):
        """
        Evaluate on flat (column-major) copies of ``args``.

        Parameters
        ----------
        *args : array_like
            One per input, with its number of entries.

        Returns
        -------
        list of numpy.ndarray
            The flat outputs (column-major), overwritten by this thread's next call.

        """
        ins, outs, trigger = self.arrays()
        for a, x in zip(ins, args):
            a[:] = np.ravel(x, order='F')
        trigger()
        return outs


def buffered(fun):
    """Return :class:`BufferedFunction` of ``fun``, or None if this CasADi has no buffers."""
    return BufferedFunction(fun) if hasattr(ca.Function, 'buffer') else None
