/* golden banner */
/* Processor-in-the-loop test of agent_1 (double) on QEMU's mps2-an386 (Cortex-M4F).
 * Every input row below is one call through pil_call (which measures its stack); each call
 * prints "R <row> <status> <stack bytes> <u...> <theta_hat_dot...> <margin>", every value
 * as the hexadecimal bit pattern of its casadi_real (exact), via semihosting. */
#include "agent_1.h"

#define PIL_ROWS 2
#define PIL_REAL_BYTES 8

struct pil_call {
  int (*fn)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);
  const casadi_real **arg;
  casadi_real **res;
  casadi_int *iw;
  casadi_real *w;
  int status;
  unsigned stack;
};
void pil_call(struct pil_call *c);
void pil_calibrate(unsigned n);
void pil_calibrate_it(unsigned n);
int pil_semihost(int op, const void *arg);
void pil_exit(int status);
void pil_setup(int row);
int main(void);

/* the inputs, as exact hexadecimal floating constants */
const casadi_real pil_t[PIL_ROWS] = {
  0x0.0p+0,
  0x1.0000000000000p-1,
};
const casadi_real pil_x[PIL_ROWS][agent_1_BUF_X] = {
  {0x1.0000000000000p+0, -0x1.0000000000000p-2},
  {0x1.999999999999ap-4, 0x1.8000000000000p+1},
};
const casadi_real pil_x_nbr[PIL_ROWS][agent_1_BUF_X_NBR] = {
  {0x0.0p+0},
  {0x0.0p+0},
};
const casadi_real pil_theta_hat[PIL_ROWS][agent_1_BUF_THETA_HAT] = {
  {0x1.8000000000000p-1},
  {-0x1.0624dd2f1a9fcp-10},
};

/* what one call needs, as its header describes */
casadi_real pil_u[agent_1_BUF_U], pil_theta_hat_dot[agent_1_BUF_THETA_HAT_DOT], pil_margin;
const casadi_real *pil_arg[agent_1_SZ_ARG];
casadi_real *pil_res[agent_1_SZ_RES];
casadi_int pil_iw[agent_1_BUF_IW];
casadi_real pil_w[agent_1_BUF_W];
struct pil_call pil_c = {agent_1, pil_arg, pil_res, pil_iw, pil_w, 0, 0};

static char pil_line[384];
static unsigned pil_len;

static void pil_put(const char *s) {
  while (*s) pil_line[pil_len++] = *s++;
}

static void pil_flush(void) {
  pil_line[pil_len] = 0;
  pil_semihost(0x04, pil_line); /* SYS_WRITE0 */
  pil_len = 0;
}

static void pil_dec(unsigned v) {
  char digits[12];
  int k = 0;
  do { digits[k++] = (char)('0' + v % 10); v /= 10; } while (v);
  while (k) pil_line[pil_len++] = digits[--k];
}

static void pil_real(casadi_real v) {
  static const char hex[] = "0123456789abcdef";
  union { casadi_real r; unsigned char b[PIL_REAL_BYTES]; } bits;
  int k;
  bits.r = v;
  pil_line[pil_len++] = ' ';
  for (k = PIL_REAL_BYTES - 1; k >= 0; --k) { /* little endian: most significant byte last */
    pil_line[pil_len++] = hex[bits.b[k] >> 4];
    pil_line[pil_len++] = hex[bits.b[k] & 15];
  }
}

/* the argument and result pointers of row `row` (also used by the instruction counter) */
void pil_setup(int row) {
  pil_arg[0] = &pil_t[row];
  pil_arg[1] = pil_x[row];
  pil_arg[2] = pil_x_nbr[row];
  pil_arg[3] = pil_theta_hat[row];
  pil_res[0] = pil_u;
  pil_res[1] = pil_theta_hat_dot;
  pil_res[2] = &pil_margin;
}

void pil_exit(int status) {
  /* SYS_EXIT: ADP_Stopped_ApplicationExit (0) or ADP_Stopped_RunTimeErrorUnknown (1) */
  pil_semihost(0x18, (const void *)(unsigned long)(status ? 0x20023 : 0x20026));
}

int main(void) {
  int row, k;
  pil_calibrate(1); /* keeps the instruction counter's reference loops in the image */
  pil_calibrate_it(1);
  pil_put("PIL BEGIN agent_1 double\n");
  pil_flush();
  for (row = 0; row < PIL_ROWS; ++row) {
    pil_setup(row);
    pil_call(&pil_c);
    pil_put("R ");
    pil_dec((unsigned)row);
    pil_put(" ");
    pil_dec((unsigned)pil_c.status);
    pil_put(" ");
    pil_dec(pil_c.stack);
    for (k = 0; k < agent_1_N_U; ++k) pil_real(pil_u[k]);
    for (k = 0; k < agent_1_N_THETA_HAT_DOT; ++k) pil_real(pil_theta_hat_dot[k]);
    pil_real(pil_margin);
    pil_put("\n");
    pil_flush();
  }
  pil_put("PIL END\n");
  pil_flush();
  return 0;
}
