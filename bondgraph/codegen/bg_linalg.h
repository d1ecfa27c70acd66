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

#endif
