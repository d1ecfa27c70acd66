/*
 * bg_fmu.c -- FMI 2.0 Model Exchange and Co-Simulation runtime for bondgraph
 * models.
 *
 * Takes in: a generated model C file that implements bg_model.h, and the
 * generated bg_fmu_config.h (GUID, sizes, start values, value references).
 * Gives: every fmi2* function of FMI 2.0.  Co-Simulation integrates with the
 * embedded solvers of bg_solvers.c (Dormand-Prince 5(4), DOP853 or RODAS4).
 *
 * Value references use one numbering for all types (see bg_fmu_config.h and
 * docs/fmu.md):  states, der(states), inputs, outputs, parameters, then the
 * solver settings _rtol, _atol, _max_step (Real) and _solver, _n_steps
 * (Integer).
 *
 * Errors: invalid arguments return fmi2Error and log a message but leave the
 * instance usable; a failure of the model equations (singular mass matrix,
 * NaN) returns fmi2Error and puts the instance into the error state, from
 * which fmi2SetFMUstate, fmi2Reset and fmi2FreeInstance recover.
 */
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"

#include "bg_fmu_config.h"
#include "bg_model.h"
#include "bg_solvers.h"

/* The compiled-in GUID, exported so that tools can compare it with the XML. */
FMI2_Export const char bg_fmu_guid[] = BG_FMU_GUID;

/* ------------------------------------------------------------------ */
/* instance                                                            */
/* ------------------------------------------------------------------ */

enum {
    M_INSTANTIATED = 1 << 0,
    M_INIT = 1 << 1,
    M_EVENT = 1 << 2,
    M_CONT = 1 << 3,
    M_STEP_COMPLETE = 1 << 4,
    M_STEP_FAILED = 1 << 5,
    M_TERMINATED = 1 << 6,
    M_ERROR = 1 << 7
};
#define M_ANY 0xff

/* a currentCommunicationPoint within this relative distance of the FMU time
 * is the FMU time (the rounding of an importer's k*dt; see fmi2DoStep) */
#define BG_FMU_SAME_TIME 1e-12

enum { LOG_ERROR = 1, LOG_WARNING = 2, LOG_CALLS = 4 };
static const char *const log_category_names[] = {"logStatusError", "logStatusWarning",
                                                 "logCalls"};
#define N_LOG_CATEGORIES 3

/* scalars of the FMU state, followed by x, u, p */
enum {
    S_T, S_RTOL, S_ATOL, S_MAX_STEP, S_H, S_SOLVER, S_MODE, S_N_STEPS,
    S_STOP_DEFINED, S_STOP_TIME, S_LAST_TIME, S_COUNT
};

typedef struct {
    fmi2CallbackFunctions cb;
    char *name;
    fmi2Type type;
    unsigned log_mask;       /* categories enabled by fmi2SetDebugLogging */

    /* the FMU state */
    double t, rtol, atol, max_step, h;
    int solver, mode;
    long n_steps;
    int stop_defined;
    double stop_time, last_time;
    double *x, *u, *p;

    /* derived values and scratch */
    double *dx, *y, *work, *jac, *xs;
    int dx_valid, y_valid;
    fmi2Status last_step_status;
    bg_ode ode;
} Inst;

typedef struct {
    uint64_t magic;
    uint64_t guid_hash;
    uint64_t ndata;
    double data[];
} Snapshot;

#define SNAPSHOT_MAGIC 0x32545346474bULL /* "KGFST2" */

/* Serialized state: four header words, then the doubles of pack().
 * The checksum (FNV-1a over the GUID hash and every byte of the body) is
 * verified, and the body is checked for sane values, before anything is
 * applied: a refused state leaves the instance as it was. */
enum { SER_MAGIC, SER_GUID, SER_NDATA, SER_CHECKSUM, SER_HEAD };

static const double state_start[BG_FMU_NX + 1] = BG_FMU_STATE_START;
static const double state_nominal[BG_FMU_NX + 1] = BG_FMU_STATE_NOMINAL;
static const double input_start[BG_FMU_NU + 1] = BG_FMU_INPUT_START;
static const double param_start[BG_FMU_NP + 1] = BG_FMU_PARAM_START;

static uint64_t guid_hash(void)
{
    uint64_t h = 1469598103934665603ULL;
    for (const char *s = BG_FMU_GUID; *s; ++s) {
        h ^= (unsigned char)*s;
        h *= 1099511628211ULL;
    }
    return h;
}

static size_t state_doubles(void) { return S_COUNT + BG_FMU_NX + BG_FMU_NU + BG_FMU_NP; }

static uint64_t body_checksum(const unsigned char *bytes, size_t n)
{
    uint64_t h = 1469598103934665603ULL ^ guid_hash();
    for (size_t i = 0; i < n; ++i) {
        h ^= bytes[i];
        h *= 1099511628211ULL;
    }
    return h;
}

/* the FMI states an instance of the given type can be in */
static int valid_mode(double m, fmi2Type type)
{
    const int common = M_INSTANTIATED | M_INIT | M_TERMINATED | M_ERROR;
    const int mask = common | (type == fmi2ModelExchange ? (M_EVENT | M_CONT)
                                                          : (M_STEP_COMPLETE | M_STEP_FAILED));
    for (int bit = 1; bit <= M_ERROR; bit <<= 1)
        if (m == (double)bit) return (bit & mask) != 0;
    return 0;
}

/* NULL when the doubles of a state (as written by pack) can be applied, else
 * what is wrong with them */
static const char *check_packed(const double *d, fmi2Type type)
{
    for (size_t i = 0; i < state_doubles(); ++i)
        if (!isfinite(d[i])) return "it contains a non-finite number";
    if (!valid_mode(d[S_MODE], type)) return "the FMI state is not valid for this instance";
    if (d[S_SOLVER] != BG_ODE_DOPRI5 && d[S_SOLVER] != BG_ODE_RODAS4 && d[S_SOLVER] != BG_ODE_DOP853
        && d[S_SOLVER] != BG_ODE_BDF && d[S_SOLVER] != BG_ODE_AUTO)
        return "the solver setting is not valid";
    if (!(d[S_RTOL] > 0.0) || !(d[S_ATOL] > 0.0) || d[S_MAX_STEP] < 0.0 || d[S_H] < 0.0)
        return "a solver tolerance or step size is out of range";
    if (d[S_N_STEPS] < 0.0 || d[S_N_STEPS] > 9.0e15 || d[S_N_STEPS] != floor(d[S_N_STEPS]))
        return "the step counter is not valid";
    if (d[S_STOP_DEFINED] != 0.0 && d[S_STOP_DEFINED] != 1.0)
        return "the stop-time flag is not valid";
    return NULL;
}

static const char *mode_name(int mode)
{
    switch (mode) {
    case M_INSTANTIATED: return "Instantiated";
    case M_INIT: return "Initialization Mode";
    case M_EVENT: return "Event Mode";
    case M_CONT: return "Continuous-Time Mode";
    case M_STEP_COMPLETE: return "Step Complete";
    case M_STEP_FAILED: return "Step Failed";
    case M_TERMINATED: return "Terminated";
    case M_ERROR: return "Error";
    default: return "unknown";
    }
}

/* ------------------------------------------------------------------ */
/* logging                                                             */
/* ------------------------------------------------------------------ */

static void logv(Inst *c, fmi2Status status, unsigned category, const char *fmt, va_list ap)
{
    if (!c || !c->cb.logger) return;
    /* errors and warnings are always reported; call traces only on request */
    if (category == LOG_CALLS && !(c->log_mask & LOG_CALLS)) return;
    char buf[1024];
    vsnprintf(buf, sizeof buf, fmt, ap);
    /* the logger takes a printf format: keep '%' out of the message */
    for (char *q = buf; *q; ++q)
        if (*q == '%') *q = ' ';
    const char *cat = category == LOG_ERROR ? log_category_names[0]
                    : category == LOG_WARNING ? log_category_names[1]
                    : log_category_names[2];
    c->cb.logger(c->cb.componentEnvironment, c->name ? c->name : "", status, cat, buf);
}

static void log_error(Inst *c, const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    logv(c, fmi2Error, LOG_ERROR, fmt, ap);
    va_end(ap);
}

static void log_warning(Inst *c, const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    logv(c, fmi2Warning, LOG_WARNING, fmt, ap);
    va_end(ap);
}

static void log_call(Inst *c, const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    logv(c, fmi2OK, LOG_CALLS, fmt, ap);
    va_end(ap);
}

static int allowed(Inst *c, const char *fn, int mask)
{
    if (!c) return 0;
    if (c->mode & mask) return 1;
    log_error(c, "%s: not allowed in state %s", fn, mode_name(c->mode));
    return 0;
}

#define CHECK(fn, mask)                                    \
    Inst *c = (Inst *)comp;                                \
    if (!c) return fmi2Error;                              \
    if (!allowed(c, fn, mask)) return fmi2Error;           \
    log_call(c, "%s", fn)

/* ------------------------------------------------------------------ */
/* evaluation of the model                                             */
/* ------------------------------------------------------------------ */

static const char *model_error_text(int rc)
{
    switch (rc) {
    case BG_ERR_SINGULAR: return "the mass matrix (or an algebraic-loop matrix) is singular";
    case BG_ERR_NAN: return "a non-finite value (NaN or Inf) was produced";
    default: return "unknown model error";
    }
}

static fmi2Status fail(Inst *c, const char *fn, const char *what, int rc)
{
    log_error(c, "%s: %s at t=%.17g: %s", fn, what, c->t, model_error_text(rc));
    c->mode = M_ERROR;
    return fmi2Error;
}

static int all_finite(int n, const double *v)
{
    for (int i = 0; i < n; ++i)
        if (!isfinite(v[i])) return 0;
    return 1;
}

static fmi2Status update_derivatives(Inst *c, const char *fn)
{
    if (c->dx_valid) return fmi2OK;
    int rc = bg_derivatives(c->t, c->x, c->u, c->p, c->dx, c->work);
    if (rc == BG_OK && !all_finite(BG_FMU_NX, c->dx)) rc = BG_ERR_NAN;
    if (rc != BG_OK) return fail(c, fn, "bg_derivatives", rc);
    c->dx_valid = 1;
    return fmi2OK;
}

static fmi2Status update_outputs(Inst *c, const char *fn)
{
    if (c->y_valid) return fmi2OK;
    int rc = bg_outputs(c->t, c->x, c->u, c->p, c->y, c->work);
    if (rc == BG_OK && !all_finite(BG_FMU_NY, c->y)) rc = BG_ERR_NAN;
    if (rc != BG_OK) return fail(c, fn, "bg_outputs", rc);
    c->y_valid = 1;
    return fmi2OK;
}

/* anything that changes t, x, u or p also drops what the Co-Simulation
 * solver carried over from the last step: the derivative at its end (FSAL)
 * and its continuation past the communication point */
static void invalidate(Inst *c)
{
    c->dx_valid = c->y_valid = 0;
    c->ode.f0_valid = c->ode.cont_valid = 0;
}

/* callbacks for the integrators: inputs and parameters are held constant */
static int ode_rhs(void *ctx, double t, const double *x, double *dx)
{
    Inst *c = (Inst *)ctx;
    int rc = bg_derivatives(t, x, c->u, c->p, dx, c->work);
    if (rc == BG_ERR_NAN) return BG_ODE_RHS_SOFT;
    if (rc != BG_OK) return rc;
    return all_finite(BG_FMU_NX, dx) ? 0 : BG_ODE_RHS_SOFT;
}

static int ode_jac(void *ctx, double t, const double *x, double *dfdx)
{
    Inst *c = (Inst *)ctx;
    int rc = bg_jacobian(t, x, c->u, c->p, dfdx, NULL, NULL, NULL, c->work);
    if (rc == BG_ERR_NAN) return BG_ODE_RHS_SOFT;
    return rc;
}

/* ------------------------------------------------------------------ */
/* memory                                                              */
/* ------------------------------------------------------------------ */

static void *alloc(Inst *c, size_t n, size_t size)
{
    return c->cb.allocateMemory(n > 0 ? n : 1, size);
}

static void set_defaults(Inst *c)
{
    c->t = 0.0;
    c->rtol = BG_FMU_DEFAULT_RTOL;
    c->atol = BG_FMU_DEFAULT_ATOL;
    c->max_step = BG_FMU_DEFAULT_MAX_STEP;
    c->h = 0.0;
    c->solver = BG_FMU_DEFAULT_SOLVER;
    c->mode = M_INSTANTIATED;
    c->n_steps = 0;
    c->stop_defined = 0;
    c->stop_time = 0.0;
    c->last_time = 0.0;
    for (int i = 0; i < BG_FMU_NX; ++i) c->x[i] = state_start[i];
    for (int i = 0; i < BG_FMU_NU; ++i) c->u[i] = input_start[i];
    for (int i = 0; i < BG_FMU_NP; ++i) c->p[i] = param_start[i];
    c->last_step_status = fmi2OK;
    invalidate(c);
}

static void pack(const Inst *c, double *d)
{
    d[S_T] = c->t;
    d[S_RTOL] = c->rtol;
    d[S_ATOL] = c->atol;
    d[S_MAX_STEP] = c->max_step;
    d[S_H] = c->h;
    d[S_SOLVER] = c->solver;
    d[S_MODE] = c->mode;
    d[S_N_STEPS] = (double)c->n_steps;
    d[S_STOP_DEFINED] = c->stop_defined;
    d[S_STOP_TIME] = c->stop_time;
    d[S_LAST_TIME] = c->last_time;
    double *v = d + S_COUNT;
    memcpy(v, c->x, sizeof(double) * BG_FMU_NX);
    memcpy(v + BG_FMU_NX, c->u, sizeof(double) * BG_FMU_NU);
    memcpy(v + BG_FMU_NX + BG_FMU_NU, c->p, sizeof(double) * BG_FMU_NP);
}

static void unpack(Inst *c, const double *d)
{
    c->t = d[S_T];
    c->rtol = d[S_RTOL];
    c->atol = d[S_ATOL];
    c->max_step = d[S_MAX_STEP];
    c->h = d[S_H];
    c->solver = (int)d[S_SOLVER];
    c->mode = (int)d[S_MODE];
    c->n_steps = (long)d[S_N_STEPS];
    c->stop_defined = (int)d[S_STOP_DEFINED];
    c->stop_time = d[S_STOP_TIME];
    c->last_time = d[S_LAST_TIME];
    const double *v = d + S_COUNT;
    memcpy(c->x, v, sizeof(double) * BG_FMU_NX);
    memcpy(c->u, v + BG_FMU_NX, sizeof(double) * BG_FMU_NU);
    memcpy(c->p, v + BG_FMU_NX + BG_FMU_NU, sizeof(double) * BG_FMU_NP);
    invalidate(c);
}

/* ------------------------------------------------------------------ */
/* common functions                                                    */
/* ------------------------------------------------------------------ */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean loggingOn,
                               size_t nCategories, const fmi2String categories[])
{
    CHECK("fmi2SetDebugLogging", M_ANY);
    if (nCategories == 0) {
        c->log_mask = loggingOn ? (LOG_ERROR | LOG_WARNING | LOG_CALLS) : 0;
        return fmi2OK;
    }
    if (!categories) {
        log_error(c, "fmi2SetDebugLogging: categories is NULL");
        return fmi2Error;
    }
    for (size_t i = 0; i < nCategories; ++i) {
        int found = 0;
        for (int k = 0; k < N_LOG_CATEGORIES; ++k) {
            if (categories[i] && strcmp(categories[i], log_category_names[k]) == 0) {
                if (loggingOn) c->log_mask |= 1u << k;
                else c->log_mask &= ~(1u << k);
                found = 1;
            }
        }
        if (!found) {
            log_error(c, "fmi2SetDebugLogging: unknown log category '%s'",
                      categories[i] ? categories[i] : "(null)");
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType,
                              fmi2String fmuGUID, fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions || !functions->allocateMemory || !functions->freeMemory) return NULL;
    /* a temporary instance only to log through the callbacks */
    Inst tmp;
    memset(&tmp, 0, sizeof tmp);
    tmp.cb = *functions;
    tmp.name = (char *)(instanceName ? instanceName : "");
    tmp.log_mask = loggingOn ? (LOG_ERROR | LOG_WARNING | LOG_CALLS) : 0;

    if (!instanceName || !*instanceName) {
        log_error(&tmp, "fmi2Instantiate: missing instance name");
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, BG_FMU_GUID) != 0) {
        log_error(&tmp, "fmi2Instantiate: GUID mismatch: the binary was built for %s "
                  "but the importer passed %s", BG_FMU_GUID, fmuGUID ? fmuGUID : "(null)");
        return NULL;
    }
    if (fmuType == fmi2ModelExchange && !BG_FMU_HAS_ME) {
        log_error(&tmp, "fmi2Instantiate: this FMU does not support Model Exchange");
        return NULL;
    }
    if (fmuType == fmi2CoSimulation && !BG_FMU_HAS_CS) {
        log_error(&tmp, "fmi2Instantiate: this FMU does not support Co-Simulation");
        return NULL;
    }
    if (fmuType != fmi2ModelExchange && fmuType != fmi2CoSimulation) {
        log_error(&tmp, "fmi2Instantiate: unknown fmuType %d", (int)fmuType);
        return NULL;
    }
    if (bg_nx != BG_FMU_NX || bg_nu != BG_FMU_NU || bg_ny != BG_FMU_NY || bg_np != BG_FMU_NP) {
        log_error(&tmp, "fmi2Instantiate: the model C (nx=%d nu=%d ny=%d np=%d) does not match "
                  "modelDescription.xml (nx=%d nu=%d ny=%d np=%d)", bg_nx, bg_nu, bg_ny, bg_np,
                  BG_FMU_NX, BG_FMU_NU, BG_FMU_NY, BG_FMU_NP);
        return NULL;
    }

    Inst *c = (Inst *)functions->allocateMemory(1, sizeof(Inst));
    if (!c) {
        log_error(&tmp, "fmi2Instantiate: out of memory");
        return NULL;
    }
    memset(c, 0, sizeof *c);
    c->cb = *functions;
    c->type = fmuType;
    c->log_mask = tmp.log_mask;
    size_t nlen = strlen(instanceName) + 1;
    c->name = (char *)alloc(c, nlen, 1);
    if (c->name) memcpy(c->name, instanceName, nlen);
    const int nx = BG_FMU_NX, nu = BG_FMU_NU, ny = BG_FMU_NY;
    c->x = (double *)alloc(c, (size_t)nx, sizeof(double));
    c->u = (double *)alloc(c, (size_t)nu, sizeof(double));
    c->p = (double *)alloc(c, (size_t)BG_FMU_NP, sizeof(double));
    c->dx = (double *)alloc(c, (size_t)nx, sizeof(double));
    c->y = (double *)alloc(c, (size_t)ny, sizeof(double));
    c->xs = (double *)alloc(c, (size_t)nx, sizeof(double));
    c->work = (double *)alloc(c, (size_t)(bg_work_size > 0 ? bg_work_size : 1), sizeof(double));
    c->jac = (double *)alloc(c, (size_t)(nx * nx + nx * nu + ny * nx + ny * nu), sizeof(double));
    c->ode.n = nx;
    c->ode.work = (double *)alloc(c, bg_ode_work_doubles(nx), sizeof(double));
    c->ode.iwork = (int *)alloc(c, (size_t)nx, sizeof(int));
    c->ode.f0 = (double *)alloc(c, (size_t)nx, sizeof(double));
    if (!c->name || !c->x || !c->u || !c->p || !c->dx || !c->y || !c->xs || !c->work
        || !c->jac || !c->ode.work || !c->ode.iwork || !c->ode.f0) {
        log_error(&tmp, "fmi2Instantiate: out of memory");
        fmi2FreeInstance(c);
        return NULL;
    }
    set_defaults(c);
    log_call(c, "fmi2Instantiate: %s, GUID %s", fmuType == fmi2ModelExchange
             ? "Model Exchange" : "Co-Simulation", BG_FMU_GUID);
    return c;
}

void fmi2FreeInstance(fmi2Component comp)
{
    Inst *c = (Inst *)comp;
    if (!c) return;
    fmi2CallbackFreeMemory fr = c->cb.freeMemory;
    void *blocks[] = {c->name, c->x, c->u, c->p, c->dx, c->y, c->xs, c->work, c->jac,
                      c->ode.work, c->ode.iwork, c->ode.f0};
    for (size_t i = 0; i < sizeof blocks / sizeof blocks[0]; ++i)
        if (blocks[i]) fr(blocks[i]);
    fr(c);
}

fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    CHECK("fmi2SetupExperiment", M_INSTANTIATED);
    if (!isfinite(startTime)) {
        log_error(c, "fmi2SetupExperiment: startTime is not finite");
        return fmi2Error;
    }
    if (stopTimeDefined && !(stopTime >= startTime)) {
        log_error(c, "fmi2SetupExperiment: stopTime %.17g is before startTime %.17g",
                  stopTime, startTime);
        return fmi2Error;
    }
    c->t = startTime;
    c->last_time = startTime;
    c->stop_defined = stopTimeDefined ? 1 : 0;
    c->stop_time = stopTimeDefined ? stopTime : 0.0;
    if (toleranceDefined && BG_FMU_HAS_CS) {
        if (tolerance > 0.0 && isfinite(tolerance)) c->rtol = tolerance;
        else log_warning(c, "fmi2SetupExperiment: ignoring tolerance %g", tolerance);
    }
    invalidate(c);
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component comp)
{
    CHECK("fmi2EnterInitializationMode", M_INSTANTIATED);
    c->mode = M_INIT;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component comp)
{
    CHECK("fmi2ExitInitializationMode", M_INIT);
    /* evaluate once so that a bad start point is reported here */
    fmi2Status st = update_derivatives(c, "fmi2ExitInitializationMode");
    if (st == fmi2OK) st = update_outputs(c, "fmi2ExitInitializationMode");
    if (st != fmi2OK) return st;
    c->last_time = c->t;
    c->mode = c->type == fmi2ModelExchange ? M_EVENT : M_STEP_COMPLETE;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component comp)
{
    CHECK("fmi2Terminate", M_INIT | M_EVENT | M_CONT | M_STEP_COMPLETE | M_STEP_FAILED
                           | M_TERMINATED | M_ERROR);
    if (c->type == fmi2CoSimulation)
        log_call(c, "fmi2Terminate: %ld accepted steps, %ld rejected, %ld evaluations of f, "
                 "%ld Jacobians, %ld switches between DOP853 and BDF", c->ode.n_accepted,
                 c->ode.n_rejected, c->ode.n_rhs, c->ode.n_jac, c->ode.n_switches);
    c->mode = M_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component comp)
{
    /* allowed in every state, even one that is not valid: it is the way out */
    Inst *c = (Inst *)comp;
    if (!c) return fmi2Error;
    log_call(c, "fmi2Reset");
    set_defaults(c);
    c->ode.n_accepted = c->ode.n_rejected = c->ode.n_rhs = c->ode.n_jac = c->ode.n_switches = 0;
    c->ode.stiff = c->ode.stiff_hits = c->ode.calm_hits = c->ode.warm_hits = c->ode.cool_hits = c->ode.trial = 0;
    return fmi2OK;
}

/* ------------------------------------------------------------------ */
/* get / set                                                           */
/* ------------------------------------------------------------------ */

typedef enum { V_NONE, V_STATE, V_DER, V_INPUT, V_OUTPUT, V_PARAM, V_RTOL, V_ATOL,
               V_MAX_STEP, V_SOLVER, V_N_STEPS } VarKind;

static VarKind real_kind(fmi2ValueReference vr, int *index)
{
    long r = (long)vr;
    if (r >= BG_VR_STATE0 && r < BG_VR_STATE0 + BG_FMU_NX) { *index = (int)(r - BG_VR_STATE0); return V_STATE; }
    if (r >= BG_VR_DER0 && r < BG_VR_DER0 + BG_FMU_NX) { *index = (int)(r - BG_VR_DER0); return V_DER; }
    if (r >= BG_VR_INPUT0 && r < BG_VR_INPUT0 + BG_FMU_NU) { *index = (int)(r - BG_VR_INPUT0); return V_INPUT; }
    if (r >= BG_VR_OUTPUT0 && r < BG_VR_OUTPUT0 + BG_FMU_NY) { *index = (int)(r - BG_VR_OUTPUT0); return V_OUTPUT; }
    if (r >= BG_VR_PARAM0 && r < BG_VR_PARAM0 + BG_FMU_NP) { *index = (int)(r - BG_VR_PARAM0); return V_PARAM; }
    *index = 0;
    if (BG_FMU_HAS_CS) {
        if (r == BG_VR_RTOL) return V_RTOL;
        if (r == BG_VR_ATOL) return V_ATOL;
        if (r == BG_VR_MAX_STEP) return V_MAX_STEP;
    }
    return V_NONE;
}

static VarKind integer_kind(fmi2ValueReference vr)
{
    if (BG_FMU_HAS_CS) {
        if ((long)vr == BG_VR_SOLVER) return V_SOLVER;
        if ((long)vr == BG_VR_N_STEPS) return V_N_STEPS;
    }
    return V_NONE;
}

static int check_args(Inst *c, const char *fn, const void *vr, size_t nvr, const void *value)
{
    if (nvr > 0 && (!vr || !value)) {
        log_error(c, "%s: NULL array argument", fn);
        return 0;
    }
    return 1;
}

fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[])
{
    CHECK("fmi2GetReal", M_ANY);
    if (!check_args(c, "fmi2GetReal", vr, nvr, value)) return fmi2Error;
    int need_dx = 0, need_y = 0;
    for (size_t i = 0; i < nvr; ++i) {
        int k;
        VarKind kind = real_kind(vr[i], &k);
        if (kind == V_NONE) {
            log_error(c, "fmi2GetReal: %u is not the value reference of a Real variable",
                      (unsigned)vr[i]);
            return fmi2Error;
        }
        need_dx |= kind == V_DER;
        need_y |= kind == V_OUTPUT;
    }
    if (need_dx && update_derivatives(c, "fmi2GetReal") != fmi2OK) return fmi2Error;
    if (need_y && update_outputs(c, "fmi2GetReal") != fmi2OK) return fmi2Error;
    for (size_t i = 0; i < nvr; ++i) {
        int k;
        switch (real_kind(vr[i], &k)) {
        case V_STATE: value[i] = c->x[k]; break;
        case V_DER: value[i] = c->dx[k]; break;
        case V_INPUT: value[i] = c->u[k]; break;
        case V_OUTPUT: value[i] = c->y[k]; break;
        case V_PARAM: value[i] = c->p[k]; break;
        case V_RTOL: value[i] = c->rtol; break;
        case V_ATOL: value[i] = c->atol; break;
        case V_MAX_STEP: value[i] = c->max_step; break;
        default: value[i] = 0.0; break;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[])
{
    CHECK("fmi2SetReal", M_INSTANTIATED | M_INIT | M_EVENT | M_CONT | M_STEP_COMPLETE);
    if (!check_args(c, "fmi2SetReal", vr, nvr, value)) return fmi2Error;
    const int before_run = M_INSTANTIATED | M_INIT;
    const int tunable = M_INSTANTIATED | M_INIT | M_EVENT | M_STEP_COMPLETE;
    /* validate everything first so that a failed call changes nothing */
    for (size_t i = 0; i < nvr; ++i) {
        int k;
        VarKind kind = real_kind(vr[i], &k);
        double v = value[i];
        const char *why = NULL;
        switch (kind) {
        case V_NONE: why = "is not the value reference of a Real variable"; break;
        case V_DER: why = "is a derivative and cannot be set"; break;
        case V_OUTPUT: why = "is an output and cannot be set"; break;
        case V_STATE:
            if (!(c->mode & (before_run | M_EVENT)))
                why = "is a continuous state: set it before initialization, in Event Mode, "
                      "or with fmi2SetContinuousStates";
            break;
        case V_PARAM: case V_RTOL: case V_ATOL: case V_MAX_STEP:
            if (!(c->mode & tunable)) why = "is a tunable parameter: it cannot be changed in this state";
            break;
        default: break;
        }
        if (!why && !isfinite(v)) why = "cannot be set to a non-finite value";
        if (!why && kind == V_RTOL && !(v > 0.0)) why = "(_rtol) must be > 0";
        if (!why && kind == V_ATOL && !(v > 0.0)) why = "(_atol) must be > 0";
        if (!why && kind == V_MAX_STEP && v < 0.0) why = "(_max_step) must be >= 0 (0 = no limit)";
        if (why) {
            log_error(c, "fmi2SetReal: value reference %u %s (state %s)", (unsigned)vr[i], why,
                      mode_name(c->mode));
            return fmi2Error;
        }
    }
    /* an importer sets every input before every step (FMPy does): setting a
     * variable to the value it has is no change and keeps what was derived */
    int changed = 0;
    for (size_t i = 0; i < nvr; ++i) {
        int k;
        double *slot = NULL;
        switch (real_kind(vr[i], &k)) {
        case V_STATE: slot = &c->x[k]; break;
        case V_INPUT: slot = &c->u[k]; break;
        case V_PARAM: slot = &c->p[k]; break;
        case V_RTOL: slot = &c->rtol; break;
        case V_ATOL: slot = &c->atol; break;
        case V_MAX_STEP:
            if (c->max_step != value[i]) c->h = 0.0;
            slot = &c->max_step;
            break;
        default: break;
        }
        if (slot && memcmp(slot, &value[i], sizeof(double)) != 0) {
            *slot = value[i];
            changed = 1;
        }
    }
    if (changed) invalidate(c);
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[])
{
    CHECK("fmi2GetInteger", M_ANY);
    if (!check_args(c, "fmi2GetInteger", vr, nvr, value)) return fmi2Error;
    for (size_t i = 0; i < nvr; ++i) {
        switch (integer_kind(vr[i])) {
        case V_SOLVER: value[i] = c->solver; break;
        case V_N_STEPS: value[i] = (fmi2Integer)(c->n_steps > 2147483647L ? 2147483647L : c->n_steps); break;
        default:
            log_error(c, "fmi2GetInteger: %u is not the value reference of an Integer variable",
                      (unsigned)vr[i]);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[])
{
    CHECK("fmi2SetInteger", M_INSTANTIATED | M_INIT | M_EVENT | M_CONT | M_STEP_COMPLETE);
    if (!check_args(c, "fmi2SetInteger", vr, nvr, value)) return fmi2Error;
    for (size_t i = 0; i < nvr; ++i) {
        VarKind kind = integer_kind(vr[i]);
        const char *why = NULL;
        if (kind == V_NONE) why = "is not the value reference of an Integer variable";
        else if (kind == V_N_STEPS) why = "(_n_steps) is computed and cannot be set";
        else if (!(c->mode & (M_INSTANTIATED | M_INIT | M_EVENT | M_STEP_COMPLETE)))
            why = "is a tunable parameter: it cannot be changed in this state";
        else if (value[i] != BG_ODE_DOPRI5 && value[i] != BG_ODE_RODAS4 && value[i] != BG_ODE_DOP853
                 && value[i] != BG_ODE_BDF && value[i] != BG_ODE_AUTO)
            why = "(_solver) must be 0 (Dormand-Prince 5(4)), 1 (RODAS4, stiff), 2 (DOP853, order 8), "
                  "3 (BDF, stiff) or 4 (BDF, DOP853 after input changes)";
        if (why) {
            log_error(c, "fmi2SetInteger: value reference %u %s", (unsigned)vr[i], why);
            return fmi2Error;
        }
    }
    for (size_t i = 0; i < nvr; ++i) {
        if (integer_kind(vr[i]) == V_SOLVER && c->solver != value[i]) {
            c->solver = value[i];
            c->h = 0.0;
            c->ode.f0_valid = c->ode.cont_valid = 0;
        }
    }
    return fmi2OK;
}

static fmi2Status no_variables(Inst *c, const char *fn, const fmi2ValueReference vr[], size_t nvr,
                               const char *type)
{
    if (nvr == 0) return fmi2OK;
    log_error(c, "%s: %u is not the value reference of a %s variable (the FMU has none)", fn,
              vr ? (unsigned)vr[0] : 0u, type);
    return fmi2Error;
}

fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[])
{
    CHECK("fmi2GetBoolean", M_ANY);
    (void)value;
    return no_variables(c, "fmi2GetBoolean", vr, nvr, "Boolean");
}

fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[])
{
    CHECK("fmi2SetBoolean", M_ANY);
    (void)value;
    return no_variables(c, "fmi2SetBoolean", vr, nvr, "Boolean");
}

fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[])
{
    CHECK("fmi2GetString", M_ANY);
    (void)value;
    return no_variables(c, "fmi2GetString", vr, nvr, "String");
}

fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[])
{
    CHECK("fmi2SetString", M_ANY);
    (void)value;
    return no_variables(c, "fmi2SetString", vr, nvr, "String");
}

/* ------------------------------------------------------------------ */
/* FMU state                                                           */
/* ------------------------------------------------------------------ */

fmi2Status fmi2GetFMUstate(fmi2Component comp, fmi2FMUstate *FMUstate)
{
    CHECK("fmi2GetFMUstate", M_ANY);
    if (!FMUstate) {
        log_error(c, "fmi2GetFMUstate: FMUstate is NULL");
        return fmi2Error;
    }
    size_t nd = state_doubles();
    Snapshot *s = (Snapshot *)*FMUstate;
    if (s && (s->magic != SNAPSHOT_MAGIC || s->guid_hash != guid_hash() || s->ndata != nd)) {
        log_error(c, "fmi2GetFMUstate: *FMUstate is not a state of this FMU");
        return fmi2Error;
    }
    if (!s) {
        s = (Snapshot *)c->cb.allocateMemory(1, sizeof(Snapshot) + nd * sizeof(double));
        if (!s) {
            log_error(c, "fmi2GetFMUstate: out of memory");
            return fmi2Error;
        }
        s->magic = SNAPSHOT_MAGIC;
        s->guid_hash = guid_hash();
        s->ndata = nd;
    }
    pack(c, s->data);
    *FMUstate = s;
    /* the solver's continuation past t is not part of the state: drop it here
     * too, so that this instance and one restored from the state go on alike */
    c->ode.f0_valid = c->ode.cont_valid = 0;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component comp, fmi2FMUstate FMUstate)
{
    CHECK("fmi2SetFMUstate", M_ANY);
    const Snapshot *s = (const Snapshot *)FMUstate;
    if (!s || s->magic != SNAPSHOT_MAGIC || s->guid_hash != guid_hash()
        || s->ndata != state_doubles()) {
        log_error(c, "fmi2SetFMUstate: not a state of this FMU");
        return fmi2Error;
    }
    const char *why = check_packed(s->data, c->type);
    if (why) {
        log_error(c, "fmi2SetFMUstate: refused, %s; the instance is unchanged", why);
        return fmi2Error;
    }
    unpack(c, s->data);
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component comp, fmi2FMUstate *FMUstate)
{
    CHECK("fmi2FreeFMUstate", M_ANY);
    if (!FMUstate) return fmi2OK;
    if (*FMUstate) c->cb.freeMemory(*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

static size_t serialized_size(void)
{
    return SER_HEAD * sizeof(uint64_t) + state_doubles() * sizeof(double);
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component comp, fmi2FMUstate FMUstate, size_t *size)
{
    CHECK("fmi2SerializedFMUstateSize", M_ANY);
    (void)FMUstate;
    if (!size) {
        log_error(c, "fmi2SerializedFMUstateSize: size is NULL");
        return fmi2Error;
    }
    *size = serialized_size();
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component comp, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size)
{
    CHECK("fmi2SerializeFMUstate", M_ANY);
    const Snapshot *s = (const Snapshot *)FMUstate;
    if (!s || s->magic != SNAPSHOT_MAGIC || s->guid_hash != guid_hash()
        || s->ndata != state_doubles()) {
        log_error(c, "fmi2SerializeFMUstate: not a state of this FMU");
        return fmi2Error;
    }
    if (!serializedState || size < serialized_size()) {
        log_error(c, "fmi2SerializeFMUstate: buffer of %lu bytes is too small (%lu needed)",
                  (unsigned long)size, (unsigned long)serialized_size());
        return fmi2Error;
    }
    uint64_t head[SER_HEAD];
    head[SER_MAGIC] = SNAPSHOT_MAGIC;
    head[SER_GUID] = s->guid_hash;
    head[SER_NDATA] = s->ndata;
    head[SER_CHECKSUM] = body_checksum((const unsigned char *)s->data, s->ndata * sizeof(double));
    memcpy(serializedState, head, sizeof head);
    memcpy(serializedState + sizeof head, s->data, s->ndata * sizeof(double));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component comp, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate)
{
    CHECK("fmi2DeSerializeFMUstate", M_ANY);
    uint64_t head[SER_HEAD];
    if (!serializedState || !FMUstate || size != serialized_size()) {
        log_error(c, "fmi2DeSerializeFMUstate: expected %lu bytes, got %lu",
                  (unsigned long)serialized_size(), (unsigned long)size);
        return fmi2Error;
    }
    memcpy(head, serializedState, sizeof head);
    if (head[SER_MAGIC] != SNAPSHOT_MAGIC || head[SER_GUID] != guid_hash()
        || head[SER_NDATA] != state_doubles()) {
        log_error(c, "fmi2DeSerializeFMUstate: the data is not a serialized state of this FMU "
                  "(GUID %s)", BG_FMU_GUID);
        return fmi2Error;
    }
    const size_t body = state_doubles() * sizeof(double);
    const unsigned char *bytes = (const unsigned char *)serializedState + sizeof head;
    if (body_checksum(bytes, body) != head[SER_CHECKSUM]) {
        log_error(c, "fmi2DeSerializeFMUstate: checksum mismatch: the serialized state is "
                  "damaged; nothing was changed");
        return fmi2Error;
    }
    /* copy to aligned memory before looking at the doubles */
    double *tmp = (double *)c->cb.allocateMemory(state_doubles(), sizeof(double));
    if (!tmp) {
        log_error(c, "fmi2DeSerializeFMUstate: out of memory");
        return fmi2Error;
    }
    memcpy(tmp, bytes, body);
    const char *why = check_packed(tmp, c->type);
    if (why) {
        c->cb.freeMemory(tmp);
        log_error(c, "fmi2DeSerializeFMUstate: refused, %s; nothing was changed", why);
        return fmi2Error;
    }
    Snapshot *s = (Snapshot *)*FMUstate;
    if (s && (s->magic != SNAPSHOT_MAGIC || s->ndata != state_doubles())) s = NULL;
    if (!s) {
        s = (Snapshot *)c->cb.allocateMemory(1, sizeof(Snapshot) + state_doubles() * sizeof(double));
        if (!s) {
            c->cb.freeMemory(tmp);
            log_error(c, "fmi2DeSerializeFMUstate: out of memory");
            return fmi2Error;
        }
    }
    s->magic = SNAPSHOT_MAGIC;
    s->guid_hash = head[SER_GUID];
    s->ndata = head[SER_NDATA];
    memcpy(s->data, tmp, body);
    c->cb.freeMemory(tmp);
    *FMUstate = s;
    return fmi2OK;
}

/* ------------------------------------------------------------------ */
/* directional derivatives (from bg_jacobian)                          */
/* ------------------------------------------------------------------ */

fmi2Status fmi2GetDirectionalDerivative(fmi2Component comp,
                                        const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    CHECK("fmi2GetDirectionalDerivative", M_INIT | M_EVENT | M_CONT | M_STEP_COMPLETE
                                          | M_STEP_FAILED | M_TERMINATED);
    const char *fn = "fmi2GetDirectionalDerivative";
    if ((nUnknown && (!vUnknown_ref || !dvUnknown)) || (nKnown && (!vKnown_ref || !dvKnown))) {
        log_error(c, "%s: NULL array argument", fn);
        return fmi2Error;
    }
    for (size_t i = 0; i < nUnknown; ++i) {
        int k;
        VarKind kind = real_kind(vUnknown_ref[i], &k);
        if (kind != V_DER && kind != V_OUTPUT) {
            log_error(c, "%s: unknown %u must be a derivative or an output", fn,
                      (unsigned)vUnknown_ref[i]);
            return fmi2Error;
        }
    }
    for (size_t j = 0; j < nKnown; ++j) {
        int k;
        VarKind kind = real_kind(vKnown_ref[j], &k);
        if (kind != V_STATE && kind != V_INPUT) {
            log_error(c, "%s: known %u must be a continuous state or an input "
                      "(derivatives with respect to parameters are not provided)", fn,
                      (unsigned)vKnown_ref[j]);
            return fmi2Error;
        }
    }
    const int nx = BG_FMU_NX, nu = BG_FMU_NU, ny = BG_FMU_NY;
    double *dfdx = c->jac, *dfdu = dfdx + nx * nx, *dydx = dfdu + nx * nu, *dydu = dydx + ny * nx;
    int rc = bg_jacobian(c->t, c->x, c->u, c->p, dfdx, dfdu, dydx, dydu, c->work);
    if (rc == BG_OK && !all_finite(nx * nx + nx * nu + ny * nx + ny * nu, c->jac)) rc = BG_ERR_NAN;
    if (rc != BG_OK) return fail(c, fn, "bg_jacobian", rc);
    for (size_t i = 0; i < nUnknown; ++i) {
        int r;
        VarKind ukind = real_kind(vUnknown_ref[i], &r);
        double sum = 0.0;
        for (size_t j = 0; j < nKnown; ++j) {
            int col;
            VarKind kkind = real_kind(vKnown_ref[j], &col);
            double d;
            if (ukind == V_DER) d = kkind == V_STATE ? dfdx[r * nx + col] : dfdu[r * nu + col];
            else d = kkind == V_STATE ? dydx[r * nx + col] : dydu[r * nu + col];
            sum += d * dvKnown[j];
        }
        dvUnknown[i] = sum;
    }
    return fmi2OK;
}

/* ------------------------------------------------------------------ */
/* Model Exchange                                                      */
/* ------------------------------------------------------------------ */

#define CHECK_ME(fn, mask)                                                     \
    CHECK(fn, mask);                                                           \
    if (c->type != fmi2ModelExchange) {                                        \
        log_error(c, "%s: only available for Model Exchange instances", fn);   \
        return fmi2Error;                                                      \
    }

#define CHECK_CS(fn, mask)                                                     \
    CHECK(fn, mask);                                                           \
    if (c->type != fmi2CoSimulation) {                                         \
        log_error(c, "%s: only available for Co-Simulation instances", fn);    \
        return fmi2Error;                                                      \
    }

fmi2Status fmi2EnterEventMode(fmi2Component comp)
{
    CHECK_ME("fmi2EnterEventMode", M_EVENT | M_CONT);
    c->mode = M_EVENT;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component comp, fmi2EventInfo *info)
{
    CHECK_ME("fmi2NewDiscreteStates", M_EVENT);
    if (!info) {
        log_error(c, "fmi2NewDiscreteStates: eventInfo is NULL");
        return fmi2Error;
    }
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component comp)
{
    CHECK_ME("fmi2EnterContinuousTimeMode", M_EVENT);
    c->mode = M_CONT;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component comp,
                                       fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode,
                                       fmi2Boolean *terminateSimulation)
{
    CHECK_ME("fmi2CompletedIntegratorStep", M_CONT);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!enterEventMode || !terminateSimulation) {
        log_error(c, "fmi2CompletedIntegratorStep: NULL argument");
        return fmi2Error;
    }
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    c->last_time = c->t;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component comp, fmi2Real time)
{
    CHECK_ME("fmi2SetTime", M_EVENT | M_CONT);
    if (!isfinite(time)) {
        log_error(c, "fmi2SetTime: time is not finite");
        return fmi2Error;
    }
    c->t = time;
    invalidate(c);
    return fmi2OK;
}

static int check_nx(Inst *c, const char *fn, const void *arr, size_t n, size_t expected)
{
    if (n != expected) {
        log_error(c, "%s: expected %lu elements, got %lu", fn, (unsigned long)expected,
                  (unsigned long)n);
        return 0;
    }
    if (n && !arr) {
        log_error(c, "%s: NULL array argument", fn);
        return 0;
    }
    return 1;
}

fmi2Status fmi2SetContinuousStates(fmi2Component comp, const fmi2Real x[], size_t nx)
{
    CHECK_ME("fmi2SetContinuousStates", M_CONT);
    if (!check_nx(c, "fmi2SetContinuousStates", x, nx, BG_FMU_NX)) return fmi2Error;
    for (size_t i = 0; i < nx; ++i) {
        if (!isfinite(x[i])) {
            log_error(c, "fmi2SetContinuousStates: state %lu is not finite (%g); "
                      "the states are unchanged", (unsigned long)i, x[i]);
            return fmi2Error;
        }
    }
    memcpy(c->x, x, nx * sizeof(double));
    invalidate(c);
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component comp, fmi2Real derivatives[], size_t nx)
{
    CHECK_ME("fmi2GetDerivatives", M_ANY & ~M_INSTANTIATED);
    if (!check_nx(c, "fmi2GetDerivatives", derivatives, nx, BG_FMU_NX)) return fmi2Error;
    if (update_derivatives(c, "fmi2GetDerivatives") != fmi2OK) return fmi2Error;
    memcpy(derivatives, c->dx, nx * sizeof(double));
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component comp, fmi2Real eventIndicators[], size_t ni)
{
    CHECK_ME("fmi2GetEventIndicators", M_ANY & ~M_INSTANTIATED);
    if (!check_nx(c, "fmi2GetEventIndicators", eventIndicators, ni, 0)) return fmi2Error;
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component comp, fmi2Real x[], size_t nx)
{
    CHECK_ME("fmi2GetContinuousStates", M_ANY);
    if (!check_nx(c, "fmi2GetContinuousStates", x, nx, BG_FMU_NX)) return fmi2Error;
    memcpy(x, c->x, nx * sizeof(double));
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component comp, fmi2Real x_nominal[], size_t nx)
{
    CHECK_ME("fmi2GetNominalsOfContinuousStates", M_ANY);
    if (!check_nx(c, "fmi2GetNominalsOfContinuousStates", x_nominal, nx, BG_FMU_NX))
        return fmi2Error;
    for (size_t i = 0; i < nx; ++i) x_nominal[i] = state_nominal[i];
    return fmi2OK;
}

/* ------------------------------------------------------------------ */
/* Co-Simulation                                                       */
/* ------------------------------------------------------------------ */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component comp, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[])
{
    CHECK_CS("fmi2SetRealInputDerivatives", M_ANY);
    (void)vr; (void)order; (void)value;
    if (nvr == 0) return fmi2OK;
    log_error(c, "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs=false); "
              "inputs are held constant over each communication step");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component comp, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[])
{
    CHECK_CS("fmi2GetRealOutputDerivatives", M_ANY);
    (void)vr; (void)order; (void)value;
    if (nvr == 0) return fmi2OK;
    log_error(c, "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentCommunicationPoint)
{
    CHECK_CS("fmi2DoStep", M_STEP_COMPLETE);
    (void)noSetFMUStatePriorToCurrentCommunicationPoint;
    const double t0 = currentCommunicationPoint, h = communicationStepSize;
    if (!isfinite(t0) || !isfinite(h) || h < 0.0) {
        log_error(c, "fmi2DoStep: invalid communication point %.17g or step size %.17g", t0, h);
        return fmi2Error;
    }
    if (fabs(t0 - c->t) > 1e-9 * (1.0 + fabs(c->t)))
        log_warning(c, "fmi2DoStep: currentCommunicationPoint %.17g differs from the FMU time "
                    "%.17g; continuing from %.17g", t0, c->t, t0);
    const double t1 = t0 + h;
    if (c->stop_defined && t1 > c->stop_time + 1e-9 * (1.0 + fabs(c->stop_time))) {
        log_error(c, "fmi2DoStep: the step to %.17g goes beyond the stop time %.17g", t1,
                  c->stop_time);
        return fmi2Error;
    }
    /* An importer that computes its communication points as k*dt (not by
     * adding up the steps) passes a t0 that differs from the FMU time t0' +
     * h' by a rounding error: that is the same point, and the step starts
     * from the FMU time, keeping what was carried over (the continuation
     * past the last point and f at its end).  Any other difference drops
     * them: they were for c->t. */
    double ts = t0;
    if (c->t != t0) {
        if (fabs(t0 - c->t) <= BG_FMU_SAME_TIME * fmax(fabs(t0), fabs(c->t)) && t0 + h > c->t)
            ts = c->t;
        else
            c->ode.f0_valid = c->ode.cont_valid = 0;
    }
    c->t = ts;
    if (h == 0.0) {
        c->last_step_status = fmi2OK;
        return fmi2OK;
    }
    memcpy(c->xs, c->x, sizeof(double) * BG_FMU_NX);
    bg_ode *s = &c->ode;
    s->rtol = c->rtol;
    s->atol = c->atol;
    s->max_step = c->max_step;
    s->h = c->h;
    s->max_steps = 0;
    s->model_status = 0;
    /* step past t1 (x(t1) from the dense output) while the inputs stay as they
     * were: when the last step was cut short by a change, end this one on t1 */
    s->overshoot = c->solver != BG_ODE_RODAS4 && (s->cont_valid || c->n_steps == 0);
    s->t_end = c->stop_defined ? c->stop_time : HUGE_VAL;
    long accepted_before = s->n_accepted;
    int rc = c->solver == BG_ODE_RODAS4 ? bg_ode_rodas4(s, ode_rhs, ode_jac, c, ts, t1, c->xs)
           : c->solver == BG_ODE_BDF ? bg_ode_bdf(s, ode_rhs, NULL, c, ts, t1, c->xs)
           : c->solver == BG_ODE_AUTO ? bg_ode_auto(s, ode_rhs, c, ts, t1, c->xs)
           : c->solver == BG_ODE_DOP853 ? bg_ode_dop853(s, ode_rhs, c, ts, t1, c->xs)
                                        : bg_ode_dopri5(s, ode_rhs, c, ts, t1, c->xs);
    c->n_steps += s->n_accepted - accepted_before;
    if (rc != BG_ODE_OK) {
        const char *detail = (rc == BG_ODE_MODEL_ERROR) ? model_error_text(s->model_status) : "";
        log_error(c, "fmi2DoStep: %s solver failed at t=%.17g in the step from %.17g to %.17g: "
                  "%s%s%s", c->solver == BG_ODE_RODAS4 ? "RODAS4"
                  : c->solver == BG_ODE_BDF ? "BDF"
                  : c->solver == BG_ODE_AUTO ? "BDF/DOP853"
                  : c->solver == BG_ODE_DOP853 ? "DOP853" : "Dormand-Prince 5(4)",
                  s->t_fail, t0, t1, bg_ode_strerror(rc), *detail ? ": " : "", detail);
        c->last_step_status = fmi2Error;
        c->mode = M_ERROR;
        s->f0_valid = s->cont_valid = 0;
        return fmi2Error;
    }
    memcpy(c->x, c->xs, sizeof(double) * BG_FMU_NX);
    c->t = t1; /* exactly the communication point */
    c->h = s->h;
    /* the continuation (and f at its point) with these u and p: kept for the next step */
    int f0_valid = s->f0_valid, cont_valid = s->cont_valid;
    invalidate(c);
    s->f0_valid = f0_valid;
    s->cont_valid = cont_valid;
    if (update_outputs(c, "fmi2DoStep") != fmi2OK) {
        c->last_step_status = fmi2Error;
        return fmi2Error;
    }
    c->last_time = t1;
    c->last_step_status = fmi2OK;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component comp)
{
    CHECK_CS("fmi2CancelStep", M_ANY);
    log_error(c, "fmi2CancelStep: no asynchronous step is pending (fmi2DoStep is synchronous)");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Status *value)
{
    CHECK_CS("fmi2GetStatus", M_ANY);
    if (!value) return fmi2Error;
    if (s == fmi2DoStepStatus) {
        *value = c->last_step_status;
        return fmi2OK;
    }
    log_warning(c, "fmi2GetStatus: status kind %d is not available", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Real *value)
{
    CHECK_CS("fmi2GetRealStatus", M_ANY);
    if (!value) return fmi2Error;
    if (s == fmi2LastSuccessfulTime) {
        *value = c->last_time;
        return fmi2OK;
    }
    log_warning(c, "fmi2GetRealStatus: status kind %d is not available", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Integer *value)
{
    CHECK_CS("fmi2GetIntegerStatus", M_ANY);
    (void)value;
    log_warning(c, "fmi2GetIntegerStatus: status kind %d is not available", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Boolean *value)
{
    CHECK_CS("fmi2GetBooleanStatus", M_ANY);
    if (!value) return fmi2Error;
    if (s == fmi2Terminated) {
        *value = fmi2False;
        return fmi2OK;
    }
    log_warning(c, "fmi2GetBooleanStatus: status kind %d is not available", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component comp, const fmi2StatusKind s, fmi2String *value)
{
    CHECK_CS("fmi2GetStringStatus", M_ANY);
    if (!value) return fmi2Error;
    if (s == fmi2PendingStatus) {
        *value = "no asynchronous step pending";
        return fmi2OK;
    }
    log_warning(c, "fmi2GetStringStatus: status kind %d is not available", (int)s);
    return fmi2Discard;
}
