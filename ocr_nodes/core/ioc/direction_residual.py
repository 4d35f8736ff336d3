"""
The maximum-likelihood fit's direction misfit and its Jacobian in C, one call a residual.

:meth:`ocr_nodes.core.ioc.ml.MLRefinement.residual` evaluates, ~140 times a fit, the misfit
L_s (n_s(q(t)) - n_obs_s(t)) of the upper arm's and forearm's directions along a joint cubic
and its Jacobian in (q0, qd0, b2, b3, t_f) and the plan's onset. In numpy that is ~60 array
operations on a few hundred numbers (~120 us, ~20 ms of a real fit); here the same arithmetic
runs in one C loop: the directions of eq. (A.4) (3D arm,
:func:`ocr_nodes.core.tracking.ik.segment_directions_3d`) or eq. (B.1) (planar arm,
:func:`~ocr_nodes.core.tracking.ik.segment_directions_2d`), their
joint Jacobians, and the cubic's chain rule. The operations are numpy's, in numpy's order,
and the compile keeps them apart (``-ffp-contract=off``: no fused multiply-adds), so the
numbers are the numpy reference's bit for bit where the C library's sin and cos are
numpy's (a test compares them).
"""
import ctypes
import threading

import numpy as np
from ocr_nodes.core.codegen import load_driver

_RESIDUAL_C = r"""
#pragma GCC optimize ("fp-contract=off")
#include <math.h>
#include <stddef.h>

typedef long long int casadi_int;
#define CASADI_SYMBOL_EXPORT __attribute__ ((visibility ("default")))
#define NC (4 * NQ + 2)

/* directions n_u, n_f (D each) and their joint Jacobians dn_u, dn_f (D x NQ, row-major) */
static void ocr_directions(const double *q, double *nu, double *nf, double *dnu, double *dnf,
                           int jac) {
#if NQ == 4
  const double cz = cos(q[0]), cy = cos(q[1]), cx = cos(q[2]), ce = cos(q[3]);
  const double sz = sin(q[0]), sy = sin(q[1]), sx = sin(q[2]), se = sin(q[3]);
  double rot[3][3];
  rot[0][0] = cz * cy; rot[0][1] = cz * sy * sx - sz * cx; rot[0][2] = cz * sy * cx + sz * sx;
  rot[1][0] = sz * cy; rot[1][1] = sz * sy * sx + cz * cx; rot[1][2] = sz * sy * cx - cz * sx;
  rot[2][0] = -sy; rot[2][1] = cy * sx; rot[2][2] = cy * cx;
  int c, j;
  for (c = 0; c < 3; ++c) {
    nu[c] = -rot[c][1];
    nf[c] = se * rot[c][0] - ce * rot[c][1];
  }
  if (!jac) return;
  /* joint axes: z, Rz y, Rz Ry x at the shoulder, R1 z at the elbow */
  const double axes[4][3] = {{0.0, 0.0, 1.0}, {-sz, cz, 0.0}, {cz * cy, sz * cy, -sy},
                             {rot[0][2], rot[1][2], rot[2][2]}};
  for (j = 0; j < 4; ++j) {
    const double *a = axes[j];
    if (j < 3) {
      dnu[0 * 4 + j] = a[1] * nu[2] - a[2] * nu[1];
      dnu[1 * 4 + j] = a[2] * nu[0] - a[0] * nu[2];
      dnu[2 * 4 + j] = a[0] * nu[1] - a[1] * nu[0];
    } else {
      dnu[3] = dnu[7] = dnu[11] = 0.0;
    }
    dnf[0 * 4 + j] = a[1] * nf[2] - a[2] * nf[1];
    dnf[1 * 4 + j] = a[2] * nf[0] - a[0] * nf[2];
    dnf[2 * 4 + j] = a[0] * nf[1] - a[1] * nf[0];
  }
#else
  const double th1 = q[0], phi = q[0] + q[1];
  const double c1 = cos(th1), s1 = sin(th1), cp = cos(phi), sp = sin(phi);
  nu[0] = -c1; nu[1] = -s1;
  nf[0] = -cp; nf[1] = -sp;
  if (!jac) return;
  dnu[0] = s1; dnu[1] = 0.0; dnu[2] = -c1; dnu[3] = 0.0;
  dnf[0] = sp; dnf[1] = sp; dnf[2] = -cp; dnf[3] = -cp;
#endif
}

/* sum_j a[j] b[j], in the order numpy's einsum sums the reference's operands */
static double ocr_dot(const double *a, const double *b) {
#if NQ == 4
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3];
#else
  return a[0] * b[0] + a[1] * b[1];
#endif
}

/* frames: T times t; the plan's onset delta; segments: n_seg, their listed frames (offsets
   n_seg + 1 into frames), observed directions (D a listed frame), lengths and upper flags;
   jac may be NULL; work: T (2 D + 2 D NQ + 4 + 2 NQ) */
CASADI_SYMBOL_EXPORT void ocr_direction_residual(
    casadi_int T, casadi_int n_seg, const double *t, const double *q0, const double *qd0,
    const double *z, const double *delta, const casadi_int *offsets,
    const casadi_int *frames, const double *obs, const double *length,
    const casadi_int *upper, double *r, double *jac, double *work) {
  const double tf = z[2 * NQ];
  const double *b2 = z, *b3 = z + NQ;
  double *nu = work, *nf = nu + T * D, *dnu = nf + T * D, *dnf = dnu + T * D * NQ;
  double *factors = dnf + T * D * NQ, *dqdtf = factors + 4 * T, *dqdd = dqdtf + T * NQ;
  casadi_int k, i, j, c, s;
  for (k = 0; k < T; ++k) {
    const double tau = t[k] - delta[0];
    const int late = tau > tf, early = tau < 0.0;
    const double tc = late ? tf : (early ? 0.0 : tau);
    const double sk = tc / tf, s2 = sk * sk, s3 = pow(sk, 3.0);
    double q[NQ];
    for (j = 0; j < NQ; ++j) q[j] = q0[j] + qd0[j] * tc + b2[j] * s2 + b3[j] * s3;
    ocr_directions(q, nu + k * D, nf + k * D, dnu + k * D * NQ, dnf + k * D * NQ,
                   jac != NULL);
    if (jac) {
      double *f = factors + 4 * k, *d = dqdtf + k * NQ, *dd = dqdd + k * NQ;
      f[0] = 1.0; f[1] = tc; f[2] = s2; f[3] = s3;
      for (j = 0; j < NQ; ++j) {
        d[j] = late ? qd0[j] : (early ? 0.0 : -(2.0 * b2[j] * s2 + 3.0 * b3[j] * s3) / tf);
        dd[j] = (late || early) ? 0.0 : -(qd0[j] + (2.0 * b2[j] * sk + 3.0 * b3[j] * s2) / tf);
      }
    }
  }
  casadi_int row = 0;
  for (s = 0; s < n_seg; ++s) {
    const double len = length[s];
    const double *model = upper[s] ? nu : nf, *dmod = upper[s] ? dnu : dnf;
    for (i = offsets[s]; i < offsets[s + 1]; ++i, ++row) {
      const casadi_int f = frames[i];
      for (c = 0; c < D; ++c) {
        r[row * D + c] = len * (model[f * D + c] - obs[i * D + c]);
        if (!jac) continue;
        double dm[NQ], *out = jac + (row * D + c) * NC;
        for (j = 0; j < NQ; ++j) dm[j] = len * dmod[(f * D + c) * NQ + j];
        for (k = 0; k < 4; ++k)
          for (j = 0; j < NQ; ++j) out[k * NQ + j] = dm[j] * factors[4 * f + k];
        out[4 * NQ] = ocr_dot(dm, dqdtf + f * NQ);
        out[4 * NQ + 1] = ocr_dot(dm, dqdd + f * NQ);
      }
    }
  }
}
"""


_LIBRARIES = {}
_LOCK = threading.Lock()


def _library(nq, d):
    """Return the compiled residual for nq joints (built and loaded once a process), or None."""
    with _LOCK:
        if nq not in _LIBRARIES:
            lib = load_driver('ocr_direction_residual_%d' % nq, _RESIDUAL_C, {'NQ': nq, 'D': d})
            fun = None
            if lib is not None:
                fun = lib.ocr_direction_residual
                fun.argtypes = [ctypes.c_longlong] * 2 + [ctypes.c_void_p] * 13
                fun.restype = None
            _LIBRARIES[nq] = fun
        return _LIBRARIES[nq]


class DirectionResidual:
    """
    The direction misfit of one refinement's segments, compiled per joint count.

    Parameters
    ----------
    nq : int
        Joints: 4 (3D arm, 3-vectors) or 2 (planar arm, 2-vectors).
    t : numpy.ndarray
        (T,) frame times.
    segments : list of tuple
        Per segment (tracked frame indices, observed directions there (n, d), length,
        is-upper-arm), in the residual's order.

    Attributes
    ----------
    compiled : bool
        False without a C compiler (the caller keeps its numpy path).

    """

    def __init__(self, nq, t, segments):
        self.nq, self.d = int(nq), 3 if nq == 4 else 2
        self.compiled = False
        self._fun = _library(self.nq, self.d)
        if self._fun is None:
            return
        self.t = np.ascontiguousarray(t, dtype=float)
        frames = [np.arange(self.t.size)[ok] for ok, _, _, _ in segments]
        self.offsets = np.cumsum([0] + [f.size for f in frames]).astype(np.int64)
        self.frames = np.ascontiguousarray(np.concatenate(frames) if frames else [],
                                           dtype=np.int64)
        self.obs = np.ascontiguousarray(
            np.concatenate([o for _, o, _, _ in segments]) if segments
            else np.zeros((0, self.d)), dtype=float)
        self.length = np.array([float(seg[2]) for seg in segments], dtype=float)
        self.upper = np.array([bool(seg[3]) for seg in segments], dtype=np.int64)
        self.n_seg = len(segments)
        self.size = int(self.frames.size * self.d)
        self.work = np.empty(self.t.size * (2 * self.d + 2 * self.d * self.nq + 4 + 2 * self.nq))
        self._const = [a.ctypes.data for a in (self.offsets, self.frames, self.obs,
                                               self.length, self.upper)]
        self.compiled = True

    def __call__(self, q0, qd0, z, delta=0.0, jac=True):
        """Return :meth:`ocr_nodes.core.ioc.ml.MLRefinement.residual` (its arguments, r, jac)."""
        q0 = np.ascontiguousarray(q0, dtype=float)
        qd0 = np.ascontiguousarray(qd0, dtype=float)
        z = np.ascontiguousarray(z, dtype=float)
        r = np.empty(self.size)
        jacobian = np.empty((self.size, 4 * self.nq + 2)) if jac else None
        onset = np.array([delta], dtype=float)
        self._fun(self.t.size, self.n_seg, self.t.ctypes.data, q0.ctypes.data,
                  qd0.ctypes.data, z.ctypes.data, onset.ctypes.data, *self._const,
                  r.ctypes.data,
                  None if jacobian is None else jacobian.ctypes.data, self.work.ctypes.data)
        return r, jacobian
