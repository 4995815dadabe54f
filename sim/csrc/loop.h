/*
 * loop.h - the closed loop around a scenario's compiled agents: the continuous-time
 * right-hand side, the sampled-data loop a robot's firmware runs, the true-state bound
 * check, and the counter-based noise generator.
 *
 * A generated file (sim/harness.py: closed_loop.c) describes one controller set as an
 * ef_model (sizes, graph, the agents as one call, the plant's uncertain term, the edges'
 * bounds) and returns it from edgeform_model(); everything that may differ between runs of
 * that controller set (initial state, true theta, duration, deployment settings) is run-time
 * data passed to the functions below, so one compiled library serves any number of runs.
 *
 * No heap, no global mutable run state: callers own every buffer (the one process-wide
 * setting is the continuous run's thread count, edgeform_set_threads).
 */
#ifndef EF_LOOP_H
#define EF_LOOP_H

#include <stdint.h>

#include "dopri5.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Agent i (0-based) at (t, x, x_nbr, theta_hat), in double at the interface; the agent's own
 * precision (double or float) inside. Returns nonzero on failure. */
typedef int (*ef_agent_call)(int i, double t, const double *x, const double *x_nbr,
                             const double *theta_hat, double *u, double *theta_hat_dot,
                             double *margin);
/* phi_i(x_i)^T theta_i of agent i: the plant's uncertain acceleration (d values). */
typedef int (*ef_plant_call)(int i, const double *x, const double *theta, double *w);
/* the same for every agent at once (N*d values), from the positions-first layout */
typedef int (*ef_plant_all_call)(const double *y, const double *theta, double *w);
/* A moving formation's references at t (docs/moving-formations.md): e^d_k(t) [edges * dim],
 * beta_k(t) [edges], the leader's p_0(t) [dim]. NULL in an ef_model: constant offsets and the
 * exponential beta of edge_bound. */
typedef int (*ef_reference_call)(double t, double *offset, double *beta, double *leader);

typedef struct {
    int agents, order, dim, nu, edges;
    int single;                /* 1: the agents compute in float */
    int max_neighbours;
    ef_agent_call agent;
    ef_plant_call plant;
    ef_plant_all_call plant_all;
    const int *nbr_start;      /* [agents + 1] */
    const int *nbr;            /* neighbour ids (0-based), ascending per agent */
    const int *edge_tail;      /* [edges] 0-based initial node i of edge [i, j] */
    const int *edge_head;      /* [edges] terminal node j */
    const int *edge_function;  /* [edges] 0: sqrt P(y) = y / sqrt(1 - y^2); 1: tan */
    const double *edge_offset; /* [edges * dim] e^d_k */
    const double *edge_bound;  /* [edges * 5] delta_lower, delta_upper, beta0, beta_inf, decay */
    /* adaptation_law = "projection": [agents * nu] bounds the sampled loop clamps the Euler
       step of theta_hat to (the continuous law keeps them by itself); NULL: no bounds */
    const double *theta_lower, *theta_upper;
    const int *theta_axis;     /* [nu] the one axis component j of theta_i acts on, -1: several */
    ef_reference_call reference; /* NULL unless moving; edge_tail -1: the leader's edge [0, j] */
} ef_model;

const ef_model *edgeform_model(void);

/* Threads of the continuous run's per-agent and per-edge loops (loop.c, built with -fopenmp):
 * EDGEFORM_THREADS (an integer >= 1) when set, else every core OpenMP may use; loops over
 * fewer than min_agents agents (default EF_PARALLEL_AGENTS, 256) run on the calling thread.
 * The results are bit-identical for any thread count. threads < 1 or min_agents < 1: the
 * default. Returns the threads now in effect (1 without OpenMP). Process-wide. */
int edgeform_set_threads(int threads, int min_agents);
int edgeform_threads(void);

/* The plant's acceleration disturbance ([plant], never seen by the controller): on agent i,
 * axis a (index i * dim + a),
 *   bias[ia] + amplitude[ia] sin(2 pi frequency t)
 *   + sum_k weight[k] sin(2 pi noise_frequency[k] t + phase[ia * components + k]). */
typedef struct {
    const double *bias, *amplitude;   /* [agents * dim] */
    double frequency;                 /* Hz */
    int components;                   /* sinusoids of the band-limited noise (may be 0) */
    const double *noise_frequency;    /* [components] Hz */
    const double *weight;             /* [components] */
    const double *phase;              /* [agents * dim * components] rad */
} ef_disturbance;

/* Run-time data shared by the right-hand sides (the ctx argument of ef_integrate). */
typedef struct {
    const double *theta;       /* [agents * nu] true theta_i, for the plant only */
    int enforce;               /* 1: margin <= 0 stops (barrier); 0: a forced run goes on */
    const double *u_held;      /* [agents * dim] zero-order-hold control (sampled loop) */
    const ef_disturbance *disturbance; /* NULL: none */
    double lag;                /* sampled loop: actuator time constant (s), 0: none; the applied
                                  u is u_held + (u_start - u_held) exp(-(t - t_start) / lag) */
    const double *u_start;     /* [agents * dim] the applied u at t_start */
    double t_start;
    double *terms;             /* NULL, or [agents * dim]: edgeform_plant_rhs leaves there the
                                  phi^T theta of its last call with the held u alone (the
                                  sampled loop's first stage of the next sample from it) */
} ef_context;

/* Continuous time: y = [x_1..x_N (order-major, n*d each); theta_hat_1..theta_hat_N]. The
 * margin is the smallest agent margin (or 1 when ctx->enforce is 0). */
int edgeform_rhs(void *ctx, double t, const double *y, double *dydt, double *margin);

/* The plant alone with u held, in positions-first layout y = [x_{1..N,1} (N*d values);
 * x_{1..N,2}; ...; x_{1..N,n}] (so that dense output is needed for the first N*d components
 * only); margin is always 1 (the sampled loop checks the bounds on dense output). */
int edgeform_plant_rhs(void *ctx, double t, const double *y, double *dydt, double *margin);
/* q[j] = exp(c |v[j]|), j < count: the friction plant's one exp per axis, all axes of the
 * plant at once. On x86-64 glibc two at a time by libmvec's SSE2 exp (_ZGVbN2v_exp, in every
 * x86-64; glibc documents <= 4 ulp), elsewhere (and for an odd last one) by exp. */
void edgeform_exp_scaled(long count, double c, const double *v, double *q);
/* phi_i^T theta_i of every agent at the positions-first y, as edgeform_plant_rhs adds it */
int edgeform_plant_terms(const double *y, const double *theta, double *w);

/* u (count * N * d) and margin (count * N) of every agent at count points (t[k], y[k]) of the
 * continuous layout; returns nonzero on failure. */
int edgeform_controls(long count, const double *t, const double *y, double *u, double *margin);

/* The true-state bound check at count points (t[k], x[k]) of positions-first layout (stride
 * values per point, the first N*n*d are x): per point, edge and axis (count * m * d values)
 *   gap[k]  = min(e~ - lower(t), upper(t) - e~)   (position units; +inf where both bounds are
 *             global at t = 0 and have not narrowed yet)
 *   norm[k] = min(zeta + delta_lower, delta_upper - zeta) / (delta_lower + delta_upper)
 * with zeta = P^-1(e~) / beta(t). Either output may be NULL. */
void edgeform_edge_margins(long count, const double *t, const double *y, long stride,
                           double *gap, double *norm);

/* The counter-th standard normal of the stream seed (see loop.c), and count of them. */
double edgeform_normal(uint64_t seed, uint64_t counter);
void edgeform_normals(uint64_t seed, uint64_t start, long count, double *out);

typedef struct {
    double rate;          /* Hz */
    double duration;      /* s */
    double rtol, atol;    /* plant integration between samples */
    const double *noise;  /* [order] std of the noise on each measured x_{j,q} */
    long delay;           /* neighbours' states arrive this many samples late */
    double u_max;         /* per-axis saturation; <= 0 or inf: none */
    uint64_t seed;
    int enforce;          /* 1: the run stops where a bound is first left */
    long max_steps;       /* integrator step attempts over the whole run; <= 0: no limit */
    int points_per_step;  /* dense-output points checked per integrator step (>= 1) */
    long record_stride;   /* record every record_stride-th sample (>= 1) */
    long record_cap;      /* capacity of the record buffers */
    const volatile int *cancel; /* nonzero: stop (SIGINT) */
    int anti_windup;      /* 1: where u_max clips an axis, no adaptation that pushes u further
                             into the clip (docs/adaptation.md) */
    const ef_disturbance *disturbance; /* the plant's disturbance; NULL: none */
    double actuator_lag;  /* s, first-order lag from the held u to the applied u; 0: none */
    int prove_inside;     /* 1: a step whose quartic provably stays inside every bound and
                             above the run's minima so far (each e~ moves at most
                             sum_k>=1 |c_k| from its start; the bounds are narrowest at the
                             step's smaller beta) is checked at its node only, the others at
                             every point: the same minima and first violation. 0: every point
                             of every step */
} ef_sampled_options;

enum {
    EF_RUN_OK = 0,          /* reached the duration */
    EF_RUN_LEFT_FUNNEL = 1, /* a true edge error left its bound (enforced runs stop there) */
    EF_RUN_NONFINITE = 2,   /* a state or a control became non-finite: divergence */
    EF_RUN_MAX_STEPS = 3,   /* the step budget ran out (undecided) */
    EF_RUN_UNDERFLOW = 4,   /* the integrator's step size collapsed (undecided) */
    EF_RUN_CANCELLED = 5,
    EF_RUN_ERROR = 6,       /* an agent or plant call failed, or bad arguments */
    EF_RUN_BUFFER = 7       /* the record buffers were too small (caller error) */
};

#define EF_GROWTH_WINDOWS 8

typedef struct {
    int status;
    long samples;          /* control samples taken */
    long agent_samples;    /* samples * agents */
    long saturated;        /* agent-samples in which u_max clipped an axis */
    long stop_cues;        /* agent-samples whose own (measured) margin was not > 0 */
    double min_measured_margin, min_measured_t; int min_measured_agent;
    double min_gap, min_gap_t; int min_gap_edge, min_gap_axis;       /* 1-based */
    double min_norm, min_norm_t; int min_norm_edge, min_norm_axis;   /* 1-based */
    double violation_t; int violation_edge, violation_axis;          /* NaN / 0: none */
    double max_abs_u, max_abs_x, max_abs_theta_hat;
    double head_rms, tail_rms; /* RMS of x_{i,q>=2} and theta_hat at the samples before /
                                  after 0.75 T */
    double final_max_abs_error; int final_edge, final_axis;
    double t_end;
    long n_rhs, n_steps, n_rejected, checked_points, recorded;
    double tail_error[EF_GROWTH_WINDOWS]; /* max |e~| at the samples of each of the equal
                                             windows of [0.75 T, T) (-1: no sample there) */
} ef_sampled_stats;

/* doubles of work edgeform_sampled needs */
long edgeform_sampled_work_size(const ef_sampled_options *opt);

/*
 * The sampled-data loop (SPEC section 1, [deployment]). y0 = [x(0) (N*n*d); theta_hat(0)
 * (N*nu)]; theta = true theta (N*nu). Records (every record_stride-th sample, plus the end):
 *   rec_t[r], rec_y[r * ny] (true x and theta_hat), rec_u[r * N*d] (u applied from rec_t[r]),
 *   rec_margin[r * N] (each agent's own margin from its measurements; NaN at the end point,
 *   which is no control sample).
 */
int edgeform_sampled(const ef_sampled_options *opt, const double *y0, const double *theta,
                     double *rec_t, double *rec_y, double *rec_u, double *rec_margin,
                     double *work, long work_size, ef_sampled_stats *stats);

/* ------------------------------------------------------------------ continuous, streaming */

/* The states kept besides the recorded grid: where the run's extremes were found. */
enum { EF_AT_MIN_GAP = 0, EF_AT_MIN_NORM = 1, EF_AT_MAX_U = 2, EF_AT_MIN_AGENT = 3,
       EF_AT_VIOLATION = 4, EF_EXTREMES = 5 };

typedef struct {
    double duration;
    double rtol, atol;
    long max_steps;            /* step attempts; <= 0: no limit */
    int points_per_step;       /* checked points per accepted step (>= 1): theta = j / p,
                                  j = 1..p (j = p: the new node), plus t = 0 */
    int enforce;               /* 1: the agents' margins are a barrier (ef_context.enforce) */
    double record_dt;          /* record the first checked point at or after every multiple
                                  of record_dt (> 0), plus the end point */
    long record_cap;           /* rows of rec_t / rec_y; >= duration / record_dt + 2 */
    const volatile int *cancel;
    const ef_disturbance *disturbance;
} ef_continuous_options;

typedef struct {
    int status;            /* EF_STATUS_* of ef_integrate (EF_STATUS_BUFFER_FULL: the record
                              buffer was too small, a caller error) */
    long n_steps, n_accepted, n_rejected, n_rejected_barrier, n_rhs;
    double t_end, t_fail;
    long checked_points, recorded;
    double min_gap, min_gap_t; int min_gap_edge, min_gap_axis;      /* 1-based */
    double min_norm, min_norm_t; int min_norm_edge, min_norm_axis;  /* 1-based */
    double violation_t; int violation_edge, violation_axis;         /* NaN / 0: none */
    double min_agent_margin, min_agent_t; int min_agent;            /* the C's own margins */
    double max_abs_u, max_abs_u_t, max_abs_x, max_abs_theta_hat;    /* NaN sticks */
    double head_rms, tail_rms; /* time-weighted (trapezoid) RMS of x_{i,q>=2} and theta_hat at
                                  the checked points before / from 0.75 T */
    double tail_error[EF_GROWTH_WINDOWS]; /* max |e~| at the checked points of each equal window
                                             of [0.75 T, T] (-1: none; non-finite: inf) */
    double extreme_t[EF_EXTREMES];        /* time of each kept state (NaN: none) */
} ef_continuous_stats;

/* doubles of work edgeform_continuous needs */
long edgeform_continuous_work_size(void);

/*
 * The continuous closed loop (edgeform_rhs) integrated by DOPRI5 in streaming mode: at
 * points_per_step points of every accepted step's dense output (the whole state) the true
 * state's bound margins (gap, normalized: edgeform_edge_margins), the agents' u and own
 * margins (edgeform_controls), the growth sums and the tail envelope are folded into the
 * stats; the first checked point outside a bound is the first violation (the run goes on,
 * as the barrier is the agents' margins). Memory: the recorded grid plus O(ny), whatever the
 * number of steps. Records rec_t[r], rec_y[r * ny]; extreme_y[k * ny] the state at
 * extreme_t[k]. Returns stats->status.
 */
int edgeform_continuous(const ef_continuous_options *opt, const double *y0, const double *theta,
                        double *rec_t, double *rec_y, double *extreme_y, double *work,
                        long work_size, ef_continuous_stats *stats);

/* The same checks for an integrator of the caller's (sim/csrc/cvode.c): begin (checks y0 at
 * t = 0; state: edgeform_stream_size() bytes; work: ny + 2 m d doubles), then every point in
 * time order (nonzero: stop), then end with the integrator's status and counters (records the
 * end point, the RMS). Each returns an EF_STATUS_*. */
long edgeform_stream_size(void);
int edgeform_stream_begin(void *state, const ef_continuous_options *opt, const double *y0,
                          double *rec_t, double *rec_y, double *extreme_y, double *work,
                          long work_size, ef_continuous_stats *stats);
int edgeform_stream_point(void *state, double t, const double *y);
int edgeform_stream_end(void *state, int status, const ef_stats *integration);

#ifdef __cplusplus
}
#endif

#endif /* EF_LOOP_H */
