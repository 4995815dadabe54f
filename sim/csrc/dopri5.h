/*
 * dopri5.h - allocation-free Dormand-Prince 5(4) integrator with a feasibility barrier.
 *
 * Embedded-style C99: no heap allocation, no global state, no I/O.  The method,
 * error norm, step-size controller, automatic initial step and continuous
 * extension are those of scipy.integrate.RK45 (Dormand & Prince 1980; quartic
 * dense output of Shampine 1986), plus a barrier test on every trial step.
 *
 * Right-hand side
 *   int f(void *ctx, double t, const double *y, double *dydt, double *margin)
 *   must write dydt[0..ny-1] and *margin and return 0.  margin > 0 (and finite)
 *   means (t, y) is inside the feasible set; margin <= 0 or NaN means outside,
 *   where dydt may be garbage.  Use margin = 1.0 when there is no barrier.
 *   *margin is preset to NaN before each call, so an rhs that does not write
 *   it is treated as "outside".  A nonzero return aborts the integration.
 *
 * Step acceptance (all required):
 *   - every stage argument y_i and derivative k_i (i = 2..7) is finite;
 *   - every stage margin (i = 2..7, k_7 being the FSAL stage at (t+h, y_new))
 *     is finite and > 0;
 *   - err = RMS_i( h*sum_j E_j k_j[i] / (atol + rtol*max(|y[i]|, |y_new[i]|)) ) <= 1.
 *   A step failing one of the first two tests ("barrier rejection") is retried
 *   with h *= 0.25.  An error-test failure uses h *= max(0.2, 0.9*err^(-1/5)).
 *   After an accepted step h *= min(10, 0.9*err^(-1/5)) (10 if err == 0),
 *   capped at 1 if the step was preceded by a rejection.  The last step is
 *   clipped so that tf is hit exactly; backward integration (tf < t0) works.
 *
 * Dense output representation (per accepted step s, t_out[s] -> t_out[s+1]):
 *   c = dense_out + s*5*ny is a row-major [5][ny] block with
 *     c[0*ny+i] = y_out[s*ny+i]                      (y at the left node)
 *     c[k*ny+i] = h * Q[i][k-1],  k = 1..4,  Q = K^T P  (scipy's RkDenseOutput.Q)
 *   where h = t_out[s+1] - t_out[s] (exactly, as computed in double).  Then for
 *   theta = (t - t_out[s]) / h in [0, 1]:
 *     y(t)[i] = c0 + theta*(c1 + theta*(c2 + theta*(c3 + theta*c4)))
 *   i.e. an ordinary power-basis quartic in theta.  At theta = 1 it reproduces
 *   y_out[s+1] up to rounding, so the interpolant is continuous.
 */
#ifndef EF_DOPRI5_H
#define EF_DOPRI5_H

#ifdef __cplusplus
extern "C" {
#endif

typedef int (*ef_rhs_fn)(void *ctx, double t, const double *y, double *dydt, double *margin);
/* returns 0 on success */

typedef struct {
    double rtol;    /* relative tolerance, >= 0 */
    double atol;    /* absolute tolerance, >= 0 (rtol + atol > 0) */
    double h0;      /* initial |step|; 0: automatic (Hairer / scipy select_initial_step) */
    double hmax;    /* maximum |step|; 0: unbounded */
    double hmin;    /* minimum |step|; 0: 1e-12 * max(1, |t|).  Never below 10 ulp(t). */
    long max_steps; /* maximum number of step attempts (accepted + rejected); <= 0: no limit */
    const volatile int *cancel; /* NULL, or polled before every step attempt: nonzero stops
                                   the integration with EF_STATUS_CANCELLED */
    int dense_components;       /* 0: dense output of every component; k > 0: of the first
                                   k only (the other dense_out entries are left unwritten) */
    /* NULL, or called after every accepted step t0 -> t1 with the new node y1 and the step's
       dense coefficients (all components, layout above): streaming. With it the buffers are
       a ring of cap >= 2 rows (node s in row s % cap, step s's coefficients in row s % cap),
       so a run of any length never fills them; a nonzero return stops the integration with
       EF_STATUS_RHS_ERROR. */
    int (*on_step)(void *user, double t0, double t1, const double *y1, const double *dense);
    void *user;
    /* NULL, or f(t0, y0) as the caller knows it (the same bits f would return there, e.g. a
       previous call's last derivative): used as the first stage instead of evaluating f
       (not counted in n_rhs; still checked finite). After a call with n_accepted > 0,
       work[0..ny) holds f(t_end, y_end) (the last accepted step's FSAL stage). */
    const double *k0;
} ef_options;

typedef struct {
    long n_steps;            /* step attempts = n_accepted + n_rejected */
    long n_accepted;         /* accepted steps; points stored = n_accepted + 1 */
    long n_rejected;         /* all rejected attempts (error test + barrier) */
    long n_rejected_barrier; /* subset of n_rejected failing the barrier/finiteness test */
    long n_rhs;              /* right-hand-side evaluations */
    double t_end;            /* last accepted time (= t_out[n_accepted]) */
    double t_fail;           /* status != 0: time at which the integration stopped; else NaN */
    int status;              /* EF_STATUS_* */
} ef_stats;

enum {
    EF_STATUS_INVALID = -1,      /* invalid arguments; nothing stored */
    EF_STATUS_OK = 0,            /* reached tf */
    EF_STATUS_BARRIER = 1,       /* step fell below hmin with barrier rejections in the
                                    current step (escape / feasible set left); also
                                    returned if the initial point has margin <= 0 */
    EF_STATUS_MAX_STEPS = 2,     /* max_steps attempts exceeded */
    EF_STATUS_NONFINITE = 3,     /* non-finite y0 or f(t0, y0) (non-finite trial
                                    stages are barrier rejections, never accepted) */
    EF_STATUS_RHS_ERROR = 4,     /* rhs returned nonzero */
    EF_STATUS_BUFFER_FULL = 5,   /* cap points stored before reaching tf */
    EF_STATUS_STEP_UNDERFLOW = 6, /* step fell below hmin from error-test rejections only */
    EF_STATUS_CANCELLED = 7       /* *opt->cancel became nonzero (e.g. SIGINT) */
};

/* Number of doubles ef_integrate needs in `work`: 9*ny (7 stages + 2 state vectors). */
#define EF_WORK_SIZE(ny) (9L * (long)(ny))

/* Same as EF_WORK_SIZE, callable through an FFI. */
long ef_work_size(int ny);

/*
 * Integrate y' = f(t, y) from t0 to tf.
 *   ny        state dimension, >= 1
 *   y0[ny]    initial state
 *   opt       options; NULL: rtol = 1e-3, atol = 1e-6, everything else automatic
 *   cap       capacity in points (>= 1); stored points = stats->n_accepted + 1
 *   t_out     [cap]          accepted times, t_out[0] = t0
 *   y_out     [cap * ny]     accepted states, row-major, y_out[0..ny-1] = y0
 *   dense_out [cap * 5 * ny] dense coefficients (see top of file); row s describes the
 *                            step t_out[s] -> t_out[s+1]; the last stored row is unused
 *   work      [EF_WORK_SIZE(ny)] scratch
 *   stats     filled on return (required)
 * Returns stats->status.  All stored data are valid for every status >= 0, so the
 * trajectory can be reconstructed on [t0, stats->t_end].
 */
int ef_integrate(ef_rhs_fn f, void *ctx, int ny, double t0, double tf, const double *y0,
                 const ef_options *opt, long cap, double *t_out, double *y_out,
                 double *dense_out, double *work, ef_stats *stats);

#ifdef __cplusplus
}
#endif

#endif /* EF_DOPRI5_H */
