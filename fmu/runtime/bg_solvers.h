/*
 * bg_solvers.h -- the ODE integrators behind fmi2DoStep (Co-Simulation).
 *
 * One-step methods with embedded error control integrating dx/dt = f(t, x)
 * from t0 to t1: either EXACTLY to t1 (the last step is shortened or
 * stretched by at most 1 % so that it ends on t1, and t1 itself is returned),
 * or, for the Dormand-Prince methods with `overshoot`, past t1 with x(t1)
 * from the dense output (see bg_ode below):
 *
 *   bg_ode_dopri5 : Dormand-Prince 5(4), explicit, FSAL (Hairer's DOPRI5
 *                   coefficients and error estimator).
 *   bg_ode_dop853 : Dormand-Prince 8(5,3), explicit, order 8, FSAL (Hairer,
 *                   Norsett & Wanner's DOP853 coefficients and its combined
 *                   5th/3rd-order error estimate); for tight tolerances.
 *   bg_ode_bdf    : variable-order BDF (orders 1-5, NDF form), implicit, for
 *                   stiff models: the Jacobian (forward differences of f)
 *                   and the LU of the Newton matrix are reused over steps.
 *   bg_ode_rodas4 : RODAS4, a 6-stage L-stable stiffly accurate Rosenbrock
 *                   method of order 4(3) (Hairer & Wanner, Solving ODEs II,
 *                   sect. IV.7) using the analytic Jacobian df/dx and a
 *                   finite-difference df/dt.
 *
 * Error norm: sqrt(mean((err_i / (atol + rtol*max(|x0_i|, |x1_i|)))^2)) <= 1.
 * No dynamic allocation: the caller passes workspace of bg_ode_work_doubles(n)
 * doubles and n ints.
 */
#ifndef BG_SOLVERS_H
#define BG_SOLVERS_H

#include <stddef.h>

/* Return codes of the integrators. */
#define BG_ODE_OK 0
#define BG_ODE_MODEL_ERROR 1     /* f or the Jacobian returned an error code */
#define BG_ODE_STEP_TOO_SMALL 2  /* step size underflow                       */
#define BG_ODE_TOO_MANY_STEPS 3  /* max_steps accepted+rejected steps reached  */
#define BG_ODE_SINGULAR 4        /* Rosenbrock matrix I/(h*gamma) - J singular */
#define BG_ODE_NONFINITE 5       /* NaN/Inf in f at an accepted point           */

#define BG_ODE_DOPRI5 0
#define BG_ODE_RODAS4 1
#define BG_ODE_DOP853 2
#define BG_ODE_BDF 3
#define BG_ODE_AUTO 4

/* Callbacks return 0 on success, BG_ODE_RHS_SOFT when the values are not
 * finite (the integrator rejects the step and retries with a smaller one;
 * at an already accepted point this is fatal: BG_ODE_NONFINITE), or any other
 * nonzero code for a fatal model error (kept in bg_ode.model_status). */
#define BG_ODE_RHS_SOFT (-1)

/* f(t, x) -> dx. */
typedef int (*bg_ode_rhs)(void *ctx, double t, const double *x, double *dx);
/* df/dx at (t, x), row-major n*n; returns 0 or a model error code. */
typedef int (*bg_ode_jac)(void *ctx, double t, const double *x, double *dfdx);

typedef struct {
    int n;               /* number of states                                 */
    double rtol, atol;   /* tolerances                                       */
    double max_step;     /* upper bound of the internal step, <= 0: none     */
    double h;            /* in: suggested first step (<= 0: estimate it);
                            out: step size to try next time                  */
    long max_steps;      /* limit of internal steps per call (<= 0: 500000)  */
    /* statistics, accumulated over calls */
    long n_accepted, n_rejected, n_rhs, n_jac;
    /* diagnostics of the last failure */
    int model_status;    /* error code returned by f / jac                   */
    double t_fail;       /* time at which the failure happened               */
    /* first-same-as-last carried over calls (the Dormand-Prince methods): when f0 is
       not NULL, a successful call leaves f(t1, x(t1)) in f0 and sets
       f0_valid; a call that finds f0_valid set uses f0 as f(t0, x) instead of
       evaluating it (the caller clears f0_valid whenever t, x, the inputs or
       the parameters changed in between).  Every call clears it first.
       DOP853 leaves f0_valid clear when its last step ends exactly on t1: that
       evaluation would be wasted if the inputs change there, and the next
       call makes it when they do not (the same value, so the same results). */
    double *f0;          /* n doubles, owned by the caller, or NULL          */
    int f0_valid;
    /* workspace, owned by the caller */
    double *work;        /* bg_ode_work_doubles(n) doubles                   */
    int *iwork;          /* n ints                                           */
    /* Stepping past t1 (the Dormand-Prince methods): with overshoot set, the
       steps are not shortened to end on t1; x(t1) comes from the dense output
       of the step that passes t1 (order 4 for DOPRI5, 7 for DOP853), and the
       integrator's own point (t_a >= t1, kept in work) is the continuation:
       a call with cont_valid set whose t0 lies on the last step
       [t_prev, t_a] goes on from there (or only interpolates when t1 <= t_a),
       ignoring x.  No step ends after max(t1, t_end) (HUGE_VAL: no bound).  The caller
       clears cont_valid (and f0_valid) whenever t, x, the inputs, the
       parameters or the tolerances changed in between.  Without overshoot
       every call ends on t1 exactly (and leaves a continuation at t1). */
    int overshoot;       /* in                                               */
    double t_end;        /* in: no step beyond max(t1, t_end), see above     */
    int cont_valid;      /* in/out                                           */
    int dense_valid;     /* out: the dense output of the last step is kept   */
    double t_a, t_prev, h_a;  /* out: the continuation's point, last step  */
    /* stiffness detection (bg_ode_auto; zero-initialise, reset with the
       statistics).  stiff_detect: 0 off, 1 test only, 2 test and return
       BG_ODE_SWITCH at an accepted interior point t_switch (x holds x(t_switch)). */
    int stiff_detect;    /* in                                               */
    int stiff;           /* in/out: the model was found stiff (BDF's regime) */
    int stiff_hits, calm_hits;  /* consecutive test outcomes                 */
    int warm_hits, cool_hits, trial;  /* the trial of BDF (see bg_ode_auto)  */
    long trial_wait, win_rhs;
    double win_t, cost_dop;
    long n_switches;     /* statistics: method switches of bg_ode_auto       */
    int auto_method;     /* the method bg_ode_auto ran last (BG_ODE_*)       */
    double t_switch;     /* out                                              */
} bg_ode;

/* Internal: the stiffness test asks for the other method (see stiff_detect). */
#define BG_ODE_SWITCH 99

size_t bg_ode_work_doubles(int n);

int bg_ode_dopri5(bg_ode *s, bg_ode_rhs f, void *ctx,
                  double t0, double t1, double *x);

int bg_ode_dop853(bg_ode *s, bg_ode_rhs f, void *ctx,
                  double t0, double t1, double *x);

int bg_ode_rodas4(bg_ode *s, bg_ode_rhs f, bg_ode_jac jac, void *ctx,
                  double t0, double t1, double *x);

/* Variable-order BDF (NDF form, orders 1..5) for stiff models, with a
 * simplified Newton iteration reusing the Jacobian and its LU over many steps
 * and calls.  jac may be NULL: forward differences of f (n evaluations per
 * Jacobian).  Steps past t1 with `overshoot` like the Dormand-Prince methods
 * (x(t1) from the interpolating polynomial); a call with cont_valid set whose
 * t0 lies on the last step goes on with the kept history (in work). */
int bg_ode_bdf(bg_ode *s, bg_ode_rhs f, bg_ode_jac jac, void *ctx,
               double t0, double t1, double *x);

/* Automatic stiffness switching (LSODA-like, own rules):
 *  - DOP853 first.  On DOP853's accepted steps, Hairer's test: with the
 *    stage at c = 1 (y12, f12) and the new point (x1, f(x1)),
 *    |h lambda| ~ h ||f(x1) - f12|| / ||x1 - y12||; above 4 (DOP853's
 *    stability boundary is about 6, where a stability-bound step controller
 *    oscillates between about 4.9 and 6.9) on 15 tests (x4 after each
 *    return to DOP853, like the trial's 20) without 6 calm ones in between,
 *    the model is stiff: BDF from that point.
 *  - A trial: the same estimate above 1 on 20 tests (x4 after each return
 *    to DOP853) without 6 below in between: the stiff modes keep DOP853's
 *    steps short, though accuracy-bound and not at the boundary (the robots
 *    under PD control).  BDF from there; after 40 BDF steps its evaluations
 *    per simulated second (the Jacobian and start-up included) are compared
 *    with DOP853's over its last stretch: BDF stays if it is cheaper.
 *  - On BDF: rho ~ the spectral radius of each new Jacobian (power
 *    iteration, no evaluations of f).  When BDF's next step h satisfies
 *    h rho < 0.5 (DOP853's stability limit would allow a step 12 times
 *    larger) on 40 consecutive steps, at least 20 steps after the switch,
 *    the model is no longer stiff: DOP853 from that point.
 *  - A call that starts after a change (cont_valid and f0_valid clear: new
 *    inputs at every communication point, a sampled controller) runs DOP853
 *    whatever the regime (a multistep method restarts badly); the test
 *    still runs, and the next call with held inputs uses the regime's method.
 * Switches are counted in n_switches.  Keeps both workspaces
 * (bg_ode_work_doubles is sized for it). */
int bg_ode_auto(bg_ode *s, bg_ode_rhs f, void *ctx, double t0, double t1, double *x);

/* Human-readable text of a BG_ODE_* code. */
const char *bg_ode_strerror(int code);

#endif
