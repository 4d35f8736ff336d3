"""
The exact solver of the cubic problem in C (:class:`~ocr_nodes.core.ocp.newton.ExactSolver`).

:class:`ExactDriver` runs :meth:`ExactSolver._solve_one` (the PHR outer loop around
``_minimise_one``: the exact Hessian of eq. (2.3) plus the path term, symmetrised and reduced
to the free variables, its eigenvalues replaced by max(|lambda|, 1e-10 max|lambda|) + mu,
Levenberg damping mu raised until the Armijo test holds, the projected-gradient and
negative-curvature tests, multipliers lam <- max(0, lam - rho c) and the penalty raised
tenfold when the violation has not fallen to a quarter) for every problem of a batch in one
call. It calls the problem's compiled derivatives and objective (with the grid points in SIMD
lanes, :class:`~ocr_nodes.core.ocp.grid_lanes.LaneDerivatives`, where they build)
through pointers into their libraries (``CubicOCP.derivatives_library`` /
``objective_library``), as the Newton tier's driver does, and writes the path term of
:class:`~ocr_nodes.core.ocp.path_bounds.PathBounds` for the joints' cubics in closed form
(each constraint depends on q_f,j, qd_f,j and log tf; the same formulas as
``PathBounds.augmentation_numpy``), for any number of interior points: M = 6 for the
recognizer, M = 101 for the inverse fit.

The numpy methods stay the reference: same rules in the same order, iterates equal up to the
rounding of the eigen-decomposition (Jacobi rotations here, LAPACK there; the tests compare
the two). In numpy one Newton iteration costs ~0.5 ms of array calls whatever the batch
size, so the recognizer's exact fallback (a few particles whose plans run into the joint
bounds) took 20-45 ms in a step, and a forward solve of the inverse fit ~9 ms.
"""
import ctypes

import numpy as np
from ocr_nodes.core.codegen import DRIVER_PRELUDE_C, function_pointers, load_driver

#: the solver's status codes, in the order of the C enum below
STATUSES = ('converged', 'saddle point (negative curvature)', 'line search failed',
            'non-finite objective at the initial guess', 'non-finite objective',
            'iteration limit', 'path bounds not met', 'path bounds violated')

_DRIVER_C = DRIVER_PRELUDE_C + r"""
/* ExactSolver._solve_one per problem (ExactDriver) */
enum { ST_CONVERGED, ST_SADDLE, ST_LINE_SEARCH, ST_NONFINITE_START, ST_NONFINITE,
       ST_ITERATIONS, ST_NOT_MET, ST_VIOLATED };

/* the problem: compiled functions, box, path basis (K interior points) and solver constants */
typedef struct {
  ocr_eval_t deriv, obj;
  const casadi_real *lo, *hi, *h1, *h2, *h3, *dh1, *dh2, *dh3;
  casadi_int K, max_iter;
  casadi_real gtol, gtol_floor;
  const casadi_real **arg;
  casadi_real **res, *w, *c;
  casadi_int *iw;
} ocr_problem;

/* one problem's data: parameter row, start state, path bounds, multipliers, penalty */
typedef struct {
  const casadi_real *p, *x0, *qlo, *qhi, *vmax;
  casadi_real *lam, rho;
} ocr_row;

/* the constraints c >= 0 (4, K, NQ) in C order: q - lo, hi - q, vmax - qd, vmax + qd at the
   interior points (PathBounds.constraints) */
static void ocr_constraints(const ocr_problem *P, const ocr_row *R, const casadi_real *z,
                            casadi_real *c) {
  const casadi_real tf = exp(z[NZ - 1]);
  const casadi_int K = P->K;
  casadi_int k;
  int j;
  for (k = 0; k < K; ++k)
    for (j = 0; j < NQ; ++j) {
      const casadi_real d = z[j] - R->x0[j], qd0 = R->x0[NQ + j], qdf = z[NQ + j];
      const casadi_real q = R->x0[j] + P->h1[k] * d + tf * (qd0 * P->h2[k] + qdf * P->h3[k]);
      const casadi_real qd = P->dh1[k] * d / tf + qd0 * P->dh2[k] + qdf * P->dh3[k];
      c[(0 * K + k) * NQ + j] = q - R->qlo[j];
      c[(1 * K + k) * NQ + j] = R->qhi[j] - q;
      c[(2 * K + k) * NQ + j] = R->vmax[j] - qd;
      c[(3 * K + k) * NQ + j] = R->vmax[j] + qd;
    }
}

/* the PHR term (max(0, lam - rho c)^2 - lam^2) / (2 rho); with g, h: its gradient and Hessian
   added to them (PathBounds.augmentation_numpy: only the constraints with r > 0 count) */
static casadi_real ocr_phr(const ocr_problem *P, const ocr_row *R, const casadi_real *z,
                           casadi_real *g, casadi_real *h) {
  const casadi_int K = P->K, n = 4 * K * NQ;
  const casadi_real rho = R->rho, tf = exp(z[NZ - 1]);
  casadi_real *c = P->c, value = 0.0;
  casadi_int i;
  ocr_constraints(P, R, z, c);
  for (i = 0; i < n; ++i) {
    const casadi_real r = fmax(0.0, R->lam[i] - rho * c[i]);
    value += r * r - R->lam[i] * R->lam[i];
  }
  value /= 2.0 * rho;
  if (!g) return value;
  for (i = 0; i < n; ++i) {
    const casadi_real re = fmax(0.0, R->lam[i] - rho * c[i]);
    if (!(re > 0.0)) continue;
    const int a = (int) (i / (K * NQ)), j = (int) (i % NQ);
    const casadi_int k = (i / NQ) % K;
    const int is_q = a < 2;
    const casadi_real sign = (a == 0 || a == 3) ? 1.0 : -1.0;
    const casadi_real d = z[j] - R->x0[j], qd0 = R->x0[NQ + j], qdf = z[NQ + j];
    const casadi_real dq_tau = tf * (qd0 * P->h2[k] + qdf * P->h3[k]);
    const casadi_real dv_tau = -P->dh1[k] * d / tf;
    casadi_real dc[3];
    /* the gradient of c in (q_f,j, qd_f,j, log tf) */
    if (is_q) { dc[0] = P->h1[k]; dc[1] = tf * P->h3[k]; dc[2] = dq_tau; }
    else { dc[0] = P->dh1[k] / tf; dc[1] = P->dh3[k]; dc[2] = dv_tau; }
    const int idx[3] = {j, NQ + j, NZ - 1};
    int u, v;
    for (u = 0; u < 3; ++u) {
      dc[u] *= sign;
      g[idx[u]] += -re * dc[u];
    }
    /* psi'' = rho on the active constraints, psi' = -r times the curvature of c */
    for (u = 0; u < 3; ++u)
      for (v = 0; v < 3; ++v) h[idx[u] * NZ + idx[v]] += rho * dc[u] * dc[v];
    const casadi_real wgt = -re * sign;
    const casadi_real cross = (is_q ? tf * P->h3[k] : -P->dh1[k] / tf) * wgt;
    const int other = is_q ? 1 : 0;
    h[idx[other] * NZ + idx[2]] += cross;
    h[idx[2] * NZ + idx[other]] += cross;
    h[idx[2] * NZ + idx[2]] += wgt * (is_q ? dq_tau : -dv_tau);
  }
  return value;
}

/* J + psi with its gradient and Hessian; 0 where it is not finite */
static int ocr_evaluate(const ocr_problem *P, const ocr_row *R, const casadi_real *z,
                        casadi_real *j, casadi_real *g, casadi_real *h) {
  P->arg[0] = z; P->arg[1] = R->p; P->res[0] = j; P->res[1] = g; P->res[2] = h;
  if (P->deriv(P->arg, P->res, P->iw, P->w, 0)) return 0;
  *j += ocr_phr(P, R, z, g, h);
  return isfinite(*j) && ocr_all_finite(g, NZ) && ocr_all_finite(h, NZ * NZ);
}

/* J alone (NaN on a failed evaluation) */
static casadi_real ocr_objective(const ocr_problem *P, const casadi_real *p,
                                 const casadi_real *z) {
  casadi_real j;
  P->arg[0] = z; P->arg[1] = p; P->res[0] = &j;
  if (P->obj(P->arg, P->res, P->iw, P->w, 0)) return NAN;
  return j;
}

/* ExactSolver._minimise_one with the path term: z in place; the status, kkt and iterations */
static int ocr_minimise(const ocr_problem *P, const ocr_row *R, casadi_real *z,
                        casadi_real *kkt_out, casadi_int *it_out) {
  casadi_real jv, g[NZ], h[NZ * NZ], hf[NZ * NZ], eig[NZ], vec[NZ * NZ], gp[NZ], proj[NZ];
  casadi_real d[NZ], trial[NZ], step[NZ];
  int free_[NZ];
  casadi_int it;
  int r, c, k;
  ocr_clip_box(P->lo, P->hi, z);
  if (!ocr_evaluate(P, R, z, &jv, g, h)) {
    *kkt_out = INFINITY; *it_out = 0;
    return ST_NONFINITE_START;
  }
  casadi_real mu = 0.0;
  for (it = 1; it <= P->max_iter; ++it) {
    const casadi_real kkt = ocr_projected(P->lo, P->hi, z, g, gp);
    int any_free = 0;
    for (k = 0; k < NZ; ++k) {
      free_[k] = gp[k] != 0.0 || g[k] == 0.0;
      any_free |= free_[k];
    }
    /* the free block of the symmetrised Hessian (held rows and columns zeroed) */
    for (r = 0; r < NZ; ++r)
      for (c = 0; c < NZ; ++c)
        hf[r * NZ + c] = (free_[r] && free_[c]) ? 0.5 * (h[r * NZ + c] + h[c * NZ + r]) : 0.0;
    ocr_jacobi_eigh(NZ, hf, eig, vec);
    casadi_real scale = 0.0, lowest = INFINITY;
    for (k = 0; k < NZ; ++k) {
      if (fabs(eig[k]) > scale) scale = fabs(eig[k]);
      if (eig[k] < lowest) lowest = eig[k];
    }
    scale = fmax(scale, 1e-12);
    const int small = kkt <= P->gtol * fmax(1.0, fabs(jv));
    if (small || !any_free) {
      *kkt_out = kkt; *it_out = it - 1;
      return (small && lowest < -1e-6 * scale) ? ST_SADDLE : ST_CONVERGED;
    }
    for (c = 0; c < NZ; ++c) {
      casadi_real sum = 0.0;
      for (r = 0; r < NZ; ++r) sum += vec[r * NZ + c] * gp[r];
      proj[c] = sum;
    }
    for (;;) {
      casadi_real slope = 0.0, curv = 0.0;
      for (r = 0; r < NZ; ++r) {
        casadi_real sum = 0.0;
        for (c = 0; c < NZ; ++c)
          sum += vec[r * NZ + c] * (proj[c] / (fmax(fabs(eig[c]), 1e-10 * scale) + mu));
        d[r] = free_[r] ? -sum : 0.0;
        trial[r] = z[r] + d[r];
      }
      ocr_clip_box(P->lo, P->hi, trial);
      for (r = 0; r < NZ; ++r) {
        step[r] = trial[r] - z[r];
        slope += g[r] * step[r];
      }
      for (r = 0; r < NZ; ++r)
        for (c = 0; c < NZ; ++c) curv += step[r] * h[r * NZ + c] * step[c];
      const casadi_real predicted = -(slope + 0.5 * curv);
      casadi_real jt = ocr_objective(P, R->p, trial);
      jt += ocr_phr(P, R, trial, NULL, NULL);
      if (isfinite(jt) && jt < jv + 1e-4 * fmin(slope, 0.0)) break;
      /* no decrease is resolvable in floating point any more */
      if (fabs(predicted) <= 1e-13 * fmax(1.0, fabs(jv)) || mu > 1e10 * scale) {
        *kkt_out = kkt; *it_out = it;
        return kkt <= P->gtol_floor * fmax(1.0, fabs(jv)) ? ST_CONVERGED : ST_LINE_SEARCH;
      }
      mu = fmax(4.0 * mu, 1e-4 * scale);
    }
    memcpy(z, trial, sizeof(trial));
    if (!ocr_evaluate(P, R, z, &jv, g, h)) {
      *kkt_out = INFINITY; *it_out = it;
      return ST_NONFINITE;
    }
    mu = mu < 1e-6 * scale ? 0.0 : mu / 8.0;
  }
  *kkt_out = ocr_projected(P->lo, P->hi, z, g, gp);
  *it_out = P->max_iter;
  return ST_ITERATIONS;
}

/* largest violation max(0, -min c) of the constraints at z */
static casadi_real ocr_violation(const ocr_problem *P, const ocr_row *R, const casadi_real *z) {
  casadi_int i;
  casadi_real low = INFINITY;
  ocr_constraints(P, R, z, P->c);
  for (i = 0; i < 4 * P->K * NQ; ++i) if (P->c[i] < low) low = P->c[i];
  return fmax(0.0, -low);
}

/* cnst: lower (NZ), upper (NZ), gtol, gtol_floor, ctol, rho0, rho_max; basis: h1, h2, h3,
   dh1, dh2, dh3 (K each); bounds: lo, hi, vmax (3 NQ a problem); out: J, kkt, iterations,
   status, violation (5 a problem) */
CASADI_SYMBOL_EXPORT int ocr_exact_solve(casadi_int n, casadi_int max_iter,
                                         casadi_int max_outer, casadi_int K,
                                         const casadi_real *p, const casadi_real *bounds,
                                         const casadi_real *cnst, const casadi_real *basis,
                                         casadi_real *z_io, casadi_real *out,
                                         void *deriv_fn, void *deriv_work_fn, void *obj_fn,
                                         void *obj_work_fn) {
  ocr_problem P;
  casadi_int sz[4] = {0, 0, 0, 0}, a2[4], i, m, outer;
  ((ocr_work_t) deriv_work_fn)(&sz[0], &sz[1], &sz[2], &sz[3]);
  ((ocr_work_t) obj_work_fn)(&a2[0], &a2[1], &a2[2], &a2[3]);
  for (m = 0; m < 4; ++m) if (a2[m] > sz[m]) sz[m] = a2[m];
  const casadi_int nc = 4 * K * NQ;
  P.deriv = (ocr_eval_t) deriv_fn; P.obj = (ocr_eval_t) obj_fn;
  P.lo = cnst; P.hi = cnst + NZ;
  P.gtol = cnst[2 * NZ]; P.gtol_floor = cnst[2 * NZ + 1];
  const casadi_real ctol = cnst[2 * NZ + 2], rho0 = cnst[2 * NZ + 3];
  const casadi_real rho_max = cnst[2 * NZ + 4];
  P.h1 = basis; P.h2 = basis + K; P.h3 = basis + 2 * K;
  P.dh1 = basis + 3 * K; P.dh2 = basis + 4 * K; P.dh3 = basis + 5 * K;
  P.K = K; P.max_iter = max_iter;
  P.arg = malloc(sizeof(*P.arg) * (sz[0] + 3));
  P.res = malloc(sizeof(*P.res) * (sz[1] + 3));
  P.iw = malloc(sizeof(*P.iw) * (sz[2] + 1));
  P.w = malloc(sizeof(*P.w) * (sz[3] + 1));
  P.c = malloc(sizeof(*P.c) * (nc + 1));
  casadi_real *lam = malloc(sizeof(*lam) * (nc + 1));
  if (!P.arg || !P.res || !P.iw || !P.w || !P.c || !lam) {
    free(P.arg); free(P.res); free(P.iw); free(P.w); free(P.c); free(lam);
    return 1;
  }
  for (i = 0; i < n; ++i) {
    casadi_real *z = z_io + i * NZ, *o = out + 5 * i;
    const casadi_real *b = bounds + i * 3 * NQ;
    ocr_row R = {p + i * NP, p + i * NP, b, b + NQ, b + 2 * NQ, lam, 0.0};
    casadi_int iters = 0, it = 0;
    casadi_real kkt = INFINITY, prev = INFINITY, violation = NAN;
    int status = ST_NOT_MET, met = 0, known = 0;
    for (m = 0; m < nc; ++m) lam[m] = 0.0;
    ocr_clip_box(P.lo, P.hi, z);
    R.rho = rho0 * fmax(1.0, fabs(ocr_objective(&P, R.p, z)));
    for (outer = 0; outer < max_outer; ++outer) {
      status = ocr_minimise(&P, &R, z, &kkt, &it);
      iters += it;
      if (status != ST_CONVERGED) {
        known = 0;
        break;
      }
      /* the multipliers' update and the PHR stopping measure */
      ocr_constraints(&P, &R, z, P.c);
      casadi_real low = INFINITY, measure = 0.0;
      for (m = 0; m < nc; ++m) {
        const casadi_real cm = P.c[m];
        if (cm < low) low = cm;
        const casadi_real e = fabs(fmin(cm, lam[m] / R.rho));
        if (e > measure) measure = e;
        lam[m] = fmax(0.0, lam[m] - R.rho * cm);
      }
      violation = fmax(0.0, -low);
      known = 1;
      met = measure <= ctol;
      if (met) break;
      if (violation > 0.25 * prev && R.rho < rho_max) R.rho *= 10.0;
      prev = violation;
    }
    if (status == ST_CONVERGED && !met) status = ST_NOT_MET;
    if (!known) violation = ocr_violation(&P, &R, z);
    if (status == ST_CONVERGED && violation > ctol) status = ST_VIOLATED;
    o[0] = ocr_objective(&P, R.p, z);
    o[1] = kkt;
    o[2] = (casadi_real) iters;
    o[3] = (casadi_real) status;
    o[4] = violation;
  }
  free(P.arg); free(P.res); free(P.iw); free(P.w); free(P.c); free(lam);
  return 0;
}
"""


class ExactDriver:
    """
    ``ExactSolver._solve_one`` for every problem of a batch in C, one call a batch.

    Compiled once per joint count and parameter count (it does not depend on the arm's
    numbers or the grid), cached on disk; it calls the problem's own compiled functions.
    Only for the joints' cubics (the closed-form path term) of a compiled problem
    (``compiled`` False otherwise: the solver keeps numpy).

    Parameters
    ----------
    ocp : CubicOCP
        The problem: ``derivatives_graph`` (z, p) -> (J, g, H) and ``objective_graph``
        (z, p) -> J compiled in ``derivatives_library`` / ``objective_library``, its box
        and its ``path`` basis.
    solver : ExactSolver
        The method's constants (``gtol``, ``gtol_floor``, ``ctol``, ``rho0``, ``rho_max``,
        ``max_outer``).

    """

    def __init__(self, ocp, solver):
        self.ocp, self.solver = ocp, solver
        self.nz, self.nq, self.n_params = int(ocp.nz), int(ocp.nq), int(ocp.n_params)
        self.compiled = False
        self._const_key = None
        graphs = (ocp.derivatives_graph, ocp.objective_graph)
        if (getattr(ocp.path, 'family', None) is not None
                or not all(graphs[0].nnz_out(i) == graphs[0].numel_out(i) for i in range(3))):
            return
        loaded = function_pointers((getattr(ocp, 'derivatives_library', None),
                                    getattr(ocp, 'objective_library', None)),
                                   [graph.name() for graph in graphs])
        if loaded is None:
            return
        self._problem_libs, pointers = loaded
        lanes = getattr(ocp, 'lane_derivatives', None)
        if lanes is not None and lanes.compiled:
            # the same derivatives and objective with the grid points in SIMD lanes
            pointers = list(lanes.pointers)
        lib = load_driver('ocr_exact_driver_%d_%d' % (self.nq, self.n_params), _DRIVER_C,
                          {'NZ': self.nz, 'NQ': self.nq, 'NP': self.n_params})
        if lib is None:
            return
        fun = lib.ocr_exact_solve
        fun.argtypes = [ctypes.c_longlong] * 4 + [ctypes.c_void_p] * 10
        fun.restype = ctypes.c_int
        path = ocp.path
        self._basis = np.ascontiguousarray(np.concatenate(
            [np.ravel(a) for a in (path.h1, path.h2, path.h3, path.dh1, path.dh2, path.dh3)]))
        self._k = int(path.h1.shape[0])
        self._lib, self._fun, self._pointers = lib, fun, pointers
        self.compiled = True

    def __call__(self, z0, p, max_iter):
        """
        Solve every problem (rows of ``z0`` and ``p``).

        Parameters
        ----------
        z0 : numpy.ndarray, shape (N, nz)
            Starting points.
        p : numpy.ndarray, shape (N, n_params)
            Parameter rows (:meth:`CubicOCP.params_vector`; the start state first).
        max_iter : int
            Newton iterations per inner solve.

        Returns
        -------
        tuple
            As :meth:`ExactSolver.solve_rows`: z (N, nz), J, kkt, iterations, status (of
            str) and violation.

        """
        ocp = self.ocp
        p = np.ascontiguousarray(np.atleast_2d(p), dtype=float)
        n = p.shape[0]
        z = np.array(np.reshape(z0, (n, self.nz)), dtype=float, order='C', copy=True)
        bounds = np.ascontiguousarray(np.concatenate(
            np.broadcast_arrays(*ocp.path_bounds_for(p[:, :2 * self.nq])), axis=1))
        out = np.empty((n, 5))
        if n:
            self._run(n, max_iter, p, bounds, z, out)
        codes = out[:, 3].astype(int)
        status = np.array([self._message(c, v, max_iter) for c, v in zip(codes, out[:, 4])],
                          dtype=object)
        return z, out[:, 0], out[:, 1], out[:, 2].astype(int), status, out[:, 4]

    def solve_one(self, z0, p, max_iter):
        """
        Solve one problem: :meth:`__call__` for a single row, without its batch arrays.

        The inverse fit's warm solves (:class:`ocr_nodes.core.ioc.ml.MLRefinement`, ~100 a
        fit) are single problems, where the batch's conversions cost twice the C call of a
        converged warm start.

        Parameters
        ----------
        z0 : numpy.ndarray
            (nz,) starting point.
        p : numpy.ndarray
            (n_params,) parameter row.
        max_iter : int
            Newton iterations per inner solve.

        Returns
        -------
        tuple
            (z (nz,), J, kkt, iterations, status, violation), the row of :meth:`__call__`.

        """
        p = np.ascontiguousarray(p, dtype=float)
        z = np.array(z0, dtype=float, copy=True)
        bounds = np.concatenate(self.ocp.path_bounds_for(p[:2 * self.nq]))
        out = np.empty(5)
        self._run(1, max_iter, p, bounds, z, out)
        return (z, float(out[0]), float(out[1]), int(out[2]),
                self._message(int(out[3]), out[4], max_iter), float(out[4]))

    def _run(self, n, max_iter, p, bounds, z, out):
        """Call the C solver on n problems (contiguous arrays; z and out are written)."""
        solver = self.solver
        key = (solver.gtol, solver.gtol_floor, solver.ctol, solver.rho0, solver.rho_max)
        if self._const_key != key:    # the solver's constants, as the C reads them
            self._const = np.concatenate((self.ocp.z_lower, self.ocp.z_upper, key)).astype(
                float)
            self._const_key = key
        if self._fun(n, int(max_iter), int(solver.max_outer), self._k, p.ctypes.data,
                     bounds.ctypes.data, self._const.ctypes.data, self._basis.ctypes.data,
                     z.ctypes.data, out.ctypes.data, *self._pointers):
            raise MemoryError('the exact driver could not allocate its work arrays')

    def _message(self, code, violation, max_iter):
        """Return the status string of ``ExactSolver`` for a code of the C enum."""
        name = STATUSES[code]
        if name == 'iteration limit':
            return f'iteration limit ({max_iter}) reached'
        if name == 'path bounds not met':
            return f'path bounds not met after {self.solver.max_outer} outer iterations'
        if name == 'path bounds violated':
            return f'path bounds violated by {violation:.2e}'
        return name
