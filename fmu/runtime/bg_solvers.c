/*
 * bg_solvers.c -- Dormand-Prince 5(4), Dormand-Prince 8(5,3), RODAS4 and a
 * variable-order BDF with step-size control.
 * See bg_solvers.h for the interface.  Plain C99, only <math.h>.
 */
#include "bg_solvers.h"

#include <float.h>
#include <math.h>
#include <string.h>
#if defined(BDF_DEBUG) || defined(AUTO_DEBUG)
#include <stdio.h>
#endif

#define BG_ODE_DEFAULT_MAX_STEPS 500000L
/* where bg_ode_auto puts BDF's workspace: after the other methods' */
#define AUTO_BDF_OFFSET(m) (27 * (m) + 2 * (m) * (m) + 8)
#define BG_ODE_MAX_SOFT_RETRIES 40
/* stiffness switching of bg_ode_auto (see bg_solvers.h) */
#define AUTO_HLAMB 4.0        /* |h lambda| of DOP853 near its stability boundary (about 6; the
                                 step controller oscillates there, from 4.9 to 6.9) */
#define AUTO_STIFF_HITS 15    /* tests above it, with fewer than AUTO_CALM_RESET calm ones between */
#define AUTO_CALM_RESET 6
#define AUTO_WARM 1.0         /* |h lambda| above this on trial_wait tests: try BDF */
#define AUTO_TRIAL_WAIT 20    /* the first trial_wait; x4 after each return to DOP853 */
#define AUTO_TRIAL_STEPS 40   /* BDF steps of a trial before the costs are compared */
#define AUTO_BACK 0.5         /* BDF's h * rho below this: DOP853's limit is 12x larger */
#define AUTO_BACK_HITS 40
#define AUTO_BACK_MIN_STEPS 20

size_t bg_ode_work_doubles(int n)
{
    size_t m = (size_t)(n > 0 ? n : 1);
    /* DOP853's / RODAS4's region, then BDF's (bg_ode_auto keeps both) */
    return AUTO_BDF_OFFSET(m) + 2 * m * m + 27 * m + 24;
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
    case BG_ODE_SWITCH: return "switch of method (internal)";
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

/* dense output of Dormand-Prince 5(4) (Hairer's CONTD5): 4th order in theta */
static const double
    dp_d1 = -12715105075.0 / 11282082432.0, dp_d3 = 87487479700.0 / 32700410799.0,
    dp_d4 = -10690763975.0 / 1880347072.0, dp_d5 = 701980252875.0 / 199316789632.0,
    dp_d6 = -1453857185.0 / 822651844.0, dp_d7 = 69997945.0 / 29380423.0;

/* The continuation kept between calls (see bg_solvers.h): the integrator's
 * point (t_a, xa) and f0 = f(t_a, xa), the last step [t_prev, t_a] and its
 * dense-output coefficients. */
static double *cont_x(const bg_ode *s) { return s->work + 18 * s->n + 2 * s->n * s->n; }
static double *cont_dense(const bg_ode *s) { return cont_x(s) + s->n; }

/* Does a call from t0 continue the last one?  Then x(t0) is on its last step. */
static int continues(const bg_ode *s, double t0)
{
    return s->cont_valid && s->f0 != NULL && s->f0_valid && s->t_prev <= t0 && t0 <= s->t_a;
}

static void dense5_eval(const bg_ode *s, double t, double *x)
{
    const int n = s->n;
    const double *r = cont_dense(s);
    double th = (t - s->t_prev) / s->h_a, th1 = 1.0 - th;
    for (int i = 0; i < n; ++i)
        x[i] = r[i] + th * (r[n + i] + th1 * (r[2 * n + i] + th * (r[3 * n + i]
                                                                  + th1 * r[4 * n + i])));
}

/* the last call's end: x(t1) = xa when the integrator stopped on t1, else
 * interpolated; the continuation is then valid */
static void finish(bg_ode *s, double t1, double *x, int order8);

int bg_ode_dopri5(bg_ode *s, bg_ode_rhs f, void *ctx,
                  double t0, double t1, double *x)
{
    const int n = s->n;
    if (n <= 0 || !(t1 > t0)) return BG_ODE_OK;
    double *w = s->work;
    double *k1 = w, *k2 = w + n, *k3 = w + 2 * n, *k4 = w + 3 * n,
           *k5 = w + 4 * n, *k6 = w + 5 * n, *k7 = w + 6 * n,
           *y = w + 7 * n, *xn = w + 8 * n, *err = w + 9 * n;
    double *xa = cont_x(s), *r = cont_dense(s);
    long max_steps = s->max_steps > 0 ? s->max_steps : BG_ODE_DEFAULT_MAX_STEPS;
    /* where a step may end: exactly t1, or (overshoot) anywhere up to t_end */
    double t_stop = s->overshoot ? fmax(t1, s->t_end) : t1;
    double hmax = s->overshoot ? t_stop - t0 : t1 - t0;
    if (s->max_step > 0.0 && s->max_step < hmax) hmax = s->max_step;

    int rc;
    double t;
    if (continues(s, t0) && (t1 > s->t_a || s->dense_valid)) {
        t = s->t_a;
        memcpy(k1, s->f0, (size_t)n * sizeof(double));
        if (t1 <= t) { finish(s, t1, x, 0); return BG_ODE_OK; }
    } else {
        t = t0;
        memcpy(xa, x, (size_t)n * sizeof(double));
        s->n_rhs++;
        s->cont_valid = s->f0_valid = 0;
        rc = classify(s, f(ctx, t0, xa, k1), t0, 1);
        if (rc) return rc;
        if (!all_finite(n, k1)) { s->t_fail = t0; return BG_ODE_NONFINITE; }
    }
    s->cont_valid = s->f0_valid = s->dense_valid = 0;

    double h = s->h > 0.0 ? s->h : initial_step(s, f, ctx, t, xa, k1, hmax, 5, y, k2);
    h = fmin(h, hmax);
    int rejected = 0, soft = 0;
    long steps = 0;

    for (;;) {
        if (steps++ >= max_steps) { s->t_fail = t; return BG_ODE_TOO_MANY_STEPS; }
        int last = 0;
        double hprop = h;
        if (t + 1.01 * h >= t_stop) { h = t_stop - t; last = 1; }
        if (step_too_small(t, h) && !last) { s->t_fail = t; return BG_ODE_STEP_TOO_SMALL; }

        int bad = 0;
#define DP_STAGE(KOUT, TT, EXPR)                                            \
        if (!bad) {                                                         \
            for (int i = 0; i < n; ++i) y[i] = xa[i] + h * (EXPR);          \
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
        double tn = last ? t_stop : t + h;
        if (!bad) {
            for (int i = 0; i < n; ++i)
                xn[i] = xa[i] + h * (dp_a71 * k1[i] + dp_a73 * k3[i] + dp_a74 * k4[i]
                                     + dp_a75 * k5[i] + dp_a76 * k6[i]);
            s->n_rhs++;
            int r_ = f(ctx, tn, xn, k7);
            if (r_ != 0) { rc = classify(s, r_, tn, 0); if (rc) return rc; bad = 1; }
        }
        if (!bad) {
            for (int i = 0; i < n; ++i)
                err[i] = h * (dp_e1 * k1[i] + dp_e3 * k3[i] + dp_e4 * k4[i]
                              + dp_e5 * k5[i] + dp_e6 * k6[i] + dp_e7 * k7[i]);
            en = error_norm(s, err, xa, xn);
            if (!all_finite(n, xn) || !all_finite(n, k7)) en = HUGE_VAL;
        }

        if (en <= 1.0) {
            soft = 0;
            s->n_accepted++;
            double fac = en > 0.0 ? 0.9 * pow(en, -0.2) : 10.0;
            fac = fmin(10.0, fmax(0.2, fac));
            if (rejected) fac = fmin(fac, 1.0);
            double hnew = h * fac;
            if (tn > t1) {  /* the step passes t1: its dense output gives x(t1) */
                for (int i = 0; i < n; ++i) {
                    double dy = xn[i] - xa[i], bspl = h * k1[i] - dy;
                    r[i] = xa[i];
                    r[n + i] = dy;
                    r[2 * n + i] = bspl;
                    r[3 * n + i] = dy - h * k7[i] - bspl;
                    r[4 * n + i] = h * (dp_d1 * k1[i] + dp_d3 * k3[i] + dp_d4 * k4[i]
                                        + dp_d5 * k5[i] + dp_d6 * k6[i] + dp_d7 * k7[i]);
                }
                s->dense_valid = 1;
            }
            memcpy(xa, xn, (size_t)n * sizeof(double));
            double *tmp = k1; k1 = k7; k7 = tmp;  /* FSAL */
            rejected = 0;
            if (tn >= t1) {
                s->t_prev = t;
                s->t_a = tn;
                s->h_a = tn - t;
                /* a step shortened to end on t1 says little about the next one */
                s->h = (last && !s->overshoot) ? fmax(hnew, fmin(hprop, hmax)) : hnew;
                if (s->max_step > 0.0) s->h = fmin(s->h, s->max_step);
                if (s->f0 != NULL) {
                    memcpy(s->f0, k1, (size_t)n * sizeof(double));
                    s->f0_valid = 1;
                }
                finish(s, t1, x, 0);
                return BG_ODE_OK;
            }
            t = tn;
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
 * new point is the first stage of the next step (FSAL; a call whose last step
 * ends exactly on t1 leaves it to the next call).  Error estimate of
 * dop853.f: a 5th-order estimate err5 corrected by a 3rd-order one err3,
 *   err = h * |err5|^2 / sqrt(n * (|err5|^2 + 0.01 |err3|^2)),
 * both norms scaled by atol + rtol*max(|x0_i|, |x1_i|).  Dense output of
 * order 7 from three more evaluations, only for a step that passes t1.  The
 * coefficients are the published ones (as printed in dop853.f), to double
 * precision.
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
/* extra stages of the continuous extension (rows 13-15 of the extended tableau) */
static const double d8_cx[3] = {0.1, 0.2, 0.7777777777777778};
static const double d8_ax[3][16] = {
    {0.056167502283047954, 0.0, 0.0, 0.0, 0.0, 0.0, 0.25350021021662483, -0.2462390374708025, -0.12419142326381637, 0.15329179827876568, 0.00820105229563469, 0.007567897660545699, -0.008298, 0.0, 0.0, 0.0},
    {0.03183464816350214, 0.0, 0.0, 0.0, 0.0, 0.028300909672366776, 0.053541988307438566, -0.05492374857139099, 0.0, 0.0, -0.00010834732869724932, 0.0003825710908356584, -0.00034046500868740456, 0.1413124436746325, 0.0, 0.0},
    {-0.42889630158379194, 0.0, 0.0, 0.0, 0.0, -4.697621415361164, 7.683421196062599, 4.06898981839711, 0.3567271874552811, 0.0, 0.0, 0.0, -0.0013990241651590145, 2.9475147891527724, -9.15095847217987, 0.0},
};
static const double d8_d[4][16] = {
    {-8.428938276109013, 0.0, 0.0, 0.0, 0.0, 0.5667149535193777, -3.0689499459498917, 2.38466765651207, 2.117034582445028, -0.871391583777973, 2.2404374302607883, 0.6315787787694688, -0.08899033645133331, 18.148505520854727, -9.194632392478356, -4.436036387594894},
    {10.427508642579134, 0.0, 0.0, 0.0, 0.0, 242.28349177525817, 165.20045171727028, -374.5467547226902, -22.113666853125306, 7.733432668472264, -30.674084731089398, -9.332130526430229, 15.697238121770845, -31.139403219565178, -9.35292435884448, 35.81684148639408},
    {19.985053242002433, 0.0, 0.0, 0.0, 0.0, -387.0373087493518, -189.17813819516758, 527.8081592054236, -11.57390253995963, 6.8812326946963, -1.0006050966910838, 0.7777137798053443, -2.778205752353508, -60.19669523126412, 84.32040550667716, 11.99229113618279},
    {-25.69393346270375, 0.0, 0.0, 0.0, 0.0, -154.18974869023643, -231.5293791760455, 357.6391179106141, 93.40532418362432, -37.45832313645163, 104.0996495089623, 29.8402934266605, -43.53345659001114, 96.32455395918828, -39.17726167561544, -149.72683625798564},
};

static void dense8_eval(const bg_ode *s, double t, double *x)
{
    const int n = s->n;
    const double *F = cont_dense(s);  /* F0 .. F6, then x at t_prev */
    double th = (t - s->t_prev) / s->h_a, th1 = 1.0 - th;
    for (int i = 0; i < n; ++i) {
        double v = 0.0;
        for (int j = 6; j >= 0; --j) {
            v += F[j * n + i];
            v *= ((6 - j) % 2 == 0) ? th : th1;
        }
        x[i] = F[7 * n + i] + v;
    }
}

static void finish(bg_ode *s, double t1, double *x, int order8)
{
    if (t1 == s->t_a) memcpy(x, cont_x(s), (size_t)s->n * sizeof(double));
    else if (order8) dense8_eval(s, t1, x);
    else dense5_eval(s, t1, x);
    s->cont_valid = 1;
}

int bg_ode_dop853(bg_ode *s, bg_ode_rhs f, void *ctx,
                  double t0, double t1, double *x)
{
    const int n = s->n;
    if (n <= 0 || !(t1 > t0)) return BG_ODE_OK;
    double *w = s->work;
    double *k[16];
    for (int i = 0; i < 16; ++i) k[i] = w + i * n;
    double *y = w + 16 * n, *xn = w + 17 * n;
    double *xa = cont_x(s), *F = cont_dense(s);
    long max_steps = s->max_steps > 0 ? s->max_steps : BG_ODE_DEFAULT_MAX_STEPS;
    double t_stop = s->overshoot ? fmax(t1, s->t_end) : t1;
    double hmax = s->overshoot ? t_stop - t0 : t1 - t0;
    if (s->max_step > 0.0 && s->max_step < hmax) hmax = s->max_step;

    int rc;
    double t;
    if (continues(s, t0) && (t1 > s->t_a || s->dense_valid)) {
        t = s->t_a;
        memcpy(k[0], s->f0, (size_t)n * sizeof(double));
        if (t1 <= t) { finish(s, t1, x, 1); return BG_ODE_OK; }
    } else {
        t = t0;
        memcpy(xa, x, (size_t)n * sizeof(double));
        s->n_rhs++;
        s->cont_valid = s->f0_valid = 0;
        rc = classify(s, f(ctx, t0, xa, k[0]), t0, 1);
        if (rc) return rc;
        if (!all_finite(n, k[0])) { s->t_fail = t0; return BG_ODE_NONFINITE; }
    }
    s->cont_valid = s->f0_valid = s->dense_valid = 0;

    double h = s->h > 0.0 ? s->h : initial_step(s, f, ctx, t, xa, k[0], hmax, 8, y, k[1]);
    h = fmin(h, hmax);
    int rejected = 0, soft = 0;
    long steps = 0;

    for (;;) {
        if (steps++ >= max_steps) { s->t_fail = t; return BG_ODE_TOO_MANY_STEPS; }
        int last = 0;
        double hprop = h;
        if (t + 1.01 * h >= t_stop) { h = t_stop - t; last = 1; }
        if (step_too_small(t, h) && !last) { s->t_fail = t; return BG_ODE_STEP_TOO_SMALL; }
        double tn = last ? t_stop : t + h;

        int bad = 0;
        for (int st = 1; st < 12 && !bad; ++st) {
            const double *a = d8_a[st];
            for (int i = 0; i < n; ++i) {
                double acc = 0.0;
                for (int j = 0; j < st; ++j) acc += a[j] * k[j][i];
                y[i] = xa[i] + h * acc;
            }
            double ts = st == 11 ? tn : t + d8_c[st] * h;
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
                xn[i] = xa[i] + h * acc;
                double sc = s->atol + s->rtol * fmax(fabs(xa[i]), fabs(xn[i]));
                e5 += (a5 / sc) * (a5 / sc);
                e3 += (a3 / sc) * (a3 / sc);
            }
            double denom = e5 + 0.01 * e3;
            en = denom > 0.0 ? h * e5 / sqrt(denom * (double)n) : 0.0;
            if (!isfinite(en) || !all_finite(n, xn)) en = HUGE_VAL;
        }
        /* a step that ends exactly on t1 needs no dense output, and f(t1, x(t1))
         * is only the first stage of the next call's first step: it is left to
         * that call (which evaluates it when f0 is not valid), so that it is
         * not wasted when the inputs change at t1 (a sampled controller) */
        const int defer = (tn == t1);
        if (en <= 1.0 && !defer) {
            /* accepted: the FSAL evaluation at the new point */
            s->n_rhs++;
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
            if (s->stiff_detect && !defer) {
                /* Hairer's stiffness test: y (the stage at c = 1) and xn at the same
                 * time tn, k[11] = f(tn, y), k[12] = f(tn, xn) */
                double num = 0.0, den = 0.0;
                for (int i = 0; i < n; ++i) {
                    double a = k[12][i] - k[11][i], b = xn[i] - y[i];
                    num += a * a;
                    den += b * b;
                }
                const double hl = den > 0.0 ? h * sqrt(num / den) : 0.0;
                int go = 0;
                if (den > 0.0 && hl > AUTO_WARM) {
                    s->cool_hits = 0;
                    if (++s->warm_hits >= s->trial_wait && s->stiff_detect == 2 && tn < t1) {
                        /* a long run of steps that the stiff modes keep short (but not at
                         * the stability boundary: accuracy-bound there): try BDF, keep
                         * it if it costs fewer evaluations per second than DOP853 did */
                        go = 1;
                        s->trial = 1;
                    }
                } else if (den > 0.0 && ++s->cool_hits >= AUTO_CALM_RESET) {
                    s->warm_hits = 0;
                }
                if (den > 0.0 && hl > AUTO_HLAMB) {
                    s->calm_hits = 0;
                    /* 15 tests, x4 after each return to DOP853 (as trial_wait) */
                    if (++s->stiff_hits >= AUTO_STIFF_HITS * (s->trial_wait / AUTO_TRIAL_WAIT)) {
                        s->stiff_hits = 0;
                        s->stiff = 1;
#ifdef AUTO_DEBUG
                        fprintf(stderr, "strong stiff t=%g hl %g\n", tn, hl);
#endif
                        s->trial = 0;
                        go = s->stiff_detect == 2 && tn < t1;
                    }
                } else if (den > 0.0 && ++s->calm_hits >= AUTO_CALM_RESET) {
                    s->stiff_hits = 0;
                }
                if (go) {
                    /* BDF from tn on: hand back x(tn) */
                    s->stiff = 1;
                    memcpy(x, xn, (size_t)n * sizeof(double));
                    s->t_switch = tn;
                    s->h = h;
                    s->cont_valid = s->f0_valid = s->dense_valid = 0;
                    return BG_ODE_SWITCH;
                }
            }
            double fac = en > 0.0 ? 0.9 * pow(en, -0.125) : 6.0;
            fac = fmin(6.0, fmax(0.333, fac));
            if (rejected) fac = fmin(fac, 1.0);
            double hnew = h * fac;
            if (tn > t1) {  /* the step passes t1: three more stages for its dense output */
                for (int e = 0; e < 3; ++e) {
                    int st = 13 + e;
                    for (int i = 0; i < n; ++i) {
                        double acc = 0.0;
                        for (int j = 0; j < st; ++j) acc += d8_ax[e][j] * k[j][i];
                        y[i] = xa[i] + h * acc;
                    }
                    double ts = t + d8_cx[e] * h;
                    s->n_rhs++;
                    int r2 = f(ctx, ts, y, k[st]);
                    if (r2 != 0 || !all_finite(n, k[st])) {
                        rc = classify(s, r2 != 0 ? r2 : BG_ODE_RHS_SOFT, ts, 1);
                        return rc ? rc : BG_ODE_NONFINITE;
                    }
                }
                for (int i = 0; i < n; ++i) {
                    double dy = xn[i] - xa[i];
                    F[i] = dy;
                    F[n + i] = h * k[0][i] - dy;
                    F[2 * n + i] = 2.0 * dy - h * (k[12][i] + k[0][i]);
                    for (int m = 0; m < 4; ++m) {
                        double acc = 0.0;
                        for (int j = 0; j < 16; ++j) acc += d8_d[m][j] * k[j][i];
                        F[(3 + m) * n + i] = h * acc;
                    }
                    F[7 * n + i] = xa[i];
                }
                s->dense_valid = 1;
            }
            memcpy(xa, xn, (size_t)n * sizeof(double));
            double *tmp = k[0]; k[0] = k[12]; k[12] = tmp;  /* FSAL */
            rejected = 0;
            if (tn >= t1) {
                s->t_prev = t;
                s->t_a = tn;
                s->h_a = tn - t;
                s->h = (last && !s->overshoot) ? fmax(hnew, fmin(hprop, hmax)) : hnew;
                if (s->max_step > 0.0) s->h = fmin(s->h, s->max_step);
                if (s->f0 != NULL && !defer) {
                    memcpy(s->f0, k[0], (size_t)n * sizeof(double));
                    s->f0_valid = 1;
                }
                finish(s, t1, x, 1);
                return BG_ODE_OK;
            }
            t = tn;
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

/* sum_{k<m} a[k] b[k] with four partial sums (the dependency chain of one sum
 * would bound the speed) */
static double dot(int m, const double *a, const double *b)
{
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    int k = 0;
    for (; k + 4 <= m; k += 4) {
        s0 += a[k] * b[k];
        s1 += a[k + 1] * b[k + 1];
        s2 += a[k + 2] * b[k + 2];
        s3 += a[k + 3] * b[k + 3];
    }
    for (; k < m; ++k) s0 += a[k] * b[k];
    return (s0 + s1) + (s2 + s3);
}

static void lu_solve(int n, const double *LU, const int *piv, double *b)
{
    /* lu_factor swaps whole rows (L's columns too), so L is stored in the
     * final row order: all the interchanges first, then L z = P b */
    for (int k = 0; k < n; ++k) {
        int p = piv[k];
        if (p != k) { double t = b[k]; b[k] = b[p]; b[p] = t; }
    }
    for (int i = 1; i < n; ++i)  /* row by row: contiguous in the row-major LU */
        b[i] -= dot(i, LU + (size_t)i * n, b);
    for (int i = n - 1; i >= 0; --i) {
        const double *row = LU + (size_t)i * n;
        b[i] = (b[i] - dot(n - 1 - i, row + i + 1, b + i + 1)) / row[i];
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
    s->f0_valid = s->cont_valid = s->dense_valid = 0;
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

/* ----------------------------------------------------------------------
 * Variable-order BDF in the NDF form (orders 1..5, quasi-constant step;
 * Shampine & Reichelt, "The MATLAB ODE Suite", SIAM J. Sci. Comput. 1997)
 * with a simplified Newton iteration whose Jacobian (forward differences
 * of f, or jac) and LU factorisation are reused over many steps.
 *
 * The solution is kept as backward differences D[j] = nabla^j y_n on a grid
 * of constant step h; the predictor is p = sum_{j<=k} D[j], and the step
 * solves for d = y_{n+1} - p
 *     (1 - kappa_k) gamma_k d + psi = h f(t_{n+1}, p + d),
 *     psi = sum_{j=1..k} gamma_j D[j],  gamma_j = sum_{i<=j} 1/i,
 * by Newton with the matrix I - c J, c = h / ((1 - kappa_k) gamma_k).  The
 * local error is (kappa_k gamma_k + 1/(k+1)) d.  A step-size change by r
 * re-expresses the differences of the interpolating polynomial on the new
 * grid (bdf_rescale).  The LU is recomputed only when c drifts by more than
 * 30 % from the c it was made with, the Jacobian only when Newton fails to
 * converge with a stale one.
 * ---------------------------------------------------------------------- */
/* compile-time knobs, for measurements (bench and tests use the defaults):
 * BDF_KMAX the highest order used, BDF_REANCHOR 0 restarts at order 1 after
 * a change of the inputs, BDF_LU_DRIFT the drift of h/alpha that makes a new
 * LU, BDF_DEBUG prints Newton and error-test failures on stderr */
#ifndef BDF_KMAX
#define BDF_KMAX 5
#endif
#define BDF_MAXK 5
#define BDF_NEWTON_MAXIT 4
#ifndef BDF_REANCHOR
#define BDF_REANCHOR 1
#endif
#ifndef BDF_LU_DRIFT
#define BDF_LU_DRIFT 0.3
#endif
#define BDF_TAG 20261215.0    /* the BDF continuation and its Jacobian are valid */
#define BDF_TAG_J 20261216.0  /* only the Jacobian (another method ran since) */
#ifdef BDF_DEBUG
long bdf_n_lu = 0;
#endif
static const double bdf_kappa[BDF_MAXK + 1] = {0.0, -0.1850, -1.0 / 9.0, -0.0823, -0.0415, 0.0};

static double bdf_gamma(int k)
{
    double g = 0.0;
    for (int i = 1; i <= k; ++i) g += 1.0 / i;
    return g;
}

static double bdf_err_const(int k)
{
    return bdf_kappa[k] * bdf_gamma(k) + 1.0 / (k + 1);
}

/* scalars of the BDF continuation, after the vectors (see bdf layout) */
enum { BQ_TAG, BQ_ORDER, BQ_NEQUAL, BQ_H, BQ_CLU, BQ_LU, BQ_JAC, BQ_CRATE, BQ_NK, BQ_RHO, BQ_NSTEP, BQ_N };

/* C(s, m) = s (s+1) ... (s+m-1) / m!: the Newton backward basis */
static double bdf_basis(double s, int m)
{
    double v = 1.0;
    for (int q = 0; q < m; ++q) v *= (s + q) / (q + 1);
    return v;
}

/* D[1..k] <- the backward differences, with step r*h, of the polynomial
 * P(t_n + s h) = sum_j D[j] C(s, j) (D[0] = P(t_n) is unchanged) */
static void bdf_rescale(int n, int k, double r, double **D, double *tmp)
{
    double T[BDF_MAXK + 1][BDF_MAXK + 1];
    for (int i = 1; i <= k; ++i)
        for (int m = 1; m <= k; ++m) {
            /* nabla'^i of C(., m) at s = 0: sum_l (-1)^l binom(i, l) C(-r l, m) */
            double acc = 0.0, bin = 1.0;
            for (int l = 0; l <= i; ++l) {
                acc += ((l & 1) ? -bin : bin) * bdf_basis(-r * l, m);
                bin = bin * (i - l) / (l + 1);
            }
            T[i][m] = acc;
        }
    for (int i = 1; i <= k; ++i)
        for (int q = 0; q < n; ++q) {
            double acc = 0.0;
            for (int m = 1; m <= k; ++m) acc += T[i][m] * D[m][q];
            tmp[(i - 1) * n + q] = acc;
        }
    for (int i = 1; i <= k; ++i) memcpy(D[i], tmp + (i - 1) * n, (size_t)n * sizeof(double));
}

/* x = P(t + s h) from the differences of order k */
static void bdf_interp(int n, int k, double s, double **D, double *x)
{
    memcpy(x, D[0], (size_t)n * sizeof(double));
    for (int j = 1; j <= k; ++j) {
        double b = bdf_basis(s, j);
        for (int q = 0; q < n; ++q) x[q] += b * D[j][q];
    }
}

/* Re-expresses the kept polynomial P (order k, step h, point t_a) on the
 * grid t0, t0 - h, ..., t0 - k h: D[j] <- nabla^j P(t0); D[k+1], D[k+2] <- 0.
 * Only when P(t0) is the caller's x (to 1e-6 of the error scale): else
 * returns 0 and changes nothing.  vals: (k+1) n doubles. */
static int bdf_reanchor(const bg_ode *s, const double *q, double **D, double *vals, double t0,
                        const double *x)
{
    const int n = s->n, k = (int)q[BQ_ORDER];
    const double h = q[BQ_H];
    if (k < 1 || k > BDF_MAXK || !(h > 0.0)) return 0;
    for (int l = 0; l <= k; ++l) bdf_interp(n, k, (t0 - l * h - s->t_a) / h, D, vals + (size_t)l * n);
    for (int i = 0; i < n; ++i) {
        double sc = s->atol + s->rtol * fabs(x[i]);
        if (!(fabs(vals[i] - x[i]) <= 1e-6 * sc)) return 0;
    }
    for (int j = 0; j <= k; ++j) {
        double bin = 1.0;  /* binom(j, l) */
        for (int i = 0; i < n; ++i) D[j][i] = 0.0;
        for (int l = 0; l <= j; ++l) {
            const double c = (l & 1) ? -bin : bin;
            const double *v = vals + (size_t)l * n;
            for (int i = 0; i < n; ++i) D[j][i] += c * v[i];
            bin = bin * (j - l) / (l + 1);
        }
    }
    memcpy(D[0], x, (size_t)n * sizeof(double));
    memset(D[k + 1], 0, (size_t)n * sizeof(double));
    memset(D[k + 2], 0, (size_t)n * sizeof(double));
    return 1;
}

/* Kinematic rows of J: row i whose only nonzero is a_i = J[i][sigma_i] in a
 * column sigma_i that is not itself such a row (dq/dt = v: the top half of a
 * mechanical model's Jacobian).  Their unknowns are eliminated from the
 * Newton system (bdf_build, bdf_solve): Delta_i = r_i + c a_i Delta_sigma_i,
 * which leaves the other n - nk rows.  sig[i] = sigma_i or -1; pos[m] = the
 * compact index of a remaining row m, or -1.  Returns nk. */
static int bdf_kinematic(int n, const double *J, double *sig, double *a, double *pos)
{
    for (int i = 0; i < n; ++i) {
        int col = -1, cnt = 0;
        const double *row = J + (size_t)i * n;
        for (int j = 0; j < n && cnt < 2; ++j)
            if (row[j] != 0.0) { col = j; ++cnt; }
        sig[i] = (cnt == 1 && col != i) ? col : -1;
        a[i] = cnt == 1 ? row[col] : 0.0;
    }
    for (int i = 0; i < n; ++i)
        if (sig[i] >= 0 && sig[(int)sig[i]] >= 0) sig[i] = -1;
    int nk = 0, m = 0;
    for (int i = 0; i < n; ++i) {
        if (sig[i] >= 0) { ++nk; pos[i] = -1; }
        else pos[i] = m++;
    }
    return nk;
}

/* W = the Newton matrix I - c J, reduced by the kinematic rows when nk > 0:
 * on the remaining rows m, columns j: delta_mj - c J_mj - c^2 sum_{i kin,
 * sigma_i = j} J_mi a_i (n - nk square, row-major) */
/* What the next call needs of the Newton matrix: its coefficient, whether its LU and the
 * Jacobian are valid, the convergence rate, the kinematic rows, and the tag of the history. */
static void bdf_keep(double *q, double c_lu, int lu_ok, int jac_ok, double crate, int nk, double tag)
{
    q[BQ_CLU] = c_lu;
    q[BQ_LU] = lu_ok;
    q[BQ_JAC] = jac_ok;
    q[BQ_CRATE] = crate;
    q[BQ_NK] = nk;
    q[BQ_TAG] = tag;
}

static void bdf_build(int n, int nk, double c, const double *J, const double *sig,
                      const double *a, const double *pos, double *W)
{
    if (nk == 0) {
        for (size_t i = 0; i < (size_t)n * n; ++i) W[i] = -c * J[i];
        for (int i = 0; i < n; ++i) W[(size_t)i * n + i] += 1.0;
        return;
    }
    const int nn = n - nk;
    for (int m = 0; m < n; ++m) {
        if (pos[m] < 0) continue;
        double *wr = W + (size_t)pos[m] * nn;
        const double *jr = J + (size_t)m * n;
        for (int j = 0; j < n; ++j)
            if (pos[j] >= 0) wr[(int)pos[j]] = -c * jr[j];
        for (int i = 0; i < n; ++i)
            if (sig[i] >= 0 && jr[i] != 0.0) wr[(int)pos[(int)sig[i]]] -= c * c * jr[i] * a[i];
        wr[(int)pos[m]] += 1.0;
    }
}

/* b <- W^-1 b for bdf_build's W (c: the c it was built with); tmp: n doubles */
static void bdf_solve(int n, int nk, double c, const double *J, const double *sig,
                      const double *a, const double *pos, const double *LU, const int *piv,
                      double *b, double *tmp)
{
    if (nk == 0) { lu_solve(n, LU, piv, b); return; }
    for (int m = 0; m < n; ++m) {
        if (pos[m] < 0) continue;
        const double *jr = J + (size_t)m * n;
        double acc = b[m];
        for (int i = 0; i < n; ++i)
            if (sig[i] >= 0) acc += c * jr[i] * b[i];
        tmp[(int)pos[m]] = acc;
    }
    lu_solve(n - nk, LU, piv, tmp);
    for (int m = 0; m < n; ++m)
        if (pos[m] >= 0) b[m] = tmp[(int)pos[m]];
    for (int i = 0; i < n; ++i)
        if (sig[i] >= 0) b[i] += c * a[i] * b[(int)sig[i]];
}

static double bdf_norm(const bg_ode *s, const double *v, const double *scale)
{
    double sum = 0.0;
    for (int i = 0; i < s->n; ++i) {
        double r = v[i] / scale[i];
        sum += r * r;
    }
    double e = sqrt(sum / (double)s->n);
    return isfinite(e) ? e : HUGE_VAL;
}

/* df/dx at (t, x) into J (row-major): jac, or forward differences of f
 * (f0 = f(t, x) is evaluated here; tmp, f1: n doubles each) */
static int bdf_jacobian(bg_ode *s, bg_ode_rhs f, bg_ode_jac jac, void *ctx, double t,
                        const double *x, double *J, double *xx, double *f0, double *f1)
{
    const int n = s->n;
    s->n_jac++;
    if (jac != NULL) {
        int rc = jac(ctx, t, x, J);
        if (rc != 0) return rc;
        return all_finite(n * n, J) ? 0 : BG_ODE_RHS_SOFT;
    }
    s->n_rhs++;
    int rc = f(ctx, t, x, f0);
    if (rc != 0) return rc;
    memcpy(xx, x, (size_t)n * sizeof(double));
    const double floor_ = fmax(s->atol / fmax(s->rtol, 1e-300), 1e-10);
    for (int j = 0; j < n; ++j) {
        double dj = sqrt(DBL_EPSILON) * fmax(fabs(x[j]), floor_);
        volatile double xp = x[j] + dj;
        dj = xp - x[j];
        xx[j] = xp;
        s->n_rhs++;
        rc = f(ctx, t, xx, f1);
        xx[j] = x[j];
        if (rc != 0) return rc;
        for (int i = 0; i < n; ++i) J[i * n + j] = (f1[i] - f0[i]) / dj;
    }
    return all_finite(n * n, J) ? 0 : BG_ODE_RHS_SOFT;
}

/* An estimate of the spectral radius of J (row-major n x n): the growth
 * ||J^m v||^(1/m) of power iteration from a fixed start vector (geometric
 * mean over the last 12 of 24 products; v, w: n doubles each).  No
 * evaluations of f; deterministic.  Non-normal J may give an overestimate
 * (the transient growth), which keeps bg_ode_auto on BDF: the safe side. */
static double spectral_radius(int n, const double *J, double *v, double *w)
{
    double nv = 0.0;
    for (int i = 0; i < n; ++i) {
        v[i] = 1.0 + 0.5 * sin(1.0 + 2.3 * i);  /* not orthogonal to much */
        nv += v[i] * v[i];
    }
    nv = sqrt(nv);
    for (int i = 0; i < n; ++i) v[i] /= nv;
    double logsum = 0.0;
    int used = 0;
    for (int it = 0; it < 24; ++it) {
        double nw = 0.0;
        for (int i = 0; i < n; ++i) {
            w[i] = dot(n, J + (size_t)i * n, v);
            nw += w[i] * w[i];
        }
        nw = sqrt(nw);
        if (!(nw > 0.0) || !isfinite(nw)) return isfinite(nw) ? 0.0 : HUGE_VAL;
        if (it >= 12) { logsum += log(nw); ++used; }
        for (int i = 0; i < n; ++i) v[i] = w[i] / nw;
    }
    return exp(logsum / used);
}

int bg_ode_bdf(bg_ode *s, bg_ode_rhs f, bg_ode_jac jac, void *ctx,
               double t0, double t1, double *x)
{
    const int n = s->n;
    if (n <= 0 || !(t1 > t0)) return BG_ODE_OK;
    /* layout: J, LU (n*n each), D[0..7], tmp (5n), p, d, y, fv, dy, sc, the scalars (16),
     * then sig, a, pos, tmp of bdf_kinematic (4n) */
    double *w = s->work;
    double *J = w, *LU = w + (size_t)n * n;
    double *D[BDF_MAXK + 3];
    double *v0 = w + 2 * (size_t)n * n;
    for (int i = 0; i < BDF_MAXK + 3; ++i) D[i] = v0 + (size_t)i * n;
    double *tmp = v0 + 8 * (size_t)n;
    double *p = tmp + 5 * (size_t)n, *d = p + n, *y = d + n, *fv = y + n, *dy = fv + n, *sc = dy + n;
    double *q = sc + n;  /* BQ_N scalars */
    double *ksig = q + 16, *ka = ksig + n, *kpos = ka + n, *ktmp = kpos + n;  /* bdf_kinematic */
    int *piv = s->iwork;
    long max_steps = s->max_steps > 0 ? s->max_steps : BG_ODE_DEFAULT_MAX_STEPS;
    double t_stop = s->overshoot ? fmax(t1, s->t_end) : t1;
    double hmax = s->max_step > 0.0 ? s->max_step : HUGE_VAL;
    const double newton_tol = fmax(10.0 * DBL_EPSILON / s->rtol, 0.03);
    int rc;

    const int mine = q[BQ_TAG] == BDF_TAG || q[BQ_TAG] == BDF_TAG_J;
    const int has_cont = q[BQ_TAG] == BDF_TAG;
    int jac_ok = mine && q[BQ_JAC] != 0.0;  /* J holds a Jacobian of this model (maybe stale) */
    int lu_ok = jac_ok && q[BQ_LU] != 0.0;
    double c_lu = q[BQ_CLU];
    /* the Newton contraction rate seen so far (1: unknown), CVODE's crate: with it,
     * one iteration may suffice */
    double crate = jac_ok && q[BQ_CRATE] > 0.0 ? q[BQ_CRATE] : 1.0;
    int nk = jac_ok ? (int)q[BQ_NK] : 0;  /* kinematic rows of J (bdf_kinematic) */
    int k, n_equal, raise_block = 0;
    double t, h;
    if (has_cont && s->cont_valid && s->t_prev <= t0 && t0 <= s->t_a) {
        t = s->t_a;
        k = (int)q[BQ_ORDER];
        n_equal = (int)q[BQ_NEQUAL];
        h = q[BQ_H];
        if (t1 <= t) {
            bdf_interp(n, k, (t1 - t) / h, D, x);
            return BG_ODE_OK;
        }
    } else if (BDF_REANCHOR && has_cont && s->t_prev <= t0 && t0 <= s->t_a && bdf_reanchor(s, q, D, tmp, t0, x)) {
        /* the inputs (or the parameters) changed at t0, on the last step: the
         * kept polynomial is still the past of this solution (x is continuous),
         * so the steps go on at the same order from t0 (a jump of dx/dt shows
         * in the error estimate, which then cuts the step and the order) */
        t = t0;
        k = (int)q[BQ_ORDER];
        h = q[BQ_H];
        /* D[0..k] are differences on an equal grid (by construction): the order
         * and step may change after one step; not to order k+1 before
         * D[k+1], D[k+2] are again differences of steps taken */
        n_equal = k;
        raise_block = k + 2;
        /* the new dx/dt at t0 (the inputs changed): the polynomial's slope
         * there, sum_j D[j] / (j h), is replaced by it (a linear term added:
         * D[1] only), so that the history has no kink at t0 */
        s->n_rhs++;
        rc = classify(s, f(ctx, t0, x, fv), t0, 1);
        if (rc) return rc;
        if (!all_finite(n, fv)) { s->t_fail = t0; return BG_ODE_NONFINITE; }
        for (int i = 0; i < n; ++i) {
            double slope = 0.0;
            for (int j = 1; j <= k; ++j) slope += D[j][i] / j;
            D[1][i] += h * fv[i] - slope;
        }
    } else {
        t = t0;
        memcpy(D[0], x, (size_t)n * sizeof(double));
        s->n_rhs++;
        rc = classify(s, f(ctx, t0, x, fv), t0, 1);
        if (rc) return rc;
        if (!all_finite(n, fv)) { s->t_fail = t0; return BG_ODE_NONFINITE; }
        h = s->h > 0.0 ? s->h : initial_step(s, f, ctx, t, x, fv, fmin(hmax, t_stop - t0), 1, y, dy);
        h = fmin(fmin(h, hmax), t_stop - t0);
        for (int i = 0; i < n; ++i) D[1][i] = h * fv[i];
        for (int j = 2; j < BDF_MAXK + 3; ++j) memset(D[j], 0, (size_t)n * sizeof(double));
        k = 1;
        n_equal = 0;
        q[BQ_NSTEP] = 0.0;
    }
    q[BQ_TAG] = 0.0;  /* until the continuation is consistent again */
    s->cont_valid = s->f0_valid = s->dense_valid = 0;
    int jac_current = 0, n_fail = 0, n_err_fail = 0;
    double h_free = 0.0;
    long steps = 0;

    for (;;) {
        if (steps++ >= max_steps) { s->t_fail = t; return BG_ODE_TOO_MANY_STEPS; }
        /* the step may not pass t_stop nor exceed hmax */
        double hnew = h;
        if (hnew > hmax) hnew = hmax;
        h_free = 0.0;
        if (t + hnew > t_stop || t + 1.0001 * hnew >= t_stop) {
            h_free = hnew;  /* the step it would have been */
            hnew = t_stop - t;
        }
        if (hnew != h) {
            bdf_rescale(n, k, hnew / h, D, tmp);
            h = hnew;
            n_equal = 0;
        }
        if (step_too_small(t, h)) { s->t_fail = t; return BG_ODE_STEP_TOO_SMALL; }
        const double tn = (t + h >= t_stop) ? t_stop : t + h;
        const double alpha = (1.0 - bdf_kappa[k]) * bdf_gamma(k);
        const double c = h / alpha;
        for (int i = 0; i < n; ++i) {
            double acc = 0.0, ps = 0.0, g = 0.0;
            for (int j = 0; j <= k; ++j) acc += D[j][i];
            for (int j = 1; j <= k; ++j) { g += 1.0 / j; ps += g * D[j][i]; }
            p[i] = acc;
            tmp[i] = ps / alpha;  /* psi / alpha */
            sc[i] = s->atol + s->rtol * fabs(acc);
        }
        if (!jac_ok) {
            rc = bdf_jacobian(s, f, jac, ctx, t, D[0], J, y, fv, dy);
            if (rc != 0) { rc = classify(s, rc, t, 1); return rc ? rc : BG_ODE_NONFINITE; }
            nk = bdf_kinematic(n, J, ksig, ka, kpos);
            if (s->stiff_detect) q[BQ_RHO] = spectral_radius(n, J, y, dy);
#ifdef BDF_DEBUG
            fprintf(stderr, "jacobian at t=%g: %d kinematic rows of %d\n", t, nk, n);
#endif
            jac_ok = jac_current = 1;
            lu_ok = 0;
            crate = 1.0;
        }
        if (!lu_ok || fabs(c / c_lu - 1.0) > BDF_LU_DRIFT) {
            bdf_build(n, nk, c, J, ksig, ka, kpos, LU);
#ifdef BDF_DEBUG
            bdf_n_lu++;
#endif
            if (lu_factor(n - nk, LU, piv)) {
                lu_ok = 0;
                s->n_rejected++;
                if (++n_fail > BG_ODE_MAX_SOFT_RETRIES) { s->t_fail = t; return BG_ODE_SINGULAR; }
                bdf_rescale(n, k, 0.5, D, tmp);
                h *= 0.5;
                n_equal = 0;
                continue;
            }
            lu_ok = 1;
            c_lu = c;
        }
        /* simplified Newton for d */
        memcpy(y, p, (size_t)n * sizeof(double));
        memset(d, 0, (size_t)n * sizeof(double));
        int converged = 0, it;
        double dy_old = 0.0, rate = -1.0;
        for (it = 0; it < BDF_NEWTON_MAXIT; ++it) {
            s->n_rhs++;
            int r_ = f(ctx, tn, y, fv);
            if (r_ != 0) {
                rc = classify(s, r_, tn, 0);
                if (rc) return rc;
                break;
            }
            for (int i = 0; i < n; ++i) dy[i] = c * fv[i] - tmp[i] - d[i];
            bdf_solve(n, nk, c_lu, J, ksig, ka, kpos, LU, piv, dy, ktmp);
            double dn = bdf_norm(s, dy, sc);
            if (!isfinite(dn)) break;
            if (it > 0) {
                rate = dn / dy_old;
                crate = fmax(0.3 * crate, rate);
                if (rate >= 1.0 || pow(rate, BDF_NEWTON_MAXIT - it) / (1.0 - rate) * dn > newton_tol) break;
            }
            for (int i = 0; i < n; ++i) { y[i] += dy[i]; d[i] += dy[i]; }
            const double cr = fmin(crate, 0.9);
            if (dn == 0.0 || cr / (1.0 - cr) * dn < newton_tol) { converged = 1; ++it; break; }
            dy_old = dn;
        }
        if (!converged) {
#ifdef BDF_DEBUG
            fprintf(stderr, "newton fail t=%g h=%g k=%d it=%d rate=%g jc=%d c/clu=%g\n", t, h, k, it, rate, jac_current, c / c_lu);
#endif
            s->n_rejected++;
            if (++n_fail > BG_ODE_MAX_SOFT_RETRIES) { s->t_fail = t; return BG_ODE_NONFINITE; }
            /* the same step again: with the LU for this c, then with a fresh Jacobian */
            if (c != c_lu) { lu_ok = 0; continue; }
            if (!jac_current) { jac_ok = 0; continue; }
            bdf_rescale(n, k, 0.5, D, tmp);
            h *= 0.5;
            n_equal = 0;
            continue;
        }
        /* error estimate */
        const double safety = 0.9 * (2 * BDF_NEWTON_MAXIT + 1) / (2 * BDF_NEWTON_MAXIT + it + 1);
        for (int i = 0; i < n; ++i) {
            sc[i] = s->atol + s->rtol * fmax(fabs(D[0][i]), fabs(y[i]));
            dy[i] = bdf_err_const(k) * d[i];
        }
        double en = bdf_norm(s, dy, sc);
        if (!all_finite(n, y)) en = HUGE_VAL;
        if (en > 1.0) {
#ifdef BDF_DEBUG
            fprintf(stderr, "err reject t=%g h=%g k=%d en=%g\n", t, h, k, en);
#endif
            s->n_rejected++;
            double fac = en == HUGE_VAL ? 0.2 : fmax(0.2, safety * pow(en, -1.0 / (k + 1)));
            /* repeated failures (CVODE's rule; also where order k is unstable for
             * the step, near the imaginary axis for k >= 3): one order less */
            if (++n_err_fail >= 2 && k > 2) --k;
            bdf_rescale(n, k, fac, D, tmp);
            h *= fac;
            n_equal = 0;
            continue;
        }
        /* accepted */
        n_fail = n_err_fail = 0;
        s->n_accepted++;
        double t_old = t;
        t = tn;
        for (int i = 0; i < n; ++i) {
            D[k + 2][i] = d[i] - D[k + 1][i];
            D[k + 1][i] = d[i];
        }
        for (int j = k; j >= 0; --j)
            for (int i = 0; i < n; ++i) D[j][i] += D[j + 1][i];
        jac_current = 0;
        n_equal++;
        raise_block--;
        int done = t >= t1;
        if (done) {
            /* x(t1) before any change of the step or the order */
            if (t == t1) memcpy(x, D[0], (size_t)n * sizeof(double));
            else bdf_interp(n, k, (t1 - t) / h, D, x);
        }
        if (n_equal >= k + 1) {
            /* order and step for the next steps: orders k-1, k, k+1 */
            double em = HUGE_VAL, ep = HUGE_VAL;
            if (k > 1) {
                for (int i = 0; i < n; ++i) dy[i] = bdf_err_const(k - 1) * D[k][i];
                em = bdf_norm(s, dy, sc);
            }
            if (k < BDF_KMAX && raise_block <= 0) {
                for (int i = 0; i < n; ++i) dy[i] = bdf_err_const(k + 1) * D[k + 2][i];
                ep = bdf_norm(s, dy, sc);
            }
            double fm = k > 1 ? (em > 0.0 ? pow(em, -1.0 / k) : 10.0) : 0.0;
            double f0 = en > 0.0 ? pow(en, -1.0 / (k + 1)) : 10.0;
            double fp = k < BDF_KMAX && raise_block <= 0 ? (ep > 0.0 ? pow(ep, -1.0 / (k + 2)) : 10.0) : 0.0;
            int dk = 0;
            double best = f0;
            if (fm > best) { best = fm; dk = -1; }
            if (fp > best) { best = fp; dk = 1; }
            double fac = fmin(10.0, safety * best);
            if (dk != 0 || fac < 1.0 || fac >= 1.2) {
                k += dk;
                bdf_rescale(n, k, fac, D, tmp);
                h *= fac;
                n_equal = 0;
            }
        }
        if (s->stiff_detect) {
            /* bg_ode_auto: still stiff at this step?  (see bg_solvers.h) */
            q[BQ_NSTEP] += 1.0;
            const double hn = done && h_free > h ? h_free : h;
            int lost = 0;
            if (s->trial && q[BQ_NSTEP] >= AUTO_TRIAL_STEPS && t > s->win_t) {
                /* the trial's verdict: evaluations per simulated second */
                const double cost = (double)(s->n_rhs - s->win_rhs) / (t - s->win_t);
                s->trial = 0;
#ifdef AUTO_DEBUG
                fprintf(stderr, "trial verdict t=%g: BDF %g / s, DOP853 %g / s\n", t, cost, s->cost_dop);
#endif
                if (cost >= s->cost_dop) {
                    lost = 1;
                    s->calm_hits = AUTO_BACK_HITS;
                }
            }
            if (lost || (q[BQ_NSTEP] >= AUTO_BACK_MIN_STEPS && hn * q[BQ_RHO] < AUTO_BACK)) {
                if (lost || ++s->calm_hits >= AUTO_BACK_HITS) {
                    /* every return to DOP853 makes the next trial 4 times rarer:
                     * no ping-pong on models at the edge (fast but not stiff) */
                    if (s->trial_wait < 100000000L) s->trial_wait *= 4;
#ifdef AUTO_DEBUG
                    fprintf(stderr, "BDF back t=%g: lost %d h %g rho %g done %d\n", t, lost, hn, q[BQ_RHO], done);
#endif
                    s->calm_hits = 0;
                    s->stiff = 0;
                    if (s->stiff_detect == 2 && !done) {
                        /* DOP853 from t on: hand back x(t), keep the Jacobian */
                        memcpy(x, D[0], (size_t)n * sizeof(double));
                        s->t_switch = t;
                        s->h = 0.0;
                        bdf_keep(q, c_lu, lu_ok, jac_ok, crate, nk, BDF_TAG_J);
                        return BG_ODE_SWITCH;
                    }
                }
            } else {
                s->calm_hits = 0;
            }
        }
        if (done) {
            /* a last step cut short to end on t1 (inputs that change at every
             * communication point): the next call starts from the step it
             * would have been, not from the remainder */
            if (h_free > h) {
                bdf_rescale(n, k, h_free / h, D, tmp);
                h = h_free;
                n_equal = 0;
            }
            s->t_prev = t_old;
            s->t_a = t;
            s->h_a = t - t_old;
            s->h = h;
            q[BQ_ORDER] = k;
            q[BQ_NEQUAL] = n_equal;
            q[BQ_H] = h;
            bdf_keep(q, c_lu, lu_ok, jac_ok, crate, nk, BDF_TAG);
            s->cont_valid = 1;
            return BG_ODE_OK;
        }
    }
}

/* ----------------------------------------------------------------------
 * BDF while the inputs are held, DOP853 in a call that follows a change
 * ---------------------------------------------------------------------- */
/* A new window of `method` from t: DOP853's cost over its window so far is
 * kept when BDF takes over (what a trial of BDF is compared with). */
static void auto_window(bg_ode *s, double t, int method)
{
    if (method == BG_ODE_BDF)
        s->cost_dop = t > s->win_t ? (double)(s->n_rhs - s->win_rhs) / (t - s->win_t) : HUGE_VAL;
    s->win_t = t;
    s->win_rhs = s->n_rhs;
    s->stiff_hits = s->calm_hits = s->warm_hits = s->cool_hits = 0;
}

int bg_ode_auto(bg_ode *s, bg_ode_rhs f, void *ctx, double t0, double t1, double *x)
{
    const int n = s->n;
    if (n <= 0 || !(t1 > t0)) return BG_ODE_OK;
    const size_t off = AUTO_BDF_OFFSET((size_t)n);
    double *q = s->work + off + 2 * (size_t)n * n + 19 * (size_t)n;  /* bg_ode_bdf's scalars */
    const int first = s->n_accepted == 0 && s->n_rejected == 0;
    if (first || s->trial_wait <= 0) {  /* (<= 0: _solver set to 4 during a run) */
        s->stiff = s->stiff_hits = s->calm_hits = s->warm_hits = s->cool_hits = s->trial = 0;
        s->trial_wait = AUTO_TRIAL_WAIT;
        s->auto_method = BG_ODE_DOP853;
        s->win_t = t0;
        s->win_rhs = s->n_rhs;
    }
    /* something changed at t0 (the inputs, most likely, at every step: a
     * sampled controller): one-step DOP853 for this call, without switching */
    const int changed = !first && !s->cont_valid && !s->f0_valid;
    int method = changed ? BG_ODE_DOP853 : s->stiff ? BG_ODE_BDF : BG_ODE_DOP853;
    if (method != s->auto_method) {
        /* the continuation belongs to the other method: a fresh start at t0 */
        s->cont_valid = s->f0_valid = 0;
        if (!changed) {
            s->h = 0.0;
            s->n_switches++;
            auto_window(s, t0, method);
        }
    }
    double t = t0;
    for (int guard = 0;; ++guard) {
        int rc;
        s->auto_method = method;
        s->stiff_detect = changed || guard > 50 ? 1 : 2;  /* no ping-pong within one call */
        if (method == BG_ODE_DOP853) {
            /* BDF's Jacobian is kept, its history is not */
            if (q[BQ_TAG] == BDF_TAG) q[BQ_TAG] = BDF_TAG_J;
            rc = bg_ode_dop853(s, f, ctx, t, t1, x);
        } else {
            double *w = s->work;
            s->work = w + off;
            rc = bg_ode_bdf(s, f, NULL, ctx, t, t1, x);
            s->work = w;
        }
        s->stiff_detect = 0;
        if (rc != BG_ODE_SWITCH) return rc;
        /* the test asked for the other method at t_switch (x = x(t_switch)) */
#ifdef AUTO_DEBUG
        fprintf(stderr, "switch at t=%g from %d: trial %d cost_dop %g rhs %ld win %g/%ld wait %ld\n", s->t_switch, method, s->trial, s->cost_dop, s->n_rhs, s->win_t, s->win_rhs, s->trial_wait);
#endif
        s->n_switches++;
        s->stiff_hits = s->calm_hits = 0;
        t = s->t_switch;
        method = method == BG_ODE_DOP853 ? BG_ODE_BDF : BG_ODE_DOP853;
        auto_window(s, t, method);
        s->cont_valid = s->f0_valid = 0;
        s->h = 0.0;
    }
}
