/* Test driver for one generated agent (tests/test_cexport.py, sanitizer run).
 *
 * Build: cc -std=c99 -DAGENT=agent_3 '-DAGENT_HEADER="agent_3.h"' -DN_X=4 -DN_NBR=8 -DN_TH=2
 *        -DN_U=2 -I<generated dir> agent_driver.c <generated dir>/agent_3.c -lm
 *
 * stdin: one case per line, 1 + N_X + N_NBR + N_TH numbers (t, x, x_nbr, theta_hat) in any
 * strtod format (hex floats, nan, inf). Every buffer is heap-allocated with its exact size so
 * AddressSanitizer flags any access past it (the agent code itself must not use the heap).
 *
 * stdout, one line per case:  <status> <same> <margin> <u_1..u_N_U> <thd_1..thd_N_TH>  (%a)
 *   status: the agent's return value (0 = ok)
 *   same:   1 when two more calls, with the work array filled with other garbage and the
 *           outputs u, theta_hat_dot skipped (null pointers) or not, gave bitwise the same
 *           results: the function is stateless and never reads work memory it did not write.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include AGENT_HEADER

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define AGENT_SZ(what) CAT(AGENT, what)

static void *exact(size_t count, size_t size) {
  void *p = malloc(count * size);  /* malloc(0): a unique zero-sized block under ASan/glibc */
  if (!p) p = malloc(1);
  if (!p) exit(3);
  return p;
}

static int read_values(casadi_real *dst, int count) {
  int k;
  for (k = 0; k < count; ++k) {
    char token[128];
    if (scanf("%127s", token) != 1) return 0;
    dst[k] = (casadi_real)strtod(token, NULL);
  }
  return 1;
}

static void print_values(const casadi_real *v, int count) {
  int k;
  for (k = 0; k < count; ++k) printf(" %a", (double)v[k]);
}

int main(void) {
  casadi_real *t = exact(1, sizeof(casadi_real));
  casadi_real *x = exact(N_X, sizeof(casadi_real));
  casadi_real *x_nbr = exact(N_NBR, sizeof(casadi_real));
  casadi_real *th = exact(N_TH, sizeof(casadi_real));
  casadi_real *u[3], *thd[3], *margin[3];
  const casadi_real **arg = exact(AGENT_SZ(_SZ_ARG), sizeof(casadi_real *));
  casadi_real **res = exact(AGENT_SZ(_SZ_RES), sizeof(casadi_real *));
  casadi_int *iw = exact(AGENT_SZ(_SZ_IW), sizeof(casadi_int));
  casadi_real *w = exact(AGENT_SZ(_SZ_W), sizeof(casadi_real));
  static const unsigned char garbage[3] = {0x00, 0xA5, 0xFF};
  int call, status = 0;
  for (call = 0; call < 3; ++call) {
    u[call] = exact(N_U, sizeof(casadi_real));
    thd[call] = exact(N_TH, sizeof(casadi_real));
    margin[call] = exact(1, sizeof(casadi_real));
  }
  if (AGENT_SZ(_n_in)() != 4 || AGENT_SZ(_n_out)() != 3) return 4;
  while (read_values(t, 1)) {
    int same = 1;
    if (!read_values(x, N_X) || !read_values(x_nbr, N_NBR) || !read_values(th, N_TH)) return 5;
    for (call = 0; call < 3; ++call) {
      memset(w, garbage[call], sizeof(casadi_real) * (size_t)AGENT_SZ(_SZ_W));
      memset(iw, garbage[call], sizeof(casadi_int) * (size_t)AGENT_SZ(_SZ_IW));
      arg[0] = t; arg[1] = x; arg[2] = x_nbr; arg[3] = th;
      res[0] = call == 1 ? NULL : u[call];
      res[1] = call == 1 ? NULL : thd[call];
      res[2] = margin[call];
      status |= AGENT(arg, res, iw, w, 0);
    }
    same = memcmp(margin[0], margin[1], sizeof(casadi_real)) == 0
        && memcmp(margin[0], margin[2], sizeof(casadi_real)) == 0
        && memcmp(u[0], u[2], sizeof(casadi_real) * N_U) == 0
        && memcmp(thd[0], thd[2], sizeof(casadi_real) * N_TH) == 0;
    printf("%d %d", status, same);
    print_values(margin[0], 1);
    print_values(u[0], N_U);
    print_values(thd[0], N_TH);
    printf("\n");
  }
  for (call = 0; call < 3; ++call) { free(u[call]); free(thd[call]); free(margin[call]); }
  free(t); free(x); free(x_nbr); free(th); free(arg); free(res); free(iw); free(w);
  return status;
}
