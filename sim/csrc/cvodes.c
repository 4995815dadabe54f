/*
 * cvodes.c - the continuous closed loop integrated by SUNDIALS CVODES (BDF, Newton, dense
 * direct linear solver with a difference-quotient Jacobian) for stiff cases, with the barrier
 * semantics of dopri5.c and the streaming checks of loop.c.
 *
 * A separate library (it links SUNDIALS; the closed-loop library does not): the caller passes
 * the closed loop's right-hand side (edgeform_rhs with its ef_context) and the streaming
 * checker (edgeform_stream_point with its state) as function pointers.
 *
 * Barrier: the right-hand side wrapper returns CVODE's "recoverable" failure (1) when a stage
 * is outside the feasible set (margin <= 0 or NaN) or non-finite, so CVODES retries the step
 * smaller, as DOPRI5 rejects a trial step whose stages leave a funnel; when it cannot get past
 * (repeated failures, step below hmin) the run ends with EF_STATUS_BARRIER.
 * Dense output: after every accepted step t - h -> t the checker sees points_per_step points,
 * theta = j / p (j = 1..p; j = p is the new node), from CVodeGetDky (CVODES's interpolating
 * polynomial of the step), as the DOPRI5 path sees its quartic.
 */
#include <math.h>
#include <string.h>

#include <cvodes/cvodes.h>
#include <nvector/nvector_serial.h>
#include <sundials/sundials_context.h>
#include <sunlinsol/sunlinsol_dense.h>
#include <sunmatrix/sunmatrix_dense.h>

#include "dopri5.h"

typedef int (*ef_point_fn)(void *state, double t, const double *y);

typedef struct {
    double duration, rtol, atol;
    long max_steps;             /* step attempts (accepted + failed); <= 0: no limit */
    int points_per_step;
    const volatile int *cancel;
} ef_cvodes_options;

typedef struct {
    ef_rhs_fn f;
    void *ctx;
    int ny;
    long n_rhs, barrier;   /* evaluations; recoverable (barrier / non-finite) failures */
    int hard_error;        /* the rhs returned nonzero */
} ef_wrap;

static int ef_finite_all(const double *v, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (!isfinite(v[i])) {
            return 0;
        }
    }
    return 1;
}

static int ef_cv_rhs(sunrealtype t, N_Vector y, N_Vector ydot, void *user)
{
    ef_wrap *w = (ef_wrap *)user;
    const double *yv = N_VGetArrayPointer(y);
    double *dv = N_VGetArrayPointer(ydot);
    double margin = (double)NAN;
    if (!ef_finite_all(yv, w->ny)) {
        w->barrier += 1;
        return 1;
    }
    w->n_rhs += 1;
    if (w->f(w->ctx, t, yv, dv, &margin) != 0) {
        w->hard_error = 1;
        return -1;
    }
    if (!ef_finite_all(dv, w->ny) || !(margin > 0.0) || !isfinite(margin)) {
        w->barrier += 1;
        return 1;
    }
    return 0;
}

static void ef_cv_quiet(int code, const char *module, const char *function, char *msg,
                        void *data)
{
    (void)code; (void)module; (void)function; (void)msg; (void)data;
}

long ef_cvodes_version(void)
{
    return 6;
}

/* Integrate from t = 0 to opt->duration; returns an EF_STATUS_* and fills stats. */
int ef_cvodes_run(ef_rhs_fn f, void *ctx, int ny, const double *y0,
                  const ef_cvodes_options *opt, ef_point_fn point, void *state,
                  ef_stats *stats)
{
    SUNContext sun = NULL;
    N_Vector y = NULL, tmp = NULL;
    SUNMatrix A = NULL;
    SUNLinearSolver LS = NULL;
    void *mem = NULL;
    ef_wrap w;
    double t = 0.0;
    int status = EF_STATUS_OK, flag, j, p = opt->points_per_step;
    long nst = 0, netf = 0, ncfn = 0, nfe_ls = 0;

    memset(stats, 0, sizeof(*stats));
    stats->t_fail = (double)NAN;
    w.f = f;
    w.ctx = ctx;
    w.ny = ny;
    w.n_rhs = w.barrier = 0;
    w.hard_error = 0;
    if (ny < 1 || p < 1 || !(opt->duration > 0.0)) {
        stats->status = EF_STATUS_INVALID;
        return stats->status;
    }
    if (SUNContext_Create(NULL, &sun) != 0) {
        stats->status = EF_STATUS_INVALID;
        return stats->status;
    }
    y = N_VNew_Serial(ny, sun);
    tmp = N_VNew_Serial(ny, sun);
    memcpy(N_VGetArrayPointer(y), y0, (size_t)ny * sizeof(double));
    {   /* the initial point: inside, finite (as dopri5.c) */
        double margin = (double)NAN;
        double *k0 = N_VGetArrayPointer(tmp);
        w.n_rhs += 1;
        if (f(ctx, 0.0, y0, k0, &margin) != 0) {
            status = EF_STATUS_RHS_ERROR;
            goto done;
        }
        if (!ef_finite_all(y0, ny) || !ef_finite_all(k0, ny)) {
            status = EF_STATUS_NONFINITE;
            goto done;
        }
        if (!(margin > 0.0) || !isfinite(margin)) {
            status = EF_STATUS_BARRIER;
            goto done;
        }
    }
    mem = CVodeCreate(CV_BDF, sun);
    if (mem == NULL || CVodeInit(mem, ef_cv_rhs, 0.0, y) != CV_SUCCESS
        || CVodeSetUserData(mem, &w) != CV_SUCCESS
        || CVodeSStolerances(mem, opt->rtol, opt->atol) != CV_SUCCESS) {
        status = EF_STATUS_INVALID;
        goto done;
    }
    CVodeSetErrHandlerFn(mem, ef_cv_quiet, NULL);
    A = SUNDenseMatrix(ny, ny, sun);
    LS = SUNLinSol_Dense(y, A, sun);
    if (A == NULL || LS == NULL || CVodeSetLinearSolver(mem, LS, A) != CV_SUCCESS) {
        status = EF_STATUS_INVALID;
        goto done;
    }
    CVodeSetMaxNumSteps(mem, -1); /* the budget is counted here, in attempts */
    CVodeSetStopTime(mem, opt->duration);
    CVodeSetMaxHnilWarns(mem, -1);
    for (;;) {
        double h = 0.0, t0;
        if (opt->cancel != NULL && *opt->cancel) {
            status = EF_STATUS_CANCELLED;
            break;
        }
        if (opt->max_steps > 0 && nst + netf + ncfn >= opt->max_steps) {
            status = EF_STATUS_MAX_STEPS;
            break;
        }
        flag = CVode(mem, opt->duration, y, &t, CV_ONE_STEP);
        CVodeGetNumSteps(mem, &nst);
        CVodeGetNumErrTestFails(mem, &netf);
        CVodeGetNumNonlinSolvConvFails(mem, &ncfn);
        if (flag < 0) {
            status = w.hard_error ? EF_STATUS_RHS_ERROR
                     : flag == CV_TOO_MUCH_WORK ? EF_STATUS_MAX_STEPS
                     : w.barrier > 0 && (flag == CV_REPTD_RHSFUNC_ERR || flag == CV_CONV_FAILURE
                                         || flag == CV_TOO_CLOSE || flag == CV_ERR_FAILURE
                                         || flag == CV_FIRST_RHSFUNC_ERR
                                         || flag == CV_UNREC_RHSFUNC_ERR
                                         || flag == CV_LSETUP_FAIL || flag == CV_LSOLVE_FAIL)
                       ? EF_STATUS_BARRIER
                     : EF_STATUS_STEP_UNDERFLOW;
            CVodeGetCurrentTime(mem, &t);
            break;
        }
        CVodeGetLastStep(mem, &h);
        t0 = t - h;
        for (j = 1; j <= p; ++j) {
            const double tj = j == p ? t : t0 + ((double)j / p) * h;
            const double *v;
            if (j == p) {
                v = N_VGetArrayPointer(y);
            } else {
                if (CVodeGetDky(mem, tj, 0, tmp) != CV_SUCCESS) {
                    status = EF_STATUS_RHS_ERROR;
                    goto done;
                }
                v = N_VGetArrayPointer(tmp);
            }
            if (point(state, tj, v)) {
                status = EF_STATUS_RHS_ERROR;
                goto done;
            }
        }
        stats->t_end = t;
        if (t >= opt->duration || flag == CV_TSTOP_RETURN) {
            status = EF_STATUS_OK;
            break;
        }
    }
done:
    if (mem != NULL) {
        CVodeGetNumSteps(mem, &nst);
        CVodeGetNumErrTestFails(mem, &netf);
        CVodeGetNumNonlinSolvConvFails(mem, &ncfn);
        CVodeGetNumLinRhsEvals(mem, &nfe_ls);
    }
    stats->n_accepted = nst;
    stats->n_rejected = netf + ncfn;
    stats->n_steps = nst + netf + ncfn;
    stats->n_rejected_barrier = w.barrier;
    stats->n_rhs = w.n_rhs;
    (void)nfe_ls; /* the Jacobian's difference quotients are counted in w.n_rhs already */
    if (status != EF_STATUS_OK) {
        stats->t_fail = stats->t_end > t ? stats->t_end : t;
        if (status == EF_STATUS_BARRIER || status == EF_STATUS_STEP_UNDERFLOW
            || status == EF_STATUS_MAX_STEPS) {
            stats->t_fail = stats->t_end;
        }
    }
    stats->status = status;
    if (LS != NULL) {
        SUNLinSolFree(LS);
    }
    if (A != NULL) {
        SUNMatDestroy(A);
    }
    if (mem != NULL) {
        CVodeFree(&mem);
    }
    if (tmp != NULL) {
        N_VDestroy(tmp);
    }
    if (y != NULL) {
        N_VDestroy(y);
    }
    SUNContext_Free(&sun);
    return status;
}
