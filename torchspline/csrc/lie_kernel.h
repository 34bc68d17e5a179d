// The per-query recursions of a cumulative spline on a matrix Lie group, and their reverse.
//
// A line-by-line port of recursive_forward / recursive_backward in torchspline/splines/_lie_group.py
// (whose module docstring derives them: Sommer et al., CVPR 2020, Theorems 5.2-5.6, plus the jerk
// recursion), with everything on the stack: no heap allocation per query. The scalar type T is a
// float / double (one query) or Lanes<float|double, 8> (lanes.h: 8 queries side by side, which is
// how the forward and backward operators run them; the Jacobian blocks run one query at a time).
// Absent cotangents are zeros here, which gives the same values as the torch code's None branches.
#pragma once

#include <cmath>
#include <cstdint>
#include <utility>

#include "groups.h"

namespace torchspline {
namespace native {

constexpr int kMaxOrder = 16;  // orders 2..16 run natively; higher orders use the torch kernels
constexpr int kMaxRows = 5;    // weights lambda^(r) for r = 0..4 (jerk, plus one for d/du)

template <typename T>
struct Weights {
  // lam[r][j] = d^r lambda_{j+1} / du^r at u, j = 0..k-2 (cumulative), or w[r][j], j = 0..k-1 (R^d).
  T lam[kMaxRows][kMaxOrder];
};

// lam[r][j - first] = sum_i coefficients[r, j, i] u^i for j = first..k-1, r < rows (T: a scalar, or
// Lanes of the coefficients' scalar type S, each lane with its own u).
template <typename T, typename S>
inline void blend_weights(const S* coefficients, int k, int rows, int first, T u, Weights<T>& w) {
  T powers[kMaxOrder];
  powers[0] = T(1);
  for (int i = 1; i < k; ++i) powers[i] = powers[i - 1] * u;
  for (int r = 0; r < rows; ++r)
    for (int j = first; j < k; ++j) {
      const S* c = coefficients + (static_cast<int64_t>(r) * k + j) * k;
      T s = T(0);
      for (int i = 0; i < k; ++i) s += T(c[i]) * powers[i];
      w.lam[r][j - first] = s;
    }
}

template <class G, typename T>
struct LieState {
  static constexpr int D = G::D, C = G::C;
  T A[kMaxOrder][C];
  typename G::Coefficients coefficients[kMaxOrder];  // of each A_j = Exp(lambda_j d_j), for J_r in the reverse walk
  T value[C];
  T omega[kMaxOrder][D], omega_dot[kMaxOrder][D], abar[kMaxOrder][D], bbar[kMaxOrder][D];
  T out[4][D];  // omega, omega_dot, omega_ddot of the last step (u-derivatives)
};

template <int D, typename T>
inline void axpy(T* acc, T a, const T* x) {
  for (int i = 0; i < D; ++i) acc[i] += a * x[i];
}

template <int D, typename T>
inline T dot(const T* a, const T* b) {
  T s = T(0);
  for (int i = 0; i < D; ++i) s += a[i] * b[i];
  return s;
}

// value = X0 A_1 ... A_{k-1} and omega, omega_dot, omega_ddot up to R (Theorems 5.2/5.3 and jerk);
// with Keep, also the per-step intermediates of the reverse walk (a plain forward skips those stores).
template <class G, typename T, bool Keep = true>
inline void lie_forward_query(int k, int R, const T* X0, const T* d, const Weights<T>& w, LieState<G, T>& st) {
  constexpr int D = G::D, C = G::C;
  const int steps = k - 1;
  T value[C], tmp[C];
  for (int i = 0; i < C; ++i) value[i] = X0[i];
  for (int j = 0; j < steps; ++j) {
    T phi[D];
    for (int i = 0; i < D; ++i) phi[i] = w.lam[0][j] * d[j * D + i];
    G::exp(phi, st.A[j], st.coefficients[j]);
    G::compose(value, st.A[j], tmp);
    for (int i = 0; i < C; ++i) value[i] = tmp[i];
  }
  for (int i = 0; i < C; ++i) st.value[i] = value[i];
  if (R == 0) return;
  T om[D] = {}, omd[D] = {}, omdd[D] = {};
  for (int j = 0; j < steps; ++j) {
    const T* dj = d + j * D;
    const T l1 = w.lam[1][j];
    T t[D];
    if (j) {
      G::inverse_adjoint_apply(st.A[j], om, t);
      for (int i = 0; i < D; ++i) om[i] = t[i] + l1 * dj[i];
    } else {
      for (int i = 0; i < D; ++i) om[i] = l1 * dj[i];
    }
    if (R >= 2) {
      const T l2 = w.lam[2][j];
      T abar[D] = {}, br[D] = {}, nomd[D];
      if (j) {
        G::inverse_adjoint_apply(st.A[j], omd, abar);
        G::bracket(om, dj, br);
        for (int i = 0; i < D; ++i) nomd[i] = abar[i] + l1 * br[i] + l2 * dj[i];
      } else {
        for (int i = 0; i < D; ++i) nomd[i] = l2 * dj[i];
      }
      if (R >= 3) {
        const T l3 = w.lam[3][j];
        T bbar[D] = {};
        if (j) {
          G::inverse_adjoint_apply(st.A[j], omdd, bbar);
          T mixed[D], br2[D];
          for (int i = 0; i < D; ++i) mixed[i] = nomd[i] + abar[i];
          G::bracket(mixed, dj, br2);
          for (int i = 0; i < D; ++i) omdd[i] = bbar[i] + l2 * br[i] + l1 * br2[i] + l3 * dj[i];
        } else {
          for (int i = 0; i < D; ++i) omdd[i] = l3 * dj[i];
        }
        if (Keep)
          for (int i = 0; i < D; ++i) st.bbar[j][i] = bbar[i];
      }
      for (int i = 0; i < D; ++i) omd[i] = nomd[i];
      if (Keep)
        for (int i = 0; i < D; ++i) st.abar[j][i] = abar[i], st.omega_dot[j][i] = nomd[i];
    }
    if (Keep)
      for (int i = 0; i < D; ++i) st.omega[j][i] = om[i];
  }
  for (int i = 0; i < D; ++i) st.out[1][i] = om[i], st.out[2][i] = omd[i], st.out[3][i] = omdd[i];
}

// Cotangents in (g[0]: right tangent of the value, g[1..3]: u-derivatives; has[r] says which are
// present) -> g_d[j] (k-1 rows of D), g_eta (D, the first knot's right tangent) and dL/du.
template <class G, typename T>
inline T lie_backward_query(int k, int top, const T* d, const Weights<T>& w, const LieState<G, T>& st, const T (*g)[G::D],
                            const bool* has, bool need_u, T* g_d, T* g_eta) {
  constexpr int D = G::D;
  const int steps = k - 1;
  T gV[D] = {}, gw[D] = {}, gwd[D] = {}, gwdd[D] = {};
  const bool hV = has[0], hW = top >= 1, hWd = top >= 2, hWdd = top >= 3;
  if (hV)
    for (int i = 0; i < D; ++i) gV[i] = g[0][i];
  if (top >= 1 && has[1])
    for (int i = 0; i < D; ++i) gw[i] = g[1][i];
  if (top >= 2 && has[2])
    for (int i = 0; i < D; ++i) gwd[i] = g[2][i];
  if (top >= 3 && has[3])
    for (int i = 0; i < D; ++i) gwdd[i] = g[3][i];
  T grad_u = T(0);
  for (int j = steps - 1; j >= 0; --j) {
    const T* dj = d + j * D;
    const T l0 = w.lam[0][j], l1 = top >= 1 ? w.lam[1][j] : T(0), l2 = top >= 2 ? w.lam[2][j] : T(0);
    const T l3 = top >= 3 ? w.lam[3][j] : T(0);
    T gd[D] = {}, y[D] = {}, glam[4] = {};
    T g_abar[D] = {}, t[D], t2[D];
    const T* w1 = st.omega[j];
    if (hWdd) {  // omega_ddot = bbar + l2 [omega, d] + l1 [omega_dot + abar, d] + l3 d
      const T* wd1 = st.omega_dot[j];
      T mixed[D];
      for (int i = 0; i < D; ++i) mixed[i] = wd1[i] + st.abar[j][i];
      T pulled[D];
      G::ad_transpose_apply(dj, gwdd, pulled);  // the VJP of [., d] is -ad_d^T
      for (int i = 0; i < D; ++i) gw[i] -= l2 * pulled[i], gwd[i] -= l1 * pulled[i];
      if (j)
        for (int i = 0; i < D; ++i) g_abar[i] = -l1 * pulled[i];
      G::ad_transpose_apply(w1, gwdd, t);
      G::ad_transpose_apply(mixed, gwdd, t2);
      for (int i = 0; i < D; ++i) gd[i] = l3 * gwdd[i] + l2 * t[i] + l1 * t2[i];
      if (need_u) {
        glam[3] = dot<D>(gwdd, dj);
        G::bracket(w1, dj, t);
        glam[2] = dot<D>(gwdd, t);
        G::bracket(mixed, dj, t);
        glam[1] = dot<D>(gwdd, t);
      }
      if (j) {
        G::ad_transpose_apply(st.bbar[j], gwdd, t);
        for (int i = 0; i < D; ++i) y[i] += t[i];
        G::inverse_adjoint_transpose_apply(st.A[j], gwdd, t);
        for (int i = 0; i < D; ++i) gwdd[i] = t[i];
      }
    }
    if (hWd) {  // omega_dot = l1 [omega, d] + abar + l2 d
      T pulled[D];
      G::ad_transpose_apply(dj, gwd, pulled);
      for (int i = 0; i < D; ++i) gw[i] -= l1 * pulled[i];
      G::ad_transpose_apply(w1, gwd, t);
      for (int i = 0; i < D; ++i) gd[i] += l2 * gwd[i] + l1 * t[i];
      if (need_u) {
        glam[2] += dot<D>(gwd, dj);
        G::bracket(w1, dj, t);
        glam[1] += dot<D>(gwd, t);
      }
      if (j) {
        for (int i = 0; i < D; ++i) g_abar[i] += gwd[i];
        G::ad_transpose_apply(st.abar[j], g_abar, t);
        for (int i = 0; i < D; ++i) y[i] += t[i];
        G::inverse_adjoint_transpose_apply(st.A[j], g_abar, gwd);
      }
    }
    if (hW) {  // omega = omega_bar + l1 d
      for (int i = 0; i < D; ++i) gd[i] += l1 * gw[i];
      if (need_u) glam[1] += dot<D>(gw, dj);
      if (j) {
        T wbar[D];
        for (int i = 0; i < D; ++i) wbar[i] = w1[i] - l1 * dj[i];
        G::ad_transpose_apply(wbar, gw, t);
        for (int i = 0; i < D; ++i) y[i] += t[i];
        G::inverse_adjoint_transpose_apply(st.A[j], gw, t);
        for (int i = 0; i < D; ++i) gw[i] = t[i];
      }
    }
    if (hV) {
      for (int i = 0; i < D; ++i) y[i] += gV[i];
      G::inverse_adjoint_transpose_apply(st.A[j], gV, t);
      for (int i = 0; i < D; ++i) gV[i] = t[i];
    }
    // everything that reaches d_j and lambda_j through A_j = Exp(lambda_j d_j)
    T phi[D];
    for (int i = 0; i < D; ++i) phi[i] = dj[i] * l0;
    G::right_jacobian_transpose_apply(phi, y, t, st.coefficients[j]);
    for (int i = 0; i < D; ++i) g_d[j * D + i] = gd[i] + l0 * t[i];
    if (need_u) {
      glam[0] = dot<D>(y, dj);
      for (int r = 0; r <= top; ++r) grad_u += glam[r] * w.lam[r + 1][j];
    }
  }
  for (int i = 0; i < D; ++i) g_eta[i] = gV[i];
  return grad_u;
}

// One row of the knot Jacobian of a linear functional of one query's outputs, after
// lie_forward_query (with Keep) up to `top`: the functional is c[0]·ε (ε the value's left error)
// + Σ_{r ≤ top} c[r]·(r-th derivative), has[r] saying which c[r] are present; row (k × D) gets block
// i over knot i's left tangent. One reverse pass (the value's probe through Adj_X, as the left error
// is Adj_X times the right one), mapped to the window knots with the pullback table Kw (k-1 blocks
// K_m = J_r^-1(d_m) Adj_{X_{m+1}^-1}, D x D, of this window). A residual whose Jacobian combines
// several outputs (an accelerometer: rotation, ω and ω̇) thus costs one pass per residual row.
template <class G, typename T>
inline void lie_jacobian_row(int k, int top, const T (*c)[G::D], const bool* has, const T* X0, const T* d, const T* Kw,
                             const Weights<T>& w, const LieState<G, T>& st, T* row) {
  constexpr int D = G::D;
  T cot[4][D] = {};
  if (has[0]) G::adjoint_transpose_apply(st.value, c[0], cot[0]);
  for (int r = 1; r <= top; ++r)
    if (has[r])
      for (int a = 0; a < D; ++a) cot[r][a] = c[r][a];
  T g_d[kMaxOrder * D], g_eta[D], first[D] = {};
  lie_backward_query<G, T>(k, top, d, w, st, cot, has, false, g_d, g_eta);
  if (has[0]) G::inverse_adjoint_transpose_apply(X0, g_eta, first);
  T zprev[D] = {};
  for (int i = 0; i < k; ++i) {
    T zi[D] = {};
    if (i <= k - 2) {
      const T* Km = Kw + i * D * D;
      for (int col = 0; col < D; ++col) {
        T acc = T(0);
        for (int a2 = 0; a2 < D; ++a2) acc += Km[a2 * D + col] * g_d[i * D + a2];
        zi[col] = acc;
      }
    }
    for (int col = 0; col < D; ++col) row[i * D + col] = zprev[col] - zi[col] + (i == 0 ? first[col] : T(0));
    for (int col = 0; col < D; ++col) zprev[col] = zi[col];
  }
}

// Jacobian blocks of one query w.r.t. left perturbations of its k window knots (lie_jacobian_row
// with unit probes): for each r <= R with want[r], out[r] (k, D, D) holds block i (output row a,
// knot-tangent column c) of the value's left error (r = 0) or of the r-th derivative.
template <class G, typename T>
inline void lie_jacobian_query(int k, int R, const bool* want, const T* X0, const T* d, const T* Kw, const Weights<T>& w,
                               const LieState<G, T>& st, T* const* out) {
  constexpr int D = G::D;
  for (int r = 0; r <= R; ++r) {
    if (!want[r]) continue;
    const bool has[4] = {r == 0, r == 1, r == 2, r == 3};
    for (int a = 0; a < D; ++a) {
      T c[4][D] = {};
      c[r][a] = T(1);
      T row[kMaxOrder * D];
      lie_jacobian_row<G, T>(k, r, c, has, X0, d, Kw, w, st, row);
      for (int i = 0; i < k; ++i)
        for (int col = 0; col < D; ++col) out[r][(i * D + a) * D + col] = row[i * D + col];
    }
  }
}

// x = J_r(phi)^-T g: J_r(phi)^T built column by column from right_jacobian_transpose_apply, then
// Gaussian elimination with partial pivoting (D <= 6; J_r is invertible for rotation angles < 2 pi).
template <class G, typename T>
inline void right_jacobian_inverse_transpose_apply(const T* phi, const T* g, T* x) {
  constexpr int D = G::D;
  T M[D][D + 1];
  for (int c = 0; c < D; ++c) {
    T e[D] = {}, col[D];
    e[c] = T(1);
    G::right_jacobian_transpose_apply(phi, e, col);
    for (int r = 0; r < D; ++r) M[r][c] = col[r];
  }
  for (int r = 0; r < D; ++r) M[r][D] = g[r];
  for (int c = 0; c < D; ++c) {
    int pivot = c;
    for (int r = c + 1; r < D; ++r)
      if (std::abs(M[r][c]) > std::abs(M[pivot][c])) pivot = r;
    if (pivot != c)
      for (int j = 0; j <= D; ++j) std::swap(M[c][j], M[pivot][j]);
    const T inv = T(1) / M[c][c];
    for (int r = c + 1; r < D; ++r) {
      const T f = M[r][c] * inv;
      for (int j = c; j <= D; ++j) M[r][j] -= f * M[c][j];
    }
  }
  for (int r = D - 1; r >= 0; --r) {
    T s = M[r][D];
    for (int j = r + 1; j < D; ++j) s -= M[r][j] * x[j];
    x[r] = s / M[r][r];
  }
}

}  // namespace native
}  // namespace torchspline
