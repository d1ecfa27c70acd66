/*
 * Hand-written model C following bondgraph/codegen/bg_model.h:
 * a damped harmonic oscillator as a bond graph, Se(F) -- 1 -- I, C, R:
 *
 *   d(mass.p)/dt   = F - spring.q / spring.C - damper.R * mass.p / mass.I
 *   d(spring.q)/dt = mass.p / mass.I
 *   position       = spring.q
 *
 * i.e. m x'' + c x' + k x = F with m = mass.I, c = damper.R, k = 1/spring.C.
 */
#include <math.h>
#include "bg_model.h"
#include "bg_linalg.h"

const int bg_nx = 2, bg_nu = 1, bg_ny = 1, bg_np = 3;
const int bg_work_size = 1;
const char *const bg_state_names[] = {"mass.p", "spring.q"};
const char *const bg_input_names[] = {"F"};
const char *const bg_output_names[] = {"position"};
const char *const bg_param_names[] = {"mass.I", "spring.C", "damper.R"};
const double bg_param_defaults[] = {1.0, 0.1, 0.5};
const double bg_input_defaults[] = {0.0};
const double bg_state_initial[] = {0.0, 1.0};

static int finite2(const double *v, int n)
{
    for (int i = 0; i < n; ++i)
        if (!isfinite(v[i])) return 0;
    return 1;
}

int bg_derivatives(double t, const double *x, const double *u, const double *p,
                   double *dx, double *work)
{
    (void)t; (void)work;
    const double I = p[0], C = p[1], R = p[2];
    const double v = x[0] / I;
    dx[0] = u[0] - x[1] / C - R * v;
    dx[1] = v;
    return finite2(dx, 2) ? BG_OK : BG_ERR_NAN;
}

int bg_outputs(double t, const double *x, const double *u, const double *p,
               double *y, double *work)
{
    (void)t; (void)u; (void)p; (void)work;
    y[0] = x[1];
    return finite2(y, 1) ? BG_OK : BG_ERR_NAN;
}

int bg_jacobian(double t, const double *x, const double *u, const double *p,
                double *dfdx, double *dfdu, double *dydx, double *dydu,
                double *work)
{
    (void)t; (void)x; (void)u; (void)work;
    const double I = p[0], C = p[1], R = p[2];
    if (dfdx) {
        dfdx[0] = -R / I; dfdx[1] = -1.0 / C;
        dfdx[2] = 1.0 / I; dfdx[3] = 0.0;
        if (!finite2(dfdx, 4)) return BG_ERR_NAN;
    }
    if (dfdu) { dfdu[0] = 1.0; dfdu[1] = 0.0; }
    if (dydx) { dydx[0] = 0.0; dydx[1] = 1.0; }
    if (dydu) { dydu[0] = 0.0; }
    return BG_OK;
}
