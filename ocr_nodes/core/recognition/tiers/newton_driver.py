"""
The Newton iterations of :meth:`~ocr_nodes.core.recognition.tiers.newton.BatchedNewton.solve` in C.

:class:`NewtonDriver` is a hand-written C loop that calls the problem's compiled exact
derivatives (J, g, H of eq. (2.3), ``CubicOCP.derivatives_graph``) and objective
(``CubicOCP.objective_graph``) through pointers into their libraries, and runs every
projected damped Newton iteration of every problem of a batch in one call: projected
gradient test, Hessian symmetrised and reduced to the free variables, eigenvalues by
cyclic Jacobi rotations and replaced by max(|lambda|, 1e-10 max|lambda|) + mu (the
eigenvalue modification of
:class:`~ocr_nodes.core.ocp.newton.ExactSolver`), Levenberg damping mu raised until the
Armijo test holds, the planned state at ``dt`` of eq. (4.4) for the convergence test. The
numpy iteration (``BatchedNewton.solve_numpy``) is the reference: same rules, same order,
iterates equal up to the rounding of the eigen-decomposition (Jacobi here, LAPACK there).
In numpy the iteration costs a few dozen array calls per iteration whatever the batch size,
which for the few problems a step gives the Newton tier (the chord tier's representatives)
is most of its time.
"""
import ctypes

import numpy as np
from ocr_nodes.core.codegen import DRIVER_PRELUDE_C, function_pointers, load_driver


_DRIVER_C = DRIVER_PRELUDE_C + r"""
/* BatchedNewton.solve, per problem (NewtonDriver) */
/* planned state at dt of the endpoint-form cubic (CubicOCP.state_at) */
static void ocr_state_at(const casadi_real *x0, const casadi_real *z, casadi_real dt,
                         casadi_real *x) {
  int k;
  casadi_real tf = exp(z[NZ - 1]);
  casadi_real s = dt / tf;
  s = s < 0.0 ? 0.0 : (s > 1.0 ? 1.0 : s);
  for (k = 0; k < NQ; ++k) {
    casadi_real q0 = x0[k], v0 = x0[NQ + k] * tf, v1 = z[NQ + k] * tf;
    casadi_real d = z[k] - q0;
    casadi_real b2 = 3.0 * d - 2.0 * v0 - v1, b3 = -2.0 * d + v0 + v1;
    x[k] = q0 + s * (v0 + s * (b2 + s * b3));
    x[NQ + k] = (v0 + s * (2.0 * b2 + 3.0 * s * b3)) / tf;
  }
}

/* planned state at dt: the problem's compiled state function (x0, z, dt) -> x where it has
   one (another family of plans than the joints' cubic), else ocr_state_at */
static void ocr_state(ocr_eval_t STATE, const casadi_real *x0, const casadi_real *z,
                      casadi_real dt, casadi_real *x, const casadi_real **arg,
                      casadi_real **res, casadi_int *iw, casadi_real *w) {
  if (!STATE) {
    ocr_state_at(x0, z, dt, x);
    return;
  }
  arg[0] = x0; arg[1] = z; arg[2] = &dt; res[0] = x;
  if (STATE(arg, res, iw, w, 0)) x[0] = NAN;
}

/* cnst: lower (NZ), upper (NZ), dt, state_tol, gtol, use_state; deriv: (z, p) -> (J, g, H),
   obj: (z, p) -> J, state (or NULL): (x0, z, dt) -> x */
CASADI_SYMBOL_EXPORT int ocr_newton_solve(casadi_int n, casadi_int iterations,
                                          casadi_int max_backtracks, const casadi_real *p,
                                          const casadi_real *x0, const casadi_real *cnst,
                                          casadi_real *z_io, casadi_real *info,
                                          void *deriv_fn, void *deriv_work_fn, void *obj_fn,
                                          void *obj_work_fn, void *state_fn,
                                          void *state_work_fn) {
  ocr_eval_t DERIV = (ocr_eval_t) deriv_fn, OBJ = (ocr_eval_t) obj_fn;
  ocr_eval_t STATE = (ocr_eval_t) state_fn;
  ocr_work_t DERIV_WORK = (ocr_work_t) deriv_work_fn, OBJ_WORK = (ocr_work_t) obj_work_fn;
  casadi_int sz_arg, sz_res, sz_iw, sz_w, a2, r2, iw2, w2, i, k, it, b;
  casadi_real jv, g[NZ], h[NZ * NZ], hs[NZ * NZ], eig[NZ], vec[NZ * NZ], gp[NZ], proj[NZ];
  casadi_real d[NZ], trial[NZ], x_new[2 * NQ], x_old[2 * NQ], jt;
  int fixed[NZ];
  const casadi_real *lo = cnst, *hi = cnst + NZ;
  casadi_real dt = cnst[2 * NZ], state_tol = cnst[2 * NZ + 1], gtol = cnst[2 * NZ + 2];
  int use_state = cnst[2 * NZ + 3] > 0.5;
  DERIV_WORK(&sz_arg, &sz_res, &sz_iw, &sz_w);
  OBJ_WORK(&a2, &r2, &iw2, &w2);
  if (a2 > sz_arg) sz_arg = a2;
  if (r2 > sz_res) sz_res = r2;
  if (iw2 > sz_iw) sz_iw = iw2;
  if (w2 > sz_w) sz_w = w2;
  if (STATE) {
    ((ocr_work_t) state_work_fn)(&a2, &r2, &iw2, &w2);
    if (a2 > sz_arg) sz_arg = a2;
    if (r2 > sz_res) sz_res = r2;
    if (iw2 > sz_iw) sz_iw = iw2;
    if (w2 > sz_w) sz_w = w2;
  }
  const casadi_real **arg = malloc(sizeof(*arg) * (sz_arg + 3));
  casadi_real **res = malloc(sizeof(*res) * (sz_res + 3));
  casadi_int *iw = malloc(sizeof(*iw) * (sz_iw + 1));
  casadi_real *w = malloc(sizeof(*w) * (sz_w + 1));
  if (!arg || !res || !iw || !w) {
    free(arg); free(res); free(iw); free(w);
    return 1;
  }
  for (i = 0; i < n; ++i) {
    casadi_real *z = z_io + i * NZ;
    const casadi_real *pi = p + i * NP, *xi = x0 + i * 2 * NQ;
    int converged = 0, failed = 0;
    casadi_int evals = 1;
    ocr_clip_box(lo, hi, z);
    arg[0] = z; arg[1] = pi; res[0] = &jv; res[1] = g; res[2] = h;
    if (DERIV(arg, res, iw, w, 0) || !isfinite(jv) || !ocr_all_finite(g, NZ)
        || !ocr_all_finite(h, NZ * NZ)) failed = 1;
    for (it = 0; it < iterations && !failed; ++it) {
      const casadi_real gmax = ocr_projected(lo, hi, z, g, gp);
      if (gmax <= gtol * fmax(1.0, fabs(jv))) {
        converged = 1;
        break;
      }
      /* held variables drop out of the Newton system (a unit diagonal) */
      for (k = 0; k < NZ; ++k) fixed[k] = gp[k] == 0.0 && g[k] != 0.0;
      int r, c;
      for (r = 0; r < NZ; ++r)
        for (c = 0; c < NZ; ++c)
          hs[r * NZ + c] = (fixed[r] || fixed[c]) ? (r == c ? 1.0 : 0.0)
                           : 0.5 * (h[r * NZ + c] + h[c * NZ + r]);
      ocr_jacobi_eigh(NZ, hs, eig, vec);
      casadi_real scale = 0.0;
      for (k = 0; k < NZ; ++k) if (fabs(eig[k]) > scale) scale = fabs(eig[k]);
      scale = fmax(scale, 1e-12);
      for (c = 0; c < NZ; ++c) {
        casadi_real sum = 0.0;
        for (r = 0; r < NZ; ++r) sum += vec[r * NZ + c] * gp[r];
        proj[c] = sum;
      }
      casadi_real mu = 0.0;
      int accepted = 0;
      for (b = 0; b < max_backtracks; ++b) {
        casadi_real slope = 0.0, big = 0.0;
        for (r = 0; r < NZ; ++r) {
          casadi_real sum = 0.0;
          for (c = 0; c < NZ; ++c)
            sum += vec[r * NZ + c] * (proj[c] / (fmax(fabs(eig[c]), 1e-10 * scale) + mu));
          d[r] = fixed[r] ? 0.0 : -sum;
          casadi_real t = z[r] + d[r];
          trial[r] = t < lo[r] ? lo[r] : (t > hi[r] ? hi[r] : t);
          casadi_real step = trial[r] - z[r];
          slope += g[r] * step;
          if (fabs(step) > big) big = fabs(step);
        }
        arg[0] = trial; arg[1] = pi; res[0] = &jt;
        if (OBJ(arg, res, iw, w, 0)) jt = NAN;
        int tiny = big < 1e-14;
        if (isfinite(jt) && jt <= jv + 1e-4 * fmin(slope, 0.0) && (jt < jv || tiny)) {
          accepted = 1;
          break;
        }
        mu = fmax(4.0 * mu, 1e-4 * scale);
      }
      if (!accepted) {
        failed = 1;
        break;
      }
      casadi_real change = 0.0;
      if (use_state) {
        ocr_state(STATE, xi, trial, dt, x_new, arg, res, iw, w);
        ocr_state(STATE, xi, z, dt, x_old, arg, res, iw, w);
        for (k = 0; k < 2 * NQ; ++k) change = fmax(change, fabs(x_new[k] - x_old[k]));
      } else {
        for (k = 0; k < NZ; ++k) change = fmax(change, fabs(trial[k] - z[k]));
      }
      memcpy(z, trial, sizeof(trial));
      /* only an undamped Newton step is near quadratic convergence */
      if (change < state_tol && mu == 0.0) {
        converged = 1;
        break;
      }
      if (it + 1 < iterations) {
        arg[0] = z; arg[1] = pi; res[0] = &jv; res[1] = g; res[2] = h;
        ++evals;
        if (DERIV(arg, res, iw, w, 0) || !isfinite(jv) || !ocr_all_finite(g, NZ)
            || !ocr_all_finite(h, NZ * NZ)) failed = 1;
      }
    }
    info[2 * i] = converged && !failed;
    info[2 * i + 1] = (casadi_real) evals;
  }
  free(arg); free(res); free(iw); free(w);
  return 0;
}
"""


class NewtonDriver:
    """
    The Newton iterations of ``BatchedNewton.solve`` in C, one call a batch.

    The loop is compiled once per joint count (it does not depend on the arm's numbers) with
    the flags of :func:`~ocr_nodes.core.codegen.compile_fast`, cached on disk, and calls the
    problem's own compiled functions (``CubicOCP.derivatives_library``,
    ``objective_library``): no second compilation of the 44,000-instruction Hessian per arm
    (13 s). Called through ctypes (which releases the GIL; the call allocates its own work
    arrays).

    Parameters
    ----------
    ocp : CubicOCP
        The problem: ``derivatives_graph`` (z, p) -> (J, g, H) and ``objective_graph``
        (z, p) -> J compiled in ``derivatives_library`` / ``objective_library``; ``nz``,
        ``nq``, ``n_params``.

    """

    def __init__(self, ocp):
        self.nz, self.nq, self.n_params = int(ocp.nz), int(ocp.nq), int(ocp.n_params)
        self.compiled = False
        self._fun = None
        graphs = (ocp.derivatives_graph, ocp.objective_graph)
        if not all(graphs[0].nnz_out(i) == graphs[0].numel_out(i) for i in range(3)):
            return
        # the problem's own compiled derivatives and objective (cubic.CubicOCP), by pointer:
        # the driver's C does not depend on the arm and compiles once, in about a second;
        # and the planned state of another family of plans (CubicOCP.state_library)
        state = getattr(ocp, 'state_library', None)
        if state is not None:
            graphs += (ocp.state_graph,)
        loaded = function_pointers((getattr(ocp, 'derivatives_library', None),
                                    getattr(ocp, 'objective_library', None))
                                   + ((state,) if state is not None else ()),
                                   [graph.name() for graph in graphs])
        if loaded is None:
            return
        self._problem_libs, pointers = loaded
        if state is None:
            pointers += [ctypes.c_void_p(None), ctypes.c_void_p(None)]
        lib = load_driver('ocr_newton_driver_%d_%d' % (self.nq, self.n_params), _DRIVER_C,
                          {'NZ': self.nz, 'NQ': self.nq, 'NP': self.n_params})
        if lib is not None:
            fun = lib.ocr_newton_solve
            # arrays by address (a ctypes pointer object costs ~5 us to make)
            fun.argtypes = [ctypes.c_longlong] * 3 + [ctypes.c_void_p] * 11
            fun.restype = ctypes.c_int
            self._lib, self._fun, self._pointers = lib, fun, pointers
            self.compiled = True

    def __call__(self, z0, p, x0, const, iterations, max_backtracks):
        """
        Run the iterations on every problem.

        Parameters
        ----------
        z0 : numpy.ndarray, shape (N, nz)
            Starts (clipped to the box here).
        p : numpy.ndarray, shape (N, n_params)
            Parameter rows.
        x0 : numpy.ndarray, shape (N, 2 nq)
            Start states (for the state test; any finite values without it).
        const : numpy.ndarray
            Lower and upper bounds of z, dt, state_tol, gtol, and 1.0 for the state test
            (0.0: the test on the step in z).
        iterations, max_backtracks : int
            As ``BatchedNewton.solve``.

        Returns
        -------
        (numpy.ndarray, numpy.ndarray, int)
            z (N, nz), converged (N,) bool (before the path check) and the number of
            derivative evaluations.

        """
        n = z0.shape[0]
        z = np.array(z0, dtype=float, order='C', copy=True)
        p = np.ascontiguousarray(p, dtype=float)
        x0 = np.ascontiguousarray(x0, dtype=float)
        const = np.ascontiguousarray(const, dtype=float)
        info = np.empty((n, 2))
        if n and self._fun(n, int(iterations), int(max_backtracks), p.ctypes.data,
                           x0.ctypes.data, const.ctypes.data, z.ctypes.data, info.ctypes.data,
                           *self._pointers):
            raise MemoryError('the Newton driver could not allocate its work arrays')
        return z, info[:, 0] > 0.5, int(info[:, 1].sum())
