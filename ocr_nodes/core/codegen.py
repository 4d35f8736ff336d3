"""
CasADi functions as compiled C: code generation, the on-disk compile cache, zero-copy calls.

:func:`compile_function` generates C for a CasADi Function, compiles it with the system C
compiler and loads it (``casadi.external``), cached on disk by a hash of the source,
compiler and flags (``$OCR_CACHE_DIR`` or ``~/.cache/ocr_nodes``); :func:`compile_fast`
does so with ``-O3 -march=native`` and the CPU model in the cache key. Without a compiler
the callers keep CasADi's virtual machine. :class:`BufferedFunction` calls a function on
preallocated numpy arrays (``casadi.Function.buffer``), which avoids the ~30 us of the
converting call for small problems. :func:`lane_source` writes an SX function as C that
evaluates it for several problems at once in SIMD lanes.
"""
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading

import casadi as ca
import numpy as np


COMPILER_FLAGS = ('-O1', '-fPIC', '-shared')
#: flags of the compiled derivatives and batch maps (:func:`compile_fast`); -march=native
#: code is cached under a key that includes the CPU model
FAST_FLAGS = ('-O3', '-march=native', '-fPIC', '-shared')


#: the start of the hand-written C drivers that call a problem's compiled functions
#: through pointers (the Newton tier's, the exact solver's): CasADi's C types and
#: function signatures, a symmetric eigen-decomposition by cyclic Jacobi rotations, the box
#: of z (clip, projected gradient; ``NZ`` defined before) and a finiteness test
DRIVER_PRELUDE_C = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef double casadi_real;
typedef long long int casadi_int;
#define CASADI_SYMBOL_EXPORT __attribute__ ((visibility ("default")))
/* the problem's compiled functions, called through pointers (CasADi's C interface) */
typedef int (*ocr_eval_t)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *,
                          int);
typedef int (*ocr_work_t)(casadi_int *, casadi_int *, casadi_int *, casadi_int *);

/* eigen-decomposition of a symmetric n x n matrix (row-major, destroyed) by cyclic Jacobi
   rotations: eigenvalues in eig, eigenvector k in column k of v (row-major) */
static void ocr_jacobi_eigh(int n, casadi_real *a, casadi_real *eig, casadi_real *v) {
  int i, p, q, k, sweep;
  for (i = 0; i < n * n; ++i) v[i] = 0.0;
  for (i = 0; i < n; ++i) v[i * n + i] = 1.0;
  for (sweep = 0; sweep < 100; ++sweep) {
    casadi_real off = 0.0;
    for (p = 0; p < n; ++p)
      for (q = p + 1; q < n; ++q) off += fabs(a[p * n + q]);
    if (off == 0.0) break;
    for (p = 0; p < n; ++p) {
      for (q = p + 1; q < n; ++q) {
        casadi_real apq = a[p * n + q];
        if (apq == 0.0) continue;
        casadi_real app = a[p * n + p], aqq = a[q * n + q];
        /* negligible against both diagonal entries: zero it (Numerical Recipes' test) */
        if (sweep > 3 && fabs(app) + 1e2 * fabs(apq) == fabs(app)
            && fabs(aqq) + 1e2 * fabs(apq) == fabs(aqq)) {
          a[p * n + q] = a[q * n + p] = 0.0;
          continue;
        }
        casadi_real theta = (aqq - app) / (2.0 * apq);
        casadi_real t = 1.0 / (fabs(theta) + sqrt(theta * theta + 1.0));
        if (theta < 0.0) t = -t;
        casadi_real c = 1.0 / sqrt(t * t + 1.0), s = t * c;
        for (k = 0; k < n; ++k) {          /* columns p, q */
          casadi_real akp = a[k * n + p], akq = a[k * n + q];
          a[k * n + p] = c * akp - s * akq;
          a[k * n + q] = s * akp + c * akq;
        }
        for (k = 0; k < n; ++k) {          /* rows p, q */
          casadi_real apk = a[p * n + k], aqk = a[q * n + k];
          a[p * n + k] = c * apk - s * aqk;
          a[q * n + k] = s * apk + c * aqk;
        }
        a[p * n + q] = a[q * n + p] = 0.0;
        for (k = 0; k < n; ++k) {
          casadi_real vkp = v[k * n + p], vkq = v[k * n + q];
          v[k * n + p] = c * vkp - s * vkq;
          v[k * n + q] = s * vkp + c * vkq;
        }
      }
    }
  }
  for (i = 0; i < n; ++i) eig[i] = a[i * n + i];
}

/* the NZ entries of z clipped to the box [lo, hi] */
static void ocr_clip_box(const casadi_real *lo, const casadi_real *hi, casadi_real *z) {
  int k;
  for (k = 0; k < NZ; ++k) z[k] = z[k] < lo[k] ? lo[k] : (z[k] > hi[k] ? hi[k] : z[k]);
}

/* the projected gradient gp: zero where z sits at a bound of the box and g points out of
   it; returns its largest magnitude */
static casadi_real ocr_projected(const casadi_real *lo, const casadi_real *hi,
                                 const casadi_real *z, const casadi_real *g, casadi_real *gp) {
  casadi_real gmax = 0.0;
  int k;
  for (k = 0; k < NZ; ++k) {
    const casadi_real tol = 1e-12 * fmax(1.0, fabs(z[k]));
    const int out = (z[k] <= lo[k] + tol && g[k] > 0.0) || (z[k] >= hi[k] - tol && g[k] < 0.0);
    gp[k] = out ? 0.0 : g[k];
    if (fabs(gp[k]) > gmax) gmax = fabs(gp[k]);
  }
  return gmax;
}

static int ocr_all_finite(const casadi_real *x, int n) {
  casadi_real sum = 0.0;
  int k;
  for (k = 0; k < n; ++k) sum += x[k];   /* non-finite iff an entry is (or overflow) */
  if (isfinite(sum)) return 1;
  for (k = 0; k < n; ++k) if (!isfinite(x[k])) return 0;
  return 1;
}

"""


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


def compile_source(name, source, compiler=None, flags=None, key_extra='', directory=None,
                   libraries=()):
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
    libraries : tuple of str
        Linker arguments after the source (``-lm`` is always there), e.g. ``('-lmvec',)``.

    Returns
    -------
    str or None
        Path of the library, or None when no compiler is available or compilation failed.

    """
    compiler = compiler or os.environ.get('CC') or shutil.which('gcc') or shutil.which('cc')
    if not compiler:
        return None
    flags = COMPILER_FLAGS if flags is None else tuple(flags)
    libraries = tuple(libraries)
    parts = [source, ca.__version__, compiler, *([key_extra] if key_extra else []), *flags,
             *libraries]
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
                subprocess.run([compiler, *flags, src, '-o', out, *libraries, '-lm'], check=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=300)
                os.replace(out, library)
    except (OSError, subprocess.SubprocessError):
        return None
    return library


def _cpu_model():
    """
    Return the CPU's model name and instruction-set flags: the cache key of native code.

    Both, because virtual machines report generic model names ('Intel(R) Xeon(R)
    Processor') over hosts with different vector units, and ``-march=native`` code (the
    AVX-512 lanes of :func:`lane_source`) must not be loaded where the flags differ, e.g.
    from a home directory shared between machines.
    """
    found = {}
    try:
        with open('/proc/cpuinfo') as handle:
            for line in handle:
                key = line.split(':', 1)[0].strip()
                if key in ('model name', 'flags', 'Features') and key not in found:
                    found[key] = line.strip()
    except OSError:
        pass
    if found:
        return '\n'.join(found[k] for k in sorted(found))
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


def compile_fast_source(name, source, directory=None, libraries=()):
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
    libraries : tuple of str
        Linker arguments after the source.

    Returns
    -------
    str or None
        Path of the library, or None without a working C compiler.

    """
    return compile_source(name, source, flags=FAST_FLAGS, key_extra=_cpu_model(),
                          directory=directory, libraries=libraries)


def function_pointers(libraries, names):
    """
    Load compiled CasADi functions for hand-written C that calls them through pointers.

    Parameters
    ----------
    libraries : sequence of str
        Paths of the compiled libraries, one per function.
    names : sequence of str
        The functions' names (``casadi.Function.name``: their symbols; ``name + '_work'``
        gives the work sizes).

    Returns
    -------
    tuple or None
        (the loaded libraries, which must stay referenced, and the pointers: each
        function's evaluation and work-size entry points, in order), or None when a library
        is missing or does not load.

    """
    if any(path is None for path in libraries):
        return None
    try:
        libs = [ctypes.CDLL(path) for path in libraries]
        pointers = [ctypes.cast(getattr(lib, symbol), ctypes.c_void_p)
                    for lib, name in zip(libs, names) for symbol in (name, name + '_work')]
    except (OSError, AttributeError):
        return None
    return libs, pointers


def lane_builds(code):
    """
    Return the builds of lane code (:func:`lane_source`) to try, best first.

    Parameters
    ----------
    code : str
        The lane functions' source.

    Returns
    -------
    list of tuple
        (prelude of the source, libraries to link): with glibc's libmvec where there is one
        (x86-64 Linux), then without it (sin and cos lane by lane).

    """
    builds = []
    if sys.platform.startswith('linux') and platform.machine() == 'x86_64':
        builds.append(('#define OCR_USE_MVEC 1\n' + code, ('-lmvec',)))
    builds.append((code, ()))
    return builds


def load_driver(name, source, defines):
    """
    Compile a hand-written C driver with its ``#define`` lines (cached) and load it.

    Parameters
    ----------
    name : str
        Library name.
    source : str
        C source.
    defines : dict
        Macro -> value, written before the source.

    Returns
    -------
    ctypes.CDLL or None
        None without a working C compiler.

    """
    text = ''.join('#define %s %s\n' % kv for kv in defines.items()) + source
    library = compile_fast_source(name, text)
    try:
        return ctypes.CDLL(library) if library is not None else None
    except OSError:
        return None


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
        #: the outputs' shapes, for :meth:`matrices`
        self.shapes = tuple(fun.size_out(i) for i in range(fun.n_out()))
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

    def matrices(self, *args):
        """
        Evaluate as :meth:`__call__` and return copies of the outputs in their shapes.

        The numbers of the converting call ``np.asarray(fun(*args)[i])``, without its DM
        conversions (a ~300-number Hessian costs ~0.3 ms through them): a list of arrays,
        output i of shape ``fun.size_out(i)``, owned by the caller.
        """
        return [out.reshape(shape, order='F').copy()
                for out, shape in zip(self(*args), self.shapes)]


def buffered(fun):
    """Return :class:`BufferedFunction` of ``fun``, or None if this CasADi has no buffers."""
    return BufferedFunction(fun) if hasattr(ca.Function, 'buffer') else None


def numeric(fun):
    """
    Return a call of ``fun`` that gives its outputs as numpy arrays of their shapes.

    :meth:`BufferedFunction.matrices` where CasADi has buffers and the function is dense,
    else the converting call.

    Parameters
    ----------
    fun : casadi.Function
        The function (compiled, or any other).

    Returns
    -------
    callable
        ``call(*args) -> list of numpy.ndarray``, arrays the caller owns.

    """
    try:
        buf = buffered(fun)
    except ValueError:                  # sparse inputs or outputs
        buf = None
    if buf is not None:
        return buf.matrices
    return lambda *args: [np.asarray(v) for v in fun.call(list(args))]


#: the lane count, vector types and vector maths of :func:`lane_source`'s code (once per
#: file): as many doubles as the target's widest vectors hold; sin/cos/exp/log from glibc's
#: libmvec where ``OCR_USE_MVEC`` is defined (link with ``-lmvec``), else lane by lane
_LANE_PRELUDE = r"""
#ifndef OCR_LANES
#include <math.h>
#if defined(__AVX512F__)
#define OCR_LANES 8
#define OCR_MVEC(f) _ZGVeN8v_##f
#elif defined(__AVX2__)
#define OCR_LANES 4
#define OCR_MVEC(f) _ZGVdN4v_##f
#elif defined(__x86_64__)
#define OCR_LANES 2
#define OCR_MVEC(f) _ZGVbN2v_##f
#else
#define OCR_LANES 2
#endif
typedef double ocr_vd __attribute__((vector_size(OCR_LANES * 8)));
typedef double ocr_vdu __attribute__((vector_size(OCR_LANES * 8), aligned(8)));
typedef __INT64_TYPE__ ocr_vl __attribute__((vector_size(OCR_LANES * 8)));
/* m ? a : b per lane (m all ones or all zeros, as comparisons give) */
static inline ocr_vd ocr_vsel(ocr_vl m, ocr_vd a, ocr_vd b) {
  return (ocr_vd)((m & (ocr_vl)a) | (~m & (ocr_vl)b));
}
/* fmax / fmin of C99 (the other argument where one is NaN), fabs (the sign bit cleared) */
static inline ocr_vd ocr_vfmax(ocr_vd a, ocr_vd b) {
  return ocr_vsel(a != a, b, ocr_vsel(b > a, b, a));
}
static inline ocr_vd ocr_vfmin(ocr_vd a, ocr_vd b) {
  return ocr_vsel(a != a, b, ocr_vsel(b < a, b, a));
}
static inline ocr_vd ocr_vfabs(ocr_vd a) {
  return (ocr_vd)((ocr_vl)a & ((ocr_vl){0} + __INT64_MAX__));
}
#define OCR_LANEWISE(name, fn) \
  static inline ocr_vd name(ocr_vd x) { \
    ocr_vd r; int l; for (l = 0; l < OCR_LANES; ++l) r[l] = fn(x[l]); return r; }
#if defined(OCR_USE_MVEC) && defined(OCR_MVEC)
extern ocr_vd OCR_MVEC(sin)(ocr_vd);
extern ocr_vd OCR_MVEC(cos)(ocr_vd);
extern ocr_vd OCR_MVEC(exp)(ocr_vd);
extern ocr_vd OCR_MVEC(log)(ocr_vd);
#define ocr_vsin OCR_MVEC(sin)
#define ocr_vcos OCR_MVEC(cos)
#define ocr_vexp OCR_MVEC(exp)
#define ocr_vlog OCR_MVEC(log)
#else
OCR_LANEWISE(ocr_vsin, sin)
OCR_LANEWISE(ocr_vcos, cos)
OCR_LANEWISE(ocr_vexp, exp)
OCR_LANEWISE(ocr_vlog, log)
#endif
OCR_LANEWISE(ocr_vsqrt, sqrt)
#endif
"""

#: SX operations :func:`lane_source` writes, as C expressions of their work variables
_LANE_OPS = {ca.OP_ASSIGN: '%s', ca.OP_NEG: '-%s', ca.OP_TWICE: '2.0*%s',
             ca.OP_SQ: '%s*%s', ca.OP_INV: '1.0/%s', ca.OP_SIN: 'ocr_vsin(%s)',
             ca.OP_COS: 'ocr_vcos(%s)', ca.OP_EXP: 'ocr_vexp(%s)',
             ca.OP_LOG: 'ocr_vlog(%s)', ca.OP_SQRT: 'ocr_vsqrt(%s)',
             ca.OP_FABS: 'ocr_vfabs(%s)', ca.OP_ADD: '%s+%s', ca.OP_SUB: '%s-%s',
             ca.OP_MUL: '%s*%s', ca.OP_DIV: '%s/%s', ca.OP_FMIN: 'ocr_vfmin(%s, %s)',
             ca.OP_FMAX: 'ocr_vfmax(%s, %s)'}


def lane_source(fun, name):
    """
    C source of an SX function evaluated for ``OCR_LANES`` problems at once (SIMD lanes).

    Each instruction of ``fun``'s algorithm becomes one statement on vectors of
    ``OCR_LANES`` doubles (GCC/Clang vector extensions; 8 with AVX-512, 4 with AVX2, else
    2), so one call evaluates the function for that many problems with the work of about
    one. Inputs and outputs are laid out by problem innermost: entry k of input i for lane
    l is at ``ii[k * OCR_LANES + l]``. The arithmetic is that of the scalar code (the same
    operations in the same order, per lane); sin, cos, exp and log come from libmvec where
    ``OCR_USE_MVEC`` is defined (within a few ulp of libm's).

    Parameters
    ----------
    fun : casadi.Function
        An SX function of dense inputs and outputs.
    name : str
        Name of the generated C function,
        ``static void name(const double *i0, ..., double *o0, ...)``.

    Returns
    -------
    str
        The C source (the prelude with ``OCR_LANES`` and the vector types, then the
        function).

    Raises
    ------
    ValueError
        For an MX function or an operation without a vector form here.

    """
    if not fun.is_a('SXFunction'):
        raise ValueError('%s is not an SX function' % fun.name())
    if any(fun.nnz_in(i) != fun.numel_in(i) for i in range(fun.n_in())) or any(
            fun.nnz_out(i) != fun.numel_out(i) for i in range(fun.n_out())):
        raise ValueError('%s has sparse inputs or outputs' % fun.name())
    lines = []
    for k in range(fun.n_instructions()):
        op, arg, res = fun.instruction_id(k), fun.instruction_input(k), fun.instruction_output(k)
        if op == ca.OP_INPUT:
            lines.append('w%d = *(const ocr_vdu *)(i%d + %d * OCR_LANES);' % (res[0], *arg))
        elif op == ca.OP_OUTPUT:
            lines.append('*(ocr_vdu *)(o%d + %d * OCR_LANES) = w%d;' % (res[0], res[1], arg[0]))
        elif op == ca.OP_CONST:
            lines.append('w%d = zero + %r;' % (res[0], float(fun.instruction_constant(k))))
        elif op in _LANE_OPS:
            expr = _LANE_OPS[op]
            names = ['w%d' % a for a in arg[:expr.count('%s')]]
            if op == ca.OP_SQ:
                names = names * 2
            lines.append('w%d = %s;' % (res[0], expr % tuple(names)))
        else:
            raise ValueError('%s: operation %d has no vector form in lane_source'
                             % (fun.name(), op))
    params = (['const double *restrict i%d' % i for i in range(fun.n_in())]
              + ['double *restrict o%d' % i for i in range(fun.n_out())])
    work = ', '.join('w%d' % k for k in range(max(1, fun.sz_w())))
    return (_LANE_PRELUDE + 'static void %s(%s) {\n  const ocr_vd zero = {0};\n  ocr_vd %s;\n'
            % (name, ', '.join(params), work) + ''.join('  %s\n' % line for line in lines)
            + '}\n')
