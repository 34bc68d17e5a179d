// torch custom operator torchspline::rigid_residual_add: one residual block of a rigid-body
// trajectory problem — orientation, position, pose, gyroscope or accelerometer measurements on an
// SO(3)×R³ or SE(3) spline — evaluated and linearized per measurement and added straight into the
// block-banded normal equations (normal_accumulate.h), with its cost ½ Σ ρ(rᵀ W r) returned.
// With linearize = false only the cost is computed (the solver's trial steps); a non-empty
// `residuals` (M, m) receives the residuals themselves. torchspline::rigid_residual_misfit runs
// the same per-measurement code for the two passes of the misfit-aware covariance.
//
// It is the fused form of torchspline/estimation/residuals.py (whose docstrings derive every
// formula; the torch path stays as fallback and test oracle): per measurement the spline's value
// and derivatives come from the recursions of lie_kernel.h, the Jacobian blocks w.r.t. the k window
// knots from its reverse passes (lie_jacobian_query), the position of an SO(3)×R³ spline from its
// B-spline weights, and the residual's Jacobians are formed on the stack — no tensor per
// intermediate. Conventions are those of the torch code: knot tangents [translation, rotation]
// (SO(3)×R³; SE(3) [v, ω]), left perturbations, derivatives per second (the caller passes blending
// stacks whose row r is scaled by dt⁻ʳ), gravity "up", sensor model s = T Qᵀ v + b.
//
// Arguments. kind: 0 SO(3)×R³, 1 SE(3). residual: 0 orientation, 1 position, 2 pose, 3 gyroscope,
// 4 accelerometer. knots: rotation knots (N, 3, 3) (SO(3)×R³) or transforms (N, 4, 4) (SE(3));
// differences (N-1, Dg) and pullback (N-1, Dg, Dg) of those knots (the tables of the native Lie
// kernel); points (N, 3) the positions of an SO(3)×R³ spline (empty for SE(3)); coefficients:
// cumulative blending stack (rows, k, k); point_coefficients: the non-cumulative one (SO(3)×R³);
// start, u (M,) each measurement's segment and unit time (torchspline::locate, at the shifted
// times); measured: (M, 3, 3) rotations, (M, 3) positions or IMU readings, (M, 4, 4) poses; W
// (1 or M, m, m) the information; params (24,): bias (3), gravity (3), lever arm (3), Q (3×3, row
// major), intrinsics (6, lower triangle row by row); slots (6, 2): per parameter role (bias,
// gravity, lever arm, rotation, intrinsics, time offset) its first extra column and tangent size
// (column −1: used but held fixed, −2: not used); maps (6, 6, 6): per role the (ambient × tangent)
// Jacobian of the parameter w.r.t. its tangent step (identity for vectors, the sphere's basis
// for a gravity direction); loss 0 none, 1 Huber, 2 Cauchy, with its scale.
//
// Bad input raises a RuntimeError naming the argument before anything is written: devices,
// dtypes, contiguity, every shape against N, k, M and m, the slot columns inside E, starts in
// 0 … N − k (tests/estimation/test_fused_residuals.py).
#include <ATen/core/Tensor.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "common.h"
#include "lie_kernel.h"
#include "normal_accumulate.h"

namespace torchspline {
namespace native {
namespace {

enum Kind : int64_t { kSO3xR3 = 0, kRigidSE3 = 1 };
enum Residual : int64_t { kOrientation = 0, kPosition = 1, kPose = 2, kGyroscope = 3, kAccelerometer = 4 };
enum Role : int { kBias = 0, kGravity = 1, kLever = 2, kRotation = 3, kIntrinsics = 4, kTime = 5, kRoles = 6 };
constexpr int kAmbient[kRoles] = {3, 3, 3, 3, 6, 1};  // each role's differential coordinates
constexpr int kMaxCols = kMaxOrder * 6;

const char* kOp = "torchspline rigid_residual_add: ";

void check_tensor(const Tensor& x, at::ScalarType dtype, int64_t dim, const char* name) {
  TORCH_CHECK(x.device().is_cpu(), kOp, name, " must be on the CPU");
  TORCH_CHECK(x.scalar_type() == dtype, kOp, name, " must be ", dtype, ", got ", x.scalar_type());
  TORCH_CHECK(dim < 0 || x.dim() == dim, kOp, name, " must have ", dim, " dimensions, got ", x.dim(), " (", x.sizes(), ")");
  TORCH_CHECK(x.is_contiguous(), kOp, name, " must be contiguous");
}

// 3 × 3 helpers on row-major arrays.
inline void hat(const double* w, double* H) {
  H[0] = 0, H[1] = -w[2], H[2] = w[1];
  H[3] = w[2], H[4] = 0, H[5] = -w[0];
  H[6] = -w[1], H[7] = w[0], H[8] = 0;
}
inline void matmul3(const double* A, const double* B, double* out) {
  double t[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) t[i * 3 + j] = A[i * 3] * B[j] + A[i * 3 + 1] * B[3 + j] + A[i * 3 + 2] * B[6 + j];
  std::copy(t, t + 9, out);
}
inline void transpose3(const double* A, double* out) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) out[j * 3 + i] = A[i * 3 + j];
}
// J_l⁻¹(φ) = I − ½ φ^ + c(θ²) φ^² (the SO(3) left Jacobian's inverse).
inline void so3_left_jacobian_inv(const double* phi, double* J) {
  double H[9], H2[9];
  hat(phi, H);
  matmul3(H, H, H2);
  const double c = jr_inv_coefficient(dot3(phi, phi));
  for (int i = 0; i < 9; ++i) J[i] = (i % 4 == 0 ? 1.0 : 0.0) - 0.5 * H[i] + c * H2[i];
}

// The spline at one measurement: rotation, position, body angular rates, and the body (SE(3):
// lin[r] = v^(r−1)) or world (SO(3)×R³: lin[r] = p^(r)) linear derivatives; the position weights
// b_j^(r) (SO(3)×R³), and what the reverse passes of the Jacobian rows read (the window's first
// knot, differences and pullback blocks, the Lie spline's blending weights).
struct RigidState {
  double R[9], p[3], w[3], wd[3], wdd[3], lin[4][3];
  double pw[kMaxRows][kMaxOrder];
  Weights<double> weights;
  const double *X0, *d, *Kw;
};

struct Inputs {
  int64_t kind, residual, k, N, M, m, D;
  const double *X, *d, *K, *P, *coef, *pcoef, *u, *measured, *W, *params, *maps;
  const int64_t* s;
  int64_t slot[kRoles], tdim[kRoles];
  bool shared_W;
  int64_t loss;
  double loss_scale;
  int R, top;                 // the highest derivative the prediction reads; with a free time offset, one more
  int64_t n, kD, E;           // N·D, k·D, the extra columns
};

// Highest spline derivative a residual's prediction reads, without and with a free time offset.
int derivatives_of(int64_t residual) {
  switch (residual) {
    case kGyroscope: return 1;
    case kAccelerometer: return 2;
    default: return 0;
  }
}

// Evaluates the spline at measurement i up to derivative `top` (keeping the recursion's
// intermediates for the reverse passes of knot_rows).
void evaluate(const Inputs& in, int64_t i, int top, LieState<SE3<double>, double>* se3, LieState<SO3<double>, double>* so3,
              RigidState& st) {
  const int k = static_cast<int>(in.k);
  const int64_t s = in.s[i];
  const double uu = in.u[i];
  if (in.kind == kSO3xR3) {
    if (!(in.residual == kPosition)) {  // a position residual reads the position spline only
      blend_weights(in.coef, k, top + 1, 1, uu, st.weights);
      st.X0 = in.X + s * 9, st.d = in.d + s * 3, st.Kw = in.K + s * 9;
      lie_forward_query<SO3<double>, double>(k, top, st.X0, st.d, st.weights, *so3);
      std::copy(so3->value, so3->value + 9, st.R);
      for (int c = 0; c < 3; ++c) st.w[c] = so3->out[1][c], st.wd[c] = so3->out[2][c], st.wdd[c] = so3->out[3][c];
    }
    Weights<double> pw;
    blend_weights(in.pcoef, k, top + 1, 0, uu, pw);
    for (int r = 0; r <= top; ++r) {
      double acc[3] = {0, 0, 0};
      for (int j = 0; j < k; ++j)
        for (int c = 0; c < 3; ++c) acc[c] += pw.lam[r][j] * in.P[(s + j) * 3 + c];
      for (int c = 0; c < 3; ++c) st.lin[r][c] = acc[c];
      for (int j = 0; j < k; ++j) st.pw[r][j] = pw.lam[r][j];
    }
    std::copy(st.lin[0], st.lin[0] + 3, st.p);
    return;
  }
  blend_weights(in.coef, k, top + 1, 1, uu, st.weights);
  st.X0 = in.X + s * 16, st.d = in.d + s * 6, st.Kw = in.K + s * 36;
  lie_forward_query<SE3<double>, double>(k, top, st.X0, st.d, st.weights, *se3);
  const double* T = se3->value;  // [R | p] 3 × 4
  for (int a = 0; a < 3; ++a) {
    for (int c = 0; c < 3; ++c) st.R[a * 3 + c] = T[a * 4 + c];
    st.p[a] = T[a * 4 + 3];
  }
  for (int c = 0; c < 3; ++c) {
    st.lin[1][c] = se3->out[1][c], st.w[c] = se3->out[1][3 + c];
    st.lin[2][c] = se3->out[2][c], st.wd[c] = se3->out[2][3 + c];
    st.lin[3][c] = se3->out[3][c], st.wdd[c] = se3->out[3][3 + c];
  }
}

// Cotangents of the residual rows on the spline's Lie outputs: per row a, c[a][0] on the value's
// left error, c[a][1] on the velocity, c[a][2] on the acceleration, in the Lie part's tangent
// (SO(3)×R³: the rotation's 3 entries; SE(3): the 6 of the twist [v, ω]); has[r]: which are used.
struct Cotangents {
  double c[6][3][6] = {};
  bool has[4] = {false, false, false, false};
};

// Adds to the Jacobian rows L.J[a] (over the window's k·D columns) the knot Jacobian of the
// functionals `cot`: one reverse pass per residual row.
void knot_rows(const Inputs& in, const RigidState& st, const LieState<SO3<double>, double>& so3,
               const LieState<SE3<double>, double>& se3, int rows, const Cotangents& cot, double (*J)[kMaxCols]) {
  const int k = static_cast<int>(in.k);
  int top = 0;
  for (int r = 0; r < 3; ++r)
    if (cot.has[r]) top = r;
  double row[kMaxOrder * 6];
  for (int a = 0; a < rows; ++a) {
    if (in.kind == kSO3xR3) {
      double c[4][3] = {};
      for (int r = 0; r < 3; ++r)
        for (int e = 0; e < 3; ++e) c[r][e] = cot.c[a][r][e];
      lie_jacobian_row<SO3<double>, double>(k, top, c, cot.has, st.X0, st.d, st.Kw, st.weights, so3, row);
      for (int j = 0; j < k; ++j)
        for (int e = 0; e < 3; ++e) J[a][j * 6 + 3 + e] += row[j * 3 + e];
    } else {
      double c[4][6] = {};
      for (int r = 0; r < 3; ++r)
        for (int e = 0; e < 6; ++e) c[r][e] = cot.c[a][r][e];
      lie_jacobian_row<SE3<double>, double>(k, top, c, cot.has, st.X0, st.d, st.Kw, st.weights, se3, row);
      for (int j = 0; j < k * 6; ++j) J[a][j] += row[j];
    }
  }
}

// The sensor matrix A = T Qᵀ (identity when neither is used), and x = Qᵀ v.
struct Sensor {
  double A[9], Qt[9], T[9];
  bool rotation, intrinsics;
};

Sensor sensor_of(const Inputs& in) {
  Sensor out{};
  out.rotation = in.slot[kRotation] != -2;
  out.intrinsics = in.slot[kIntrinsics] != -2;
  const double* p = in.params;
  for (int i = 0; i < 9; ++i) out.Qt[i] = out.T[i] = out.A[i] = (i % 4 == 0) ? 1.0 : 0.0;
  if (out.rotation) transpose3(p + 9, out.Qt);
  if (out.intrinsics) {
    const double* e = p + 18;
    const double T[9] = {e[0], 0, 0, e[1], e[2], 0, e[3], e[4], e[5]};
    std::copy(T, T + 9, out.T);
  }
  matmul3(out.T, out.Qt, out.A);
  return out;
}

// Per residual: r (m), its Jacobian rows over the window (m × k·D) and per role the Jacobian in
// the role's differential coordinates (m × ambient).
struct Linear {
  double r[6], J[6][kMaxCols], P[kRoles][6][6];
};

inline void apply3(const double* A, const double* v, double* out) { matvec3<double, 3>(A, v, out); }

// ∂r/∂(bias, rotation, intrinsics) of a sensor reading at the body quantity v (3).
void sensor_jacobians(const Inputs& in, const Sensor& S, const double* v, Linear& L) {
  if (in.slot[kBias] >= 0)
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) L.P[kBias][a][b] = a == b ? 1.0 : 0.0;
  double x[3];
  apply3(S.Qt, v, x);
  if (in.slot[kRotation] >= 0) {  // T Qᵀ v^
    double H[9], M[9];
    hat(v, H);
    matmul3(S.Qt, H, M);
    matmul3(S.T, M, M);
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) L.P[kRotation][a][b] = M[a * 3 + b];
  }
  if (in.slot[kIntrinsics] >= 0) {  // ∂(T x)/∂ entries: entry (i, j) contributes x_j to row i
    static constexpr int rows[6] = {0, 1, 1, 2, 2, 2}, cols[6] = {0, 0, 1, 0, 1, 2};
    for (int a = 0; a < 3; ++a)
      for (int e = 0; e < 6; ++e) L.P[kIntrinsics][a][e] = rows[e] == a ? x[cols[e]] : 0.0;
  }
}

// Residual and (with jacobians) its Jacobians at one measurement (evaluate first).
void linearize_one(const Inputs& in, int64_t i, const RigidState& st, const LieState<SO3<double>, double>& so3,
                   const LieState<SE3<double>, double>& se3, bool jacobians, Linear& L) {
  const int k = static_cast<int>(in.k), kD = k * 6, m = static_cast<int>(in.m);
  const bool split = in.kind == kSO3xR3;
  const double* meas = in.measured;
  const bool time_free = in.slot[kTime] >= 0;
  double rate[6] = {0, 0, 0, 0, 0, 0};
  Cotangents cot;
  if (jacobians)
    for (int a = 0; a < m; ++a) std::fill(L.J[a], L.J[a] + kD, 0.0);
  switch (in.residual) {
    case kOrientation:
    case kPose: {
      const bool pose = in.residual == kPose;
      if (pose && !split) {
        // r = Log(T T̃⁻¹), ∂r/∂δ = J_l⁻¹(r) J0, dr/dt = J_l⁻¹(r) Adj_T ξ.
        const double* Tm = meas + i * 16;
        double Tv[12], Tm12[12], Tinv[12], E[12];
        for (int a = 0; a < 3; ++a) {
          for (int c = 0; c < 3; ++c) Tv[a * 4 + c] = st.R[a * 3 + c];
          Tv[a * 4 + 3] = st.p[a];
        }
        for (int a = 0; a < 12; ++a) Tm12[a] = Tm[a];  // the top 3 rows of the 4 × 4 matrix
        SE3<double>::inverse(Tm12, Tinv);
        SE3<double>::compose(Tv, Tinv, E);
        SE3<double>::log(E, L.r);
        if (!jacobians) return;
        // Rows of J_l⁻¹(r) = J_r(−r)⁻¹: row c is J_r(−r)⁻ᵀ e_c.
        double Jinv[6][6], neg[6];
        for (int a = 0; a < 6; ++a) neg[a] = -L.r[a];
        for (int c = 0; c < 6; ++c) {
          double e[6] = {0, 0, 0, 0, 0, 0};
          e[c] = 1.0;
          right_jacobian_inverse_transpose_apply<SE3<double>, double>(neg, e, Jinv[c]);
        }
        cot.has[0] = true;
        for (int a = 0; a < 6; ++a)
          for (int b = 0; b < 6; ++b) cot.c[a][0][b] = Jinv[a][b];
        knot_rows(in, st, so3, se3, 6, cot, L.J);
        if (time_free) {
          double Rw[3], Rv[3], pRw[3], left[6];
          apply3(st.R, st.w, Rw);
          apply3(st.R, st.lin[1], Rv);
          cross3(st.p, Rw, pRw);
          for (int a = 0; a < 3; ++a) left[a] = Rv[a] + pRw[a], left[3 + a] = Rw[a];
          for (int a = 0; a < 6; ++a) {
            rate[a] = 0;
            for (int b = 0; b < 6; ++b) rate[a] += Jinv[a][b] * left[b];
          }
        }
        break;
      }
      // Orientation (both kinds) and the SO(3)×R³ pose [p − p̃, Log(R R̃ᵀ)].
      const int o = pose ? 3 : 0;  // where the rotation rows start
      double Rmt[9], E[9];
      if (pose) {
        const double* Tm = meas + i * 16;
        for (int a = 0; a < 3; ++a)
          for (int c = 0; c < 3; ++c) Rmt[c * 3 + a] = Tm[a * 4 + c];
        for (int a = 0; a < 3; ++a) L.r[a] = st.p[a] - Tm[a * 4 + 3];
      } else {
        transpose3(meas + i * 9, Rmt);
      }
      matmul3(st.R, Rmt, E);
      so3_log<double, 3>(E, L.r + o);
      if (!jacobians) return;
      double Ji[9];
      so3_left_jacobian_inv(L.r + o, Ji);  // ∂r/∂δ = J_l⁻¹(r) J0 (rotation rows)
      cot.has[0] = true;
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) cot.c[a][0][(split ? 0 : 3) + b] = Ji[a * 3 + b];
      knot_rows(in, st, so3, se3, 3, cot, L.J + o);
      if (pose)
        for (int a = 0; a < 3; ++a)
          for (int j = 0; j < k; ++j) L.J[a][j * 6 + a] = st.pw[0][j];
      if (time_free) {
        double Rw[3];
        apply3(st.R, st.w, Rw);
        apply3(Ji, Rw, rate + o);
        if (pose)
          for (int a = 0; a < 3; ++a) rate[a] = st.lin[1][a];
      }
      break;
    }
    case kPosition: {
      const double* pm = meas + i * 3;
      for (int a = 0; a < 3; ++a) L.r[a] = st.p[a] - pm[a];
      if (!jacobians) return;
      if (split) {
        for (int a = 0; a < 3; ++a)
          for (int j = 0; j < k; ++j) L.J[a][j * 6 + a] = st.pw[0][j];
        if (time_free)
          for (int a = 0; a < 3; ++a) rate[a] = st.lin[1][a];
      } else {
        // A left step Exp(ε) moves p by ε_v + ε_ω × p: ∂p/∂ε = [I, −p^].
        double Hp[9];
        hat(st.p, Hp);
        cot.has[0] = true;
        for (int a = 0; a < 3; ++a) {
          cot.c[a][0][a] = 1.0;
          for (int b = 0; b < 3; ++b) cot.c[a][0][3 + b] = -Hp[a * 3 + b];
        }
        knot_rows(in, st, so3, se3, 3, cot, L.J);
        if (time_free) apply3(st.R, st.lin[1], rate);
      }
      break;
    }
    case kGyroscope: {
      const Sensor S = sensor_of(in);
      const double* gm = meas + i * 3;
      double sw[3];
      apply3(S.A, st.w, sw);
      for (int a = 0; a < 3; ++a) L.r[a] = sw[a] - gm[a] + (in.slot[kBias] != -2 ? in.params[a] : 0.0);
      if (!jacobians) return;
      cot.has[1] = true;  // ∂r/∂δ = A ∂ω/∂δ
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) cot.c[a][1][(split ? 0 : 3) + b] = S.A[a * 3 + b];
      knot_rows(in, st, so3, se3, 3, cot, L.J);
      sensor_jacobians(in, S, st.w, L);
      if (time_free) apply3(S.A, st.wd, rate);
      break;
    }
    case kAccelerometer: {
      const Sensor S = sensor_of(in);
      const double* g = in.params + 3;
      const bool lever = in.slot[kLever] != -2;
      const double* l = in.params + 6;
      double Rt[9], alin[3], bg[3], f[3];
      transpose3(st.R, Rt);
      if (split) {
        apply3(Rt, st.lin[2], alin);  // Rᵀ p̈
      } else {
        cross3(st.w, st.lin[1], alin);  // ω × v + v̇
        for (int a = 0; a < 3; ++a) alin[a] += st.lin[2][a];
      }
      apply3(Rt, g, bg);
      for (int a = 0; a < 3; ++a) f[a] = alin[a] + bg[a];
      double wl[3] = {0, 0, 0}, wwl[3] = {0, 0, 0}, wdl[3] = {0, 0, 0};
      if (lever) {
        cross3(st.w, l, wl);
        cross3(st.w, wl, wwl);
        cross3(st.wd, l, wdl);
        for (int a = 0; a < 3; ++a) f[a] += wdl[a] + wwl[a];
      }
      double sf[3];
      apply3(S.A, f, sf);
      const double* am = meas + i * 3;
      for (int a = 0; a < 3; ++a) L.r[a] = sf[a] - am[a] + (in.slot[kBias] != -2 ? in.params[a] : 0.0);
      if (!jacobians) return;
      // ∂f/∂δ = ∂a_lin/∂δ + Rᵀ g^ J_R − r^ ∂ω̇/∂δ + (ω rᵀ + (ω·r) I − 2 r ωᵀ) ∂ω/∂δ, times A; as
      // cotangents on the rotation's left error (value), the velocity and the acceleration:
      //   SO(3)×R³: value A Rᵀ (g^ + p̈^), velocity A (…) of the lever terms, acceleration −A r^,
      //             and the translation columns A Rᵀ b_j^(2) directly;
      //   SE(3): value [0 | A Rᵀ g^], velocity [A ω^ | A (dw − v^)], acceleration [A | −A r^].
      double Hg[9], M[9], CR[9], Cw[9] = {}, Cwd[9] = {};
      hat(g, Hg);
      matmul3(Rt, Hg, M);
      if (split) {
        double Hp[9], M2[9];
        hat(st.lin[2], Hp);
        matmul3(Rt, Hp, M2);
        for (int a = 0; a < 9; ++a) M[a] += M2[a];
      }
      matmul3(S.A, M, CR);
      if (lever) {
        double Hl[9], dw[9];
        hat(l, Hl);
        const double wl_dot = dot3(st.w, l);
        for (int a = 0; a < 3; ++a)
          for (int b = 0; b < 3; ++b) dw[a * 3 + b] = st.w[a] * l[b] + (a == b ? wl_dot : 0.0) - 2.0 * l[a] * st.w[b];
        matmul3(S.A, dw, Cw);
        matmul3(S.A, Hl, Cwd);
        for (int a = 0; a < 9; ++a) Cwd[a] = -Cwd[a];
      }
      cot.has[0] = true;
      cot.has[1] = lever || !split;
      cot.has[2] = lever || !split;
      const int rot = split ? 0 : 3;  // where the rotation part of the Lie tangent starts
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) {
          cot.c[a][0][rot + b] = CR[a * 3 + b];
          cot.c[a][1][rot + b] = Cw[a * 3 + b];
          cot.c[a][2][rot + b] = Cwd[a * 3 + b];
        }
      if (!split) {
        double Hw[9], Hv[9], Aw[9], Av[9];
        hat(st.w, Hw);
        hat(st.lin[1], Hv);
        matmul3(S.A, Hw, Aw);
        matmul3(S.A, Hv, Av);
        for (int a = 0; a < 3; ++a)
          for (int b = 0; b < 3; ++b) {
            cot.c[a][1][b] = Aw[a * 3 + b];
            cot.c[a][1][3 + b] -= Av[a * 3 + b];
            cot.c[a][2][b] = S.A[a * 3 + b];
          }
      }
      knot_rows(in, st, so3, se3, 3, cot, L.J);
      if (split) {
        double ARt[9];
        matmul3(S.A, Rt, ARt);
        for (int j = 0; j < k; ++j)
          for (int a = 0; a < 3; ++a)
            for (int c = 0; c < 3; ++c) L.J[a][j * 6 + c] += ARt[a * 3 + c] * st.pw[2][j];
      }
      sensor_jacobians(in, S, f, L);
      if (in.slot[kGravity] >= 0) {  // A Rᵀ
        matmul3(S.A, Rt, M);
        for (int a = 0; a < 3; ++a)
          for (int b = 0; b < 3; ++b) L.P[kGravity][a][b] = M[a * 3 + b];
      }
      if (in.slot[kLever] >= 0) {  // A (ω̇^ + ω^ ω^)
        double Hw[9], Hwd[9], H2[9];
        hat(st.w, Hw);
        hat(st.wd, Hwd);
        matmul3(Hw, Hw, H2);
        for (int a = 0; a < 9; ++a) H2[a] += Hwd[a];
        matmul3(S.A, H2, M);
        for (int a = 0; a < 3; ++a)
          for (int b = 0; b < 3; ++b) L.P[kLever][a][b] = M[a * 3 + b];
      }
      if (time_free) {
        // d a_lin/dt − ω × (Rᵀ g) + ω̈ × r + ω̇ × (ω × r) + ω × (ω̇ × r)
        double da[3], t1[3], t2[3];
        if (split) {  // −ω × (Rᵀ p̈) + Rᵀ p⃛
          double Rj[3];
          cross3(st.w, alin, t1);
          apply3(Rt, st.lin[3], Rj);
          for (int a = 0; a < 3; ++a) da[a] = Rj[a] - t1[a];
        } else {  // ω̇ × v + ω × v̇ + v̈
          cross3(st.wd, st.lin[1], t1);
          cross3(st.w, st.lin[2], t2);
          for (int a = 0; a < 3; ++a) da[a] = t1[a] + t2[a] + st.lin[3][a];
        }
        cross3(st.w, bg, t1);
        for (int a = 0; a < 3; ++a) da[a] -= t1[a];
        if (lever) {
          double a1[3], a2[3], a3[3];
          cross3(st.wdd, l, a1);
          cross3(st.wd, wl, a2);
          cross3(st.w, wdl, a3);
          for (int a = 0; a < 3; ++a) da[a] += a1[a] + a2[a] + a3[a];
        }
        apply3(S.A, da, rate);
      }
      break;
    }
    default: break;
  }
  if (time_free)
    for (int a = 0; a < m; ++a) L.P[kTime][a][0] = rate[a];
}

double robust_rho(int64_t loss, double c, double s) {
  switch (loss) {
    case 1: return s <= c * c ? s : 2 * c * std::sqrt(s) - c * c;
    case 2: return c * c * std::log1p(s / (c * c));
    default: return s;
  }
}

double robust_weight(int64_t loss, double c, double s) {
  switch (loss) {
    case 1: return std::min(1.0, c / std::sqrt(std::max(s, c * c)));
    case 2: return 1.0 / (1.0 + s / (c * c));
    default: return 1.0;
  }
}

// The local columns a residual can touch (the others are structurally zero): an SO(3)×R³ gyroscope
// or orientation only the rotation tangents, a position only the translation ones.
std::vector<int64_t> active_columns(const Inputs& in) {
  std::vector<int64_t> cols;
  for (int64_t j = 0; j < in.k; ++j)
    for (int64_t c = 0; c < 6; ++c) {
      bool used = true;
      if (in.kind == kSO3xR3) {
        if (in.residual == kGyroscope || in.residual == kOrientation) used = c >= 3;
        if (in.residual == kPosition) used = c < 3;
      }
      if (used) cols.push_back(j * 6 + c);
    }
  return cols;
}

// The checks of every argument that describes the spline, the measurements and the parameters,
// and the Inputs they make; E: the extra columns the outputs have (0: none, only a cost).
Inputs make_inputs(int64_t kind, int64_t residual, const Tensor& knots, const Tensor& differences, const Tensor& pullback,
                   const Tensor& points, const Tensor& coefficients, const Tensor& point_coefficients, const Tensor& start,
                   const Tensor& u, const Tensor& measured, const Tensor& W, const Tensor& params, const Tensor& slots,
                   const Tensor& maps, int64_t loss, double loss_scale, int64_t E, bool jacobians) {
  TORCH_CHECK(kind == kSO3xR3 || kind == kRigidSE3, kOp, "kind must be 0 (so3xr3) or 1 (se3), got ", kind);
  TORCH_CHECK(residual >= kOrientation && residual <= kAccelerometer, kOp, "residual must be 0 … 4, got ", residual);
  TORCH_CHECK(loss >= 0 && loss <= 2, kOp, "loss must be 0 (none), 1 (Huber) or 2 (Cauchy), got ", loss);
  TORCH_CHECK(loss == 0 || (std::isfinite(loss_scale) && loss_scale > 0), kOp, "loss_scale must be positive, got ", loss_scale);
  const auto f64 = at::kDouble;
  const bool se3 = kind == kRigidSE3;
  const int64_t Dg = se3 ? 6 : 3, n_mat = se3 ? 4 : 3;
  check_tensor(knots, f64, 3, "knots");
  const int64_t N = knots.size(0);
  TORCH_CHECK(knots.size(1) == n_mat && knots.size(2) == n_mat, kOp, "knots must be (N, ", n_mat, ", ", n_mat, "), got ", knots.sizes());
  check_tensor(differences, f64, 2, "differences");
  check_tensor(pullback, f64, 3, "pullback");
  TORCH_CHECK(N >= 2 && differences.size(0) == N - 1 && differences.size(1) == Dg, kOp, "differences must be (N − 1, ", Dg,
              ") with N = ", N, " ≥ 2, got ", differences.sizes());
  TORCH_CHECK(pullback.size(0) == N - 1 && pullback.size(1) == Dg && pullback.size(2) == Dg, kOp, "pullback must be (N − 1, ", Dg, ", ",
              Dg, "), got ", pullback.sizes());
  check_tensor(coefficients, f64, 3, "coefficients");
  const int64_t k = coefficients.size(2);
  TORCH_CHECK(k >= 2 && k <= kMaxOrder && coefficients.size(1) == k && N >= k, kOp, "coefficients must be (rows, k, k) with 2 ≤ k ≤ ",
              kMaxOrder, " and k ≤ N = ", N, ", got ", coefficients.sizes());
  if (!se3) {
    check_tensor(points, f64, 2, "points");
    TORCH_CHECK(points.size(0) == N && points.size(1) == 3, kOp, "points must be (N, 3) = (", N, ", 3), got ", points.sizes());
    check_tensor(point_coefficients, f64, 3, "point_coefficients");
    TORCH_CHECK(point_coefficients.size(1) == k && point_coefficients.size(2) == k, kOp, "point_coefficients must be (rows, ", k, ", ",
                k, "), got ", point_coefficients.sizes());
  }
  check_tensor(start, at::kLong, 1, "start");
  check_tensor(u, f64, 1, "u");
  const int64_t M = start.size(0);
  TORCH_CHECK(u.size(0) == M, kOp, "u must be (M,) = (", M, ",), got ", u.sizes());
  const int64_t m = (residual == kPose) ? 6 : 3;
  check_tensor(measured, f64, -1, "measured");
  {
    std::vector<int64_t> want;
    if (residual == kOrientation) want = {M, 3, 3};
    else if (residual == kPose) want = {M, 4, 4};
    else want = {M, 3};
    TORCH_CHECK(measured.sizes().vec() == want, kOp, "measured must be ", c10::IntArrayRef(want), ", got ", measured.sizes());
  }
  check_tensor(W, f64, 3, "W");
  TORCH_CHECK((W.size(0) == 1 || W.size(0) == M) && W.size(1) == m && W.size(2) == m, kOp, "W must be (1 or M, ", m, ", ", m, "), got ",
              W.sizes());
  check_tensor(params, f64, 1, "params");
  TORCH_CHECK(params.size(0) == 24, kOp, "params must be (24,), got ", params.sizes());
  check_tensor(slots, at::kLong, 2, "slots");
  TORCH_CHECK(slots.size(0) == kRoles && slots.size(1) == 2, kOp, "slots must be (6, 2), got ", slots.sizes());
  check_tensor(maps, f64, 3, "maps");
  TORCH_CHECK(maps.size(0) == kRoles && maps.size(1) == 6 && maps.size(2) == 6, kOp, "maps must be (6, 6, 6), got ", maps.sizes());
  const int64_t D = 6, kD = checked_mul(k, D, "k·D");
  const int64_t n = checked_mul(N, D, "N·D");
  Inputs in{};
  in.kind = kind, in.residual = residual, in.k = k, in.N = N, in.M = M, in.m = m, in.D = D;
  const int64_t* sl = slots.data_ptr<int64_t>();
  const int R = derivatives_of(residual);
  for (int r = 0; r < kRoles; ++r) {
    in.slot[r] = sl[2 * r], in.tdim[r] = sl[2 * r + 1];
    TORCH_CHECK(in.slot[r] >= -2, kOp, "slots[", r, "] column must be ≥ −2, got ", in.slot[r]);
    if (in.slot[r] >= 0 && jacobians)
      TORCH_CHECK(in.tdim[r] >= 1 && in.tdim[r] <= 6 && in.slot[r] <= E - in.tdim[r], kOp, "slots[", r, "] = (", in.slot[r], ", ",
                  in.tdim[r], ") must lie inside the E = ", E, " extra columns");
  }
  const bool time_free = in.slot[kTime] >= 0 && jacobians;
  const int top = R + (time_free ? 1 : 0);
  TORCH_CHECK(coefficients.size(0) >= top + 1, kOp, "coefficients must have ", top + 1, " rows, got ", coefficients.size(0));
  if (!se3)
    TORCH_CHECK(point_coefficients.size(0) >= top + 1, kOp, "point_coefficients must have ", top + 1, " rows, got ",
                point_coefficients.size(0));
  const int64_t* s = start.data_ptr<int64_t>();
  for (int64_t i = 0; i < M; ++i)
    TORCH_CHECK(s[i] >= 0 && s[i] <= N - k, kOp, "measurement ", i, " starts at knot ", s[i], ", outside 0 … ", N - k);
  in.X = knots.data_ptr<double>(), in.d = differences.data_ptr<double>(), in.K = pullback.data_ptr<double>();
  in.P = se3 ? nullptr : points.data_ptr<double>();
  in.coef = coefficients.data_ptr<double>(), in.pcoef = se3 ? nullptr : point_coefficients.data_ptr<double>();
  in.u = u.data_ptr<double>(), in.measured = measured.data_ptr<double>(), in.W = W.data_ptr<double>();
  in.params = params.data_ptr<double>(), in.maps = maps.data_ptr<double>(), in.s = s;
  in.shared_W = W.size(0) == 1, in.loss = loss, in.loss_scale = loss_scale;
  if (!jacobians) in.slot[kTime] = std::min<int64_t>(in.slot[kTime], -1);
  in.R = R, in.top = top, in.n = n, in.kD = kD, in.E = E;
  return in;

}

// The extra columns a block touches (every free role's tangent columns) and, per column, its role
// and its index in the role's tangent.
struct ExtraColumns {
  std::vector<int64_t> columns;
  std::vector<int> role, index;
};

ExtraColumns extra_columns(const Inputs& in) {
  ExtraColumns out;
  for (int r = 0; r < kRoles; ++r) {
    if (in.slot[r] < 0) continue;
    const bool sensor = in.residual == kGyroscope || in.residual == kAccelerometer;
    const bool used = r == kTime || ((r == kBias || r == kRotation || r == kIntrinsics) ? sensor : in.residual == kAccelerometer);
    if (!used) continue;
    for (int64_t t = 0; t < in.tdim[r]; ++t)
      out.columns.push_back(in.slot[r] + t), out.role.push_back(r), out.index.push_back(static_cast<int>(t));
  }
  return out;
}

// Je (m × |columns|) of one residual: each role's Jacobian in its differential coordinates times
// the role's map to its tangent step.
void extra_jacobian(const Inputs& in, const ExtraColumns& x, const Linear& L, double* Je) {
  const int64_t ne = static_cast<int64_t>(x.columns.size());
  for (int64_t e = 0; e < ne; ++e) {
    const int role = x.role[e], t = x.index[e];
    const double* map = in.maps + role * 36;  // (ambient 6 × tangent 6)
    for (int64_t c = 0; c < in.m; ++c) {
      double v = 0;
      for (int a = 0; a < kAmbient[role]; ++a) v += L.P[role][c][a] * map[a * 6 + t];
      Je[c * ne + e] = v;
    }
  }
}

// The weighted squared norm s = rᵀ W r of residual i.
double squared_norm(const Inputs& in, int64_t i, const double* r) {
  const int64_t m = in.m;
  const double* Wi = in.W + (in.shared_W ? 0 : i * m * m);
  double v = 0;
  for (int64_t a = 0; a < m; ++a)
    for (int64_t b = 0; b < m; ++b) v += r[a] * Wi[a * m + b] * r[b];
  return v;
}

// Per-thread scratch of the per-measurement code.
struct Scratch {
  LieState<SE3<double>, double> se3;
  LieState<SO3<double>, double> so3;
  RigidState st;
  Linear lin;
};

double rigid_residual_add(Tensor band, Tensor B, Tensor C, Tensor g_knots, Tensor g_extra, int64_t kind, int64_t residual,
                          const Tensor& knots, const Tensor& differences, const Tensor& pullback, const Tensor& points,
                          const Tensor& coefficients, const Tensor& point_coefficients, const Tensor& start, const Tensor& u,
                          const Tensor& measured, const Tensor& W, const Tensor& params, const Tensor& slots, const Tensor& maps,
                          int64_t loss, double loss_scale, bool linearize, Tensor residuals) {
  const auto f64 = at::kDouble;
  int64_t E = 0;
  if (linearize) {
    check_tensor(C, f64, 2, "C");
    TORCH_CHECK(C.size(0) == C.size(1), kOp, "C must be (E, E), got ", C.sizes());
    E = C.size(0);
  }
  const Inputs in = make_inputs(kind, residual, knots, differences, pullback, points, coefficients, point_coefficients, start, u,
                                measured, W, params, slots, maps, loss, loss_scale, E, linearize);
  const int64_t M = in.M, m = in.m, k = in.k, D = in.D, n = in.n, kD = in.kD;
  if (linearize) {
    check_tensor(band, f64, -1, "band");
    check_tensor(B, f64, -1, "B");
    check_tensor(g_knots, f64, -1, "g_knots");
    check_tensor(g_extra, f64, -1, "g_extra");
    TORCH_CHECK(band.dim() == 2 && band.size(0) == kD && band.size(1) == n, kOp, "band must be (k·D, N·D) = (", kD, ", ", n, "), got ",
                band.sizes());
    TORCH_CHECK(B.dim() == 2 && B.size(0) == n && B.size(1) == E && g_knots.dim() == 1 && g_knots.size(0) == n && g_extra.dim() == 1 &&
                    g_extra.size(0) == E,
                kOp, "B (N·D, E), g_knots (N·D,), g_extra (E,) must match N·D = ", n, " and E = ", E, ", got B ", B.sizes(), ", g_knots ",
                g_knots.sizes(), ", g_extra ", g_extra.sizes());
  }
  double* r_out = nullptr;
  if (residuals.numel()) {
    check_tensor(residuals, f64, 2, "residuals");
    TORCH_CHECK(residuals.size(0) == M && residuals.size(1) == m, kOp, "residuals must be (M, m) = (", M, ", ", m, "), got ",
                residuals.sizes());
    r_out = residuals.data_ptr<double>();
  }
  const int64_t participants = participants_for(M / kResidualsPerParticipant + 1);
  std::vector<double> costs(participants, 0.0);
  std::vector<Scratch> scratch(participants);
  if (!linearize) {
    run_blocks_static(participants, [&](int64_t, int64_t p) {
      Scratch& w = scratch[p];
      for (int64_t i = p * M / participants, hi = (p + 1) * M / participants; i < hi; ++i) {
        evaluate(in, i, in.R, &w.se3, &w.so3, w.st);
        linearize_one(in, i, w.st, w.so3, w.se3, false, w.lin);
        costs[p] += 0.5 * robust_rho(in.loss, in.loss_scale, squared_norm(in, i, w.lin.r));
        if (r_out) std::copy(w.lin.r, w.lin.r + m, r_out + i * m);
      }
    });
  } else {
    const ExtraColumns extras = extra_columns(in);
    const std::vector<int64_t> cols = active_columns(in);
    const NormalOutputs out{band.data_ptr<double>(), B.data_ptr<double>(), C.data_ptr<double>(), g_knots.data_ptr<double>(),
                            g_extra.data_ptr<double>(), n, E};
    const int64_t nc = static_cast<int64_t>(cols.size());
    accumulate_normal_any(out, in.s, M, k, D, m, cols, extras.columns, participants,
                          [&](int64_t p, int64_t i, double* Lr, double* Je, double* r, double* Wi) {
                            Scratch& w = scratch[p];
                            evaluate(in, i, in.top, &w.se3, &w.so3, w.st);
                            linearize_one(in, i, w.st, w.so3, w.se3, true, w.lin);
                            const Linear& L = w.lin;
                            std::copy(L.r, L.r + m, r);
                            if (r_out) std::copy(L.r, L.r + m, r_out + i * m);
                            const double sq = squared_norm(in, i, L.r);
                            costs[p] += 0.5 * robust_rho(in.loss, in.loss_scale, sq);
                            const double weight = robust_weight(in.loss, in.loss_scale, sq);
                            const double* Wsrc = in.W + (in.shared_W ? 0 : i * m * m);
                            for (int64_t a = 0; a < m * m; ++a) Wi[a] = weight * Wsrc[a];
                            for (int64_t c = 0; c < m; ++c)
                              for (int64_t a = 0; a < nc; ++a) Lr[c * nc + a] = L.J[c][cols[a]];
                            extra_jacobian(in, extras, L, Je);
                          });
  }
  double cost = 0;
  for (double c : costs) cost += c;
  return cost;
}

// The two passes of the misfit-aware covariance (torchspline/estimation/solver.py,
// misfit_uncertainty) over one block, with the same per-measurement linearization:
//
// - K empty: out (N·D + E, P) += Jᵀ u_i, the probes' gradient, for u_i = √ω_i noise_i (noise
//   (M, m, P): W^½ z of the information W, ω_i the robust weight: u_i = (ω_i W)^½ z);
// - else: out (S, E, 1 + P) += J̃_iᵀ [ω_i W r_i, u_i − ω_i W J_i h] in the row segment[i], with
//   J̃_i = J_θ,i − J_knot,i K (the reduced Jacobian, K = A⁻¹ B (N·D, E)) and h = steps (N·D + E, P)
//   (P may be 0: noise and steps empty).
//
// Threads: each sums into its own slice of `out` (the rows its share touches), added in thread order.
void rigid_residual_misfit(Tensor out, int64_t kind, int64_t residual, const Tensor& knots, const Tensor& differences,
                           const Tensor& pullback, const Tensor& points, const Tensor& coefficients, const Tensor& point_coefficients,
                           const Tensor& start, const Tensor& u, const Tensor& measured, const Tensor& W, const Tensor& params,
                           const Tensor& slots, const Tensor& maps, int64_t loss, double loss_scale, int64_t E, const Tensor& noise,
                           const Tensor& K, const Tensor& steps, const Tensor& segment) {
  const auto f64 = at::kDouble;
  TORCH_CHECK(E >= 0, kOp, "E must be ≥ 0, got ", E);
  const Inputs in = make_inputs(kind, residual, knots, differences, pullback, points, coefficients, point_coefficients, start, u,
                                measured, W, params, slots, maps, loss, loss_scale, E, true);
  const int64_t M = in.M, m = in.m, D = in.D, n = in.n, kD = in.kD;
  const bool scores = K.numel() > 0 || (E == 0 && segment.numel() > 0);
  int64_t P = 0;
  if (noise.numel()) {
    check_tensor(noise, f64, 3, "noise");
    TORCH_CHECK(noise.size(0) == M && noise.size(1) == m, kOp, "noise must be (M, m, P) = (", M, ", ", m, ", P), got ", noise.sizes());
    P = noise.size(2);
  }
  check_tensor(out, f64, -1, "out");
  int64_t S = 0;
  if (scores) {
    check_tensor(K, f64, 2, "K");
    TORCH_CHECK(K.size(0) == n && K.size(1) == E, kOp, "K must be (N·D, E) = (", n, ", ", E, "), got ", K.sizes());
    if (P) {
      check_tensor(steps, f64, 2, "steps");
      TORCH_CHECK(steps.size(0) == n + E && steps.size(1) == P, kOp, "steps must be (N·D + E, P) = (", n + E, ", ", P, "), got ",
                  steps.sizes());
    }
    check_tensor(segment, at::kLong, 1, "segment");
    TORCH_CHECK(segment.size(0) == M, kOp, "segment must be (M,) = (", M, ",), got ", segment.sizes());
    TORCH_CHECK(out.dim() == 3 && out.size(1) == E && out.size(2) == 1 + P, kOp, "out must be (S, E, 1 + P) = (S, ", E, ", ", 1 + P,
                "), got ", out.sizes());
    S = out.size(0);
    const int64_t* seg = segment.data_ptr<int64_t>();
    for (int64_t i = 0; i < M; ++i)
      TORCH_CHECK(seg[i] >= 0 && seg[i] < S, kOp, "segment[", i, "] = ", seg[i], " is outside 0 … ", S - 1);
  } else {
    TORCH_CHECK(P > 0, kOp, "the probes' gradient needs noise (M, m, P) with P ≥ 1");
    TORCH_CHECK(out.dim() == 2 && out.size(0) == n + E && out.size(1) == P, kOp, "out must be (N·D + E, P) = (", n + E, ", ", P, "), got ",
                out.sizes());
  }
  const ExtraColumns extras = extra_columns(in);
  const int64_t ne = static_cast<int64_t>(extras.columns.size());
  const int64_t participants = participants_for(M / kResidualsPerParticipant + 1);
  // Each participant sums into its own slice of `out`: the knot rows (gradient) or the segment
  // rows (scores) its share of the measurements touches, from `base` (and the E extra rows of the
  // gradient after them) — never a copy of the whole output per call.
  std::vector<int64_t> base(participants, 0), length(participants, 0);
  const int64_t* seg_p = scores ? segment.data_ptr<int64_t>() : nullptr;
  for (int64_t p = 0; p < participants; ++p) {
    const int64_t lo = p * M / participants, hi = (p + 1) * M / participants;
    if (lo >= hi) continue;
    const int64_t* key = scores ? seg_p : in.s;
    const auto [mn, mx] = std::minmax_element(key + lo, key + hi);
    if (scores) {
      base[p] = *mn * E * (1 + P), length[p] = (*mx - *mn + 1) * E * (1 + P);
    } else {
      base[p] = *mn * D * P, length[p] = (*mx + in.k - *mn) * D * P;
    }
  }
  std::vector<std::vector<double>> sums(participants);
  for (int64_t p = 0; p < participants; ++p) sums[p].assign(length[p] + (scores ? 0 : E * P), 0.0);
  std::vector<Scratch> scratch(participants);
  const double* noise_p = P ? noise.data_ptr<double>() : nullptr;
  const double* Kp = scores ? K.data_ptr<double>() : nullptr;
  const double* hp = (scores && P) ? steps.data_ptr<double>() : nullptr;
  const int64_t* seg = scores ? segment.data_ptr<int64_t>() : nullptr;
  run_blocks_static(participants, [&](int64_t, int64_t p) {
    Scratch& w = scratch[p];
    double* acc = sums[p].data() - base[p];  // acc[j] is out[j] for j in the slice
    double* acc_extra = sums[p].data() + length[p];  // the gradient's E extra rows
    std::vector<double> Je(m * std::max<int64_t>(ne, 1)), reduced(m * std::max<int64_t>(E, 1)), u_i(m * std::max<int64_t>(P, 1));
    std::vector<double> weighted(m * (1 + P));
    for (int64_t i = p * M / participants, hi = (p + 1) * M / participants; i < hi; ++i) {
      evaluate(in, i, in.top, &w.se3, &w.so3, w.st);
      linearize_one(in, i, w.st, w.so3, w.se3, true, w.lin);
      const Linear& L = w.lin;
      extra_jacobian(in, extras, L, Je.data());
      const double sq = squared_norm(in, i, L.r);
      const double weight = robust_weight(in.loss, in.loss_scale, sq), root = std::sqrt(weight);
      const double* Wi = in.W + (in.shared_W ? 0 : i * m * m);
      const int64_t s0 = in.s[i] * D;  // the window's first knot column
      for (int64_t c = 0; c < m; ++c)
        for (int64_t q = 0; q < P; ++q) u_i[c * P + q] = root * noise_p[(i * m + c) * P + q];
      if (!scores) {  // g += Jᵀ u
        for (int64_t col = 0; col < kD; ++col) {
          double* g = acc + (s0 + col) * P;
          for (int64_t c = 0; c < m; ++c) {
            const double j = L.J[c][col];
            if (j == 0.0) continue;
            for (int64_t q = 0; q < P; ++q) g[q] += j * u_i[c * P + q];
          }
        }
        for (int64_t e = 0; e < ne; ++e) {
          double* g = acc_extra + extras.columns[e] * P;
          for (int64_t c = 0; c < m; ++c)
            for (int64_t q = 0; q < P; ++q) g[q] += Je[c * ne + e] * u_i[c * P + q];
        }
        continue;
      }
      // J̃ = J_θ − J_knot K over all E columns.
      for (int64_t c = 0; c < m; ++c) {
        double* row = &reduced[c * E];
        for (int64_t e = 0; e < E; ++e) row[e] = 0.0;
        for (int64_t e = 0; e < ne; ++e) row[extras.columns[e]] += Je[c * ne + e];
        for (int64_t col = 0; col < kD; ++col) {
          const double j = L.J[c][col];
          if (j == 0.0) continue;
          const double* Krow = Kp + (s0 + col) * E;
          for (int64_t e = 0; e < E; ++e) row[e] -= j * Krow[e];
        }
      }
      // weighted[:, 0] = ω W r, weighted[:, 1 + q] = u_q − ω W (J h_q).
      std::vector<double>& v = weighted;
      std::fill(v.begin(), v.end(), 0.0);
      double Jh[6 * 64];
      const bool small = P <= 64;
      TORCH_CHECK(small, kOp, "at most 64 probes, got ", P);
      for (int64_t c = 0; c < m; ++c) {
        for (int64_t q = 0; q < P; ++q) Jh[c * P + q] = 0.0;
        for (int64_t col = 0; col < kD; ++col) {
          const double j = L.J[c][col];
          if (j == 0.0) continue;
          const double* h = hp + (s0 + col) * P;
          for (int64_t q = 0; q < P; ++q) Jh[c * P + q] += j * h[q];
        }
        for (int64_t e = 0; e < ne; ++e) {
          const double* h = hp + (n + extras.columns[e]) * P;
          for (int64_t q = 0; q < P; ++q) Jh[c * P + q] += Je[c * ne + e] * h[q];
        }
      }
      for (int64_t c = 0; c < m; ++c) {
        double wr = 0;
        for (int64_t b = 0; b < m; ++b) wr += Wi[c * m + b] * L.r[b];
        v[c * (1 + P)] = weight * wr;
        for (int64_t q = 0; q < P; ++q) {
          double wjh = 0;
          for (int64_t b = 0; b < m; ++b) wjh += Wi[c * m + b] * Jh[b * P + q];
          v[c * (1 + P) + 1 + q] = u_i[c * P + q] - weight * wjh;
        }
      }
      double* out_row = acc + seg[i] * E * (1 + P);
      for (int64_t c = 0; c < m; ++c)
        for (int64_t e = 0; e < E; ++e) {
          const double x = reduced[c * E + e];
          if (x == 0.0) continue;
          double* o = out_row + e * (1 + P);
          const double* vc = &v[c * (1 + P)];
          for (int64_t q = 0; q <= P; ++q) o[q] += x * vc[q];
        }
    }
  });
  double* o = out.data_ptr<double>();
  for (int64_t p = 0; p < participants; ++p) {
    const double* part = sums[p].data();
    for (int64_t e = 0; e < length[p]; ++e) o[base[p] + e] += part[e];
    if (!scores)
      for (int64_t e = 0; e < E * P; ++e) o[n * P + e] += part[length[p] + e];
  }
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(torchspline, m) {
  m.def(
      "rigid_residual_add(Tensor(a!) band, Tensor(b!) B, Tensor(c!) C, Tensor(d!) g_knots, Tensor(e!) g_extra, int kind, "
      "int residual, Tensor knots, Tensor differences, Tensor pullback, Tensor points, Tensor coefficients, "
      "Tensor point_coefficients, Tensor start, Tensor u, Tensor measured, Tensor W, Tensor params, Tensor slots, Tensor maps, "
      "int loss, float loss_scale, bool linearize, Tensor(f!) residuals) -> float");
  m.def(
      "rigid_residual_misfit(Tensor(a!) out, int kind, int residual, Tensor knots, Tensor differences, Tensor pullback, "
      "Tensor points, Tensor coefficients, Tensor point_coefficients, Tensor start, Tensor u, Tensor measured, Tensor W, "
      "Tensor params, Tensor slots, Tensor maps, int loss, float loss_scale, int E, Tensor noise, Tensor K, Tensor steps, "
      "Tensor segment) -> ()");
}

TORCH_LIBRARY_IMPL(torchspline, CPU, m) {
  m.impl("rigid_residual_add", &rigid_residual_add);
  m.impl("rigid_residual_misfit", &rigid_residual_misfit);
}

}  // namespace native
}  // namespace torchspline
