/*
 * dopri5.c - Dormand-Prince 5(4) with FSAL, quartic dense output and a
 * feasibility barrier.  See dopri5.h for the contract.
 */
#include "dopri5.h"

#include <math.h>
#include <stddef.h>

#define EF_NSTAGES 7

/* Butcher tableau (scipy.integrate.RK45). */
static const double ef_c[EF_NSTAGES] = {0.0, 1.0 / 5.0, 3.0 / 10.0, 4.0 / 5.0, 8.0 / 9.0, 1.0, 1.0};

static const double ef_a[EF_NSTAGES - 1][EF_NSTAGES - 1] = {
    {0.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {1.0 / 5.0, 0.0, 0.0, 0.0, 0.0, 0.0},
    {3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0, 0.0},
    {44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0, 0.0},
    {19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0, 0.0, 0.0},
    {9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0, 49.0 / 176.0, -5103.0 / 18656.0, 0.0}};

static const double ef_b[EF_NSTAGES - 1] = {35.0 / 384.0,     0.0,          500.0 / 1113.0,
                                            125.0 / 192.0,    -2187.0 / 6784.0, 11.0 / 84.0};

/* Error estimate coefficients: b - bhat (7th entry multiplies the FSAL stage). */
static const double ef_e[EF_NSTAGES] = {-71.0 / 57600.0, 0.0,           71.0 / 16695.0,
                                        -71.0 / 1920.0,  17253.0 / 339200.0, -22.0 / 525.0,
                                        1.0 / 40.0};

/* Continuous extension (Shampine 1986), scipy's RK45.P: Q = K^T P. */
static const double ef_p[EF_NSTAGES][4] = {
    {1.0, -8048581381.0 / 2820520608.0, 8663915743.0 / 2820520608.0,
     -12715105075.0 / 11282082432.0},
    {0.0, 0.0, 0.0, 0.0},
    {0.0, 131558114200.0 / 32700410799.0, -68118460800.0 / 10900136933.0,
     87487479700.0 / 32700410799.0},
    {0.0, -1754552775.0 / 470086768.0, 14199869525.0 / 1410260304.0,
     -10690763975.0 / 1880347072.0},
    {0.0, 127303824393.0 / 49829197408.0, -318862633887.0 / 49829197408.0,
     701980252875.0 / 199316789632.0},
    {0.0, -282668133.0 / 205662961.0, 2019193451.0 / 616988883.0,
     -1453857185.0 / 822651844.0},
    {0.0, 40617522.0 / 29380423.0, -110615467.0 / 29380423.0, 69997945.0 / 29380423.0}};

#define EF_SAFETY 0.9
#define EF_MIN_FACTOR 0.2
#define EF_MAX_FACTOR 10.0
#define EF_BARRIER_FACTOR 0.25
#define EF_ERR_EXPONENT (-0.2)

/* Result of one stage evaluation. */
enum { EF_EVAL_OK = 0, EF_EVAL_OUTSIDE = 1, EF_EVAL_NONFINITE = 2, EF_EVAL_RHS_ERROR = -1 };

/* 1 if every v[i] is finite: v * 0 is 0 for a finite v and NaN for +-inf or NaN, so
   branch-free sums decide (IEEE arithmetic; no -ffast-math); four partial sums, as a NaN
   reaches the total in any order, so the adds do not wait on each other */
static inline int ef_all_finite(int ny, const double *v)
{
    double p0 = 0.0, p1 = 0.0, p2 = 0.0, p3 = 0.0;
    int i;
    for (i = 0; i + 3 < ny; i += 4) {
        p0 += v[i] * 0.0;
        p1 += v[i + 1] * 0.0;
        p2 += v[i + 2] * 0.0;
        p3 += v[i + 3] * 0.0;
    }
    for (; i < ny; ++i) {
        p0 += v[i] * 0.0;
    }
    return (p0 + p1) + (p2 + p3) == 0.0;
}

/* Evaluate k = f(t, y) with the finiteness and barrier checks. */
static int ef_eval(ef_rhs_fn f, void *ctx, int ny, double t, const double *y, double *k,
                   ef_stats *st)
{
    double margin = (double)NAN;
    if (!ef_all_finite(ny, y)) {
        return EF_EVAL_NONFINITE;
    }
    st->n_rhs += 1;
    if (f(ctx, t, y, k, &margin) != 0) {
        return EF_EVAL_RHS_ERROR;
    }
    if (!ef_all_finite(ny, k)) {
        return EF_EVAL_NONFINITE;
    }
    if (!(margin > 0.0) || !isfinite(margin)) {
        return EF_EVAL_OUTSIDE;
    }
    return EF_EVAL_OK;
}

/* RMS norm of v / scale, scale = atol + rtol*|w|. */
static double ef_rms_scaled(int ny, const double *v, const double *w, double rtol, double atol)
{
    double sum = 0.0;
    int i;
    for (i = 0; i < ny; ++i) {
        double q = v[i] / (atol + rtol * fabs(w[i]));
        sum += q * q;
    }
    return sqrt(sum / (double)ny);
}

/*
 * Automatic initial step (Hairer, Norsett & Wanner, Sec. II.4; scipy's
 * select_initial_step with error-estimator order 4).  If the probe point lies
 * outside the feasible set the probe step is reduced by 4 a few times; if it
 * never gets inside the tentative step is returned and the step loop handles it.
 * Returns a status (EF_STATUS_OK or EF_STATUS_RHS_ERROR) and writes *h_out.
 */
static int ef_initial_step(ef_rhs_fn f, void *ctx, int ny, double t0, double tf, double dir,
                           const double *y0, const double *f0, double rtol, double atol,
                           double hmax, double hmin, double *y1, double *f1, ef_stats *st,
                           double *h_out)
{
    const double interval = fabs(tf - t0);
    double d0, d1, d2, h0, h1, sum;
    int i, tries, r = EF_EVAL_OUTSIDE;

    d0 = ef_rms_scaled(ny, y0, y0, rtol, atol);
    d1 = ef_rms_scaled(ny, f0, y0, rtol, atol);
    h0 = (d0 < 1e-5 || d1 < 1e-5) ? 1e-6 : 0.01 * d0 / d1;
    if (h0 > interval) {
        h0 = interval;
    }
    for (tries = 0; tries < 16 && h0 >= hmin; ++tries) {
        for (i = 0; i < ny; ++i) {
            y1[i] = y0[i] + h0 * dir * f0[i];
        }
        r = ef_eval(f, ctx, ny, t0 + h0 * dir, y1, f1, st);
        if (r == EF_EVAL_RHS_ERROR) {
            return EF_STATUS_RHS_ERROR;
        }
        if (r == EF_EVAL_OK) {
            break;
        }
        h0 *= EF_BARRIER_FACTOR;
    }
    if (r != EF_EVAL_OK) {
        *h_out = h0 < hmin ? hmin : h0;
        return EF_STATUS_OK;
    }
    sum = 0.0;
    for (i = 0; i < ny; ++i) {
        double q = (f1[i] - f0[i]) / (atol + rtol * fabs(y0[i]));
        sum += q * q;
    }
    d2 = sqrt(sum / (double)ny) / h0;
    if (d1 <= 1e-15 && d2 <= 1e-15) {
        h1 = h0 * 1e-3 > 1e-6 ? h0 * 1e-3 : 1e-6;
    } else {
        h1 = pow(0.01 / (d1 > d2 ? d1 : d2), 0.2);
    }
    h1 = h1 < 100.0 * h0 ? h1 : 100.0 * h0;
    h1 = h1 < interval ? h1 : interval;
    h1 = h1 < hmax ? h1 : hmax;
    *h_out = h1;
    return EF_STATUS_OK;
}

/*
 * One trial step of signed size h from (t, y) with K[0] = f(t, y) already set (and checked
 * finite). Writes K[1..6] and ynew; returns an EF_EVAL_* code.
 *
 * Each stage's input is one loop over the components, ((0.0 + a_s0 K_0) + a_s1 K_1) + ...
 * in stage order, then y + h * sum: the bits of summing stage by stage into a zeroed buffer.
 * A stage's output needs no finiteness test of its own: the next stage's input (or ynew)
 * has a nonzero coefficient on it (a_{s,s-1}, b_5), so a non-finite output makes that input
 * non-finite, which is rejected before the next evaluation as ef_eval would have rejected
 * the output (the caller treats both alike: EF_EVAL_OUTSIDE or _NONFINITE, a barrier
 * rejection, with the same right-hand sides evaluated). The last stage's output is tested.
 * Stage 1 has zero weight in ynew (b_1 = 0): adding 0 * K_1 (finite) to a sum that starts at
 * +0.0 changes no bit, so it is left out.
 */
static int ef_trial_step(ef_rhs_fn f, void *ctx, int ny, double t, double t_new, double h,
                         const double *y, double *K, double *ytmp, double *ynew, ef_stats *st)
{
    const size_t n = (size_t)ny;
    const double *K0 = K, *K1 = K + n, *K2 = K + 2 * n, *K3 = K + 3 * n, *K4 = K + 4 * n,
                 *K5 = K + 5 * n;
    double margin;
    int i, r;
#define EF_STAGE(s, expr)                                                                   \
    for (i = 0; i < ny; ++i) {                                                              \
        ytmp[i] = y[i] + h * (expr);                                                        \
    }                                                                                       \
    if (!ef_all_finite(ny, ytmp)) {                                                         \
        return EF_EVAL_NONFINITE;                                                           \
    }                                                                                       \
    st->n_rhs += 1;                                                                         \
    margin = (double)NAN;                                                                   \
    if (f(ctx, t + ef_c[s] * h, ytmp, K + (size_t)(s) * n, &margin) != 0) {                 \
        return EF_EVAL_RHS_ERROR;                                                           \
    }                                                                                       \
    if (!(margin > 0.0) || !isfinite(margin)) {                                             \
        return EF_EVAL_OUTSIDE;                                                             \
    }
    EF_STAGE(1, 0.0 + ef_a[1][0] * K0[i])
    EF_STAGE(2, (0.0 + ef_a[2][0] * K0[i]) + ef_a[2][1] * K1[i])
    EF_STAGE(3, ((0.0 + ef_a[3][0] * K0[i]) + ef_a[3][1] * K1[i]) + ef_a[3][2] * K2[i])
    EF_STAGE(4, (((0.0 + ef_a[4][0] * K0[i]) + ef_a[4][1] * K1[i]) + ef_a[4][2] * K2[i])
                + ef_a[4][3] * K3[i])
    EF_STAGE(5, ((((0.0 + ef_a[5][0] * K0[i]) + ef_a[5][1] * K1[i]) + ef_a[5][2] * K2[i])
                 + ef_a[5][3] * K3[i]) + ef_a[5][4] * K4[i])
#undef EF_STAGE
    for (i = 0; i < ny; ++i) {
        ynew[i] = y[i] + h * (((((0.0 + ef_b[0] * K0[i]) + ef_b[2] * K2[i]) + ef_b[3] * K3[i])
                               + ef_b[4] * K4[i]) + ef_b[5] * K5[i]);
    }
    r = ef_eval(f, ctx, ny, t_new, ynew, K + (size_t)(EF_NSTAGES - 1) * n, st);
    return r;
}

/* err[0..ny) is scratch: each component's error sum in stage order (stage 1's weight is 0:
   left out, the same bits as above), then the scaled error, summed in component order */
static double ef_error_norm(int ny, double h, const double *K, const double *y,
                            const double *ynew, double rtol, double atol, double *err)
{
    const size_t n = (size_t)ny;
    const double *K0 = K, *K2 = K + 2 * n, *K3 = K + 3 * n, *K4 = K + 4 * n, *K5 = K + 5 * n,
                 *K6 = K + 6 * n;
    double sum = 0.0;
    int i;
    for (i = 0; i < ny; ++i) {
        const double e = (((((0.0 + ef_e[0] * K0[i]) + ef_e[2] * K2[i]) + ef_e[3] * K3[i])
                           + ef_e[4] * K4[i]) + ef_e[5] * K5[i]) + ef_e[6] * K6[i];
        const double ya = fabs(y[i]), yb = fabs(ynew[i]);
        err[i] = e * h / (atol + rtol * (ya > yb ? ya : yb));
    }
    for (i = 0; i < ny; ++i) {
        sum += err[i] * err[i];
    }
    return sqrt(sum / (double)ny);
}

/* the dense rows of the first count components; stage 1's row of P is 0 (left out: the
   same bits, as above) */
static void ef_dense_coeffs(int ny, int count, double h, const double *K, const double *y,
                            double *c)
{
    const size_t n = (size_t)ny;
    int i, j, q;
    for (i = 0; i < count; ++i) {
        c[i] = y[i];
    }
    for (q = 0; q < 4; ++q) {  /* each of the four sums of a component in stage order */
        const double p0 = ef_p[0][q], p2 = ef_p[2][q], p3 = ef_p[3][q], p4 = ef_p[4][q],
                     p5 = ef_p[5][q], p6 = ef_p[6][q];
        double *cq = c + (size_t)(q + 1) * n;
        (void)j;
        for (i = 0; i < count; ++i) {
            const size_t k = (size_t)i;
            cq[k] = h * ((((((0.0 + K[k] * p0) + K[2 * n + k] * p2) + K[3 * n + k] * p3)
                           + K[4 * n + k] * p4) + K[5 * n + k] * p5) + K[6 * n + k] * p6);
        }
    }
}

long ef_work_size(int ny)
{
    return ny > 0 ? EF_WORK_SIZE(ny) : 0L;
}

int ef_integrate(ef_rhs_fn f, void *ctx, int ny, double t0, double tf, const double *y0,
                 const ef_options *opt, long cap, double *t_out, double *y_out,
                 double *dense_out, double *work, ef_stats *stats)
{
    double rtol = 1e-3, atol = 1e-6, h_user = 0.0, hmax = (double)INFINITY, hmin_user = 0.0;
    long max_steps = 0, n_out;
    const volatile int *cancel = NULL;
    int dense = 0;
    int (*on_step)(void *, double, double, const double *, const double *) = NULL;
    void *user = NULL;
    const double *k0 = NULL;
    double dir, t, h;
    double *K, *ytmp, *ynew;
    size_t n;
    int i, r, status;

    if (stats == NULL) {
        return EF_STATUS_INVALID;
    }
    stats->n_steps = stats->n_accepted = stats->n_rejected = 0;
    stats->n_rejected_barrier = stats->n_rhs = 0;
    stats->t_end = t0;
    stats->t_fail = t0;
    stats->status = EF_STATUS_INVALID;
    if (opt != NULL) {
        rtol = opt->rtol;
        atol = opt->atol;
        h_user = opt->h0;
        hmax = opt->hmax > 0.0 ? opt->hmax : (double)INFINITY;
        hmin_user = opt->hmin;
        max_steps = opt->max_steps;
        cancel = opt->cancel;
        dense = opt->dense_components;
        on_step = opt->on_step;
        user = opt->user;
        k0 = opt->k0;
    }
    if (f == NULL || ny < 1 || y0 == NULL || cap < 1 || t_out == NULL || y_out == NULL ||
        dense_out == NULL || work == NULL || !isfinite(t0) || !isfinite(tf) ||
        !(rtol >= 0.0) || !(atol >= 0.0) || !(rtol + atol > 0.0) || !isfinite(rtol) ||
        !isfinite(atol) || !(h_user >= 0.0) || !(hmin_user >= 0.0) || isnan(hmax) ||
        (on_step != NULL && cap < 2)) {
        return EF_STATUS_INVALID;
    }

    n = (size_t)ny;
    K = work;
    ytmp = work + (size_t)EF_NSTAGES * n;
    ynew = ytmp + n;
    dir = tf >= t0 ? 1.0 : -1.0;
    t = t0;

    t_out[0] = t0;
    for (i = 0; i < ny; ++i) {
        y_out[i] = y0[i];
    }
    n_out = 1;

    if (k0 != NULL) {  /* the caller's f(t0, y0): the checks of ef_eval, no evaluation */
        for (i = 0; i < ny; ++i) {
            K[i] = k0[i];
        }
        r = ef_all_finite(ny, y0) && ef_all_finite(ny, K) ? EF_EVAL_OK : EF_EVAL_NONFINITE;
    } else {
        r = ef_eval(f, ctx, ny, t0, y0, K, stats);
    }
    if (r == EF_EVAL_RHS_ERROR) {
        status = EF_STATUS_RHS_ERROR;
        goto done;
    }
    if (r == EF_EVAL_NONFINITE) {
        status = EF_STATUS_NONFINITE;
        goto done;
    }
    if (r == EF_EVAL_OUTSIDE) {
        status = EF_STATUS_BARRIER;
        goto done;
    }
    if (t0 == tf) {
        status = EF_STATUS_OK;
        goto done;
    }

    if (h_user > 0.0) {
        h = h_user;
    } else {
        double hmin0 = hmin_user > 0.0 ? hmin_user : 1e-12 * (fabs(t0) > 1.0 ? fabs(t0) : 1.0);
        status = ef_initial_step(f, ctx, ny, t0, tf, dir, y0, K, rtol, atol, hmax, hmin0, ytmp,
                                 K + n, stats, &h);
        if (status != EF_STATUS_OK) {
            goto done;
        }
    }

    for (;;) {
        /* the row of node n_out - 1 (a ring when streaming) */
        const long row = on_step != NULL ? (n_out - 1) % cap : n_out - 1;
        const long next = on_step != NULL ? n_out % cap : n_out;
        const double *y = y_out + (size_t)row * n;
        double hmin, ulp10, t_new = t, hs = 0.0, err = 0.0;
        int rejected = 0, barrier = 0;

        if (t == tf) {
            status = EF_STATUS_OK;
            goto done;
        }
        if (on_step == NULL && n_out >= cap) {
            status = EF_STATUS_BUFFER_FULL;
            goto done;
        }
        hmin = hmin_user > 0.0 ? hmin_user : 1e-12 * (fabs(t) > 1.0 ? fabs(t) : 1.0);
        ulp10 = 10.0 * fabs(nextafter(t, dir * (double)INFINITY) - t);
        if (hmin < ulp10) {
            hmin = ulp10;
        }
        if (h > hmax) {
            h = hmax;
        } else if (h < hmin) {
            h = hmin;
        }

        for (;;) {
            if (h < hmin) {
                status = barrier ? EF_STATUS_BARRIER : EF_STATUS_STEP_UNDERFLOW;
                goto done;
            }
            if (max_steps > 0 && stats->n_steps >= max_steps) {
                status = EF_STATUS_MAX_STEPS;
                goto done;
            }
            if (cancel != NULL && *cancel) {
                status = EF_STATUS_CANCELLED;
                goto done;
            }
            t_new = t + dir * h;
            if (dir * (t_new - tf) > 0.0) {
                t_new = tf;
            }
            hs = t_new - t;
            h = fabs(hs);
            stats->n_steps += 1;

            r = ef_trial_step(f, ctx, ny, t, t_new, hs, y, K, ytmp, ynew, stats);
            if (r == EF_EVAL_RHS_ERROR) {
                status = EF_STATUS_RHS_ERROR;
                goto done;
            }
            if (r != EF_EVAL_OK) {
                stats->n_rejected += 1;
                stats->n_rejected_barrier += 1;
                rejected = barrier = 1;
                h *= EF_BARRIER_FACTOR;
                continue;
            }
            err = ef_error_norm(ny, hs, K, y, ynew, rtol, atol, ytmp);
            if (err <= 1.0) {
                break;
            }
            stats->n_rejected += 1;
            rejected = 1;
            if (isfinite(err)) {
                double fac = EF_SAFETY * pow(err, EF_ERR_EXPONENT);
                h *= fac > EF_MIN_FACTOR ? fac : EF_MIN_FACTOR;
            } else {
                h *= EF_MIN_FACTOR;
            }
        }

        /* Accept: dense coefficients for [t, t_new], then the new node. */
        ef_dense_coeffs(ny, dense > 0 && dense < ny && on_step == NULL ? dense : ny, hs, K, y,
                        dense_out + (size_t)row * 5u * n);
        t_out[next] = t_new;
        for (i = 0; i < ny; ++i) {
            y_out[(size_t)next * n + (size_t)i] = ynew[i];
            K[i] = K[(size_t)(EF_NSTAGES - 1) * n + (size_t)i]; /* FSAL */
        }
        if (on_step != NULL
            && on_step(user, t, t_new, y_out + (size_t)next * n, dense_out + (size_t)row * 5u * n)) {
            t = t_new;
            n_out += 1;
            stats->n_accepted += 1;
            status = EF_STATUS_RHS_ERROR;
            goto done;
        }
        n_out += 1;
        stats->n_accepted += 1;
        t = t_new;
        stats->t_end = t;
        if (t != tf) {  /* the next step's size (none after the last) */
            double fac = err == 0.0 ? EF_MAX_FACTOR : EF_SAFETY * pow(err, EF_ERR_EXPONENT);
            if (fac > EF_MAX_FACTOR) {
                fac = EF_MAX_FACTOR;
            }
            if (rejected && fac > 1.0) {
                fac = 1.0;
            }
            h *= fac;
        }
    }

done:
    stats->t_end = t;
    stats->t_fail = status == EF_STATUS_OK ? (double)NAN : t;
    stats->status = status;
    return status;
}
