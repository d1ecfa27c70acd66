/*
 * bg_solvers.c -- Dormand-Prince 5(4), Dormand-Prince 8(5,3) and RODAS4 with
 * step-size control.
 * See bg_solvers.h for the interface.  Plain C99, only <math.h>.
 */
#include "bg_solvers.h"

#include <float.h>
#include <math.h>
#include <string.h>

#define BG_ODE_DEFAULT_MAX_STEPS 500000L
#define BG_ODE_MAX_SOFT_RETRIES 40

size_t bg_ode_work_doubles(int n)
{
    size_t m = (size_t)(n > 0 ? n : 1);
    return 16 * m + 2 * m * m + 8;
}

const char *bg_ode_strerror(int code)
{
    switch (code) {
    case BG_ODE_OK: return "ok";
    case BG_ODE_MODEL_ERROR: return "the model equations returned an error";
    case BG_ODE_STEP_TOO_SMALL: return "step size became too small";
    case BG_ODE_TOO_MANY_STEPS: return "too many internal steps";
    case BG_ODE_SINGULAR: return "the Rosenbrock iteration matrix is singular";
    case BG_ODE_NONFINITE: return "the state derivatives are not finite (NaN or Inf)";
    default: return "unknown integrator error";
    }
}

static int all_finite(int n, const double *v)
{
    for (int i = 0; i < n; ++i)
        if (!isfinite(v[i])) return 0;
    return 1;
}

/* RMS norm of err scaled by atol + rtol*max(|a|,|b|); NaN -> +inf. */
static double error_norm(const bg_ode *s, const double *err,
                         const double *a, const double *b)
{
    double sum = 0.0;
    for (int i = 0; i < s->n; ++i) {
        double sc = s->atol + s->rtol * fmax(fabs(a[i]), fabs(b[i]));
        double r = err[i] / sc;
        sum += r * r;
    }
    double e = sqrt(sum / (double)s->n);
    return isfinite(e) ? e : HUGE_VAL;
}

/* Record a callback failure; returns the integrator code to give back
 * (0 when the failure is soft and the step may be retried). */
static int classify(bg_ode *s, int rc, double t, int at_accepted_point)
{
    if (rc == 0) return BG_ODE_OK;
    s->t_fail = t;
    if (rc == BG_ODE_RHS_SOFT) {
        s->model_status = rc;
        return at_accepted_point ? BG_ODE_NONFINITE : BG_ODE_OK;
    }
    s->model_status = rc;
    return BG_ODE_MODEL_ERROR;
}

/* Initial step size (Hairer & Wanner, DOPRI5 HINIT). */
static double initial_step(bg_ode *s, bg_ode_rhs f, void *ctx, double t,
                           const double *x, const double *f0, double hmax,
                           int order, double *y1, double *f1)
{
    int n = s->n;
    double dnf = 0.0, dny = 0.0;
    for (int i = 0; i < n; ++i) {
        double sk = s->atol + s->rtol * fabs(x[i]);
        dnf += (f0[i] / sk) * (f0[i] / sk);
        dny += (x[i] / sk) * (x[i] / sk);
    }
    double h = (dnf <= 1e-10 || dny <= 1e-10) ? 1e-6 : sqrt(dny / dnf) * 0.01;
    h = fmin(h, hmax);
    for (int i = 0; i < n; ++i) y1[i] = x[i] + h * f0[i];
    s->n_rhs++;
    int rc = f(ctx, t + h, y1, f1);
    if (rc != 0 || !all_finite(n, f1)) return fmin(hmax, 1e-3 * h);
    double der2 = 0.0;
    for (int i = 0; i < n; ++i) {
        double sk = s->atol + s->rtol * fabs(x[i]);
        double d = (f1[i] - f0[i]) / sk;
        der2 += d * d;
    }
    der2 = sqrt(der2) / h;
    double der12 = fmax(der2, sqrt(dnf));
    double h1 = (der12 <= 1e-15) ? fmax(1e-6, h * 1e-3)
                                 : pow(0.01 / der12, 1.0 / (order + 1));
    return fmin(fmin(100.0 * h, h1), hmax);
}

static int step_too_small(double t, double h)
{
    return !(h > 0.0) || 0.1 * h <= fabs(t) * DBL_EPSILON || h < 1e-300;
}

/* ----------------------------------------------------------------------
 * Dormand-Prince 5(4)
 * ---------------------------------------------------------------------- */
static const double
    dp_c2 = 1.0 / 5.0, dp_c3 = 3.0 / 10.0, dp_c4 = 4.0 / 5.0, dp_c5 = 8.0 / 9.0,
    dp_a21 = 1.0 / 5.0,
    dp_a31 = 3.0 / 40.0, dp_a32 = 9.0 / 40.0,
    dp_a41 = 44.0 / 45.0, dp_a42 = -56.0 / 15.0, dp_a43 = 32.0 / 9.0,
    dp_a51 = 19372.0 / 6561.0, dp_a52 = -25360.0 / 2187.0,
    dp_a53 = 64448.0 / 6561.0, dp_a54 = -212.0 / 729.0,
    dp_a61 = 9017.0 / 3168.0, dp_a62 = -355.0 / 33.0, dp_a63 = 46732.0 / 5247.0,
    dp_a64 = 49.0 / 176.0, dp_a65 = -5103.0 / 18656.0,
    dp_a71 = 35.0 / 384.0, dp_a73 = 500.0 / 1113.0, dp_a74 = 125.0 / 192.0,
    dp_a75 = -2187.0 / 6784.0, dp_a76 = 11.0 / 84.0,
    dp_e1 = 71.0 / 57600.0, dp_e3 = -71.0 / 16695.0, dp_e4 = 71.0 / 1920.0,
    dp_e5 = -17253.0 / 339200.0, dp_e6 = 22.0 / 525.0, dp_e7 = -1.0 / 40.0;

int bg_ode_dopri5(bg_ode *s, bg_ode_rhs f, void *ctx,
                  double t0, double t1, double *x)
{
    const int n = s->n;
    if (n <= 0 || !(t1 > t0)) return BG_ODE_OK;
    double *w = s->work;
    double *k1 = w, *k2 = w + n, *k3 = w + 2 * n, *k4 = w + 3 * n,
           *k5 = w + 4 * n, *k6 = w + 5 * n, *k7 = w + 6 * n,
           *y = w + 7 * n, *xn = w + 8 * n, *err = w + 9 * n;
    long max_steps = s->max_steps > 0 ? s->max_steps : BG_ODE_DEFAULT_MAX_STEPS;
    double hmax = t1 - t0;
    if (s->max_step > 0.0 && s->max_step < hmax) hmax = s->max_step;

    int rc, reuse = s->f0 != NULL && s->f0_valid;
    s->f0_valid = 0;
    if (reuse) {
        memcpy(k1, s->f0, (size_t)n * sizeof(double));
    } else {
        s->n_rhs++;
        rc = classify(s, f(ctx, t0, x, k1), t0, 1);
        if (rc) return rc;
        if (!all_finite(n, k1)) { s->t_fail = t0; return BG_ODE_NONFINITE; }
    }

    double h = s->h > 0.0 ? s->h : initial_step(s, f, ctx, t0, x, k1, hmax, 5, y, k2);
    h = fmin(h, hmax);
    double t = t0;
    int rejected = 0, soft = 0;
    long steps = 0;

    for (;;) {
        if (steps++ >= max_steps) { s->t_fail = t; return BG_ODE_TOO_MANY_STEPS; }
        int last = 0;
        double hprop = h;
        if (t + 1.01 * h >= t1) { h = t1 - t; last = 1; }
        if (step_too_small(t, h) && !last) { s->t_fail = t; return BG_ODE_STEP_TOO_SMALL; }

        int bad = 0;
#define DP_STAGE(KOUT, TT, EXPR)                                            \
        if (!bad) {                                                         \
            for (int i = 0; i < n; ++i) y[i] = x[i] + h * (EXPR);           \
            s->n_rhs++;                                                     \
            int r_ = f(ctx, (TT), y, KOUT);                                 \
            if (r_ != 0) { rc = classify(s, r_, (TT), 0); if (rc) return rc; bad = 1; } \
        }
        DP_STAGE(k2, t + dp_c2 * h, dp_a21 * k1[i])
        DP_STAGE(k3, t + dp_c3 * h, dp_a31 * k1[i] + dp_a32 * k2[i])
        DP_STAGE(k4, t + dp_c4 * h, dp_a41 * k1[i] + dp_a42 * k2[i] + dp_a43 * k3[i])
        DP_STAGE(k5, t + dp_c5 * h, dp_a51 * k1[i] + dp_a52 * k2[i] + dp_a53 * k3[i]
                                    + dp_a54 * k4[i])
        DP_STAGE(k6, t + h, dp_a61 * k1[i] + dp_a62 * k2[i] + dp_a63 * k3[i]
                            + dp_a64 * k4[i] + dp_a65 * k5[i])
#undef DP_STAGE
        double en = HUGE_VAL;
        if (!bad) {
            for (int i = 0; i < n; ++i)
                xn[i] = x[i] + h * (dp_a71 * k1[i] + dp_a73 * k3[i] + dp_a74 * k4[i]
                                    + dp_a75 * k5[i] + dp_a76 * k6[i]);
            s->n_rhs++;
            int r_ = f(ctx, last ? t1 : t + h, xn, k7);
            if (r_ != 0) { rc = classify(s, r_, t + h, 0); if (rc) return rc; bad = 1; }
        }
        if (!bad) {
            for (int i = 0; i < n; ++i)
                err[i] = h * (dp_e1 * k1[i] + dp_e3 * k3[i] + dp_e4 * k4[i]
                              + dp_e5 * k5[i] + dp_e6 * k6[i] + dp_e7 * k7[i]);
            en = error_norm(s, err, x, xn);
            if (!all_finite(n, xn) || !all_finite(n, k7)) en = HUGE_VAL;
        }

        if (en <= 1.0) {
            soft = 0;
            s->n_accepted++;
            double fac = en > 0.0 ? 0.9 * pow(en, -0.2) : 10.0;
            fac = fmin(10.0, fmax(0.2, fac));
            if (rejected) fac = fmin(fac, 1.0);
            double hnew = h * fac;
            memcpy(x, xn, (size_t)n * sizeof(double));
            double *tmp = k1; k1 = k7; k7 = tmp;  /* FSAL */
            rejected = 0;
            if (last) {
                /* a shortened final step says little about the next one */
                s->h = fmax(hnew, fmin(hprop, hmax));
                if (s->max_step > 0.0) s->h = fmin(s->h, s->max_step);
                if (s->f0 != NULL) {  /* k1 = f(t1, x(t1)) after the FSAL swap */
                    memcpy(s->f0, k1, (size_t)n * sizeof(double));
                    s->f0_valid = 1;
                }
                return BG_ODE_OK;
            }
            t += h;
            h = fmin(hnew, hmax);
        } else {
            s->n_rejected++;
            rejected = 1;
            if (en == HUGE_VAL) {
                if (++soft > BG_ODE_MAX_SOFT_RETRIES) { s->t_fail = t; return BG_ODE_NONFINITE; }
                h *= 0.2;
            } else {
                h *= fmax(0.2, 0.9 * pow(en, -0.2));
            }
            if (step_too_small(t, h)) { s->t_fail = t; return BG_ODE_STEP_TOO_SMALL; }
        }
    }
}

/* ----------------------------------------------------------------------
 * Dormand-Prince 8(5,3) (DOP853 of Hairer, Norsett & Wanner, Solving ODEs I,
 * sect. II.5 and II.10): 12 stages of order 8, the 13th evaluation at the
 * new point is the first stage of the next step (FSAL).  Error estimate of
 * dop853.f: a 5th-order estimate err5 corrected by a 3rd-order one err3,
 *   err = h * |err5|^2 / sqrt(n * (|err5|^2 + 0.01 |err3|^2)),
 * both norms scaled by atol + rtol*max(|x0_i|, |x1_i|).  The coefficients are
 * the published ones (as printed in dop853.f), to double precision.
 * ---------------------------------------------------------------------- */
static const double d8_c[12] = {0.0, 0.05260015195876773, 0.0789002279381516, 0.1183503419072274, 0.2816496580927726, 0.3333333333333333, 0.25, 0.3076923076923077, 0.6512820512820513, 0.6, 0.8571428571428571, 1.0};
/* stage matrix: row i holds a_ij, j < i */
static const double d8_a[12][12] = {
    {0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {0.05260015195876773, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {0.0197250569845379, 0.0591751709536137, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {0.02958758547680685, 0.0, 0.08876275643042054, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {0.2413651341592667, 0.0, -0.8845494793282861, 0.924834003261792, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {0.037037037037037035, 0.0, 0.0, 0.17082860872947386, 0.12546768756682242, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {0.037109375, 0.0, 0.0, 0.17025221101954405, 0.06021653898045596, -0.017578125, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {0.03709200011850479, 0.0, 0.0, 0.17038392571223998, 0.10726203044637328, -0.015319437748624402, 0.008273789163814023, 0.0, 0.0, 0.0, 0.0, 0.0},
    {0.6241109587160757, 0.0, 0.0, -3.3608926294469414, -0.868219346841726, 27.59209969944671, 20.154067550477894, -43.48988418106996, 0.0, 0.0, 0.0, 0.0},
    {0.47766253643826434, 0.0, 0.0, -2.4881146199716677, -0.590290826836843, 21.230051448181193, 15.279233632882423, -33.28821096898486, -0.020331201708508627, 0.0, 0.0, 0.0},
    {-0.9371424300859873, 0.0, 0.0, 5.186372428844064, 1.0914373489967295, -8.149787010746927, -18.52006565999696, 22.739487099350505, 2.4936055526796523, -3.0467644718982196, 0.0, 0.0},
    {2.273310147516538, 0.0, 0.0, -10.53449546673725, -2.0008720582248625, -17.9589318631188, 27.94888452941996, -2.8589982771350235, -8.87285693353063, 12.360567175794303, 0.6433927460157636, 0.0},
};
static const double d8_b[12] = {0.054293734116568765, 0.0, 0.0, 0.0, 0.0, 4.450312892752409, 1.8915178993145003, -5.801203960010585, 0.3111643669578199, -0.1521609496625161, 0.20136540080403034, 0.04471061572777259};
static const double d8_e5[12] = {0.01312004499419488, 0.0, 0.0, 0.0, 0.0, -1.2251564463762044, -0.4957589496572502, 1.6643771824549864, -0.35032884874997366, 0.3341791187130175, 0.08192320648511571, -0.022355307863886294};
static const double d8_e3[12] = {-0.18980075407240762, 0.0, 0.0, 0.0, 0.0, 4.450312892752409, 1.8915178993145003, -5.801203960010585, -0.4226823213237919, -0.1521609496625161, 0.20136540080403034, 0.02265179219836082};

int bg_ode_dop853(bg_ode *s, bg_ode_rhs f, void *ctx,
                  double t0, double t1, double *x)
{
    const int n = s->n;
    if (n <= 0 || !(t1 > t0)) return BG_ODE_OK;
    double *w = s->work;
    double *k[13];
    for (int i = 0; i < 13; ++i) k[i] = w + i * n;
    double *y = w + 13 * n, *xn = w + 14 * n;
    long max_steps = s->max_steps > 0 ? s->max_steps : BG_ODE_DEFAULT_MAX_STEPS;
    double hmax = t1 - t0;
    if (s->max_step > 0.0 && s->max_step < hmax) hmax = s->max_step;

    int rc, reuse = s->f0 != NULL && s->f0_valid;
    s->f0_valid = 0;
    if (reuse) {
        memcpy(k[0], s->f0, (size_t)n * sizeof(double));
    } else {
        s->n_rhs++;
        rc = classify(s, f(ctx, t0, x, k[0]), t0, 1);
        if (rc) return rc;
        if (!all_finite(n, k[0])) { s->t_fail = t0; return BG_ODE_NONFINITE; }
    }

    double h = s->h > 0.0 ? s->h : initial_step(s, f, ctx, t0, x, k[0], hmax, 8, y, k[1]);
    h = fmin(h, hmax);
    double t = t0;
    int rejected = 0, soft = 0;
    long steps = 0;

    for (;;) {
        if (steps++ >= max_steps) { s->t_fail = t; return BG_ODE_TOO_MANY_STEPS; }
        int last = 0;
        double hprop = h;
        if (t + 1.01 * h >= t1) { h = t1 - t; last = 1; }
        if (step_too_small(t, h) && !last) { s->t_fail = t; return BG_ODE_STEP_TOO_SMALL; }

        int bad = 0;
        for (int st = 1; st < 12 && !bad; ++st) {
            const double *a = d8_a[st];
            for (int i = 0; i < n; ++i) {
                double acc = 0.0;
                for (int j = 0; j < st; ++j) acc += a[j] * k[j][i];
                y[i] = x[i] + h * acc;
            }
            double ts = (st == 11 && last) ? t1 : t + d8_c[st] * h;
            s->n_rhs++;
            int r_ = f(ctx, ts, y, k[st]);
            if (r_ != 0) { rc = classify(s, r_, ts, 0); if (rc) return rc; bad = 1; }
        }
        double en = HUGE_VAL;
        if (!bad) {
            double e5 = 0.0, e3 = 0.0;
            for (int i = 0; i < n; ++i) {
                double acc = 0.0, a5 = 0.0, a3 = 0.0;
                for (int j = 0; j < 12; ++j) {
                    acc += d8_b[j] * k[j][i];
                    a5 += d8_e5[j] * k[j][i];
                    a3 += d8_e3[j] * k[j][i];
                }
                xn[i] = x[i] + h * acc;
                double sc = s->atol + s->rtol * fmax(fabs(x[i]), fabs(xn[i]));
                e5 += (a5 / sc) * (a5 / sc);
                e3 += (a3 / sc) * (a3 / sc);
            }
            double denom = e5 + 0.01 * e3;
            en = denom > 0.0 ? h * e5 / sqrt(denom * (double)n) : 0.0;
            if (!isfinite(en) || !all_finite(n, xn)) en = HUGE_VAL;
        }
        if (en <= 1.0) {
            /* accepted: the FSAL evaluation at the new point */
            s->n_rhs++;
            double tn = last ? t1 : t + h;
            int r_ = f(ctx, tn, xn, k[12]);
            if (r_ != 0 || !all_finite(n, k[12])) {
                rc = classify(s, r_ != 0 ? r_ : BG_ODE_RHS_SOFT, tn, 0);
                if (rc) return rc;
                en = HUGE_VAL;  /* not finite at the new point: retry smaller */
            }
        }

        if (en <= 1.0) {
            soft = 0;
            s->n_accepted++;
            double fac = en > 0.0 ? 0.9 * pow(en, -0.125) : 6.0;
            fac = fmin(6.0, fmax(0.333, fac));
            if (rejected) fac = fmin(fac, 1.0);
            double hnew = h * fac;
            memcpy(x, xn, (size_t)n * sizeof(double));
            double *tmp = k[0]; k[0] = k[12]; k[12] = tmp;  /* FSAL */
            rejected = 0;
            if (last) {
                s->h = fmax(hnew, fmin(hprop, hmax));
                if (s->max_step > 0.0) s->h = fmin(s->h, s->max_step);
                if (s->f0 != NULL) {
                    memcpy(s->f0, k[0], (size_t)n * sizeof(double));
                    s->f0_valid = 1;
                }
                return BG_ODE_OK;
            }
            t += h;
            h = fmin(hnew, hmax);
        } else {
            s->n_rejected++;
            rejected = 1;
            if (en == HUGE_VAL) {
                if (++soft > BG_ODE_MAX_SOFT_RETRIES) { s->t_fail = t; return BG_ODE_NONFINITE; }
                h *= 0.2;
            } else {
                h *= fmax(0.333, 0.9 * pow(en, -0.125));
            }
            if (step_too_small(t, h)) { s->t_fail = t; return BG_ODE_STEP_TOO_SMALL; }
        }
    }
}

/* ----------------------------------------------------------------------
 * Dense LU (partial pivoting) kept separate from bg_lu_solve because the
 * Rosenbrock method solves six systems with one factorisation.
 * ---------------------------------------------------------------------- */
static int lu_factor(int n, double *A, int *piv)
{
    double scale = 0.0;
    for (int i = 0; i < n * n; ++i) {
        double a = fabs(A[i]);
        if (!(a == a)) return 1;
        if (a > scale) scale = a;
    }
    if (scale == 0.0) return 1;
    for (int k = 0; k < n; ++k) {
        int p = k;
        double big = fabs(A[k * n + k]);
        for (int i = k + 1; i < n; ++i) {
            double v = fabs(A[i * n + k]);
            if (v > big) { big = v; p = i; }
        }
        if (big <= 1e-14 * scale || !isfinite(big)) return 1;
        piv[k] = p;
        if (p != k)
            for (int j = 0; j < n; ++j) {
                double t = A[k * n + j]; A[k * n + j] = A[p * n + j]; A[p * n + j] = t;
            }
        double inv = 1.0 / A[k * n + k];
        for (int i = k + 1; i < n; ++i) {
            double l = A[i * n + k] * inv;
            A[i * n + k] = l;
            if (l != 0.0)
                for (int j = k + 1; j < n; ++j) A[i * n + j] -= l * A[k * n + j];
        }
    }
    return 0;
}

static void lu_solve(int n, const double *LU, const int *piv, double *b)
{
    for (int k = 0; k < n; ++k) {
        int p = piv[k];
        if (p != k) { double t = b[k]; b[k] = b[p]; b[p] = t; }
        for (int i = k + 1; i < n; ++i) b[i] -= LU[i * n + k] * b[k];
    }
    for (int i = n - 1; i >= 0; --i) {
        double sum = b[i];
        for (int j = i + 1; j < n; ++j) sum -= LU[i * n + j] * b[j];
        b[i] = sum / LU[i * n + i];
    }
}

/* ----------------------------------------------------------------------
 * RODAS4 (coefficients of Hairer's rodas.f, "transformed" W-form):
 *   (I/(h*gamma) - J) k_i = f(t + c_i h, x + sum_j a_ij k_j)
 *                           + sum_j (C_ij / h) k_j + h d_i df/dt
 *   x_new = x + sum_{j<6} a_6j k_j + k_6,   error estimate = k_6.
 * ---------------------------------------------------------------------- */
#define RS 6
static const double ro_gamma = 0.25;
static const double ro_c[RS] = {0.0, 0.386, 0.21, 0.63, 1.0, 1.0};
static const double ro_d[RS] = {0.25, -0.1043, 0.1035, -0.0362, 0.0, 0.0};
static const double ro_a[RS][RS] = {
    {0, 0, 0, 0, 0, 0},
    {1.544, 0, 0, 0, 0, 0},
    {0.9466785280815826, 0.2557011698983284, 0, 0, 0, 0},
    {3.314825187068521, 2.896124015972201, 0.9986419139977817, 0, 0, 0},
    {1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 0, 0},
    {1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 1.0, 0},
};
static const double ro_C[RS][RS] = {
    {0, 0, 0, 0, 0, 0},
    {-5.6688, 0, 0, 0, 0, 0},
    {-2.430093356833875, -0.2063599157091915, 0, 0, 0, 0},
    {-0.1073529058151375, -9.594562251023355, -20.47028614809616, 0, 0, 0},
    {7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160, 0, 0},
    {8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136,
     -6.058818238834054, 0},
};

int bg_ode_rodas4(bg_ode *s, bg_ode_rhs f, bg_ode_jac jac, void *ctx,
                  double t0, double t1, double *x)
{
    const int n = s->n;
    if (n <= 0 || !(t1 > t0)) return BG_ODE_OK;
    double *w = s->work;
    double *k[RS];
    for (int i = 0; i < RS; ++i) k[i] = w + i * n;
    double *fx = w + 6 * n, *ft = w + 7 * n, *y = w + 8 * n, *xn = w + 9 * n,
           *rhs = w + 10 * n, *J = w + 12 * n, *W = J + n * n;
    int *piv = s->iwork;
    long max_steps = s->max_steps > 0 ? s->max_steps : BG_ODE_DEFAULT_MAX_STEPS;
    double hmax = t1 - t0;
    if (s->max_step > 0.0 && s->max_step < hmax) hmax = s->max_step;

    double t = t0, h = s->h;
    int need_point = 1, rejected = 0, soft = 0, rc;
    s->f0_valid = 0;
    long steps = 0;

    for (;;) {
        if (need_point) {
            /* f, J and df/dt at the accepted point (t, x) */
            s->n_rhs++;
            rc = classify(s, f(ctx, t, x, fx), t, 1);
            if (rc) return rc;
            if (!all_finite(n, fx)) { s->t_fail = t; return BG_ODE_NONFINITE; }
            s->n_jac++;
            rc = classify(s, jac(ctx, t, x, J), t, 1);
            if (rc) return rc;
            if (!all_finite(n * n, J)) { s->t_fail = t; return BG_ODE_NONFINITE; }
            double dt = sqrt(DBL_EPSILON) * fmax(1e-5, fabs(t));
            s->n_rhs++;
            int r_ = f(ctx, t + dt, x, ft);
            if (r_ != 0 || !all_finite(n, ft)) {
                memset(ft, 0, (size_t)n * sizeof(double));  /* treat as autonomous */
            } else {
                for (int i = 0; i < n; ++i) ft[i] = (ft[i] - fx[i]) / dt;
            }
            if (!(h > 0.0)) h = initial_step(s, f, ctx, t, x, fx, hmax, 3, y, rhs);
            h = fmin(h, hmax);
            need_point = 0;
        }
        if (steps++ >= max_steps) { s->t_fail = t; return BG_ODE_TOO_MANY_STEPS; }
        int last = 0;
        double hprop = h;
        if (t + 1.01 * h >= t1) { h = t1 - t; last = 1; }
        if (step_too_small(t, h) && !last) { s->t_fail = t; return BG_ODE_STEP_TOO_SMALL; }

        double fac_w = 1.0 / (h * ro_gamma);
        for (int i = 0; i < n * n; ++i) W[i] = -J[i];
        for (int i = 0; i < n; ++i) W[i * n + i] += fac_w;
        int bad = lu_factor(n, W, piv);
        int singular = bad;

        for (int st = 0; st < RS && !bad; ++st) {
            if (st == 0) {
                memcpy(rhs, fx, (size_t)n * sizeof(double));
            } else {
                for (int i = 0; i < n; ++i) {
                    double acc = x[i];
                    for (int j = 0; j < st; ++j) acc += ro_a[st][j] * k[j][i];
                    y[i] = acc;
                }
                s->n_rhs++;
                double ts = (st >= 4 && last) ? t1 : t + ro_c[st] * h;
                int r_ = f(ctx, ts, y, rhs);
                if (r_ != 0) {
                    rc = classify(s, r_, ts, 0);
                    if (rc) return rc;
                    bad = 1;
                    break;
                }
            }
            for (int i = 0; i < n; ++i) {
                double acc = rhs[i] + h * ro_d[st] * ft[i];
                for (int j = 0; j < st; ++j) acc += (ro_C[st][j] / h) * k[j][i];
                k[st][i] = acc;
            }
            lu_solve(n, W, piv, k[st]);
        }

        double en = HUGE_VAL;
        if (!bad) {
            for (int i = 0; i < n; ++i) {
                double acc = x[i] + k[5][i];
                for (int j = 0; j < 5; ++j) acc += ro_a[5][j] * k[j][i];
                xn[i] = acc;
            }
            en = error_norm(s, k[5], x, xn);
            if (!all_finite(n, xn)) en = HUGE_VAL;
        }

        if (en <= 1.0) {
            soft = 0;
            s->n_accepted++;
            double fac = en > 0.0 ? 0.9 * pow(en, -0.25) : 6.0;
            fac = fmin(6.0, fmax(0.2, fac));
            if (rejected) fac = fmin(fac, 1.0);
            double hnew = h * fac;
            memcpy(x, xn, (size_t)n * sizeof(double));
            rejected = 0;
            if (last) {
                s->h = fmax(hnew, fmin(hprop, hmax));
                if (s->max_step > 0.0) s->h = fmin(s->h, s->max_step);
                return BG_ODE_OK;
            }
            t += h;
            h = fmin(hnew, hmax);
            need_point = 1;
        } else {
            s->n_rejected++;
            rejected = 1;
            if (en == HUGE_VAL) {
                if (++soft > BG_ODE_MAX_SOFT_RETRIES) {
                    s->t_fail = t;
                    return singular ? BG_ODE_SINGULAR : BG_ODE_NONFINITE;
                }
                h *= singular ? 0.5 : 0.2;
            } else {
                h *= fmax(0.2, 0.9 * pow(en, -0.25));
            }
            if (step_too_small(t, h)) { s->t_fail = t; return BG_ODE_STEP_TOO_SMALL; }
        }
    }
}
