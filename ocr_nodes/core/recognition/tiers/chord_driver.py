"""
The chord iteration of :meth:`~ocr_nodes.core.recognition.tiers.chord.ChordNewton.solve` in C.

:class:`ChordStep` writes one iteration after the gradient (BFGS update of the Newton
matrix H~, projected step, planned state at ``dt`` of eq. (4.4), the error estimates and the
descent test) as a CasADi function; :class:`ChordDriver` generates C for the problem's
gradient and runs the same step as hand-written C (``_STEP_C``, checked against the CasADi
function), with a small loop that runs every iteration of every problem of a batch, and the
path check of the accepted plans, in one call. The gradient, the step and the path check
are evaluated for several problems at once, one per SIMD lane
(:func:`~ocr_nodes.core.codegen.lane_source`).
"""
from concurrent.futures import ThreadPoolExecutor
import ctypes

import casadi as ca
import numpy as np
from ocr_nodes.core.codegen import compile_fast_source, lane_builds, lane_source
from ocr_nodes.core.model.lagrangian import cholesky_solve
from ocr_nodes.core.ocp.cubic import state_at_sx


def _chord_step_layout(nz, nq):
    """Rows of the packed input and output columns of the fused chord step."""
    n_x = 2 * nq
    inputs = (('z', nz), ('h', nz * nz), ('g', nz), ('j', 1), ('g_bad', 1), ('j_nan', 1),
              ('z_prev', nz), ('g_prev', nz), ('n_prev', 1), ('x_cur', n_x), ('x0', n_x),
              ('cap', 1))
    outputs = inputs + (('keep', 1), ('done', 1), ('descent', 1), ('est', 1))

    def offsets(rows):
        out, start = {}, 0
        for name, size in rows:
            out[name] = slice(start, start + size)
            start += size
        return out, start
    return offsets(inputs), offsets(outputs)


class ChordStep:
    """
    One iteration of ``ChordNewton.solve`` after the gradient, as a CasADi function.

    Per problem, with the gradient g_j and J_j at z_j already evaluated: the BFGS update of
    H~ with the secant pair (z_j - z_j-1, g_j - g_j-1) where its curvature is positive, the
    projected chord step d_j = -H~^-1 P g_j clipped to the box of z, the planned state at
    ``dt`` of z_j + d_j (eq. (4.4), the cubic of sec. 2.1.1), the contraction rate
    rho = |d_j| / |d_j-1|, the error estimates rho / (1 - rho) |d_j| and
    rho / (1 - rho) |x(z_j + d_j) - x(z_j)|, the projected-gradient estimate rho |P g_j|
    relative to max(1, |J|) (eq. (4.3)) and the descent test J_j <= J_max. The arithmetic is
    that of the numpy iteration; ``function`` maps the packed column of ``inp`` and the
    constants to the packed column of ``out`` (the next iteration's column, then the
    flags) and depends on the number of joints only. :class:`ChordDriver` generates C for it.

    Parameters
    ----------
    nq : int
        Number of joints (nz = 2 nq + 1).
    state_at : callable, optional
        ``state_at(x0, z, dt)``: the planned state at dt in SX (``CubicOCP.state_at_sx``);
        default the joints' cubic of sec. 2.1.1 (:func:`~ocr_nodes.core.ocp.cubic.state_at_sx`,
        the arithmetic of the hand-written ``_STEP_C``).
    name : str
        Suffix of the function's name (the family of plans when ``state_at`` is another's).

    """

    def __init__(self, nq, state_at=None, name=''):
        self.nq = int(nq)
        self.nz = 2 * self.nq + 1
        nz, nq = self.nz, self.nq
        (self.inp, self.n_in), (self.out, self.n_out) = _chord_step_layout(nz, nq)
        col = ca.SX.sym('col', self.n_in)
        # constants: box, dt, first iteration flag, rho_max, ztol, state_tol, kkt_tol,
        # max_first_step, descent_tol
        const = ca.SX.sym('const', 2 * nz + 8)
        lo, hi = const[:nz], const[nz:2 * nz]
        dt, first, rho_max, ztol, state_tol, kkt_tol, max_first, descent_tol = (
            const[2 * nz + k] for k in range(8))
        v = {name: col[sl] for name, sl in self.inp.items()}
        # h is packed row-major (numpy), CasADi reshapes column-major
        z, g, jv, h = v['z'], v['g'], v['j'][0], ca.reshape(v['h'], nz, nz).T
        good = 1 - v['g_bad'][0]   # the caller zeroes a non-finite gradient
        # BFGS update (eq. of ChordNewton.solve), skipped on the first iteration
        s_vec = z - v['z_prev']
        y_vec = g - v['g_prev']
        sy = ca.dot(s_vec, y_vec)
        hs = ca.mtimes(h, s_vec)
        shs = ca.dot(s_vec, hs)
        upd = ca.logic_and(ca.logic_and(ca.logic_and(1 - first, good),
                                        sy > 1e-10 * ca.norm_2(s_vec) * ca.norm_2(y_vec)),
                           shs > 0.0)
        h_new = ca.if_else(upd, h + (ca.mtimes(y_vec, y_vec.T) / sy
                                     - ca.mtimes(hs, hs.T) / shs), h)
        # projected step (ChordNewton._step)
        tol = 1e-12 * ca.fmax(1.0, ca.fabs(z))
        fixed = ca.logic_or(ca.logic_and(z <= lo + tol, g > 0.0),
                            ca.logic_and(z >= hi - tol, g < 0.0))
        free = 1 - fixed
        a = h_new * ca.mtimes(free, free.T) + ca.diag(1 - free)
        gp = g * free
        d = -cholesky_solve(a, gp)
        trial = ca.fmin(ca.fmax(z + d, lo), hi)
        d = trial - z
        norm = ca.mmax(ca.fabs(d))
        keep = ca.if_else(first, norm <= max_first, 1)
        rho = ca.if_else(v['n_prev'][0] > 0.0, norm / v['n_prev'][0],
                         ca.if_else(norm > 0.0, ca.inf, 0.0))
        factor = ca.if_else(rho < 1.0, rho / ca.fmax(1.0 - rho, 1e-12), ca.inf)
        x_new = (state_at_sx(v['x0'], trial, dt, nq) if state_at is None
                 else state_at(v['x0'], trial, dt))
        change = ca.mmax(ca.fabs(x_new - v['x_cur']))
        est = factor * change
        kkt = rho * ca.mmax(ca.fabs(gp))
        done = ca.logic_and(ca.logic_and(ca.logic_and(rho <= rho_max, factor * norm <= ztol),
                                         est <= state_tol),
                            kkt <= kkt_tol * ca.fmax(1.0, ca.fabs(jv)))
        done = ca.logic_and(ca.logic_and(1 - first, done), 1 - v['j_nan'][0])
        cap = v['cap'][0]
        descent = jv <= cap + descent_tol * ca.fmax(1.0, ca.fabs(cap))
        # the next iteration's column (same layout), then the flags
        out = ca.vertcat(trial, ca.vec(h_new.T), g, v['j'], v['g_bad'], v['j_nan'], z, g,
                         norm, x_new, v['x0'], v['cap'], ca.logic_and(keep, good), done,
                         descent, est)
        self.function = ca.Function('ocr_chord_step_%d%s' % (nq, name), [col, const], [out])


#: ``ChordStep.function`` written by hand for OCR_LANES problems at once (the vector types of
#: :func:`~ocr_nodes.core.codegen.lane_source`; compiled with the lane gradient): the same
#: packed columns and the same arithmetic in the same order per lane, the branches as
#: selections, fmax / fmin with CasADi's NaN rule (the other argument). The generated code of
#: the symbolic step spends about twice the time of a gradient on its ~2200 scalar
#: instructions, and one problem's step written in scalar C is bound by the latency of its
#: Cholesky factorisation and triangular solves (a chain of dependent divisions and square
#: roots); in lanes the chains of OCR_LANES problems run side by side.
_STEP_C = r"""
#ifdef OCR_LANES_GRAD
/* a mask as 1.0 / 0.0 */
static inline ocr_vd ocr_vb(ocr_vl m) { return ocr_vsel(m, (ocr_vd){0} + 1.0, (ocr_vd){0}); }
#define OCR_LOAD(v, off) for (l = 0; l < OCR_LANES; ++l) (v)[l] = col[l][off]
#define OCR_STORE(off, v) for (l = 0; l < OCR_LANES; ++l) out[l][off] = (v)[l]

static void ocr_chord_step_v(casadi_real *const *col, const casadi_real *cnst,
                             casadi_real *const *out) {
  const casadi_real *lo = cnst, *hi = cnst + NZ;
  const casadi_real dt = cnst[2 * NZ], first = cnst[2 * NZ + 1], rho_max = cnst[2 * NZ + 2];
  const casadi_real ztol = cnst[2 * NZ + 3], state_tol = cnst[2 * NZ + 4];
  const casadi_real kkt_tol = cnst[2 * NZ + 5], max_first = cnst[2 * NZ + 6];
  const casadi_real descent_tol = cnst[2 * NZ + 7];
  const int is_first = first != 0.0;
  const ocr_vd zero = {0}, one = zero + 1.0;
  const ocr_vl none = {0};
  ocr_vd z[NZ], h[NZ * NZ], g[NZ], jv, gbad, jnan, nprev, cap, x0[2 * NQ], xc[2 * NQ];
  ocr_vd sv[NZ], yv[NZ], hsv[NZ], gp[NZ], low[NZ * NZ], yl[NZ], d[NZ], inv[NZ];
  ocr_vd hn[NZ * NZ], trial[NZ], x_new[2 * NQ];
  ocr_vd sy = zero, ss = zero, yy = zero, shs = zero;
  ocr_vl free_[NZ];
  int r, c, k, l;
  for (k = 0; k < NZ; ++k) {
    ocr_vd zp, gq;
    OCR_LOAD(z[k], Z + k); OCR_LOAD(g[k], G + k);
    OCR_LOAD(zp, Z_PREV + k); OCR_LOAD(gq, G_PREV + k);
    sv[k] = z[k] - zp;
    yv[k] = g[k] - gq;
    sy += sv[k] * yv[k];
    ss += sv[k] * sv[k];
    yy += yv[k] * yv[k];
  }
  for (k = 0; k < NZ * NZ; ++k) OCR_LOAD(h[k], H + k);
  OCR_LOAD(jv, J); OCR_LOAD(gbad, G_BAD); OCR_LOAD(jnan, J_NAN); OCR_LOAD(nprev, N_PREV);
  OCR_LOAD(cap, CAP);
  for (k = 0; k < 2 * NQ; ++k) { OCR_LOAD(x0[k], X0 + k); OCR_LOAD(xc[k], X_CUR + k); }
  const ocr_vl good = gbad == 0.0;
  /* BFGS update with the secant pair, not on the first step */
  for (r = 0; r < NZ; ++r) {
    ocr_vd acc = zero;
    for (c = 0; c < NZ; ++c) acc += h[r * NZ + c] * sv[c];
    hsv[r] = acc;
  }
  for (k = 0; k < NZ; ++k) shs += sv[k] * hsv[k];
  const ocr_vl upd = (is_first ? none : ~none) & good
                     & (sy > 1e-10 * ocr_vsqrt(ss) * ocr_vsqrt(yy)) & (shs > 0.0);
  {
    const ocr_vd isy = one / sy, ishs = one / shs;
    for (r = 0; r < NZ; ++r) {
      const ocr_vd yr = yv[r] * isy, hr = hsv[r] * ishs;
      for (c = 0; c < NZ; ++c)
        hn[r * NZ + c] = ocr_vsel(upd, h[r * NZ + c] + (yr * yv[c] - hr * hsv[c]),
                                  h[r * NZ + c]);
    }
  }
  /* projected step: variables at a bound with an outward gradient are held */
  for (k = 0; k < NZ; ++k) {
    const ocr_vd tol = 1e-12 * ocr_vfmax(one, ocr_vfabs(z[k]));
    const ocr_vl fixed = ((z[k] <= lo[k] + tol) & (g[k] > 0.0))
                         | ((z[k] >= hi[k] - tol) & (g[k] < 0.0));
    free_[k] = ~fixed;
    gp[k] = ocr_vsel(fixed, zero, g[k]);
  }
  /* L L^T of the free block (unit diagonal on the held variables) */
  for (c = 0; c < NZ; ++c) {
    ocr_vd diag = ocr_vsel(free_[c], hn[c * NZ + c], one);
    for (k = 0; k < c; ++k) diag -= low[c * NZ + k] * low[c * NZ + k];
    low[c * NZ + c] = ocr_vsqrt(diag);
    inv[c] = one / low[c * NZ + c];
    for (r = c + 1; r < NZ; ++r) {
      ocr_vd off = ocr_vsel(free_[r] & free_[c], hn[r * NZ + c], zero);
      for (k = 0; k < c; ++k) off -= low[r * NZ + k] * low[c * NZ + k];
      low[r * NZ + c] = off * inv[c];
    }
  }
  for (r = 0; r < NZ; ++r) {
    ocr_vd acc = gp[r];
    for (k = 0; k < r; ++k) acc -= low[r * NZ + k] * yl[k];
    yl[r] = acc * inv[r];
  }
  for (r = NZ - 1; r >= 0; --r) {
    ocr_vd acc = yl[r];
    for (k = r + 1; k < NZ; ++k) acc -= low[k * NZ + r] * d[k];
    d[r] = acc * inv[r];
  }
  ocr_vd norm = zero, gmax = zero;
  for (k = 0; k < NZ; ++k) {
    trial[k] = ocr_vfmin(ocr_vfmax(z[k] - d[k], zero + lo[k]), zero + hi[k]);
    norm = ocr_vfmax(norm, ocr_vfabs(trial[k] - z[k]));
    gmax = ocr_vfmax(gmax, ocr_vfabs(gp[k]));
  }
  const ocr_vl keep = is_first ? (norm <= max_first) : ~none;
  const ocr_vd inf = zero + INFINITY;
  const ocr_vd rho = ocr_vsel(nprev > 0.0, norm / nprev, ocr_vsel(norm > 0.0, inf, zero));
  const ocr_vd factor = ocr_vsel(rho < 1.0, rho / ocr_vfmax(one - rho, zero + 1e-12), inf);
  /* planned state at dt of the new iterate (eq. (4.4)) */
  const ocr_vd tf = ocr_vexp(trial[NZ - 1]);
  const ocr_vd s = ocr_vfmin(ocr_vfmax(dt / tf, zero), one);
  ocr_vd change = zero;
  for (k = 0; k < NQ; ++k) {
    const ocr_vd v0 = x0[NQ + k] * tf, v1 = trial[NQ + k] * tf, dq = trial[k] - x0[k];
    const ocr_vd b2 = 3.0 * dq - 2.0 * v0 - v1, b3 = -2.0 * dq + v0 + v1;
    x_new[k] = x0[k] + s * (v0 + s * (b2 + s * b3));
    x_new[NQ + k] = (v0 + s * (2.0 * b2 + 3.0 * s * b3)) / tf;
  }
  for (k = 0; k < 2 * NQ; ++k) change = ocr_vfmax(change, ocr_vfabs(x_new[k] - xc[k]));
  const ocr_vd est = factor * change, kkt = rho * gmax;
  ocr_vl done = (rho <= rho_max) & (factor * norm <= ztol) & (est <= state_tol)
                & (kkt <= kkt_tol * ocr_vfmax(one, ocr_vfabs(jv)));
  done = (is_first ? none : ~none) & done & (jnan == 0.0);
  const ocr_vl descent = jv <= cap + descent_tol * ocr_vfmax(one, ocr_vfabs(cap));
  /* the next iteration's column (same layout), then the flags */
  for (k = 0; k < NZ; ++k) {
    OCR_STORE(Z + k, trial[k]);
    OCR_STORE(G + k, g[k]);
    OCR_STORE(Z_PREV + k, z[k]);
    OCR_STORE(G_PREV + k, g[k]);
  }
  for (k = 0; k < NZ * NZ; ++k) OCR_STORE(H + k, hn[k]);
  OCR_STORE(J, jv); OCR_STORE(G_BAD, gbad); OCR_STORE(J_NAN, jnan); OCR_STORE(N_PREV, norm);
  for (k = 0; k < 2 * NQ; ++k) { OCR_STORE(X_CUR + k, x_new[k]); OCR_STORE(X0 + k, x0[k]); }
  OCR_STORE(CAP, cap);
  OCR_STORE(KEEP, ocr_vb(keep & good)); OCR_STORE(DONE, ocr_vb(done));
  OCR_STORE(DESCENT, ocr_vb(descent)); OCR_STORE(EST, est);
}

/* the lane step alone, for its test against the symbolic step: n a multiple of
   OCR_LANES */
CASADI_SYMBOL_EXPORT void ocr_chord_step_lanes(casadi_int n, casadi_real *cols,
                                               const casadi_real *cnst, casadi_real *outs) {
  casadi_int i;
  int l;
  for (i = 0; i + OCR_LANES <= n; i += OCR_LANES) {
    casadi_real *cp[OCR_LANES], *op[OCR_LANES];
    for (l = 0; l < OCR_LANES; ++l) {
      cp[l] = cols + (i + l) * N_IN;
      op[l] = outs + (i + l) * N_OUT;
    }
    ocr_chord_step_v(cp, cnst, op);
  }
}
#endif
"""

_DRIVER_C = r"""
/* ChordNewton.solve over a batch (ChordDriver): every problem's iteration, in rounds. A
   round evaluates the gradient of every problem still iterating (OCR_LANES at a time when
   the lane gradient is there, else one by one), then runs each one's step and acceptance
   rules; the rules and their order per problem are those of ChordNewton.solve_numpy. */
#include <stdlib.h>
#include <string.h>

/* problems per gradient call: OCR_LANES with the lane gradient, else 1 */
CASADI_SYMBOL_EXPORT int ocr_chord_lanes(void) {
#ifdef OCR_LANES_GRAD
  return OCR_LANES;
#else
  return 1;
#endif
}

/* work arrays of one chunk of problems (ocr_chord_solve) */
typedef struct {
  const casadi_real **arg;
  casadi_real **res, *w, *cols, *outs, *jvs, *gs, *errs;
  casadi_int *iw, *active;
  int *flags;
} ocr_chord_work;

static void ocr_chord_chunk(casadi_int n, casadi_int steps, const casadi_real *p,
                            const casadi_real *z_in, const casadi_real *h_in,
                            const casadi_real *x0_in, const casadi_real *cap_in,
                            const casadi_real *cnst_in, casadi_real give_up,
                            casadi_int has_cap, casadi_real *z_out, casadi_real *h_out,
                            casadi_real *info, const casadi_real *path_cnst,
                            ocr_chord_work *wk) {
  casadi_int i, j, k, a, b, na;
  casadi_real cnst[N_CONST];
  const casadi_real **arg = wk->arg;
  casadi_real **res = wk->res, *w = wk->w, *cols = wk->cols, *outs = wk->outs;
  casadi_real *jvs = wk->jvs, *gs = wk->gs, *errs = wk->errs;
  casadi_int *iw = wk->iw, *active = wk->active;
  int *flags = wk->flags;
  memcpy(cnst, cnst_in, sizeof(cnst));
  for (i = 0; i < n; ++i) {
    /* this problem's packed column: z, H~, x0 and the cap; the rest zero */
    casadi_real *col = cols + i * N_IN;
    memset(col, 0, sizeof(casadi_real) * N_IN);
    memcpy(col + Z, z_in + i * NZ, sizeof(casadi_real) * NZ);
    memcpy(col + H, h_in + i * NZ * NZ, sizeof(casadi_real) * NZ * NZ);
    memcpy(col + X0, x0_in + i * 2 * NQ, sizeof(casadi_real) * 2 * NQ);
    if (has_cap) col[CAP] = cap_in[i];
    errs[i] = INFINITY;
    flags[4 * i] = 0; flags[4 * i + 1] = 1; flags[4 * i + 2] = 0; flags[4 * i + 3] = 0;
    active[i] = i;
  }
  na = n;
  for (j = 0; j < steps && na > 0; ++j) {
#ifdef OCR_LANES_GRAD
    /* J and g of the problems still iterating, OCR_LANES at a time (the last block padded
       with its last problem) */
    for (a = 0; a < na; a += OCR_LANES) {
      casadi_real zl[NZ * OCR_LANES], pl[NP * OCR_LANES], jl[OCR_LANES], gl[NZ * OCR_LANES];
      int l;
      for (l = 0; l < OCR_LANES; ++l) {
        const casadi_int q = active[a + l < na ? a + l : na - 1];
        const casadi_real *zq = cols + q * N_IN + Z, *pq = p + q * NP;
        for (k = 0; k < NZ; ++k) zl[k * OCR_LANES + l] = zq[k];
        for (k = 0; k < NP; ++k) pl[k * OCR_LANES + l] = pq[k];
      }
      OCR_LANES_GRAD(zl, pl, jl, gl);
      for (l = 0; l < OCR_LANES && a + l < na; ++l) {
        const casadi_int q = active[a + l];
        jvs[q] = jl[l];
        for (k = 0; k < NZ; ++k) gs[q * NZ + k] = gl[k * OCR_LANES + l];
      }
    }
#else
    for (a = 0; a < na; ++a) {
      const casadi_int q = active[a];
      arg[0] = cols + q * N_IN + Z; arg[1] = p + q * NP; res[0] = jvs + q;
      res[1] = gs + q * NZ;
      if (GRAD(arg, res, iw, w, 0)) {
        jvs[q] = NAN;
        for (k = 0; k < NZ; ++k) gs[q * NZ + k] = NAN;
      }
    }
#endif
    /* each one's column for its step */
    for (a = 0; a < na; ++a) {
      const casadi_int q = active[a];
      casadi_real *col = cols + q * N_IN;
      const casadi_real jv = jvs[q], *g = gs + q * NZ;
      casadi_real cap = col[CAP];
      int good = 1;
      for (k = 0; k < NZ; ++k) good = good && isfinite(g[k]);
      if (j == 0 && !has_cap) cap = isfinite(jv) ? jv : -INFINITY;
      for (k = 0; k < NZ; ++k) col[G + k] = good ? g[k] : 0.0;
      col[J] = jv; col[G_BAD] = !good; col[J_NAN] = isnan(jv); col[CAP] = cap;
    }
    cnst[FIRST] = j == 0 ? 1.0 : 0.0;
#if defined(OCR_LANES_GRAD) && defined(OCR_HAND_STEP)
    /* the steps, OCR_LANES at a time (the last block repeats its last problem) */
    for (a = 0; a < na; a += OCR_LANES) {
      casadi_real *cp[OCR_LANES], *op[OCR_LANES];
      int l;
      for (l = 0; l < OCR_LANES; ++l) {
        const casadi_int q = active[a + l < na ? a + l : na - 1];
        cp[l] = cols + q * N_IN;
        op[l] = outs + q * N_OUT;
      }
      ocr_chord_step_v(cp, cnst, op);
    }
#else
    /* the generated code of the symbolic step, one problem at a time */
    for (a = 0; a < na; ++a) {
      const casadi_int q = active[a];
      arg[0] = cols + q * N_IN; arg[1] = cnst; res[0] = outs + q * N_OUT;
      STEP(arg, res, iw, w, 0);
    }
#endif
    /* acceptance and stopping rules; the ones going on stay active */
    for (a = 0, b = 0; a < na; ++a) {
      const casadi_int q = active[a];
      casadi_real *col = cols + q * N_IN, *out = outs + q * N_OUT;
      const casadi_real jv = jvs[q], cap = col[CAP];
      int go, keep;
      /* one finiteness test of z and H~: a sum is non-finite iff an entry is */
      casadi_real sum = 0.0;
      for (k = 0; k < N_FIN; ++k) sum += out[k];
      keep = out[KEEP] > 0.5 && isfinite(sum);
      if (j > 0) {
        int done = keep && out[DONE] > 0.5;
        errs[q] = isfinite(out[EST]) ? out[EST] : INFINITY;
        if (done && out[DESCENT] > 0.5) flags[4 * q] = 1;
        go = keep && !done && !(jv > cap + give_up * fmax(1.0, fabs(cap)));
      } else {
        go = keep;
      }
      flags[4 * q + 1] = go;
      flags[4 * q + 2] = keep;
      ++flags[4 * q + 3];
      if (go) {
        memcpy(col, out, sizeof(casadi_real) * N_IN);
        active[b++] = q;
      }
    }
    na = b;
  }
  for (i = 0; i < n; ++i) {
    const casadi_real *col = cols + i * N_IN, *out = outs + i * N_OUT;
    const int go = flags[4 * i + 1], keep = flags[4 * i + 2];
    int ok = flags[4 * i];
    /* leaving: z_j+1 where the step was kept, else z_j; H~ as updated */
    const casadi_real *zs = (go || keep) ? (go ? col + Z : out + Z) : col + Z;
    const casadi_real *hs = go ? col + H : out + H;
    memcpy(z_out + i * NZ, zs, sizeof(casadi_real) * NZ);
#if defined(PATH) && !defined(OCR_LANES_PATH)
    /* an accepted plan must meet the interior path bounds (PathCheck) */
    if (ok) {
      casadi_real pcol[NZ + 2 * NQ], viol = 0.0;
      memcpy(pcol, zs, sizeof(casadi_real) * NZ);
      memcpy(pcol + NZ, col + X0, sizeof(casadi_real) * 2 * NQ);
      arg[0] = pcol; arg[1] = path_cnst; res[0] = &viol;
      PATH(arg, res, iw, w, 0);
      if (viol > 1e-5) ok = 0;
    }
#endif
    memcpy(h_out + i * NZ * NZ, hs, sizeof(casadi_real) * NZ * NZ);
    info[3 * i] = ok;
    info[3 * i + 1] = errs[i];
    info[3 * i + 2] = (casadi_real) flags[4 * i + 3];
  }
#if defined(PATH) && defined(OCR_LANES_PATH)
  /* the path check of the accepted plans, OCR_LANES at a time */
  for (i = 0, na = 0; i < n; ++i)
    if (info[3 * i] > 0.5) active[na++] = i;
  {
    casadi_real pc[N_PATH_CONST * OCR_LANES];
    int l;
    for (k = 0; k < N_PATH_CONST; ++k)
      for (l = 0; l < OCR_LANES; ++l) pc[k * OCR_LANES + l] = path_cnst[k];
    for (a = 0; a < na; a += OCR_LANES) {
      casadi_real pin[(NZ + 2 * NQ) * OCR_LANES], viol[OCR_LANES];
      for (l = 0; l < OCR_LANES; ++l) {
        const casadi_int q = active[a + l < na ? a + l : na - 1];
        for (k = 0; k < NZ; ++k) pin[k * OCR_LANES + l] = z_out[q * NZ + k];
        for (k = 0; k < 2 * NQ; ++k)
          pin[(NZ + k) * OCR_LANES + l] = cols[q * N_IN + X0 + k];
      }
      OCR_LANES_PATH(pin, pc, viol);
      for (l = 0; l < OCR_LANES && a + l < na; ++l)
        if (viol[l] > 1e-5) info[3 * active[a + l]] = 0.0;
    }
  }
#endif
}

/* problems per chunk: their columns and outputs (~3 kB a problem) stay in the L2 cache
   through the rounds */
#define OCR_CHUNK 128

CASADI_SYMBOL_EXPORT int ocr_chord_solve(casadi_int n, casadi_int steps,
                                         const casadi_real *p, const casadi_real *z_in,
                                         const casadi_real *h_in, const casadi_real *x0_in,
                                         const casadi_real *cap_in,
                                         const casadi_real *cnst_in, casadi_real give_up,
                                         casadi_int has_cap, casadi_real *z_out,
                                         casadi_real *h_out, casadi_real *info,
                                         const casadi_real *path_cnst) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w, a2, r2, iw2, w2, c;
  const casadi_int m = n < OCR_CHUNK ? n : OCR_CHUNK;
  ocr_chord_work wk;
  GRAD_WORK(&sz_arg, &sz_res, &sz_iw, &sz_w);
  STEP_WORK(&a2, &r2, &iw2, &w2);
  if (a2 > sz_arg) sz_arg = a2;
  if (r2 > sz_res) sz_res = r2;
  if (iw2 > sz_iw) sz_iw = iw2;
  if (w2 > sz_w) sz_w = w2;
#ifdef PATH
  PATH_WORK(&a2, &r2, &iw2, &w2);
  if (a2 > sz_arg) sz_arg = a2;
  if (r2 > sz_res) sz_res = r2;
  if (iw2 > sz_iw) sz_iw = iw2;
  if (w2 > sz_w) sz_w = w2;
#endif
  wk.arg = malloc(sizeof(*wk.arg) * (sz_arg + 2));
  wk.res = malloc(sizeof(*wk.res) * (sz_res + 2));
  wk.iw = malloc(sizeof(*wk.iw) * (sz_iw + 1));
  wk.w = malloc(sizeof(*wk.w) * (sz_w + 1));
  wk.cols = malloc(sizeof(casadi_real) * (m * N_IN + 1));
  wk.outs = malloc(sizeof(casadi_real) * (m * N_OUT + 1));
  wk.jvs = malloc(sizeof(casadi_real) * (m + 1));
  wk.gs = malloc(sizeof(casadi_real) * (m * NZ + 1));
  wk.errs = malloc(sizeof(casadi_real) * (m + 1));
  wk.active = malloc(sizeof(casadi_int) * (m + 1));
  wk.flags = malloc(sizeof(int) * (4 * m + 1));   /* ok, go, keep, gradients */
  const int failed = !wk.arg || !wk.res || !wk.iw || !wk.w || !wk.cols || !wk.outs
                     || !wk.jvs || !wk.gs || !wk.errs || !wk.active || !wk.flags;
  for (c = 0; c < n && !failed; c += m) {
    const casadi_int k = n - c < m ? n - c : m;
    ocr_chord_chunk(k, steps, p + c * NP, z_in + c * NZ, h_in + c * NZ * NZ,
                    x0_in + c * 2 * NQ, has_cap ? cap_in + c : cap_in, cnst_in, give_up,
                    has_cap, z_out + c * NZ, h_out + c * NZ * NZ, info + 3 * c, path_cnst,
                    &wk);
  }
  free(wk.arg); free(wk.res); free(wk.iw); free(wk.w); free(wk.cols); free(wk.outs);
  free(wk.jvs); free(wk.gs); free(wk.errs); free(wk.active); free(wk.flags);
  return failed;
}
"""


class ChordDriver:
    """
    The whole chord iteration of ``ChordNewton.solve`` in generated C, one call a batch.

    The C code of the problem's gradient (``BatchGradient.function``) and of the step
    (:attr:`ChordStep.function`) is generated into one file with a small hand-written loop
    that runs in rounds, over chunks of 128 problems: each round evaluates J and g at z_j
    of every problem still iterating, then runs each one's step and the acceptance and
    stopping rules of ``ChordNewton.solve_numpy`` (per problem the same sequence as there,
    at most ``steps`` gradients). The gradients of a round are evaluated ``lanes``
    problems at a time by the vector code of :func:`~ocr_nodes.core.codegen.lane_source`
    (8 with AVX-512: 0.19 us a gradient against 0.7 us one by one on the development
    host), with libmvec's sin and cos where glibc has them, and the steps as well
    (``_STEP_C``, the hand-written step in lanes); without vector support the driver
    runs the gradient and the generated code of the symbolic step one problem at a time.
    Compiled once per arm (the gradient depends on it) with the flags of
    :func:`compile_fast`, cached on disk, called through ctypes (which releases the GIL;
    the call allocates its own work arrays).

    Parameters
    ----------
    gradient : casadi.Function
        (z, p) -> (J, g) of one problem (SX).
    step : ChordStep
        The step function and its packed layout.
    n_params : int
        Length of a parameter row.
    hand_step : bool
        Run the step as the hand-written lane C of ``_STEP_C`` (the same arithmetic as
        :attr:`ChordStep.function`, checked against it by :meth:`step_lanes`) instead of
        the generated code of the symbolic step (which the driver also runs where the lanes
        do not build).
    path : PathCheck, optional
        The problem's path check (:func:`~ocr_nodes.core.ocp.path_bounds.path_check`): an
        accepted plan whose largest violation of the interior path bounds exceeds 1e-5 is
        rejected in the same call (else the caller checks).
    threads : int
        Threads a batch is split over (contiguous chunks, the same results as one call;
        the calls release the GIL). For one body per process on an idle machine: it
        lowers the step's wall time, not its CPU time, so several recognizers sharing the
        cores (one per body) keep 1.
    lanes : bool
        Evaluate the gradients in SIMD lanes where the compiler can (else one by one; the
        same iterates up to the rounding of libmvec's functions).

    Attributes
    ----------
    lanes : int
        Problems per gradient call of the compiled driver (1: one by one; 0: not compiled).
    build : str
        Which build loaded, for reports: '8 lanes, libmvec', '4 lanes', 'one problem at a
        time' or 'not compiled'.

    """

    #: fewest problems per thread worth a thread hand-off (~20 us)
    MIN_CHUNK = 64

    def __init__(self, gradient, step, n_params, hand_step=True, path=None, threads=1,
                 lanes=True):
        self.step = step
        self.threads = max(1, int(threads))
        self._pool = None
        self.has_path = path is not None
        self._path_const = (np.ascontiguousarray(path.const, dtype=float) if self.has_path
                            else np.zeros(1))
        self.nz = step.nz
        self.n_params = int(n_params)
        self.hand_step = bool(hand_step)
        inp, out = step.inp, step.out
        defines = {'GRAD': gradient.name(), 'STEP': step.function.name(),
                   'GRAD_WORK': gradient.name() + '_work',
                   'STEP_WORK': step.function.name() + '_work',
                   'N_IN': step.n_in, 'N_OUT': step.n_out, 'NZ': self.nz, 'NP': self.n_params,
                   'N_CONST': step.function.nnz_in(1), 'FIRST': 2 * self.nz + 1,
                   'N_FIN': self.nz + self.nz * self.nz,
                   'Z': inp['z'].start, 'H': inp['h'].start, 'G': inp['g'].start,
                   'J': inp['j'].start, 'G_BAD': inp['g_bad'].start,
                   'J_NAN': inp['j_nan'].start, 'CAP': inp['cap'].start,
                   'KEEP': out['keep'].start, 'DONE': out['done'].start,
                   'DESCENT': out['descent'].start, 'EST': out['est'].start,
                   'Z_PREV': inp['z_prev'].start, 'G_PREV': inp['g_prev'].start,
                   'N_PREV': inp['n_prev'].start, 'X_CUR': inp['x_cur'].start,
                   'X0': inp['x0'].start, 'NQ': step.nq}
        if self.hand_step:
            defines['OCR_HAND_STEP'] = 1
        gen = ca.CodeGenerator('ocr_chord.c', {'with_header': False})
        gen.add(gradient)
        gen.add(step.function)
        if self.has_path:
            gen.add(path.function)
            defines['PATH'] = path.function.name()
            defines['PATH_WORK'] = path.function.name() + '_work'
            defines['N_PATH_CONST'] = path.function.nnz_in(1)
        base = gen.dump() + ''.join('#define %s %s\n' % kv for kv in defines.items())
        # the lane gradient with libmvec, without it, then the one-by-one gradient: the
        # first that compiles and loads
        self._lib, self._fun, self.lanes, self.build = None, None, 0, 'not compiled'
        for prelude, libraries in self._builds(gradient, path, lanes):
            library = compile_fast_source('ocr_chord_' + gradient.name(),
                                          prelude + base + _STEP_C + _DRIVER_C,
                                          libraries=libraries)
            try:
                self._lib = ctypes.CDLL(library) if library is not None else None
            except OSError:
                self._lib = None
            if self._lib is not None:
                self.lanes = int(self._lib.ocr_chord_lanes())
                self.build = ('one problem at a time' if self.lanes == 1 else
                              '%d lanes%s' % (self.lanes, ', libmvec' * bool(libraries)))
                break
        self.compiled = self._lib is not None
        if self.compiled:
            fun = self._lib.ocr_chord_solve
            ptr = ctypes.POINTER(ctypes.c_double)
            addr = ctypes.c_void_p
            fun.argtypes = [ctypes.c_longlong, ctypes.c_longlong, addr, addr, addr, addr, addr,
                            addr, ctypes.c_double, ctypes.c_longlong, addr, addr, addr, addr]
            fun.restype = ctypes.c_int
            self._fun = fun
            self._step_lanes = None
            if self.lanes > 1:
                lanes_step = self._lib.ocr_chord_step_lanes
                lanes_step.argtypes = [ctypes.c_longlong, ptr, ptr, ptr]
                lanes_step.restype = None
                self._step_lanes = lanes_step

    @staticmethod
    def _builds(gradient, path, lanes):
        """Return the sources to try, best first: (prelude of the source, libraries)."""
        code = None
        if lanes:
            try:
                code = (lane_source(gradient, 'ocr_grad_lanes')
                        + '#define OCR_LANES_GRAD ocr_grad_lanes\n')
                if path is not None:
                    code += (lane_source(path.function, 'ocr_path_lanes')
                             + '#define OCR_LANES_PATH ocr_path_lanes\n')
            except (TypeError, ValueError):
                code = None
        return (lane_builds(code) if code is not None else []) + [('', ())]

    def step_lanes(self, cols, const):
        """
        Run the hand-written lane step of ``_STEP_C`` (its test's entry point).

        Parameters
        ----------
        cols : numpy.ndarray, shape (N, n_in)
            Packed input columns; N a multiple of ``lanes``.
        const : numpy.ndarray
            Constants of :class:`ChordStep`.

        Returns
        -------
        numpy.ndarray, shape (N, n_out)
            What ``ChordStep.function`` returns for each column, up to rounding.

        """
        if self._step_lanes is None or cols.shape[0] % self.lanes:
            raise ValueError('need the lane step and a multiple of %d columns' % self.lanes)
        cols = np.ascontiguousarray(cols, dtype=float)
        const = np.ascontiguousarray(const, dtype=float)
        outs = np.empty((cols.shape[0], self.step.n_out))
        ptr = ctypes.POINTER(ctypes.c_double)
        self._step_lanes(cols.shape[0], cols.ctypes.data_as(ptr), const.ctypes.data_as(ptr),
                         outs.ctypes.data_as(ptr))
        return outs

    def __call__(self, z0, hm, x0, cap, p, const, steps, give_up):
        """
        Run the iteration on every problem.

        Parameters
        ----------
        z0 : numpy.ndarray, shape (N, nz)
            Starts (in the box of z).
        hm : numpy.ndarray, shape (N, nz, nz) or (N, nz * nz)
            Newton matrices H~ (row-major).
        x0 : numpy.ndarray, shape (N, 2 nq)
            Start states.
        cap : numpy.ndarray, shape (N,), or None
            Largest accepted objective per problem (None: J at the start).
        p : numpy.ndarray, shape (N, n_params)
            Parameter rows.
        const : numpy.ndarray
            Constants of :class:`ChordStep` (box, dt, first-iteration flag, tolerances).
        steps : int
            Gradient evaluations at most.
        give_up : float
            ``ChordNewton.give_up``.

        Returns
        -------
        tuple
            z (N, nz), H~ (N, nz * nz), ok (N,) bool, error estimates (N,) and the
            number of gradient evaluations.

        """
        n = z0.shape[0]
        arrays = [np.ascontiguousarray(a, dtype=float).reshape(n, -1) for a in (z0, hm, x0, p)]
        has_cap = cap is not None
        caps = np.ascontiguousarray(cap, dtype=float) if has_cap else np.zeros(1)
        const = np.ascontiguousarray(const, dtype=float)
        z, h, info = np.empty((n, self.nz)), np.empty((n, self.nz * self.nz)), np.empty((n, 3))
        # row-major arrays passed by address (a ctypes pointer object costs ~5 us to make)
        rows = [(a.ctypes.data, a.strides[0]) for a in (*arrays, z, h, info)]
        cap_at = caps.ctypes.data
        fixed = (const.ctypes.data, float(give_up), int(has_cap))

        def run(a, b):
            a, b = int(a), int(b)
            zi, hi, xi, pi, zo, ho, io = (addr + a * stride for addr, stride in rows)
            ci = cap_at + (8 * a if has_cap else 0)
            return self._fun(b - a, int(steps), pi, zi, hi, xi, ci, *fixed, zo, ho, io,
                             self._path_const.ctypes.data)
        chunks = min(self.threads, n // self.MIN_CHUNK)
        if chunks > 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix='ocr_chord')
            bounds = np.linspace(0, n, chunks + 1).astype(int)
            futures = [self._pool.submit(run, a, b) for a, b in zip(bounds[1:-1], bounds[2:])]
            failed = run(bounds[0], bounds[1])
            results = [f.result() for f in futures]   # every chunk done before returning
            failed = any(results) or failed
        else:
            failed = bool(n) and run(0, n)
        if failed:
            raise MemoryError('the chord driver could not allocate its work arrays')
        return z, h, info[:, 0] > 0.5, info[:, 1], int(info[:, 2].sum())
