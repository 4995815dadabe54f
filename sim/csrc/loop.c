/*
 * loop.c - the closed loop around a scenario's compiled agents (see loop.h).
 *
 * Noise generator: the counter-th standard normal of stream `seed` is Box-Muller on two
 * outputs of splitmix64 (Steele, Lea & Flood 2014), taken directly at their position in the
 * sequence: out(s, c) = mix(s + (c + 1) * 0x9e3779b97f4a7c15) with mix the splitmix64
 * finalizer, u1 = ((out(s, 2c) >> 11) + 0.5) 2^-53 in (0, 1), u2 = (out(s, 2c + 1) >> 11)
 * 2^-53, z = sqrt(-2 ln u1) cos(2 pi u2). The integer stream is exact on every machine; the
 * transform uses libm's log, sqrt and cos (as the controllers and the plant use exp and
 * tanh), so runs are bit-for-bit reproducible with the same C library. A measurement's
 * counter is fixed by (sample k, measuring agent i, slot p: 0 own state, 1.. neighbours in
 * x_nbr order, component c): ((k N + i)(max_neighbours + 1) + p) n d + c, so the noise of one
 * measurement never depends on the order of evaluation or on other settings.
 */
#include "loop.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#ifdef _OPENMP
#include <omp.h>
#endif

#include "ef_sizes.h" /* generated: EF_MAX_* stack buffer sizes of this controller set */

/* x86-64 glibc: the friction plant's exps two at a time by libmvec (edgeform_exp_scaled) */
#if defined(__x86_64__) && defined(__GLIBC__) && !defined(EF_NO_MVEC)
#define EF_MVEC 1
#include <emmintrin.h>
#else
#define EF_MVEC 0
#endif

#define EF_PI 3.14159265358979323846
#define EF_INTERVAL_CAP 64 /* integrator points per call between two samples */
/* relative rounding allowance of a quartic's evaluation (a few ulp of the sum of its terms'
   magnitudes, times 1e3 for safety) in the proof that a step stays inside its bounds */
#define EF_INSIDE_SLACK 1e-12

/* ------------------------------------------------------------------ threads */
/* The continuous run's per-agent loops (controls and plant in the right-hand side, the
   controls at every checked point) and per-edge loop (the true-state bound check) run on
   ef_threads_setting threads from EF_PARALLEL_AGENTS agents on (built with -fopenmp; without
   it, or below the threshold, on the calling thread). Each agent and edge writes only its own
   outputs and every reduction (min, argmin, sums) stays serial in index order, so the results
   are bit-identical for any thread count. The setting is process-wide configuration, not run
   state: EDGEFORM_THREADS (an integer >= 1) when set, else every core OpenMP may use
   (omp_get_max_threads: OMP_NUM_THREADS, the affinity mask); edgeform_set_threads changes it. */
#ifndef EF_PARALLEL_AGENTS
#define EF_PARALLEL_AGENTS 256
#endif

static int ef_threads_setting = 0;          /* 0: not read yet */
static int ef_min_agents = EF_PARALLEL_AGENTS;

static int ef_default_threads(void)
{
    const char *env = getenv("EDGEFORM_THREADS");
    if (env != NULL && *env != '\0') {
        char *end = NULL;
        const long v = strtol(env, &end, 10);
        if (end != NULL && *end == '\0' && v >= 1 && v <= 4096) {
            return (int)v;
        }
    }
#ifdef _OPENMP
    return omp_get_max_threads();
#else
    return 1;
#endif
}

int edgeform_threads(void)
{
    if (ef_threads_setting < 1) {
        ef_threads_setting = ef_default_threads();
    }
#ifdef _OPENMP
    return ef_threads_setting;
#else
    return 1;
#endif
}

int edgeform_set_threads(int threads, int min_agents)
{
    ef_threads_setting = threads >= 1 ? threads : ef_default_threads();
    ef_min_agents = min_agents >= 1 ? min_agents : EF_PARALLEL_AGENTS;
    return edgeform_threads();
}

/* threads for a loop over `agents` agents (or their edges) */
static int ef_team(int agents)
{
    return agents >= ef_min_agents ? edgeform_threads() : 1;
}

/* ------------------------------------------------------------------ noise */
static uint64_t ef_splitmix(uint64_t seed, uint64_t counter)
{
    uint64_t z = seed + (counter + 1u) * UINT64_C(0x9e3779b97f4a7c15);
    z = (z ^ (z >> 30)) * UINT64_C(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)) * UINT64_C(0x94d049bb133111eb);
    return z ^ (z >> 31);
}

double edgeform_normal(uint64_t seed, uint64_t counter)
{
    const double scale = 1.0 / 9007199254740992.0; /* 2^-53 */
    double u1 = ((double)(ef_splitmix(seed, 2u * counter) >> 11) + 0.5) * scale;
    double u2 = (double)(ef_splitmix(seed, 2u * counter + 1u) >> 11) * scale;
    return sqrt(-2.0 * log(u1)) * cos(2.0 * EF_PI * u2);
}

void edgeform_normals(uint64_t seed, uint64_t start, long count, double *out)
{
    long k;
    for (k = 0; k < count; ++k) {
        out[k] = edgeform_normal(seed, start + (uint64_t)k);
    }
}

/* ------------------------------------------------------------------ bounds */
static double ef_iota(int fn)
{
    return fn == 0 ? 1.0 : EF_PI / 2.0;
}

static double ef_P(int fn, double y)
{
    return fn == 0 ? y / sqrt(1.0 - y * y) : tan(y);
}

/* P^-1, saturating where e^2 would overflow (the C controllers' margin does the same) */
static double ef_P_inv(int fn, double e)
{
    if (fn == 0) {
        if (fabs(e) >= 1e18) {
            return e > 0 ? 1.0 : -1.0;
        }
        return e / sqrt(1.0 + e * e);
    }
    return atan(e);
}

/* the references of a moving formation at t (m->reference), NaN if they fail */
typedef struct {
    double offset[EF_REF_EDGES * EF_MAX_DIM], beta[EF_REF_EDGES], leader[EF_MAX_DIM];
} ef_ref;

static void ef_reference_at(const ef_model *m, double t, ef_ref *r)
{
    int k;
    if (m->reference != NULL && m->reference(t, r->offset, r->beta, r->leader) != 0) {
        for (k = 0; k < m->edges * m->dim; ++k) {
            r->offset[k] = NAN;
        }
    }
}

/* e~ of edge k, axis a at x (agent i's position at x + i * stride); the leader's edge starts
   at p_0(t) */
static double ef_edge_error(const ef_model *m, const ef_ref *r, const double *x, long stride,
                            int k, int a)
{
    const int d = m->dim, tail = m->edge_tail[k];
    const double start = tail < 0 ? r->leader[a] : x[tail * stride + a];
    const double offset = m->reference != NULL ? r->offset[k * d + a] : m->edge_offset[k * d + a];
    return start - x[m->edge_head[k] * stride + a] - offset;
}

/* beta(t) of the bound row b: the exponential funnel, or from the one-entry cache when it
   holds (b, t) (NULL: none); the sampled loop's step end is its node and the next step's
   start, so one exp serves the three */
typedef struct {
    const double *row;
    double t, value;
} ef_beta_cache;

static double ef_beta_of(ef_beta_cache *cache, const double *b, double t)
{
    double beta;
    if (cache != NULL && cache->row == b && cache->t == t) {
        return cache->value;
    }
    beta = (b[2] - b[3]) * exp(-b[4] * t) + b[3];
    if (cache != NULL) {
        cache->row = b;
        cache->t = t;
        cache->value = beta;
    }
    return beta;
}

/* gap and normalized margin of every edge and axis at (t, x) (agent i's position at
   x + i * stride), ref the references at t (ef_reference_at). beta(t) and the bounds are
   computed once for a run of consecutive edges with the same bound (the usual case). */
static void ef_margins_range(const ef_model *m, const ef_ref *ref, double t, const double *x,
                             long stride, double *gap, double *norm, ef_beta_cache *cache,
                             int k0, int k1)
{
    const int d = m->dim;
    const double *prev = NULL;
    double inv_beta = 0.0, lower = 0.0, upper = 0.0, inv_width = 0.0;
    int k, a, prev_fn = -1;
    for (k = k0; k < k1; ++k) {
        const int fn = m->edge_function[k];
        const double *b = m->edge_bound + 5 * k;
        const double dl = b[0], du = b[1];
        if (m->reference != NULL || prev == NULL || fn != prev_fn
            || memcmp(prev, b, 5 * sizeof(double)) != 0) {
            const double beta = m->reference != NULL ? ref->beta[k] : ef_beta_of(cache, b, t);
            inv_beta = 1.0 / beta;
            inv_width = 1.0 / (dl + du);
            lower = dl * beta >= ef_iota(fn) ? -INFINITY : -ef_P(fn, dl * beta);
            upper = du * beta >= ef_iota(fn) ? INFINITY : ef_P(fn, du * beta);
            prev = b;
            prev_fn = fn;
        }
        for (a = 0; a < d; ++a) {
            const double e = ef_edge_error(m, ref, x, stride, k, a);
            double g = e - lower < upper - e ? e - lower : upper - e;
            if (g != g || e != e) {
                g = -INFINITY;
            }
            if (gap != NULL) {
                gap[k * d + a] = g;
            }
            if (norm != NULL) {  /* P^-1 only when asked for */
                const double zeta = ef_P_inv(fn, e) * inv_beta;
                double z = zeta + dl < du - zeta ? zeta + dl : du - zeta;
                if (z != z) {
                    z = -INFINITY;
                }
                norm[k * d + a] = z * inv_width;
            }
        }
    }
}

/* every edge's margins, beta(t) from the one-entry cache (the sampled loop) */
static void ef_margins_cached(const ef_model *m, const ef_ref *ref, double t, const double *x,
                              long stride, double *gap, double *norm, ef_beta_cache *cache)
{
    ef_margins_range(m, ref, t, x, stride, gap, norm, cache, 0, m->edges);
}

/* every edge's margins (no beta cache) with the edges split into one contiguous range per thread (the continuous
   run's checks): each range recomputes its first edge's bound, the same operations on the
   same numbers, so the same bits as one range */
static void ef_margins_par(const ef_model *m, const ef_ref *ref, double t, const double *x,
                           long stride, double *gap, double *norm)
{
    const int ef_nt = ef_team(m->agents);
    if (ef_nt <= 1) {
        ef_margins_range(m, ref, t, x, stride, gap, norm, NULL, 0, m->edges);
        return;
    }
#ifdef _OPENMP
#pragma omp parallel num_threads(ef_nt)
    {
        const int nt = omp_get_num_threads(), id = omp_get_thread_num();
        const int k0 = (int)((long)m->edges * id / nt);
        const int k1 = (int)((long)m->edges * (id + 1) / nt);
        ef_margins_range(m, ref, t, x, stride, gap, norm, NULL, k0, k1);
    }
#endif
}

void edgeform_edge_margins(long count, const double *t, const double *y, long stride,
                           double *gap, double *norm)
{
    const ef_model *m = edgeform_model();
    const long md = (long)m->edges * m->dim;
    long k;
    ef_ref ref;
    for (k = 0; k < count; ++k) {
        ef_reference_at(m, t[k], &ref);
        ef_margins_par(m, &ref, t[k], y + k * stride, (long)m->order * m->dim,
                       gap != NULL ? gap + k * md : NULL, norm != NULL ? norm + k * md : NULL);
    }
}

/* ------------------------------------------------------------------ continuous time */
/* agent i's controls at (t, x, theta_hat): its neighbours' states gathered, one agent call */
static int ef_one_agent(const ef_model *m, int i, double t, const double *x,
                        const double *theta_hat, double *u, double *thd, double *margin)
{
    const int nx = m->order * m->dim;
    double x_nbr[EF_MAX_NBR_X];
    int p;
    for (p = m->nbr_start[i]; p < m->nbr_start[i + 1]; ++p) {
        memcpy(x_nbr + (p - m->nbr_start[i]) * nx, x + m->nbr[p] * nx,
               (size_t)nx * sizeof(double));
    }
    return m->agent(i, t, x + i * nx, x_nbr, theta_hat + i * m->nu, u + i * m->dim,
                    thd + i * m->nu, margin + i) != 0;
}

/* every agent's controls (on ef_team threads; each agent writes its own outputs) */
static int ef_all_agents(const ef_model *m, double t, const double *x, const double *theta_hat,
                         double *u, double *thd, double *margin)
{
    const int ef_nt = ef_team(m->agents);
    int i, failed = 0;
    if (ef_nt <= 1) {
        for (i = 0; i < m->agents; ++i) {
            if (ef_one_agent(m, i, t, x, theta_hat, u, thd, margin)) {
                return 1;
            }
        }
        return 0;
    }
#ifdef _OPENMP
#pragma omp parallel for num_threads(ef_nt) schedule(static) reduction(| : failed)
#endif
    for (i = 0; i < m->agents; ++i) {
        if (!failed) {
            failed |= ef_one_agent(m, i, t, x, theta_hat, u, thd, margin);
        }
    }
    return failed;
}

/* the disturbance on agent i, axis a at t (0 without one) */
static double ef_disturbance_at(const ef_disturbance *D, int d, int i, int a, double t)
{
    const long ia = (long)i * d + a;
    const double two_pi = 6.283185307179586;
    double w;
    int k;
    if (D == NULL) {
        return 0.0;
    }
    w = D->bias[ia] + D->amplitude[ia] * sin(two_pi * D->frequency * t);
    for (k = 0; k < D->components; ++k) {
        w += D->weight[k] * sin(two_pi * D->noise_frequency[k] * t
                                + D->phase[ia * D->components + k]);
    }
    return w;
}

/* agent i's part of the closed loop's right-hand side: its controls (u, thd, am: its own
   entries) and its states' derivatives; nonzero: its call failed */
static int ef_agent_rhs(const ef_model *m, const ef_context *c, int i, double t,
                        const double *y, double *dydt, double *u, double *am)
{
    const int nx = m->order * m->dim, d = m->dim, n = m->order;
    const double *theta_hat = y + m->agents * nx;
    double *thd = dydt + (long)m->agents * nx; /* theta_hat_dot: the agents write it there */
    const double *x = y + i * nx;
    double *dx = dydt + i * nx;
    double w[EF_MAX_DIM];
    int q, a;
    if (ef_one_agent(m, i, t, y, theta_hat, u, thd, am)
        || m->plant(i, x, c->theta + i * m->nu, w)) {
        return 1;
    }
    for (q = 0; q + 1 < n; ++q) {
        for (a = 0; a < d; ++a) {
            dx[q * d + a] = x[(q + 1) * d + a];
        }
    }
    for (a = 0; a < d; ++a) {
        dx[(n - 1) * d + a] = u[i * d + a] + w[a] + ef_disturbance_at(c->disturbance, d, i, a, t);
    }
    return 0;
}

int edgeform_rhs(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    const ef_model *m = edgeform_model();
    const ef_context *c = (const ef_context *)ctx;
    double u[EF_MAX_U], am[EF_MAX_AGENTS], mm;
    const int ef_nt = ef_team(m->agents);
    int i, failed = 0;
    /* agent i's controls and plant in one pass; on threads one parallel region per
       right-hand side. One thread takes a plain loop: a parallel region with its if clause
       false still enters libgomp at every call (3 ms of a 5-agent run's 13, measured) */
    if (ef_nt <= 1) {
        for (i = 0; i < m->agents; ++i) {
            if (ef_agent_rhs(m, c, i, t, y, dydt, u, am)) {
                return 1;
            }
        }
    } else {
#ifdef _OPENMP
#pragma omp parallel for num_threads(ef_nt) schedule(static) reduction(| : failed)
#endif
        for (i = 0; i < m->agents; ++i) {
            if (!failed) {
                failed |= ef_agent_rhs(m, c, i, t, y, dydt, u, am);
            }
        }
    }
    if (failed) {
        return 1;
    }
    mm = am[0];
    for (i = 1; i < m->agents; ++i) {
        if (am[i] < mm || am[i] != am[i]) {
            mm = am[i];
        }
    }
    *margin = c->enforce ? mm : 1.0;
    return 0;
}

int edgeform_plant_rhs(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    const ef_model *m = edgeform_model();
    const ef_context *c = (const ef_context *)ctx;
    const int n = m->order;
    const long block = (long)m->agents * m->dim;
    const double fade = c->lag > 0.0 ? exp(-(t - c->t_start) / c->lag) : 0.0;
    long k;
    *margin = 1.0;
    for (k = 0; k < (n - 1) * block; ++k) {
        dydt[k] = y[block + k];
    }
    if (m->plant_all(y, c->theta, dydt + (n - 1) * block)) {
        return 1;
    }
    if (c->disturbance == NULL && !(fade > 0.0)) {  /* the held u alone (the common case) */
        double *acc = dydt + (n - 1) * block;
        const double *u = c->u_held;
        if (c->terms != NULL) {  /* keep the terms, add u: one loop (no memcpy call) */
            double *terms = c->terms;
            for (k = 0; k < block; ++k) {
                const double w = acc[k];
                terms[k] = w;
                acc[k] = w + (u[k] + 0.0);
            }
            return 0;
        }
        for (k = 0; k < block; ++k) {
            acc[k] += u[k] + 0.0;  /* + 0.0: the bits of the general form below */
        }
        return 0;
    }
    {
        const int d = m->dim;
        int i, a;
        for (i = 0, k = 0; i < m->agents; ++i) {
            for (a = 0; a < d; ++a, ++k) {
                const double u = fade > 0.0
                                 ? c->u_held[k] + (c->u_start[k] - c->u_held[k]) * fade
                                 : c->u_held[k];
                dydt[(n - 1) * block + k] += u
                    + ef_disturbance_at(c->disturbance, d, i, a, t);
            }
        }
    }
    return 0;
}

#if EF_MVEC
__m128d _ZGVbN2v_exp(__m128d x); /* glibc's libmvec (linked with -lmvec: sim/integrate.py) */
#endif

void edgeform_exp_scaled(long count, double c, const double *v, double *q)
{
    long j = 0;
#if EF_MVEC
    for (; j + 1 < count; j += 2) {
        _mm_storeu_pd(q + j, _ZGVbN2v_exp(_mm_set_pd(c * fabs(v[j + 1]), c * fabs(v[j]))));
    }
#endif
    for (; j < count; ++j) {
        q[j] = exp(c * fabs(v[j]));
    }
}

/* the sampled plant's phi_i^T theta_i of every agent at y (positions-first), as its
   right-hand side evaluates it (for the tests' comparison with the reference plant) */
int edgeform_plant_terms(const double *y, const double *theta, double *w)
{
    return edgeform_model()->plant_all(y, theta, w);
}

/* agent-major x (x_i = [x_{i,1}; ...; x_{i,n}]) <-> positions-first y (the plant's layout):
   to_plant copies x into y, else y into x */
static void ef_relayout(const ef_model *m, double *x, double *y, int to_plant)
{
    const int d = m->dim, n = m->order, nx = n * d;
    const long block = (long)m->agents * d;
    int i, q, a;
    for (i = 0; i < m->agents; ++i) {  /* d doubles at a time: a loop, not a memcpy call */
        for (q = 0; q < n; ++q) {
            double *agent = x + i * nx + q * d, *plant = y + q * block + i * d;
            double *to = to_plant ? plant : agent;
            const double *from = to_plant ? agent : plant;
            for (a = 0; a < d; ++a) {
                to[a] = from[a];
            }
        }
    }
}

int edgeform_controls(long count, const double *t, const double *y, double *u, double *margin)
{
    const ef_model *m = edgeform_model();
    const long ny = (long)m->agents * (m->order * m->dim + m->nu);
    double thd[EF_MAX_THD];
    long k;
    for (k = 0; k < count; ++k) {
        if (ef_all_agents(m, t[k], y + k * ny, y + k * ny + (long)m->agents * m->order * m->dim,
                          u + k * m->agents * m->dim, thd, margin + k * m->agents)) {
            return 1;
        }
    }
    return 0;
}

/* ------------------------------------------------------------------ sampled loop */
long edgeform_sampled_work_size(const ef_sampled_options *opt)
{
    const ef_model *m = edgeform_model();
    const long nxs = (long)m->agents * m->order * m->dim;
    const long md = (long)m->edges * m->dim;
    const long cap = EF_INTERVAL_CAP;
    return nxs * (opt->delay + 2) + 3 * nxs + 2 * md + cap * (1 + 6 * nxs) + 9 * nxs + nxs;
}

typedef struct {
    const ef_model *m;
    ef_sampled_stats *st;
    double *gap, *norm, *point; /* scratch: [m*d], [m*d], [N*n*d] */
    double head_end;            /* 0.75 T */
    int enforce;
    int prove_inside;           /* skip the interior points of steps that provably stay in */
    ef_beta_cache beta;         /* the last beta computed (a step's end: its node, the next
                                   step's start) */
} ef_checker;

/* margins of every edge and axis at (t, x) into c->gap / c->norm, x in the plant's
   positions-first layout; 1 if all are > 0 */
static int ef_inside(ef_checker *c, double t, const double *x)
{
    const long md = (long)c->m->edges * c->m->dim;
    long k;
    ef_ref ref;
    ef_reference_at(c->m, t, &ref);
    ef_margins_cached(c->m, &ref, t, x, c->m->dim, c->gap, c->norm, &c->beta);
    for (k = 0; k < md; ++k) {
        if (!(c->gap[k] > 0.0) || !(c->norm[k] > 0.0)) {
            return 0;
        }
    }
    return 1;
}

/* fold the gaps last computed (c->gap) at time t into the run's minimum gap */
static void ef_fold_gaps(ef_checker *c, double t)
{
    const ef_model *m = c->m;
    ef_sampled_stats *st = c->st;
    const long md = (long)m->edges * m->dim;
    long k;
    for (k = 0; k < md; ++k) {
        if (c->gap[k] < st->min_gap) {
            st->min_gap = c->gap[k];
            st->min_gap_t = t;
            st->min_gap_edge = (int)(k / m->dim) + 1;
            st->min_gap_axis = (int)(k % m->dim) + 1;
        }
    }
}

/* fold the margins last computed by ef_inside at time t into the run's minima */
static void ef_track_margins(ef_checker *c, double t)
{
    const ef_model *m = c->m;
    ef_sampled_stats *st = c->st;
    const long md = (long)m->edges * m->dim;
    long k;
    st->checked_points += 1;
    ef_fold_gaps(c, t);  /* the minima are independent: two passes keep each one's first */
    for (k = 0; k < md; ++k) {
        if (c->norm[k] < st->min_norm) {
            st->min_norm = c->norm[k];
            st->min_norm_t = t;
            st->min_norm_edge = (int)(k / m->dim) + 1;
            st->min_norm_axis = (int)(k % m->dim) + 1;
        }
    }
}

/* the gaps alone at (t, x) (no normalized margin: no P^-1), folded into the run's minimum
   gap, a checked point as ef_inside + ef_track_margins count it */
static void ef_gaps(ef_checker *c, double t, const double *x)
{
    const ef_model *m = c->m;
    ef_ref ref;
    ef_reference_at(m, t, &ref);
    ef_margins_cached(m, &ref, t, x, m->dim, c->gap, NULL, &c->beta);
    c->st->checked_points += 1;
    ef_fold_gaps(c, t);
}

/* the first edge and axis whose margins last computed are not > 0 */
static void ef_note_violation(ef_checker *c, double t)
{
    const ef_model *m = c->m;
    const long md = (long)m->edges * m->dim;
    long k;
    for (k = 0; k < md; ++k) {
        if (!(c->gap[k] > 0.0) || !(c->norm[k] > 0.0)) {
            c->st->violation_t = t;
            c->st->violation_edge = (int)(k / m->dim) + 1;
            c->st->violation_axis = (int)(k % m->dim) + 1;
            return;
        }
    }
}

/* the positions (the first N*d components, positions-first layout) of one step's dense
   output at theta into c->point */
static void ef_dense_point(const ef_checker *c, const double *dense, double theta, long nxs)
{
    const long count = (long)c->m->agents * c->m->dim;
    long j;
    for (j = 0; j < count; ++j) {
        c->point[j] = dense[j] + theta * (dense[nxs + j] + theta * (dense[2 * nxs + j]
                      + theta * (dense[3 * nxs + j] + theta * dense[4 * nxs + j])));
    }
}

/* the smallest e with side(e) = P^-1(e) / beta + dl >= z for every beta in [bmin, bmax]
 * (lower: side increases with P^-1(e) >= 0 at the larger beta, P^-1(e) < 0 at the smaller),
 * or for upper (side(e) = du - P^-1(e) / beta) the largest e with side(e) >= z; -inf / +inf
 * when every e qualifies, +inf / -inf when none does. P increases on (-iota, iota). The
 * threshold moves by slack (|e| + width) toward the safe side: the rounding of P here and of
 * P^-1 in ef_margins_range (width: the funnel's (dl + du) beta_max, its scale near e = 0). */
static double ef_side_threshold(int fn, int upper, double slack, double a, double bmin,
                                double bmax, double width)
{
    const double iota = ef_iota(fn);
    double y, e;
    if (!upper) { /* P^-1(e) >= a * beta_sel, a = z - dl */
        y = a > 0.0 ? a * bmax : a * bmin;
        if (!(y > -iota)) {
            return y != y ? INFINITY : -INFINITY;
        }
        if (y >= iota) {
            return INFINITY;
        }
        e = ef_P(fn, y);
        return e + slack * (fabs(e) + width);
    }
    /* P^-1(e) <= b * beta_sel, b = du - z */
    y = a >= 0.0 ? a * bmin : a * bmax;
    if (!(y < iota)) {
        return y != y ? -INFINITY : INFINITY;
    }
    if (y <= -iota) {
        return -INFINITY;
    }
    e = ef_P(fn, y);
    return e - slack * (fabs(e) + width);
}

/* 1 when no interior point of the step t0 -> t1 (dense rows ds, positions-first) can be
 * outside a bound or below the run's minima so far: per edge and axis the quartic
 * e~(theta) = sum_k q_k theta^k stays within R = sum_{k>=1} |q_k| of e~(0) on theta in [0, 1]
 * (plus a slack for the rounding of its evaluation), and beta is monotone, so over the step
 *   gap  >= min(e~(0) - R - max(lower(t0), lower(t1)), min(upper(t0), upper(t1)) - e~(0) - R)
 *   norm >= min(P^-1(e~(0) - R) / beta + dl, du - P^-1(e~(0) + R) / beta) / (dl + du)
 * with beta the end of [beta(t1), beta(t0)] that makes each side smallest (P^-1 increases).
 * When both lower bounds are >= the minima so far (and > 0, unless a violation was already
 * found) the interior points could change neither the minima nor the first violation.
 * The norm's condition is tested in e~: norm >= min_norm on the lower side is
 * e~(0) - R >= P((z - dl) beta_sel), z = min_norm (dl + du), on the upper side
 * e~(0) + R <= P((du - z) beta_sel) (ef_side_threshold, once per run of edges with the same
 * bound, widened by a relative EF_INSIDE_SLACK): no P^-1 or division per edge and axis. */
static int ef_step_inside(ef_checker *c, double t0, double t1, const double *ds, long nxs)
{
    const ef_model *m = c->m;
    const ef_sampled_stats *st = c->st;
    const int d = m->dim;
    const int seen = st->violation_t == st->violation_t;
    const double *prev = NULL;
    double lo = 0.0, hi = 0.0, el = 0.0, eu = 0.0;
    int k, a, q, prev_fn = -1;
    if (m->reference != NULL) {  /* a moving formation: offsets and beta(t) are formulas of
                                    t, not the exponential this bound is made for */
        return 0;
    }
    for (k = 0; k < m->edges; ++k) {
        const int fn = m->edge_function[k];
        const double *b = m->edge_bound + 5 * k;
        const long ti = (long)m->edge_tail[k] * d, hj = (long)m->edge_head[k] * d;
        if (prev == NULL || fn != prev_fn || memcmp(prev, b, 5 * sizeof(double)) != 0) {
            const double dl = b[0], du = b[1];
            const double beta0 = ef_beta_of(&c->beta, b, t0);
            const double beta1 = ef_beta_of(&c->beta, b, t1);
            const double bmin = beta0 < beta1 ? beta0 : beta1;
            const double bmax = beta0 < beta1 ? beta1 : beta0;
            const double z = st->min_norm * (dl + du), w = (dl + du) * bmax;
            /* the bounds are narrowest at the smallest beta */
            lo = dl * bmin >= ef_iota(fn) ? -INFINITY : -ef_P(fn, dl * bmin);
            hi = du * bmin >= ef_iota(fn) ? INFINITY : ef_P(fn, du * bmin);
            el = ef_side_threshold(fn, 0, EF_INSIDE_SLACK, z - dl, bmin, bmax, w);
            eu = ef_side_threshold(fn, 1, EF_INSIDE_SLACK, du - z, bmin, bmax, w);
            prev = b;
            prev_fn = fn;
        }
        for (a = 0; a < d; ++a) {
            const double e0 = ds[ti + a] - ds[hj + a] - m->edge_offset[k * d + a];
            double reach = 0.0, size = fabs(ds[ti + a]) + fabs(ds[hj + a]), gap;
            for (q = 1; q < 5; ++q) {
                const double ci = ds[q * nxs + ti + a], cj = ds[q * nxs + hj + a];
                reach += fabs(ci - cj);
                size += fabs(ci) + fabs(cj);
            }
            reach += EF_INSIDE_SLACK * (size + fabs(m->edge_offset[k * d + a]));
            gap = e0 - reach - lo < hi - e0 - reach ? e0 - reach - lo : hi - e0 - reach;
            if (!(e0 - reach >= el) || !(e0 + reach <= eu) || (!seen && !(gap > 0.0))) {
                return 0;
            }
        }
    }
    return 1;
}

/* Check points_per_step points inside every accepted step of one integrator call. The first
 * violation of the run is located by bisection on the dense output (its time, edge and axis
 * go into the stats); an enforced run stops there, leaving the positions at the crossing in
 * c->point and returning 1. */
static int ef_check_steps(ef_checker *c, long n_acc, const double *t_out, const double *y_out,
                          const double *dense, long nxs, int points, double *t_stop)
{
    const long positions = (long)c->m->agents * c->m->dim;
    long s;
    int j, it;
    for (s = 0; s < n_acc; ++s) {
        const double t0 = t_out[s], h = t_out[s + 1] - t_out[s];
        const double *ds = dense + s * 5 * nxs;
        /* a step that provably stays inside, above the minima: its node only */
        const int proven = c->prove_inside && points > 1
                           && ef_step_inside(c, t0, t_out[s + 1], ds, nxs);
        const int first = proven ? points : 1;
        if (proven) {
            /* the proof covers the node too (theta = 1): its normalized margins are >= the
               minimum so far (the strict comparisons of ef_track_margins leave the minimum
               and where it was found as they are) and every gap is > 0 unless a violation
               was already found, so only the gaps' minimum can change there */
            ef_gaps(c, t_out[s + 1], y_out + (s + 1) * nxs); /* the positions come first */
            continue;
        }
        for (j = first; j <= points; ++j) {
            const double theta = (double)j / points;
            const double t = j == points ? t_out[s + 1] : t0 + theta * h;
            if (j == points) {
                memcpy(c->point, y_out + (s + 1) * nxs, (size_t)positions * sizeof(double));
            } else {
                ef_dense_point(c, ds, theta, nxs);
            }
            if (ef_inside(c, t, c->point) || c->st->violation_t == c->st->violation_t) {
                ef_track_margins(c, t);
                continue;
            }
            {   /* the first violation: bisect ((j-1)/points, j/points] to the crossing */
                double lo = (double)(j - 1) / points, hi = theta;
                for (it = 0; it < 40; ++it) {
                    const double mid = 0.5 * (lo + hi);
                    ef_dense_point(c, ds, mid, nxs);
                    if (ef_inside(c, t0 + mid * h, c->point)) {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                ef_dense_point(c, ds, hi, nxs);
                ef_inside(c, t0 + hi * h, c->point);
                ef_track_margins(c, t0 + hi * h);
                ef_note_violation(c, t0 + hi * h);
                if (c->enforce) {
                    *t_stop = t0 + hi * h;
                    return 1;
                }
                if (j == points) {
                    memcpy(c->point, y_out + (s + 1) * nxs, (size_t)positions * sizeof(double));
                } else {
                    ef_dense_point(c, ds, theta, nxs);
                }
                ef_inside(c, t, c->point);
                ef_track_margins(c, t);
            }
        }
    }
    return 0;
}

static int ef_finite(const double *v, long count)
{
    long k;
    for (k = 0; k < count; ++k) {
        if (!isfinite(v[k])) {
            return 0;
        }
    }
    return 1;
}

/* Anti-windup of agent i at one sample: u is affine in theta_hat (u = ... - phi^T theta_hat),
   so one probe call at theta_hat + thd gives the change adaptation makes to u; on every axis
   clipped in direction blocked[a] (+1 / -1) where that change points further into the clip,
   the components of thd acting on that axis (or on several) are set to 0. */
static int ef_anti_windup(const ef_model *m, int i, double t, const double *meas,
                          const double *nbr, const double *theta_hat, const double *u_raw,
                          const int *blocked, double *thd)
{
    double probe[EF_MAX_THD], u2[EF_MAX_DIM], thd2[EF_MAX_THD], m2;
    int a, j;
    for (j = 0; j < m->nu; ++j) {
        probe[j] = theta_hat[j] + thd[j];
    }
    if (m->agent(i, t, meas, nbr, probe, u2, thd2, &m2)) {
        return 1;
    }
    for (a = 0; a < m->dim; ++a) {
        if (blocked[a] != 0 && (double)blocked[a] * (u2[a] - u_raw[a]) > 0.0) {
            for (j = 0; j < m->nu; ++j) {
                if (m->theta_axis[j] == a || m->theta_axis[j] < 0) {
                    thd[j] = 0.0;
                }
            }
        }
    }
    return 0;
}

int edgeform_sampled(const ef_sampled_options *opt, const double *y0, const double *theta,
                     double *rec_t, double *rec_y, double *rec_u, double *rec_margin,
                     double *work, long work_size, ef_sampled_stats *st)
{
    const ef_model *m = edgeform_model();
    const int N = m->agents, n = m->order, d = m->dim, nu = m->nu, nx = n * d;
    const long nxs = (long)N * nx, nth = (long)N * nu, ny = nxs + nth;
    const long md = (long)m->edges * d, slots = opt->delay + 1, block = (long)N * d;
    const long cap = EF_INTERVAL_CAP;
    const double interval = 1.0 / opt->rate, T = opt->duration;
    const int saturate = opt->u_max > 0.0 && isfinite(opt->u_max);
    /* intervals: duration * rate, rounded up (but an exact product stays), at least one: a
       rate below 1 / duration samples at t = 0 and holds that u to the end */
    const double intervals = ceil(T * opt->rate - 1e-9);
    const long K = intervals < 1.0 ? 1 : (long)intervals;
    double *x, *xq, *hist, *meas, *nbr, *gapbuf, *normbuf, *t_out, *y_out, *dense, *dwork, *k0;
    double terms[EF_MAX_U], kept_terms[EF_MAX_U];
    int have_k0 = 0; /* k0 holds f(t, xq) but for the held u's term, kept_terms phi^T theta */
    double u[EF_MAX_U], thd[EF_MAX_THD], am[EF_MAX_AGENTS];
    double theta_hat[EF_MAX_THD], u_applied[EF_MAX_U];
    double noise[EF_MAX_NX]; /* the noise std of each state component of an agent */
    double h_next = 0.0, t_stop = 0.0, squares[2] = {0.0, 0.0};
    long counts[2] = {0, 0};
    ef_context ctx;
    ef_options io;
    ef_checker chk;
    long k, r = 0, c;
    int i, a, p, q, status = EF_RUN_OK, stopped = 0, noisy = 0;

    memset(st, 0, sizeof(*st));
    st->min_measured_margin = st->min_gap = st->min_norm = INFINITY;
    st->violation_t = NAN;
    for (c = 0; c < EF_GROWTH_WINDOWS; ++c) {
        st->tail_error[c] = -1.0;
    }
    if (opt->rate <= 0.0 || !(T > 0.0) || opt->delay < 0 || opt->record_stride < 1 ||
        opt->points_per_step < 1 || work_size < edgeform_sampled_work_size(opt) ||
        nth > EF_MAX_THD || (long)N * d > EF_MAX_U || nx > EF_MAX_NX) {
        st->status = EF_RUN_ERROR;
        return st->status;
    }
    for (c = 0; c < nx; ++c) {
        noise[c] = opt->noise[c / d];
        noisy |= noise[c] > 0.0;
    }
    x = work;
    xq = x + nxs;
    hist = xq + nxs;
    meas = hist + slots * nxs;
    nbr = meas + nxs;
    gapbuf = nbr + nxs;
    normbuf = gapbuf + md;
    t_out = normbuf + md;
    y_out = t_out + cap;
    dense = y_out + cap * nxs;
    dwork = dense + cap * 5 * nxs;
    k0 = dwork + 9 * nxs;

    memcpy(x, y0, (size_t)nxs * sizeof(double));
    memcpy(theta_hat, y0 + nxs, (size_t)nth * sizeof(double));
    ctx.theta = theta;
    ctx.enforce = 0;
    ctx.u_held = u;
    ctx.disturbance = opt->disturbance;
    ctx.lag = opt->actuator_lag > 0.0 ? opt->actuator_lag : 0.0;
    ctx.u_start = u_applied;
    ctx.t_start = 0.0;
    /* with u held alone (no disturbance, no actuator lag) the plant's derivative at a
       sample's start is its FSAL stage at the previous sample's end but for the held u's
       term, which ctx.terms keeps: one evaluation fewer per sample, the same bits */
    ctx.terms = opt->disturbance == NULL && !(ctx.lag > 0.0) ? terms : NULL;
    memset(u_applied, 0, sizeof(u_applied)); /* the actuator starts at rest */
    io.rtol = opt->rtol;
    io.atol = opt->atol;
    io.hmax = 0.0;
    io.hmin = 0.0;
    io.cancel = opt->cancel;
    io.dense_components = N * d; /* the bound check needs positions only */
    io.on_step = NULL;
    io.user = NULL;
    io.k0 = NULL;
    chk.m = m;
    chk.st = st;
    chk.gap = gapbuf;
    chk.norm = normbuf;
    chk.point = meas; /* scratch: meas is free while checking */
    chk.head_end = 0.75 * T;
    chk.enforce = opt->enforce;
    chk.prove_inside = opt->prove_inside;
    chk.beta.row = NULL;
    chk.beta.t = chk.beta.value = 0.0;

    ef_relayout(m, x, xq, 1);
    if (!ef_inside(&chk, 0.0, xq)) {
        ef_note_violation(&chk, 0.0);
        if (opt->enforce) {
            status = EF_RUN_LEFT_FUNNEL;
            stopped = 1;
            t_stop = 0.0;
        }
    }
    ef_track_margins(&chk, 0.0);
    for (k = 0; k < K && !stopped; ++k) {
        const double tk = (double)k * interval;
        const double tk1 = k + 1 < K ? (double)(k + 1) * interval : T;
        const long src = (k > opt->delay ? k - opt->delay : 0) % slots;
        const int in_head = tk < chk.head_end;
        const double *seen_x = slots > 1 ? hist + src * nxs : xq; /* what neighbours see */
        t_stop = tk;
        if (opt->cancel != NULL && *opt->cancel) {
            status = EF_RUN_CANCELLED;
            break;
        }
        /* the states the neighbours will see, in the plant's layout: component c = q d + a
           of agent j at xq[q N d + j d + a] */
        if (slots > 1) {  /* without a delay the neighbours' states are xq itself */
            memcpy(hist + (k % slots) * nxs, xq, (size_t)nxs * sizeof(double));
        }
        /* measure, compute, saturate */
        for (i = 0; i < N; ++i) {
            const uint64_t base = ((uint64_t)k * (uint64_t)N + (uint64_t)i)
                                  * (uint64_t)(m->max_neighbours + 1);
            if (!noisy) {  /* x + 0.0: the bits of the noisy form with s = 0 */
                for (q = 0; q < n; ++q) {
                    for (a = 0; a < d; ++a) {
                        meas[q * d + a] = xq[q * block + i * d + a] + 0.0;
                    }
                }
                for (p = m->nbr_start[i]; p < m->nbr_start[i + 1]; ++p) {
                    const double *xj = seen_x + (long)m->nbr[p] * d;
                    double *to = nbr + (long)(p - m->nbr_start[i]) * nx;
                    for (q = 0; q < n; ++q) {
                        for (a = 0; a < d; ++a) {
                            to[q * d + a] = xj[q * block + a] + 0.0;
                        }
                    }
                }
            } else {
            for (c = 0; c < nx; ++c) {
                const double s = noise[c];
                meas[c] = xq[(c / d) * block + i * d + c % d]
                          + (s > 0.0 ? s * edgeform_normal(opt->seed, base * (uint64_t)nx
                                                           + (uint64_t)c) : 0.0);
            }
            for (p = m->nbr_start[i]; p < m->nbr_start[i + 1]; ++p) {
                const int slot = p - m->nbr_start[i] + 1;
                const double *xj = seen_x + (long)m->nbr[p] * d;
                for (c = 0; c < nx; ++c) {
                    const double s = noise[c];
                    nbr[(slot - 1) * nx + c] = xj[(c / d) * block + c % d]
                        + (s > 0.0 ? s * edgeform_normal(opt->seed, (base + (uint64_t)slot)
                                                         * (uint64_t)nx + (uint64_t)c) : 0.0);
                }
            }
            }
            if (m->agent(i, tk, meas, nbr, theta_hat + i * nu, u + i * d, thd + i * nu,
                         am + i)) {
                status = EF_RUN_ERROR;
                stopped = 1;
                break;
            }
            if (!(am[i] > 0.0)) {
                st->stop_cues += 1;
            }
            if (!(am[i] >= st->min_measured_margin)) {
                st->min_measured_margin = am[i] != am[i] ? -INFINITY : am[i];
                st->min_measured_t = tk;
                st->min_measured_agent = i + 1;
            }
            if (saturate) {
                int clipped = 0, blocked[EF_MAX_DIM];
                double u_raw[EF_MAX_DIM];
                memcpy(u_raw, u + i * d, (size_t)d * sizeof(double));
                for (a = 0; a < d; ++a) {
                    double *v = u + i * d + a;
                    blocked[a] = 0;
                    if (*v > opt->u_max) {
                        *v = opt->u_max;
                        clipped = 1;
                        blocked[a] = 1;
                    } else if (*v < -opt->u_max) {
                        *v = -opt->u_max;
                        clipped = 1;
                        blocked[a] = -1;
                    }
                }
                st->saturated += clipped;
                if (clipped && opt->anti_windup && nu > 0
                    && ef_anti_windup(m, i, tk, meas, nbr, theta_hat + i * nu, u_raw, blocked,
                                      thd + i * nu)) {
                    status = EF_RUN_ERROR;
                    stopped = 1;
                    break;
                }
            }
        }
        if (stopped) {
            break;
        }
        st->samples += 1;
        st->agent_samples += N;
        if (k % opt->record_stride == 0) {
            if (r >= opt->record_cap) {
                status = EF_RUN_BUFFER;
                break;
            }
            rec_t[r] = tk;
            ef_relayout(m, x, xq, 0);
            memcpy(rec_y + r * ny, x, (size_t)nxs * sizeof(double));
            memcpy(rec_y + r * ny + nxs, theta_hat, (size_t)nth * sizeof(double));
            memcpy(rec_u + r * N * d, u, (size_t)(N * d) * sizeof(double));
            memcpy(rec_margin + r * N, am, (size_t)N * sizeof(double));
            r += 1;
        }
        for (c = 0; c < (long)N * d; ++c) {
            const double a = fabs(u[c]);
            if (!(a <= st->max_abs_u)) {
                st->max_abs_u = a;
            }
        }
        {   /* the peaks (the comparisons of before, also for a NaN), and the squares of
               theta_hat and of the velocities and higher orders, which judge growth, summed
               in this order (agent by agent, as x's layout) from the plant's layout */
            double *sq = squares + (in_head ? 0 : 1), sum = *sq, peak = st->max_abs_theta_hat;
            for (c = 0; c < nth; ++c) {
                const double v = theta_hat[c], av = fabs(v);
                peak = av <= peak ? peak : av;
                sum += v * v;
            }
            st->max_abs_theta_hat = peak;
            peak = st->max_abs_x;
            {   /* in the plant's order; without a NaN (here or before) the order does not
                   matter, with one the agent-major order decides as before */
                double flat = peak;
                int nan = peak != peak;
                for (c = 0; c < nxs; ++c) {
                    const double av = fabs(xq[c]);
                    flat = av <= flat ? flat : av;
                    nan |= av != av;
                }
                if (!nan) {
                    peak = flat;
                } else {
                    for (i = 0; i < N; ++i) {
                        for (q = 0; q < n; ++q) {
                            for (a = 0; a < d; ++a) {
                                const double av = fabs(xq[q * block + i * d + a]);
                                peak = av <= peak ? peak : av;
                            }
                        }
                    }
                }
            }
            st->max_abs_x = peak;
            for (i = 0; i < N; ++i) {
                for (q = 1; q < n; ++q) {
                    for (a = 0; a < d; ++a) {
                        const double v = xq[q * block + i * d + a];
                        sum += v * v;
                    }
                }
            }
            *sq = sum;
            counts[in_head ? 0 : 1] += nth + (long)N * (nx - d);
        }
        if (!in_head) {  /* the edge errors' envelope over the last quarter, per window */
            long w = (long)((tk - chk.head_end) / (T - chk.head_end) * EF_GROWTH_WINDOWS);
            w = w < 0 ? 0 : (w >= EF_GROWTH_WINDOWS ? EF_GROWTH_WINDOWS - 1 : w);
            ef_ref ref;
            ef_reference_at(m, tk, &ref);
            for (c = 0; c < md; ++c) {
                const int kk = (int)(c / d), aa = (int)(c % d);
                const double e = fabs(ef_edge_error(m, &ref, xq, d, kk, aa));
                if (!(e <= st->tail_error[w])) {
                    st->tail_error[w] = e;
                }
            }
        }
        if (!ef_finite(u, (long)N * d) || !ef_finite(theta_hat, nth)) {
            status = EF_RUN_NONFINITE;
            t_stop = tk;
            break;
        }
        /* the estimate, as the firmware integrates it (in the controller's precision); after
           the last sample no control uses it */
        for (c = 0; c < nth && k + 1 < K; ++c) {
            const double next = theta_hat[c] + thd[c] * interval;
            theta_hat[c] = m->single ? (double)(float)next : next;
            if (m->theta_lower != NULL) {  /* projection: the Euler step clamped to the box */
                theta_hat[c] = theta_hat[c] < m->theta_lower[c] ? m->theta_lower[c]
                               : theta_hat[c] > m->theta_upper[c] ? m->theta_upper[c]
                               : theta_hat[c];
            }
        }
        /* the plant with u held over [t_k, t_{k+1}], bounds checked on dense output */
        ctx.t_start = tk;
        {
            double t = tk;
            while (t < tk1 && !stopped) {
                ef_stats is;
                int rc;
                /* the first step of an interval: twice the largest step of the previous
                   one (the held u jumps at every sample), at most what is left */
                io.h0 = h_next > 0.0 && 2.0 * h_next < tk1 - t ? 2.0 * h_next
                        : (k > 0 ? tk1 - t : 0.0);
                io.max_steps = opt->max_steps > 0 ? opt->max_steps - st->n_steps : 0;
                if (opt->max_steps > 0 && io.max_steps <= 0) {
                    status = EF_RUN_MAX_STEPS;
                    stopped = 1;
                    t_stop = t;
                    break;
                }
                io.k0 = NULL;
                if (have_k0) {  /* f(t, xq) = [higher orders; phi^T theta + u + 0.0] */
                    double *acc = k0 + (n - 1) * (long)N * d;
                    for (c = 0; c < (long)N * d; ++c) {
                        acc[c] = kept_terms[c] + u[c] + 0.0;
                    }
                    io.k0 = k0;
                }
                have_k0 = 0;
                rc = ef_integrate(edgeform_plant_rhs, &ctx, (int)nxs, t, tk1, xq, &io, cap,
                                  t_out, y_out, dense, dwork, &is);
                if (ctx.terms != NULL && is.n_accepted > 0
                    && (rc == EF_STATUS_OK || rc == EF_STATUS_BUFFER_FULL)) {
                    /* dwork[0..nxs) = f(t_end, y_end), its last evaluation: keep it when
                       its phi^T theta term is the one ctx.terms holds */
                    const double *acc = dwork + (n - 1) * (long)N * d;
                    have_k0 = 1;
                    for (c = 0; c < (long)N * d; ++c) {
                        have_k0 &= terms[c] + u[c] + 0.0 == acc[c];
                    }
                    if (have_k0) {
                        memcpy(k0, dwork, (size_t)nxs * sizeof(double));
                        memcpy(kept_terms, terms, (size_t)(N * d) * sizeof(double));
                    }
                }
                st->n_rhs += is.n_rhs;
                st->n_steps += is.n_steps;
                st->n_rejected += is.n_rejected;
                if (is.n_accepted > 0) {
                    long j;
                    h_next = 0.0;
                    for (j = 0; j < is.n_accepted; ++j) {
                        const double step = t_out[j + 1] - t_out[j];
                        h_next = step > h_next ? step : h_next;
                    }
                    if (ef_check_steps(&chk, is.n_accepted, t_out, y_out, dense, nxs,
                                       opt->points_per_step, &t_stop)) {
                        /* the state where the bound was left: positions at the crossing,
                           higher orders from the step's start (only positions are bisected) */
                        status = EF_RUN_LEFT_FUNNEL;
                        stopped = 1;
                        memcpy(xq, chk.point, (size_t)(N * d) * sizeof(double));
                        break;
                    }
                    memcpy(xq, y_out + is.n_accepted * nxs, (size_t)nxs * sizeof(double));
                }
                t = is.t_end;
                if (rc == EF_STATUS_OK || rc == EF_STATUS_BUFFER_FULL) {
                    continue;
                }
                stopped = 1;
                t_stop = t;
                status = rc == EF_STATUS_NONFINITE ? EF_RUN_NONFINITE
                         : rc == EF_STATUS_MAX_STEPS ? EF_RUN_MAX_STEPS
                         : rc == EF_STATUS_STEP_UNDERFLOW ? EF_RUN_UNDERFLOW
                         : rc == EF_STATUS_CANCELLED ? EF_RUN_CANCELLED : EF_RUN_ERROR;
            }
        }
        if (ctx.lag > 0.0) {  /* the actuator's output at t_{k+1}: where the next one starts */
            const double fade = exp(-(tk1 - tk) / ctx.lag);
            for (c = 0; c < (long)N * d; ++c) {
                u_applied[c] = u[c] + (u_applied[c] - u[c]) * fade;
            }
        }
    }
    st->t_end = status == EF_RUN_OK ? T : t_stop;
    ef_relayout(m, x, xq, 0); /* the end state, agent by agent */
    /* the end point: the state at T (or where the run stopped) */
    if (r < opt->record_cap && status != EF_RUN_BUFFER) {
        rec_t[r] = st->t_end;
        memcpy(rec_y + r * ny, x, (size_t)nxs * sizeof(double));
        memcpy(rec_y + r * ny + nxs, theta_hat, (size_t)nth * sizeof(double));
        memcpy(rec_u + r * N * d, u, (size_t)(N * d) * sizeof(double));
        for (i = 0; i < N; ++i) {
            rec_margin[r * N + i] = NAN; /* no control sample at the end point */
        }
        r += 1;
    }
    st->recorded = r;
    st->final_max_abs_error = -1.0;
    {
    ef_ref ref;
    ef_reference_at(m, st->t_end, &ref);
    for (c = 0; c < md; ++c) {
        const int kk = (int)(c / d), aa = (int)(c % d);
        const double e = ef_edge_error(m, &ref, x, nx, kk, aa);
        if (!(fabs(e) <= st->final_max_abs_error)) {
            st->final_max_abs_error = e != e ? INFINITY : fabs(e);
            st->final_edge = kk + 1;
            st->final_axis = aa + 1;
        }
    }
    }
    st->head_rms = counts[0] > 0 ? sqrt(squares[0] / (double)counts[0]) : 0.0;
    st->tail_rms = counts[1] > 0 ? sqrt(squares[1] / (double)counts[1]) : 0.0;
    st->status = status;
    return status;
}

/* ------------------------------------------------------------------ continuous, streaming */
typedef struct {
    const ef_model *m;
    const ef_continuous_options *opt;
    ef_continuous_stats *st;
    long ny, nxs, md;
    double *point, *gap, *norm; /* scratch: [ny], [m*d], [m*d] */
    double *rec_t, *rec_y, *extreme_y;
    double head_end;
    long grid;                  /* the next multiple of record_dt to record at */
    double prev_t, prev_mean;
    int have_prev, prev_window, buffer_full;
    double sums[2], weights[2]; /* trapezoid sums of the mean square, head / tail */
} ef_streamer;

long edgeform_continuous_work_size(void)
{
    const ef_model *m = edgeform_model();
    const long ny = (long)m->agents * (m->order * m->dim + m->nu);
    const long md = (long)m->edges * m->dim;
    /* integrator scratch, a ring of 2 nodes and 2 dense rows, the point, gap and norm */
    return EF_WORK_SIZE(ny) + 2 + 2 * ny + 10 * ny + ny + 2 * md;
}

/* the state at c->point kept as extreme `which` (found at t) */
static void ef_keep(ef_streamer *c, int which, double t)
{
    c->st->extreme_t[which] = t;
    memcpy(c->extreme_y + which * c->ny, c->point, (size_t)c->ny * sizeof(double));
}

/* max |v| with a NaN sticking (as numpy's max); 1 when it rose */
static int ef_peak(double v, double *peak)
{
    const double a = fabs(v);
    if (*peak == *peak && !(a <= *peak)) {
        *peak = a;
        return 1;
    }
    return 0;
}

/* every agent's controls (ef_all_agents) and the margins of every edge and axis
   (ef_margins_range) at (t, y) of the continuous layout, in one parallel region: the agents
   split by OpenMP's static schedule, the edges in one contiguous range per thread */
static int ef_agents_and_margins(const ef_model *m, const ef_ref *ref, double t,
                                 const double *y, double *u, double *thd, double *am,
                                 double *gap, double *norm)
{
    const int ef_nt = ef_team(m->agents);
    const double *theta_hat = y + (long)m->agents * m->order * m->dim;
    int failed = 0;
    if (ef_nt <= 1) {
        if (ef_all_agents(m, t, y, theta_hat, u, thd, am)) {
            return 1;
        }
        ef_margins_range(m, ref, t, y, m->order * m->dim, gap, norm, NULL, 0, m->edges);
        return 0;
    }
#ifdef _OPENMP
#pragma omp parallel num_threads(ef_nt) reduction(| : failed)
    {
        const int nt = omp_get_num_threads(), id = omp_get_thread_num();
        int i;
#pragma omp for schedule(static) nowait
        for (i = 0; i < m->agents; ++i) {
            if (!failed) {
                failed |= ef_one_agent(m, i, t, y, theta_hat, u, thd, am);
            }
        }
        ef_margins_range(m, ref, t, y, m->order * m->dim, gap, norm, NULL,
                         (int)((long)m->edges * id / nt), (int)((long)m->edges * (id + 1) / nt));
    }
#endif
    return failed;
}

/* every check at one point (t, c->point) of the continuous layout; nonzero: stop (an agent
   call failed, or the record buffer is full) */
static int ef_check_point(ef_streamer *c, double t)
{
    const ef_model *m = c->m;
    ef_continuous_stats *st = c->st;
    const int N = m->agents, n = m->order, d = m->dim, nx = n * d;
    const double *y = c->point;
    double u[EF_MAX_U], thd[EF_MAX_THD], am[EF_MAX_AGENTS], sum = 0.0, mean;
    const long count = (long)N * (n - 1) * d + (long)N * m->nu;
    long k;
    int i, q, a, kept_gap = 0, kept_norm = 0, kept_u = 0, kept_agent = 0, window;
    ef_ref ref;

    st->checked_points += 1;
    ef_reference_at(m, t, &ref);  /* once: the margins and the growth envelope below */
    if (ef_agents_and_margins(m, &ref, t, y, u, thd, am, c->gap, c->norm)) {
        return 1;
    }
    for (i = 0; i < N; ++i) {
        const double v = am[i] != am[i] ? -INFINITY : am[i];
        if (v < st->min_agent_margin) {
            st->min_agent_margin = v;
            st->min_agent_t = t;
            st->min_agent = i + 1;
            kept_agent = 1;
        }
    }
    for (k = 0; k < (long)N * d; ++k) {
        if (ef_peak(u[k], &st->max_abs_u)) {
            st->max_abs_u_t = t;
            kept_u = 1;
        }
    }
    for (k = 0; k < c->md; ++k) {
        if (st->min_gap_edge == 0 || c->gap[k] < st->min_gap) {
            st->min_gap = c->gap[k];
            st->min_gap_t = t;
            st->min_gap_edge = (int)(k / d) + 1;
            st->min_gap_axis = (int)(k % d) + 1;
            kept_gap = 1;
        }
        if (st->min_norm_edge == 0 || c->norm[k] < st->min_norm) {
            st->min_norm = c->norm[k];
            st->min_norm_t = t;
            st->min_norm_edge = (int)(k / d) + 1;
            st->min_norm_axis = (int)(k % d) + 1;
            kept_norm = 1;
        }
        if (st->violation_t != st->violation_t && !(c->gap[k] > 0.0 && c->norm[k] > 0.0)) {
            st->violation_t = t;
            st->violation_edge = (int)(k / d) + 1;
            st->violation_axis = (int)(k % d) + 1;
            ef_keep(c, EF_AT_VIOLATION, t);
        }
    }
    if (kept_gap) {
        ef_keep(c, EF_AT_MIN_GAP, t);
    }
    if (kept_norm) {
        ef_keep(c, EF_AT_MIN_NORM, t);
    }
    if (kept_u) {
        ef_keep(c, EF_AT_MAX_U, t);
    }
    if (kept_agent) {
        ef_keep(c, EF_AT_MIN_AGENT, t);
    }
    /* peaks and growth: velocities and up, and theta_hat */
    for (i = 0; i < N; ++i) {
        for (q = 0; q < n; ++q) {
            for (a = 0; a < d; ++a) {
                const double v = y[i * nx + q * d + a];
                ef_peak(v, &st->max_abs_x);
                if (q > 0) {
                    sum += v * v;
                }
            }
        }
    }
    for (k = c->nxs; k < c->ny; ++k) {
        ef_peak(y[k], &st->max_abs_theta_hat);
        sum += y[k] * y[k];
    }
    mean = count > 0 ? sum / (double)count : 0.0;
    window = t < c->head_end ? 0 : 1;
    if (c->have_prev) {
        const double half = 0.5 * (t - c->prev_t);
        c->sums[c->prev_window] += half * c->prev_mean;
        c->weights[c->prev_window] += half;
        c->sums[window] += half * mean;
        c->weights[window] += half;
    }
    c->have_prev = 1;
    c->prev_t = t;
    c->prev_mean = mean;
    c->prev_window = window;
    if (window == 1) {  /* the edge errors' envelope over the last quarter, per window */
        const double T = c->opt->duration;
        long w = (long)((t - c->head_end) / (T - c->head_end) * EF_GROWTH_WINDOWS);
        double peak = 0.0;
        w = w < 0 ? 0 : (w >= EF_GROWTH_WINDOWS ? EF_GROWTH_WINDOWS - 1 : w);
        for (k = 0; k < c->md; ++k) {
            const int kk = (int)(k / d), aa = (int)(k % d);
            const double e = ef_edge_error(m, &ref, y, nx, kk, aa);
            if (!(fabs(e) <= peak)) {
                peak = fabs(e);
            }
        }
        if (!isfinite(peak)) {
            peak = INFINITY;
        }
        if (peak > st->tail_error[w]) {
            st->tail_error[w] = peak;
        }
    }
    /* the recorded grid: the first checked point at or after each multiple of record_dt */
    if (t >= (double)c->grid * c->opt->record_dt) {
        if (st->recorded >= c->opt->record_cap) {
            c->buffer_full = 1;
            return 1;
        }
        c->rec_t[st->recorded] = t;
        memcpy(c->rec_y + st->recorded * c->ny, y, (size_t)c->ny * sizeof(double));
        st->recorded += 1;
        while ((double)c->grid * c->opt->record_dt <= t) {
            c->grid += 1;
        }
    }
    return 0;
}

/* ef_options.on_step: the checks at points_per_step points of the step t0 -> t1 */
static int ef_stream_step(void *user, double t0, double t1, const double *y1, const double *dense)
{
    ef_streamer *c = (ef_streamer *)user;
    const int p = c->opt->points_per_step;
    const long ny = c->ny;
    const double h = t1 - t0;
    long i;
    int j;
    for (j = 1; j <= p; ++j) {
        const double theta = (double)j / p;
        if (j == p) {
            memcpy(c->point, y1, (size_t)ny * sizeof(double));
        } else {
            for (i = 0; i < ny; ++i) {
                c->point[i] = dense[i] + theta * (dense[ny + i] + theta * (dense[2 * ny + i]
                              + theta * (dense[3 * ny + i] + theta * dense[4 * ny + i])));
            }
        }
        if (ef_check_point(c, j == p ? t1 : t0 + theta * h)) {
            return 1;
        }
    }
    return 0;
}

long edgeform_stream_size(void)
{
    return (long)sizeof(ef_streamer);
}

int edgeform_stream_begin(void *state, const ef_continuous_options *opt, const double *y0,
                          double *rec_t, double *rec_y, double *extreme_y, double *work,
                          long work_size, ef_continuous_stats *st)
{
    const ef_model *m = edgeform_model();
    const long nxs = (long)m->agents * m->order * m->dim;
    const long ny = nxs + (long)m->agents * m->nu, md = (long)m->edges * m->dim;
    ef_streamer *c = (ef_streamer *)state;
    int k;

    memset(st, 0, sizeof(*st));
    st->min_gap = st->min_norm = st->min_agent_margin = INFINITY;
    st->violation_t = NAN;
    for (k = 0; k < EF_GROWTH_WINDOWS; ++k) {
        st->tail_error[k] = -1.0;
    }
    for (k = 0; k < EF_EXTREMES; ++k) {
        st->extreme_t[k] = NAN;
    }
    st->status = EF_STATUS_INVALID;
    if (opt == NULL || !(opt->duration > 0.0) || opt->points_per_step < 1
        || !(opt->record_dt > 0.0) || opt->record_cap < 1 || work_size < ny + 2 * md
        || (long)m->agents * m->dim > EF_MAX_U || (long)m->agents * m->nu > EF_MAX_THD
        || m->agents > EF_MAX_AGENTS) {
        return st->status;
    }
    c->point = work;
    c->gap = c->point + ny;
    c->norm = c->gap + md;
    c->m = m;
    c->opt = opt;
    c->st = st;
    c->ny = ny;
    c->nxs = nxs;
    c->md = md;
    c->rec_t = rec_t;
    c->rec_y = rec_y;
    c->extreme_y = extreme_y;
    c->head_end = 0.75 * opt->duration;
    c->grid = 0;
    c->prev_t = c->prev_mean = 0.0;
    c->have_prev = c->prev_window = c->buffer_full = 0;
    c->sums[0] = c->sums[1] = c->weights[0] = c->weights[1] = 0.0;
    memcpy(c->point, y0, (size_t)ny * sizeof(double));
    if (ef_check_point(c, 0.0)) {
        st->status = c->buffer_full ? EF_STATUS_BUFFER_FULL : EF_STATUS_RHS_ERROR;
        return st->status;
    }
    st->status = EF_STATUS_OK;
    return st->status;
}

int edgeform_stream_point(void *state, double t, const double *y)
{
    ef_streamer *c = (ef_streamer *)state;
    memcpy(c->point, y, (size_t)c->ny * sizeof(double));
    return ef_check_point(c, t);
}

int edgeform_stream_end(void *state, int status, const ef_stats *is)
{
    ef_streamer *c = (ef_streamer *)state;
    ef_continuous_stats *st = c->st;
    st->status = c->buffer_full ? EF_STATUS_BUFFER_FULL : status;
    st->n_steps = is->n_steps;
    st->n_accepted = is->n_accepted;
    st->n_rejected = is->n_rejected;
    st->n_rejected_barrier = is->n_rejected_barrier;
    st->n_rhs = is->n_rhs;
    st->t_end = is->t_end;
    st->t_fail = is->t_fail;
    /* the end point: the last checked point (the last node) */
    if (!c->buffer_full && (st->recorded == 0 || c->rec_t[st->recorded - 1] != st->t_end)) {
        if (st->recorded >= c->opt->record_cap) {
            st->status = EF_STATUS_BUFFER_FULL;
        } else {
            c->rec_t[st->recorded] = st->t_end;
            memcpy(c->rec_y + st->recorded * c->ny, c->point, (size_t)c->ny * sizeof(double));
            st->recorded += 1;
        }
    }
    st->head_rms = c->weights[0] > 0.0 ? sqrt(c->sums[0] / c->weights[0]) : 0.0;
    st->tail_rms = c->weights[1] > 0.0 ? sqrt(c->sums[1] / c->weights[1]) : 0.0;
    return st->status;
}

int edgeform_continuous(const ef_continuous_options *opt, const double *y0, const double *theta,
                        double *rec_t, double *rec_y, double *extreme_y, double *work,
                        long work_size, ef_continuous_stats *st)
{
    const ef_model *m = edgeform_model();
    const long ny = (long)m->agents * (m->order * m->dim + m->nu);
    double *t_ring, *y_ring, *dense, *dwork;
    ef_streamer c;
    ef_context ctx;
    ef_options io;
    ef_stats is;
    int rc;

    if (work_size < edgeform_continuous_work_size()) {
        memset(st, 0, sizeof(*st));
        st->status = EF_STATUS_INVALID;
        return st->status;
    }
    dwork = work;
    t_ring = dwork + EF_WORK_SIZE(ny);
    y_ring = t_ring + 2;
    dense = y_ring + 2 * ny;
    rc = edgeform_stream_begin(&c, opt, y0, rec_t, rec_y, extreme_y, dense + 10 * ny,
                               work_size - (EF_WORK_SIZE(ny) + 2 + 12 * ny), st);
    if (rc != EF_STATUS_OK) {
        return rc;
    }
    ctx.theta = theta;
    ctx.enforce = opt->enforce;
    ctx.u_held = NULL;
    ctx.disturbance = opt->disturbance;
    ctx.lag = 0.0;
    ctx.u_start = NULL;
    ctx.t_start = 0.0;
    ctx.terms = NULL;
    io.rtol = opt->rtol;
    io.atol = opt->atol;
    io.h0 = io.hmax = io.hmin = 0.0;
    io.max_steps = opt->max_steps;
    io.cancel = opt->cancel;
    io.dense_components = 0;
    io.on_step = ef_stream_step;
    io.user = &c;
    io.k0 = NULL;
    rc = ef_integrate(edgeform_rhs, &ctx, (int)ny, 0.0, opt->duration, y0, &io, 2, t_ring,
                      y_ring, dense, dwork, &is);
    return edgeform_stream_end(&c, rc, &is);
}
