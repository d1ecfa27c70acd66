/*
 * bg_linalg.h -- small dense linear algebra for generated models and the FMU.
 * LU with partial pivoting; no external library.  Header-only (static inline)
 * so that both the C simulation backend and the FMU binary compile it in.
 */
#ifndef BG_LINALG_H
#define BG_LINALG_H
#include <math.h>

/* Solve A x = b in place: A is n*n row-major (destroyed), b becomes x.
 * piv needs n ints.  Returns 0, or 1 if A is singular (pivot tiny relative
 * to the largest entry of its column). */
static inline int bg_lu_solve(int n, double *A, double *b, int *piv)
{
    double scale = 0.0;
    for (int i = 0; i < n * n; ++i) {
        double a = fabs(A[i]);
        if (!(a == a)) return 2; /* NaN */
        if (a > scale) scale = a;
    }
    if (scale == 0.0) return n > 0;
    for (int k = 0; k < n; ++k) {
        int p = k;
        double big = fabs(A[k * n + k]);
        for (int i = k + 1; i < n; ++i) {
            double v = fabs(A[i * n + k]);
            if (v > big) { big = v; p = i; }
        }
        if (big <= 1e-14 * scale) return 1;
        piv[k] = p;
        if (p != k) {
            for (int j = 0; j < n; ++j) {
                double t = A[k * n + j]; A[k * n + j] = A[p * n + j]; A[p * n + j] = t;
            }
            double t = b[k]; b[k] = b[p]; b[p] = t;
        }
        double inv = 1.0 / A[k * n + k];
        for (int i = k + 1; i < n; ++i) {
            double l = A[i * n + k] * inv;
            if (l != 0.0) {
                A[i * n + k] = l;
                for (int j = k + 1; j < n; ++j) A[i * n + j] -= l * A[k * n + j];
                b[i] -= l * b[k];
            } else {
                A[i * n + k] = 0.0;
            }
        }
    }
    for (int i = n - 1; i >= 0; --i) {
        double s = b[i];
        for (int j = i + 1; j < n; ++j) s -= A[i * n + j] * b[j];
        b[i] = s / A[i * n + i];
    }
    return 0;
}

/* The dense fallback of a static sparse LU (bondgraph/codegen/blocksolve.py):
 * A (n*n, row-major) is zeroed and given the m entries val[k] at positions
 * pos[k] (row * n + column) and 1.0 at the nu positions unit[k]; then
 * bg_lu_solve(n, A, b, piv).  pos or unit may be 0 when m or nu is. */
static inline int bg_scatter_lu_solve(int n, int m, const int *pos, const double *val, int nu,
                                      const int *unit, double *A, double *b, int *piv)
{
    for (int i = 0; i < n * n; ++i) A[i] = 0.0;
    for (int k = 0; k < m; ++k) A[pos[k]] = val[k];
    for (int k = 0; k < nu; ++k) A[unit[k]] = 1.0;
    return bg_lu_solve(n, A, b, piv);
}

/* A diagonal block of the structured solve (bondgraph/codegen/blocksolve.py,
 * block_elimination): C := D^-1 C in place by LU with partial pivoting, D m*m
 * and C m*nc row-major (D destroyed).  Returns the ratio of D's largest entry to
 * its smallest pivot (at least 1; the generated code checks it against its
 * largest allowed multiplier), or HUGE_VAL when a pivot is at most 1e-14 of D's
 * largest entry or an entry is not finite (the code then takes its dense
 * fallback). */
static inline double bg_block_solve(int m, int nc, double *D, double *C)
{
    double scale = 0.0;
    for (int i = 0; i < m * m; ++i) {
        double a = fabs(D[i]);
        if (!(a <= HUGE_VAL)) return HUGE_VAL; /* NaN */
        if (a > scale) scale = a;
    }
    for (int i = 0; i < m * nc; ++i)
        if (!(fabs(C[i]) < HUGE_VAL)) return HUGE_VAL;
    if (!(scale > 0.0) || scale == HUGE_VAL) return HUGE_VAL;
    double least = HUGE_VAL;
    for (int k = 0; k < m; ++k) {
        int p = k;
        double big = fabs(D[k * m + k]);
        for (int i = k + 1; i < m; ++i) {
            double v = fabs(D[i * m + k]);
            if (v > big) { big = v; p = i; }
        }
        if (!(big > 1e-14 * scale)) return HUGE_VAL;
        if (big < least) least = big;
        if (p != k) {
            for (int j = k; j < m; ++j) {
                double t = D[k * m + j]; D[k * m + j] = D[p * m + j]; D[p * m + j] = t;
            }
            for (int j = 0; j < nc; ++j) {
                double t = C[k * nc + j]; C[k * nc + j] = C[p * nc + j]; C[p * nc + j] = t;
            }
        }
        double inv = 1.0 / D[k * m + k];
        for (int i = k + 1; i < m; ++i) {
            double l = D[i * m + k] * inv;
            if (l != 0.0) {
                for (int j = k + 1; j < m; ++j) D[i * m + j] -= l * D[k * m + j];
                for (int j = 0; j < nc; ++j) C[i * nc + j] -= l * C[k * nc + j];
            }
        }
    }
    for (int i = m - 1; i >= 0; --i) {
        double inv = 1.0 / D[i * m + i];
        for (int j = 0; j < nc; ++j) {
            double s = C[i * nc + j];
            for (int k = i + 1; k < m; ++k) s -= D[i * m + k] * C[k * nc + j];
            C[i * nc + j] = s * inv;
        }
    }
    return scale / least;
}

/* ------------------------------------------------------------------
 * Robust Newton for the nonlinear algebraic loops of generated models.
 *
 * Reverse communication: the generated code evaluates the residuals r at
 * the point s->T and calls bg_nl_residual(); when that asks for it
 * (BG_NL_JAC), it also fills the Newton matrix J = dr/dT at that point and
 * calls bg_nl_jacobian().  Both return what to do next:
 *   BG_NL_EVAL  evaluate r at the new s->T,
 *   BG_NL_JAC   fill J at s->T (the point just evaluated was accepted),
 *   BG_NL_DONE  s->T is the solution (evaluate the loop once more there),
 *   BG_NL_SINGULAR / BG_NL_NOCONV / BG_NL_NAN  give up.
 *
 * The method: Newton steps with backtracking on phi = |r|^2 (Armijo); where
 * J is singular, a Levenberg-Marquardt step (J'J + mu I) d = J'r; where even
 * the gradient J'r vanishes with r != 0 (a law whose slope is zero at the
 * start, e = k f|f| at f = 0), the start is perturbed by a growing relative
 * amount, alternately up and down.  Nothing ever divides by a zero slope.
 * The start is the last solution (warm start, kept in the caller's work
 * memory), so in a simulation one or two steps usually suffice.
 * ------------------------------------------------------------------ */
#define BG_NL_EVAL 0
#define BG_NL_JAC 1
#define BG_NL_DONE 2
#define BG_NL_SINGULAR (-1)
#define BG_NL_NOCONV (-2)
#define BG_NL_NAN (-3)
#define BG_NL_MAXIT 200
#define BG_NL_MAXPERTURB 12
#define BG_NL_TOL 1e-12

typedef struct {
    int n, it, have, perturbs, lm;  /* lm: the current step is Levenberg-Marquardt's */
    double phi, lam;
    double *T;   /* n: where to evaluate next */
    double *Tp;  /* n: the last accepted point */
    double *d;   /* n: the current step (T = Tp - lam d) */
    double *g;   /* n: scratch */
    double *A;   /* n*n: scratch */
    int *piv;    /* n */
} bg_nl;

/* mem: 4n + n*n doubles; warm: n doubles (the previous solution, or zeros). */
static inline void bg_nl_init(bg_nl *s, int n, double *mem, int *piv, const double *warm)
{
    s->n = n; s->it = 0; s->have = 0; s->perturbs = 0; s->lm = 0; s->phi = 0.0; s->lam = 1.0;
    s->T = mem; s->Tp = mem + n; s->d = mem + 2 * n; s->g = mem + 3 * n; s->A = mem + 4 * n;
    s->piv = piv;
    int ok = 1;
    for (int i = 0; i < n; ++i) if (!isfinite(warm[i])) ok = 0;
    for (int i = 0; i < n; ++i) s->T[i] = ok ? warm[i] : 0.0;
}

static inline double bg_nl_norm(int n, const double *v)
{
    double m = 0.0;
    for (int i = 0; i < n; ++i) { double a = fabs(v[i]); if (a > m || a != a) m = a; }
    return m;
}

/* Restart from the last accepted point (or the current one) moved by a relative amount. */
static inline int bg_nl_perturb(bg_nl *s)
{
    if (s->perturbs >= BG_NL_MAXPERTURB) return BG_NL_SINGULAR;
    const int k = s->perturbs++;
    const double h = 1e-3 * pow(10.0, (double)(k / 2)) * ((k & 1) ? -1.0 : 1.0);
    const double *base = s->have ? s->Tp : s->T;
    for (int i = 0; i < s->n; ++i) s->T[i] = base[i] + h * (1.0 + fabs(base[i]));
    s->have = 0;
    s->lam = 1.0;
    return BG_NL_EVAL;
}

static inline int bg_nl_residual(bg_nl *s, const double *r)
{
    const int n = s->n;
    if (++s->it > BG_NL_MAXIT) return BG_NL_NOCONV;
    double phi = 0.0;
    for (int i = 0; i < n; ++i) phi += r[i] * r[i];
    if (!isfinite(phi)) phi = INFINITY;
    if (s->have && !(phi <= (1.0 - 2e-4 * s->lam) * s->phi)) {
        /* reject the trial point: backtrack along d */
        const double tmax = bg_nl_norm(n, s->Tp);
        if (s->lam * bg_nl_norm(n, s->d) <= BG_NL_TOL * (1.0 + tmax)) {
            /* no better point this close along a Newton step: converged (to round-off);
             * along a Levenberg-Marquardt step: a minimum of |r| that is no root */
            if (s->lm) return bg_nl_perturb(s);
            for (int i = 0; i < n; ++i) s->T[i] = s->Tp[i];
            return BG_NL_DONE;
        }
        s->lam *= isfinite(phi) ? 0.5 : 0.1;
        if (s->lam < 1e-10) return bg_nl_perturb(s);
        for (int i = 0; i < n; ++i) s->T[i] = s->Tp[i] - s->lam * s->d[i];
        return BG_NL_EVAL;
    }
    if (!isfinite(phi)) return s->perturbs ? bg_nl_perturb(s) : BG_NL_NAN;
    for (int i = 0; i < n; ++i) s->Tp[i] = s->T[i];
    s->phi = phi;
    s->have = 1;
    if (phi == 0.0) return BG_NL_DONE;
    return BG_NL_JAC;
}

/* J: n*n row-major Newton matrix at s->Tp (kept intact); r: the residuals there. */
static inline int bg_nl_jacobian(bg_nl *s, const double *J, const double *r)
{
    const int n = s->n;
    double *A = s->A, *d = s->d;
    for (int i = 0; i < n * n; ++i) A[i] = J[i];
    for (int i = 0; i < n; ++i) d[i] = r[i];
    int rc = bg_lu_solve(n, A, d, s->piv);
    if (rc == 2) return BG_NL_NAN;
    if (rc == 0 && !isfinite(bg_nl_norm(n, d))) rc = 1;
    if (rc) {
        /* Levenberg-Marquardt: (J'J + mu I) d = J'r */
        double dmax = 0.0, gmax = 0.0;
        for (int i = 0; i < n; ++i) {
            double gi = 0.0;
            for (int k = 0; k < n; ++k) gi += J[k * n + i] * r[k];
            s->g[i] = gi;
            if (fabs(gi) > gmax) gmax = fabs(gi);
            for (int j = 0; j < n; ++j) {
                double a = 0.0;
                for (int k = 0; k < n; ++k) a += J[k * n + i] * J[k * n + j];
                A[i * n + j] = a;
            }
            if (A[i * n + i] > dmax) dmax = A[i * n + i];
        }
        if (!(gmax > 0.0) || !(dmax > 0.0)) return bg_nl_perturb(s);  /* zero slope: move the start */
        for (int i = 0; i < n; ++i) { A[i * n + i] += 1e-6 * dmax; d[i] = s->g[i]; }
        if (bg_lu_solve(n, A, d, s->piv) || !isfinite(bg_nl_norm(n, d))) return bg_nl_perturb(s);
    }
    const double tmax = bg_nl_norm(n, s->Tp);
    if (bg_nl_norm(n, d) <= BG_NL_TOL * (1.0 + tmax)) {
        /* a full Newton step this small: converged.  A Levenberg-Marquardt step
         * this small with r != 0 is a minimum of |r| that is no root: restart. */
        if (rc) return bg_nl_perturb(s);
        for (int i = 0; i < n; ++i) s->T[i] = s->Tp[i] - d[i];
        return BG_NL_DONE;
    }
    for (int i = 0; i < n; ++i) s->T[i] = s->Tp[i] - d[i];
    s->lam = 1.0;
    s->lm = rc != 0;
    return BG_NL_EVAL;
}

#endif
