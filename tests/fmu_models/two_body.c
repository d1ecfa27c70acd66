/*
 * Hand-written model C following bondgraph/codegen/bg_model.h:
 * two masses on springs in relative coordinates, which gives a 2x2 mass
 * matrix solved with bg_lu_solve inside bg_derivatives:
 *
 *   T = m1 v0^2 / 2 + m2 (v0 + v1)^2 / 2,   V = k1 q0^2 / 2 + k2 q1^2 / 2
 *   M = [[m1 + m2, m2], [m2, m2]],  M dv/dt = [-k1 q0, -k2 q1],  dq/dt = v
 *
 * det M = m1 m2, so M is singular for m1 = 0 (or m2 = 0).
 * Output x2 = q0 + q1, the absolute position of the second mass.
 */
#include <math.h>
#include "bg_model.h"
#include "bg_linalg.h"

const int bg_nx = 4, bg_nu = 0, bg_ny = 1, bg_np = 4;
const int bg_work_size = 8;
const char *const bg_state_names[] = {"link1.q[0]", "link1.q[1]", "link1.v[0]", "link1.v[1]"};
const char *const bg_input_names[] = {0};
const char *const bg_output_names[] = {"x2"};
const char *const bg_param_names[] = {"m1", "m2", "k1", "k2"};
const double bg_param_defaults[] = {1.0, 0.5, 4.0, 2.0};
const double bg_input_defaults[] = {0.0};
const double bg_state_initial[] = {0.1, 0.2, 0.0, 0.0};

static void mass_matrix(const double *p, double *M)
{
    M[0] = p[0] + p[1]; M[1] = p[1];
    M[2] = p[1];        M[3] = p[1];
}

int bg_derivatives(double t, const double *x, const double *u, const double *p,
                   double *dx, double *work)
{
    (void)t; (void)u;
    double *M = work; /* 4 doubles */
    int piv[2];
    mass_matrix(p, M);
    dx[0] = x[2];
    dx[1] = x[3];
    dx[2] = -p[2] * x[0];
    dx[3] = -p[3] * x[1];
    int rc = bg_lu_solve(2, M, dx + 2, piv);
    if (rc == 1) return BG_ERR_SINGULAR;
    if (rc != 0) return BG_ERR_NAN;
    for (int i = 0; i < 4; ++i)
        if (!isfinite(dx[i])) return BG_ERR_NAN;
    return BG_OK;
}

int bg_outputs(double t, const double *x, const double *u, const double *p,
               double *y, double *work)
{
    (void)t; (void)u; (void)p; (void)work;
    y[0] = x[0] + x[1];
    return isfinite(y[0]) ? BG_OK : BG_ERR_NAN;
}

int bg_jacobian(double t, const double *x, const double *u, const double *p,
                double *dfdx, double *dfdu, double *dydx, double *dydu,
                double *work)
{
    (void)t; (void)x; (void)u; (void)dfdu; (void)dydu;
    if (dfdx) {
        /* rows 2,3: M^-1 diag(-k1, -k2), one column at a time */
        for (int i = 0; i < 16; ++i) dfdx[i] = 0.0;
        dfdx[0 * 4 + 2] = 1.0;
        dfdx[1 * 4 + 3] = 1.0;
        for (int j = 0; j < 2; ++j) {
            double *M = work, b[2] = {0.0, 0.0};
            int piv[2];
            mass_matrix(p, M);
            b[j] = -p[2 + j];
            int rc = bg_lu_solve(2, M, b, piv);
            if (rc == 1) return BG_ERR_SINGULAR;
            if (rc != 0) return BG_ERR_NAN;
            dfdx[2 * 4 + j] = b[0];
            dfdx[3 * 4 + j] = b[1];
        }
    }
    if (dydx) { dydx[0] = 1.0; dydx[1] = 1.0; dydx[2] = 0.0; dydx[3] = 0.0; }
    return BG_OK;
}
