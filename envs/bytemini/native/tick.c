/* Native control loop of the ByteMini-v2 shoe-lacing simulator.
 *
 * A transliteration of DiffIKController.apply_fast (controller.py), of the
 * grasp fast path of bytemini.grasp.Grasps.update and of the physics loop of
 * bytemini.loop.PythonLoop.advance, and of its post_step (bm_post), the
 * crossing counts of LaceTopology.count (bm_cross) and the observation entries
 * of bytemini.observation.observe (bm_obs). It calls the same MuJoCo functions in the
 * same order on the same operands as the Python path and does the element-wise
 * arithmetic in the same order; built with -O2 -ffp-contract=off (no FMA
 * contraction) and without the sin/cos builtins (no sincos fusion), it gives
 * bitwise the same ctrl, and hence the same trajectories, as the Python path
 * (tests/envs/test_native_tick.py checks that over whole teleoperated
 * episodes). Change the two together.
 *
 * Layout of the arguments (filled by bytemini/native/__init__.py):
 *   ci (int):    see the CI_* indices below
 *   cf (double): see the CF_* indices below
 *   io (double): the tick schedule of the current policy step:
 *                [T][2][3] pinch targets, [T][2][3][3] rotation targets,
 *                [2] gripper commands, [3] base velocity (T = ci[CI_TICKS])
 */
#include <math.h>

#include <mujoco/mujoco.h>

enum {
  CI_NV, CI_SITE0, CI_SITE1, CI_Q0, CI_Q1, CI_D0, CI_D1, CI_BQ0,
  CI_ACT0, CI_ACT1, CI_FACT0, CI_FACT1, CI_BACT0, CI_FQ0, CI_FQ1,
  CI_TICKS, CI_SUBSTEPS, CI_FD0, CI_FD1, CI_N
};

enum {
  CF_INV_W, CF_W, CF_NEG_KN, CF_MAXSTEP, CF_FT,
  CF_LACE_LO, CF_LACE_HI, CF_TAB_LO, CF_TAB_HI,
  CF_GH = 9,         /* [2][7] nullspace_gain * q_home */
  CF_LO = 23,        /* [2][7] joint lower limits */
  CF_HI = 37,        /* [2][7] joint upper limits */
  CF_DAMP = 51,      /* [6][6] damping^2 * I */
  CF_N = 87
};

/* flags of bm_advance */
#define BM_HOLDING 1   /* a grasp is held: Grasps.update runs in Python every tick */
#define BM_FIXED_TICK 2 /* every tick uses schedule row `tick` (the reset's settling) */
#define BM_NO_KINEMATICS 4 /* no mj_kinematics after the last tick */
#define BM_TAB_ON 8    /* the heel tab is graspable in this episode (ShoeLacingSim._tab_on) */

int bm_layout(int which) {
  return which == 0 ? CI_N : CF_N;
}

/* The data pointer of a numpy array passed as a Python object: the field
 * after PyObject_HEAD in numpy's PyArrayObject (the loader checks it against
 * ndarray.ctypes.data before any use). Cheaper from Python than
 * __array_interface__; every such argument is a C-contiguous array of the
 * documented dtype. */
#define ND_DATA(obj) (*(void**)((char*)(obj) + 2 * sizeof(void*)))

void* bm_array_data(void* obj) {
  return ND_DATA(obj);
}

/* np.maximum / np.minimum of float64: NaN in the first operand propagates */
static inline double np_max(double a, double b) { return (a >= b || isnan(a)) ? a : b; }
static inline double np_min(double a, double b) { return (a <= b || isnan(a)) ? a : b; }

/* One controller tick (DiffIKController.apply_fast): writes d->ctrl. */
static void ctrl_tick(const mjModel* m, mjData* d, const int* ci, const double* cf,
                      const double* tpos, const double* tR, const double* grip, const double* bv) {
  const int nv = ci[CI_NV];
  const int bq0 = ci[CI_BQ0];
  const int site[2] = {ci[CI_SITE0], ci[CI_SITE1]};
  const int q0[2] = {ci[CI_Q0], ci[CI_Q1]};
  const int d0[2] = {ci[CI_D0], ci[CI_D1]};
  const int act[2] = {ci[CI_ACT0], ci[CI_ACT1]};
  const int fact[2] = {ci[CI_FACT0], ci[CI_FACT1]};
  const double inv_w = cf[CF_INV_W], w = cf[CF_W], neg_kn = cf[CF_NEG_KN], mjs = cf[CF_MAXSTEP];

  const double x = d->qpos[bq0], y = d->qpos[bq0 + 1], yaw = d->qpos[bq0 + 2];
  const double c = cos(yaw), s = sin(yaw);
  const double Rb[9] = {c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0};
  const double p0[3] = {x, y, 0.0};
  double e[2][6], J[2][6][7];
  double jac[6 * nv];
  double WR[9], Rerr[9], q[4];

  for (int a = 0; a < 2; a++) {
    double* ea = e[a];
    mju_mulMatVec3(ea, Rb, tpos + 3 * a);
    mju_addTo3(ea, p0);
    mju_subFrom3(ea, d->site_xpos + 3 * site[a]);
    mju_mulMatMat(WR, Rb, tR + 9 * a, 3, 3, 3);
    mju_mulMatMatT(Rerr, WR, d->site_xmat + 9 * site[a], 3, 3, 3);
    mju_mat2Quat(q, Rerr);
    if (q[0] < 0) {
      for (int i = 0; i < 4; i++) q[i] = -q[i];
    }
    mju_quat2Vel(ea + 3, q, inv_w);
    mj_jacSite(m, d, jac, jac + 3 * nv, site[a]);
    mju_scl(jac + 3 * nv, jac + 3 * nv, w, 3 * nv);
    for (int r = 0; r < 6; r++) {
      for (int j = 0; j < 7; j++) J[a][r][j] = jac[r * nv + d0[a] + j];
    }
  }
  for (int a = 0; a < 2; a++) {
    double n[7], A[36], tmp[6], rhs[6], sol[6], dq[7];
    const double* Ja = &J[a][0][0];
    const double* qa = d->qpos + q0[a];
    mju_addScl(n, cf + CF_GH + 7 * a, qa, neg_kn, 7);
    mju_mulMatMatT(A, Ja, Ja, 6, 7, 6);
    mju_addTo(A, cf + CF_DAMP, 36);
    mju_mulMatVec(tmp, Ja, n, 6, 7);
    mju_sub(rhs, e[a], tmp, 6);
    mju_cholFactor(A, 6, 0.0);
    mju_cholSolve(sol, A, rhs, 6);
    mju_mulMatTVec(dq, Ja, sol, 6, 7);
    mju_addTo(dq, n, 7);
    double* ctrl = d->ctrl + act[a];
    for (int j = 0; j < 7; j++) {
      double v = np_max(dq[j], -mjs);
      v = np_min(v, mjs);
      v = v + qa[j];
      v = np_max(v, cf[CF_LO + 7 * a + j]);
      ctrl[j] = np_min(v, cf[CF_HI + 7 * a + j]);
    }
  }
  /* grippers: 0 closed (a small negative target squeezes), 1 open */
  const double k = cf[CF_FT] + 0.004;
  for (int a = 0; a < 2; a++) {
    double g = np_min(np_max(grip[a], 0.0), 1.0);
    double gc = -0.004 + k * g;
    d->ctrl[fact[a]] = gc;
    d->ctrl[fact[a] + 1] = gc;
  }
  /* base: body-frame velocity to world-frame joint velocity targets */
  double* cb = d->ctrl + ci[CI_BACT0];
  const double vx = bv[0], vy = bv[1], wz = bv[2];
  cb[0] = c * vx - s * vy;
  cb[1] = s * vx + c * vy;
  cb[2] = wz;
}

/* Would Grasps.update do anything this tick (nothing held)? Its checks for
 * a closed gripper, up to the point where it acts or looks at the lace: the
 * jaws stopped (finger speeds <= 0.01) on something lace-thick, or tab-thick
 * in an episode with a tab (jaw gap in an open window; _try_grasp_shoe returns
 * at once without a tab) need the Python logic; so does a non-finite finger
 * speed (numpy's max propagates NaN: the Python logic decides). */
static int grasp_needs_python(const mjData* d, const int* ci, const double* cf, const double* grip, int tab_on) {
  const int fq[2] = {ci[CI_FQ0], ci[CI_FQ1]};
  const int fd[2] = {ci[CI_FD0], ci[CI_FD1]};
  for (int a = 0; a < 2; a++) {
    if (grip[a] >= 0.5) continue;
    const double gap = d->qpos[fq[a]] + d->qpos[fq[a] + 1];
    const int lace = cf[CF_LACE_LO] < gap && gap < cf[CF_LACE_HI];
    const int tab = cf[CF_TAB_LO] < gap && gap < cf[CF_TAB_HI];
    if (!lace && !tab) continue;
    const double v0 = d->qvel[fd[a]], v1 = d->qvel[fd[a] + 1];
    if (isnan(v0) || isnan(v1)) return 1;
    /* abs(qvel[finger_dof[a]]).max() > 0.01: still moving, nothing to do */
    if (fabs(v0) > 0.01 || fabs(v1) > 0.01) continue;
    if (lace || tab_on) return 1;
  }
  return 0;
}

/* Up to n controller ticks, each followed by ci[CI_SUBSTEPS] mj_step calls,
 * from schedule row `tick` on (clamped to the last row); then mj_kinematics.
 *
 * Returns the number k of ticks completed. k < n: tick k has had its
 * controller tick but needs the Python grasp logic, then its physics steps
 * (and no mj_kinematics has run). */
int bm_advance(const mjModel* m, mjData* d, const int* ci, const double* cf, const double* io,
               int tick, int n, int flags) {
  const int T = ci[CI_TICKS], sub = ci[CI_SUBSTEPS];
  const double* grip = io + 24 * T;
  const double* bv = grip + 2;
  for (int k = 0; k < n; k++) {
    int t = (flags & BM_FIXED_TICK) ? tick : tick + k;
    if (t > T - 1) t = T - 1;
    ctrl_tick(m, d, ci, cf, io + 6 * t, io + 6 * T + 18 * t, grip, bv);
    if ((flags & BM_HOLDING) || grasp_needs_python(d, ci, cf, grip, flags & BM_TAB_ON)) return k;
    for (int i = 0; i < sub; i++) mj_step(m, d);
  }
  if (!(flags & BM_NO_KINEMATICS)) mj_kinematics(m, d);
  return n;
}

/* PythonLoop.post_step (bytemini/loop.py): the bad-state check, then
 * LaceTopology.keypoints_world and the speed / height figures of the lace keypoints.
 *
 * cp: [nk, ne2, tip0, tip1, shoe_body, warn_lo, warn_hi, poly_body[nk - 2],
 * eyelet_site[ne2]]; ring_sign: [ne2]. Returns 1 for a bad state (a bad-state
 * warning counted, a non-finite qpos, |qvel| > 200 or NaN), leaving buf alone.
 * Else 0, with buf = [nk + ne2 + 1][3] world points (lace keypoints left tip
 * to right tip, eyelet centres, shoe origin) then [ne2][3] ring inward axes,
 * out[0] = max |kp - prev_kp| and out[1] = min keypoint z (NaN if any is:
 * numpy's max / min propagate NaN), and rel = [ne2][nk][3] the keypoints
 * relative to each eyelet centre (the first array of _ring_sides). */
int bm_post(const mjModel* m, const mjData* d, const int* cp, const double* ring_sign,
            void* buf_o, void* prev_kp_o, double* out, void* rel_o) {
  double* buf = ND_DATA(buf_o);
  const double* prev_kp = ND_DATA(prev_kp_o);
  double* rel = ND_DATA(rel_o);
  const int nk = cp[0], ne2 = cp[1], tip0 = cp[2], tip1 = cp[3], shoe = cp[4];
  const int* poly = cp + 7;
  const int* eyelet = poly + (nk - 2);
  for (int w = cp[5]; w < cp[6]; w++) {
    if (d->warning[w].number) return 1;
  }
  for (int i = 0; i < m->nq; i++) {
    if (!isfinite(d->qpos[i])) return 1;
  }
  for (int i = 0; i < m->nv; i++) {
    const double v = d->qvel[i];
    if (isnan(v) || fabs(v) > 200.0) return 1;
  }
  double* W = buf;
  for (int k = 0; k < 3; k++) {
    W[k] = d->site_xpos[3 * tip0 + k];
    W[3 * (nk - 1) + k] = d->site_xpos[3 * tip1 + k];
    W[3 * (nk + ne2) + k] = d->xpos[3 * shoe + k];
  }
  for (int i = 0; i < nk - 2; i++) {
    for (int k = 0; k < 3; k++) W[3 * (i + 1) + k] = d->xpos[3 * poly[i] + k];
  }
  for (int j = 0; j < ne2; j++) {
    for (int k = 0; k < 3; k++) W[3 * (nk + j) + k] = d->site_xpos[3 * eyelet[j] + k];
  }
  double* rn = buf + 3 * (nk + ne2 + 1);
  const double* xm = d->xmat + 9 * shoe;
  for (int j = 0; j < ne2; j++) {
    for (int k = 0; k < 3; k++) rn[3 * j + k] = ring_sign[j] * xm[3 * k + 1];  /* the shoe's y axis */
  }
  int nan_speed = 0, nan_z = 0;
  double mx = 0.0, zmin = INFINITY;
  for (int i = 0; i < nk; i++) {
    for (int k = 0; k < 3; k++) {
      const double v = fabs(W[3 * i + k] - prev_kp[3 * i + k]);
      if (isnan(v)) nan_speed = 1;
      else if (v > mx) mx = v;
    }
    const double z = W[3 * i + 2];
    if (isnan(z)) nan_z = 1;
    else if (z < zmin) zmin = z;
  }
  out[0] = nan_speed ? NAN : mx;
  out[1] = nan_z ? NAN : zmin;
  /* _ring_sides' kp[None] - ring_c[:, None] */
  for (int j = 0; j < ne2; j++) {
    const double* c = W + 3 * (nk + j);
    for (int i = 0; i < nk; i++) {
      for (int k = 0; k < 3; k++) rel[3 * (j * nk + i) + k] = W[3 * i + k] - c[k];
    }
  }
  return 0;
}

/* The crossing counts of ShoeLacingSim._after_step after the ring-plane
 * sides: the rest of _crossings, then the tip pieces, the tunnelling check
 * and _count_ends, the same values as numpy.
 *
 * rel: [R][P1][3] keypoints relative to each ring centre, s: [R][P1] their
 * sides (numpy computed both: s comes from a matmul); P = P1 - 1 pieces.
 * prev_total, prev_tip: [R] the last step's totals and tip-piece sums. out: [R][P] sigma
 * (sign * inside, -0.0 where numpy has it), [R] totals, [R] tip pieces
 * (sigma[:, 0] + sigma[:, -1]), [2][R] end counts; lower: the two lower
 * pieces (-1: none).
 *
 * The in-ring test is numpy's sqrt(add.reduce(x * x, axis=-1)) < radius,
 * with the element-wise arithmetic of _crossings; the three possible orders
 * of the 3-term sum are all tried and an entry where they decide differently
 * (on the ring's rim to an ulp) returns -1: the caller runs the numpy code.
 * The sums of sigma are exact (entries -1, +-0, 1): numpy's are the same
 * integers, a zero sum +0.0, as here (summed from +0.0). Returns bit 0:
 * tunnelling. */
int bm_cross(void* rel_o, void* s_o, int R, int P1, int ne, double radius,
             void* prev_total_o, void* prev_tip_o, void* out_o, int* lower) {
  const double* rel = ND_DATA(rel_o);
  const double* s = ND_DATA(s_o);
  const double* prev_total = ND_DATA(prev_total_o);
  const double* prev_tip = ND_DATA(prev_tip_o);
  double* out = ND_DATA(out_o);
  const int P = P1 - 1;
  double* sigma = out;
  double* total = out + R * P;
  double* tip = total + R;
  double* ends = tip + R;
  for (int r = 0; r < R; r++) {
    const double* sr = s + r * P1;
    double* g = sigma + r * P;
    for (int p = 0; p < P; p++) {
      const double sa = sr[p], sb = sr[p + 1];
      const double sign = (double)(sb >= 0) - (double)(sa >= 0);
      double inside = 0.0;
      if (sign != 0.0) {
        const double t = sa / (sa - sb);
        const double* ra = rel + 3 * (r * P1 + p);
        const double* rb = ra + 3;
        double q[3];
        for (int k = 0; k < 3; k++) {
          const double dk = rb[k] - ra[k];
          const double mk = t * dk;
          const double xk = ra[k] + mk;
          q[k] = xk * xk;
        }
        const int i1 = sqrt((q[0] + q[1]) + q[2]) < radius;
        const int i2 = sqrt(q[0] + (q[1] + q[2])) < radius;
        const int i3 = sqrt((q[0] + q[2]) + q[1]) < radius;
        if (i1 != i2 || i1 != i3) return -1;
        inside = (double)i1;
      }
      g[p] = sign * inside;
    }
  }
  int tunnel = 0;
  for (int r = 0; r < R; r++) {
    const double* g = sigma + r * P;
    double sum = 0.0;
    for (int p = 0; p < P; p++) sum += g[p];
    total[r] = sum;
    tip[r] = g[0] + g[P - 1];
    const double dt = sum - prev_total[r], dp = tip[r] - prev_tip[r];
    if (dt != 0.0 && dt != dp) tunnel = 1;
  }
  /* _count_ends: the left end's pieces before the first crossing of ring 0
   * (counted toward the tip: negated), the right end's after the last of ring ne */
  int iL = -1, iR = -1;
  for (int p = 0; p < P; p++) {
    if (sigma[p] != 0.0) { iL = p; break; }
  }
  for (int p = P - 1; p >= 0; p--) {
    if (sigma[ne * P + p] != 0.0) { iR = p; break; }
  }
  lower[0] = iL;
  lower[1] = iR;
  for (int r = 0; r < R; r++) {
    const double* g = sigma + r * P;
    double a = 0.0, b = 0.0;
    if (iL >= 0) {
      for (int p = 0; p < iL; p++) a += g[p];
      ends[r] = -a;
    } else {
      ends[r] = 0.0;
    }
    if (iR >= 0) {
      for (int p = iR + 1; p < P; p++) b += g[p];
      ends[R + r] = b;
    } else {
      ends[R + r] = 0.0;
    }
  }
  return tunnel;
}

/* mat_to_rotvec (controller.py) of a row-major 3x3 matrix */
static void rotvec(const double* R, double* v) {
  double q[4];
  mju_mat2Quat(q, R);
  if (q[0] < 0) {
    for (int i = 0; i < 4; i++) q[i] = -q[i];
  }
  mju_quat2Vel(v, q, 1.0);
}

/* The part of ShoeLacingSim._observation between its matmuls (numpy's) and
 * the target / stage entries, the same float32 values: per arm the joint
 * angles and speeds, the pinch rotation vector (of Rp[a], base frame) and
 * the jaw opening; the shoe's rotation vector (of Rs), the two grasp entries
 * (held piece h0 / h1, -1: none) and the end counts ec [2][ne2].
 *
 * oi: [q0 arm 0, q0 arm 1, dof0 arm 0, dof0 arm 1, finger q arm 0, finger q
 * arm 1, index of the shoe rotation vector in pr, lace bodies nb, rings ne2];
 * jaw_div: 2 * finger_travel. */
void bm_obs(const mjData* d, const int* oi, double jaw_div, void* Rp_o, void* Rs_o,
            int h0, int h1, void* ec_o, void* st_o, void* pr_o) {
  const double* Rp = ND_DATA(Rp_o);
  const double* Rs = ND_DATA(Rs_o);
  const double* ec = ND_DATA(ec_o);
  float* st = ND_DATA(st_o);
  float* pr = ND_DATA(pr_o);
  double v[3];
  for (int a = 0; a < 2; a++) {
    float* arm = st + 6 + 21 * a;
    const double* q = d->qpos + oi[a];
    const double* qd = d->qvel + oi[2 + a];
    for (int j = 0; j < 7; j++) {
      arm[j] = (float)q[j];
      arm[7 + j] = (float)qd[j];
    }
    rotvec(Rp + 9 * a, v);
    for (int k = 0; k < 3; k++) arm[17 + k] = (float)v[k];
    const double* f = d->qpos + oi[4 + a];
    arm[20] = (float)((f[0] + f[1]) / jaw_div);
  }
  float* p = pr + oi[6];
  rotvec(Rs, v);
  for (int k = 0; k < 3; k++) p[k] = (float)v[k];
  p += 3;
  const int nb = oi[7], ne2 = oi[8];
  const int held[2] = {h0, h1};
  for (int a = 0; a < 2; a++) {
    const int h = held[a];
    p[2 * a] = h >= 0 ? 1.0f : 0.0f;
    p[2 * a + 1] = h >= 0 ? (float)(2.0 * (double)h / (double)(nb - 1) - 1.0) : 0.0f;
  }
  p += 4;
  for (int k = 0; k < 2 * ne2; k++) p[k] = (float)ec[k];
}
