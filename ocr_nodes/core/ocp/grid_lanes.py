"""
The objective of the cubic problem with its gradient and Hessian, the grid points in SIMD lanes.

The energy of eq. (2.3) is a sum over the M grid points of one function of (z, x0, s_k, w_k)
(``CubicOCP.point_graph``: the torque of the cubic at s_k by the inverse dynamics, squared,
with its gradient and Hessian in z), plus the terminal term h(x_M) of eq. (2.7)
(``CubicOCP.terminal_graph``). The compiled derivatives of the problem evaluate the points
one after the other (CasADi's serial map). :class:`LaneDerivatives` evaluates them
``OCR_LANES`` at a time, one point per SIMD lane (:func:`~ocr_nodes.core.codegen.lane_source`:
4 lanes with AVX2, 8 with AVX-512), and adds the lanes up: the same function, summed in
another order (the values agree to rounding; a test compares them). It exports the C
interface of a CasADi function, ``(z, p) -> (J, g, H)``, for the hand-written drivers that
call the problem's derivatives through a pointer (the exact solver's); at M = 101 one
evaluation costs about a third of the serial one.
"""
import ctypes

import casadi as ca
import numpy as np
from ocr_nodes.core.codegen import (compile_fast_source, function_pointers, lane_builds,
                                    lane_source)

_GRID_C = r"""
/* z and the start state x0 (the head of p) in every lane */
static void ocr_grid_broadcast(const casadi_real *z, const casadi_real *p, casadi_real *zl,
                               casadi_real *xl) {
  int k, l;
  for (k = 0; k < NZ; ++k) for (l = 0; l < OCR_LANES; ++l) zl[k * OCR_LANES + l] = z[k];
  for (k = 0; k < 2 * NQ; ++k) for (l = 0; l < OCR_LANES; ++l) xl[k * OCR_LANES + l] = p[k];
}

/* the grid points k, k + 1, ... of one block, a lane past the grid padded with weight 0 */
static void ocr_grid_block(int k, casadi_real *sl, casadi_real *wl) {
  int l;
  for (l = 0; l < OCR_LANES; ++l) {
    const int idx = k + l < OCR_M ? k + l : OCR_M - 1;
    sl[l] = ocr_grid_s[idx];
    wl[l] = k + l < OCR_M ? ocr_grid_w[idx] : 0.0;
  }
}

/* J, g, H of (z, p): the terminal term, then the grid points OCR_LANES at a time */
CASADI_SYMBOL_EXPORT int ocr_grid_derivatives(const casadi_real **arg, casadi_real **res,
                                              casadi_int *iw, casadi_real *w, int mem) {
  casadi_real zl[NZ * OCR_LANES], xl[2 * NQ * OCR_LANES], sl[OCR_LANES], wl[OCR_LANES];
  casadi_real el[OCR_LANES], gl[NZ * OCR_LANES], hl[NZ * NZ * OCR_LANES];
  casadi_real sum_e[OCR_LANES] = {0}, sum_g[NZ * OCR_LANES] = {0};
  casadi_real sum_h[NZ * NZ * OCR_LANES] = {0};
  int i, k, l;
  if (TERMINAL(arg, res, iw, w, mem)) return 1;
  ocr_grid_broadcast(arg[0], arg[1], zl, xl);
  for (k = 0; k < OCR_M; k += OCR_LANES) {
    ocr_grid_block(k, sl, wl);
    ocr_point_lanes(zl, xl, sl, wl, el, gl, hl);
    for (l = 0; l < OCR_LANES; ++l) sum_e[l] += el[l];
    for (i = 0; i < NZ * OCR_LANES; ++i) sum_g[i] += gl[i];
    for (i = 0; i < NZ * NZ * OCR_LANES; ++i) sum_h[i] += hl[i];
  }
  for (l = 0; l < OCR_LANES; ++l) {
    res[0][0] += sum_e[l];
    for (i = 0; i < NZ; ++i) res[1][i] += sum_g[i * OCR_LANES + l];
    for (i = 0; i < NZ * NZ; ++i) res[2][i] += sum_h[i * OCR_LANES + l];
  }
  return 0;
}

CASADI_SYMBOL_EXPORT int ocr_grid_derivatives_work(casadi_int *sz_arg, casadi_int *sz_res,
                                                   casadi_int *sz_iw, casadi_int *sz_w) {
  return TERMINAL_WORK(sz_arg, sz_res, sz_iw, sz_w);
}

/* J alone of (z, p), the same way */
CASADI_SYMBOL_EXPORT int ocr_grid_objective(const casadi_real **arg, casadi_real **res,
                                            casadi_int *iw, casadi_real *w, int mem) {
  casadi_real zl[NZ * OCR_LANES], xl[2 * NQ * OCR_LANES], sl[OCR_LANES], wl[OCR_LANES];
  casadi_real el[OCR_LANES], sum_e[OCR_LANES] = {0};
  int k, l;
  if (TERMINAL_VALUE(arg, res, iw, w, mem)) return 1;
  ocr_grid_broadcast(arg[0], arg[1], zl, xl);
  for (k = 0; k < OCR_M; k += OCR_LANES) {
    ocr_grid_block(k, sl, wl);
    ocr_point_value_lanes(zl, xl, sl, wl, el);
    for (l = 0; l < OCR_LANES; ++l) sum_e[l] += el[l];
  }
  for (l = 0; l < OCR_LANES; ++l) res[0][0] += sum_e[l];
  return 0;
}

CASADI_SYMBOL_EXPORT int ocr_grid_objective_work(casadi_int *sz_arg, casadi_int *sz_res,
                                                 casadi_int *sz_iw, casadi_int *sz_w) {
  return TERMINAL_VALUE_WORK(sz_arg, sz_res, sz_iw, sz_w);
}
"""


def _first(fun, name):
    """Return the first output of ``fun`` alone, as one SX function called ``name``."""
    args = [ca.SX.sym('a%d' % i, fun.size1_in(i), fun.size2_in(i)) for i in range(fun.n_in())]
    return ca.Function(name, args, [fun(*args)[0]])


def _dense(fun, name):
    """Return ``fun`` with its outputs densified, as one SX function called ``name``."""
    args = [ca.SX.sym('a%d' % i, fun.size1_in(i), fun.size2_in(i)) for i in range(fun.n_in())]
    return ca.Function(name, args, [ca.densify(o) for o in fun(*args)])


#: fewest grid points for which a problem builds its lane derivatives: they cost a compile
#: per subject (~1.9 s for the inverse fit's 10-node Gauss rule, which is also its coarse
#: problem; cached on disk) and pay from a few lanes' worth of points on (the inverse fit's
#: warm forward solves 1.5x faster, the thesis's M = 101 2x); the recognizer's M = 6 (its
#: exact tier runs rarely) keeps the serial ones
MIN_POINTS = 8


class LaneDerivatives:
    """
    (z, p) -> (J, g, H) of a :class:`~ocr_nodes.core.ocp.cubic.CubicOCP` in SIMD lanes.

    Built once per problem (cached on disk); ``compiled`` is False where the lane code does
    not build (another architecture, no compiler) or the problem has no per-point graph.

    Parameters
    ----------
    ocp : CubicOCP
        The problem (``point_graph``, ``terminal_graph``, ``s_grid``, its energy weights).

    Attributes
    ----------
    pointers : list of ctypes.c_void_p
        The evaluation and work-size entry points of (z, p) -> (J, g, H) and of
        (z, p) -> J (``CubicOCP.derivatives_graph``'s and ``objective_graph``'s C
        interface), None until compiled.

    """

    def __init__(self, ocp):
        self.compiled = False
        self.pointers = None
        self.nz = int(ocp.nz)
        point = getattr(ocp, 'point_graph', None)
        terminal = getattr(ocp, 'terminal_graph', None)
        if point is None or terminal is None:
            return
        point = _dense(point, 'ocr_grid_point')
        terminal = _dense(terminal, 'ocr_grid_terminal')
        point_value = _first(point, 'ocr_grid_point_value')
        terminal_value = _first(terminal, 'ocr_grid_terminal_value')
        try:
            lanes = (lane_source(point, 'ocr_point_lanes')
                     + lane_source(point_value, 'ocr_point_value_lanes'))
        except (TypeError, ValueError):
            return
        gen = ca.CodeGenerator('ocr_grid.c', {'with_header': False})
        gen.add(terminal)
        gen.add(terminal_value)
        s, weights = ocp.s_grid, ocp._energy_w
        defines = {'NZ': ocp.nz, 'NQ': ocp.nq, 'OCR_M': ocp.M, 'TERMINAL': terminal.name(),
                   'TERMINAL_WORK': terminal.name() + '_work',
                   'TERMINAL_VALUE': terminal_value.name(),
                   'TERMINAL_VALUE_WORK': terminal_value.name() + '_work'}
        grid = ('static const casadi_real ocr_grid_s[%d] = {%s};\n'
                'static const casadi_real ocr_grid_w[%d] = {%s};\n'
                % (len(s), ', '.join(repr(float(v)) for v in s),
                   len(weights), ', '.join(repr(float(v)) for v in weights)))
        body = (gen.dump() + ''.join('#define %s %s\n' % kv for kv in defines.items())
                + grid + _GRID_C)
        name = 'ocr_grid_derivatives_%d_%d' % (ocp.nq, ocp.M)
        for prelude, libraries in lane_builds(lanes):
            library = compile_fast_source(name, prelude + body, libraries=libraries)
            loaded = function_pointers((library, library),
                                       ('ocr_grid_derivatives', 'ocr_grid_objective'))
            if loaded is not None:
                self._libs, self.pointers = loaded
                self.compiled = True
                break

    def __call__(self, z, p):
        """
        Evaluate J, g, H at one point (the tests' entry; the drivers call the pointers).

        Parameters
        ----------
        z : numpy.ndarray, shape (nz,)
            Decision vector.
        p : numpy.ndarray, shape (n_params,)
            Parameter row.

        Returns
        -------
        tuple
            J (float), g (nz,), H (nz, nz).

        """
        j, g, h = self._evaluate(0, z, p, (1, self.nz, self.nz * self.nz))
        return float(j[0]), g, h.reshape(self.nz, self.nz)

    def value(self, z, p):
        """
        Evaluate J alone at one point.

        Parameters
        ----------
        z, p : numpy.ndarray
            As for :meth:`__call__`.

        Returns
        -------
        float

        """
        return float(self._evaluate(2, z, p, (1,))[0][0])

    def _evaluate(self, entry, z, p, sizes):
        """Call the entry point ``entry`` (its work size at ``entry + 1``) on (z, p)."""
        z = np.ascontiguousarray(z, dtype=float)
        p = np.ascontiguousarray(p, dtype=float)
        dims = [ctypes.c_longlong() for _ in range(4)]
        ll = ctypes.POINTER(ctypes.c_longlong)
        ctypes.CFUNCTYPE(ctypes.c_int, ll, ll, ll, ll)(self.pointers[entry + 1].value)(
            *[ctypes.byref(v) for v in dims])
        n_arg, n_res, n_iw, n_w = (max(v.value, 3) + 3 for v in dims)
        outs = [np.zeros(n) for n in sizes]
        dp = ctypes.POINTER(ctypes.c_double)
        arg = (dp * n_arg)(z.ctypes.data_as(dp), p.ctypes.data_as(dp))
        res = (dp * n_res)(*[o.ctypes.data_as(dp) for o in outs])
        fun = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(dp), ctypes.POINTER(dp), ll, dp,
                               ctypes.c_int)(self.pointers[entry].value)
        if fun(arg, res, (ctypes.c_longlong * n_iw)(), (ctypes.c_double * n_w)(), 0):
            raise FloatingPointError('the lane derivatives failed')
        return outs
