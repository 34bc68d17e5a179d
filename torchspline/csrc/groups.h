// Per-query group operations of the native kernels: SO(3), SE(3), SO(2), SE(2) on plain arrays.
//
// The formulas are those of torchspline/lie/component_major (the torch kernels' reference), one
// element at a time. Storage: a group element is its top rows in row-major order (SO(3) 3x3: 9
// entries; SE(3) [R | p] 3x4: 12; SO(2) 2x2: 4; SE(2) [R | p] 2x3: 6), which is also the first C
// entries of the standard (n, n) matrix, so a knot or an output is read and written in place.
// Tangents: SE(n) twists are [v; omega] (translation first).
#pragma once

#include <cmath>

#include "lanes.h"

// The per-element helpers are small and called in the innermost loops: always inline them.
#define TS_INLINE inline __attribute__((always_inline))

namespace torchspline {
namespace native {

// Taylor coefficients in powers of theta^2 (the same series as torchspline/lie/_series.py).
constexpr double kSinc[7] = {1.0, -1.0 / 6, 1.0 / 120, -1.0 / 5040, 1.0 / 362880, -1.0 / 39916800, 1.0 / 6227020800};
constexpr double kOneMinusCos[7] = {1.0 / 2,        -1.0 / 24,         1.0 / 720,         -1.0 / 40320,
                                    1.0 / 3628800,  -1.0 / 479001600,  1.0 / 87178291200};
constexpr double kThetaMinusSin[7] = {1.0 / 6,          -1.0 / 120,         1.0 / 5040,          -1.0 / 362880,
                                      1.0 / 39916800,   -1.0 / 6227020800,  1.0 / 1307674368000};
constexpr double kSe3Q2[7] = {1.0 / 24,           -1.0 / 720,           1.0 / 40320,          -1.0 / 3628800,
                              1.0 / 479001600,    -1.0 / 87178291200,   1.0 / 20922789888000};
constexpr double kSe3Q3[7] = {1.0 / 120,           -1.0 / 2520,            1.0 / 120960,         -1.0 / 9979200,
                              1.0 / 1245404160,    -1.0 / 217945728000,    1.0 / 50812489728000};

constexpr double kJrInv[7] = {1.0 / 12,       1.0 / 720,          1.0 / 30240,         1.0 / 1209600,
                              1.0 / 47900160, 691.0 / 1307674368000, 1.0 / 74724249600};  // 1/t^2 - cot(t/2)/(2t)
constexpr double kAtan[5] = {1.0, -1.0 / 3, 1.0 / 5, -1.0 / 7, 1.0 / 9};              // atan(x)/x in x^2

template <typename T, int n>
TS_INLINE T horner(T x, const double (&c)[n]) {
  T r = T(c[n - 1]);
  for (int i = n - 2; i >= 0; --i) r = r * x + T(c[i]);
  return r;
}

// Below this angle the Taylor branch is used (0.3 in float64, 0.6 in float32, as in _series.py).
template <typename T>
constexpr typename ScalarType<T>::type small_angle() {
  using S = typename ScalarType<T>::type;
  return sizeof(S) == 8 ? S(0.3) : S(0.6);
}

// where(theta2 < ts^2, taylor(theta2), closed(theta2)) for a scalar or for Lanes (lane by lane, the
// closed form on a safe 1 in the Taylor lanes; a branch that no lane takes is not computed).
template <int n, typename T, class Taylor, class Closed>
TS_INLINE void guarded(T theta2, T (&out)[n], Taylor&& taylor, Closed&& closed) {
  const auto limit = small_angle<T>() * small_angle<T>();
  if constexpr (IsLanes<T>::value) {
    const int small = count_below(theta2, limit);
    if (small == T::width) return taylor(theta2, out);
    closed(choose_below(theta2, limit, T(1), theta2), out);
    if (small == 0) return;
    T series[n];
    taylor(theta2, series);
    for (int i = 0; i < n; ++i) out[i] = choose_below(theta2, limit, series[i], out[i]);
  } else {
    if (theta2 < limit) return taylor(theta2, out);
    closed(theta2, out);
  }
}

// (sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3) as functions of t^2.
template <typename T>
TS_INLINE void rotation_coefficients(T theta2, T& sinc, T& one_minus_cos, T& theta_minus_sin) {
  T out[3];
  guarded(
      theta2, out,
      [](T x, T (&o)[3]) { o[0] = horner(x, kSinc), o[1] = horner(x, kOneMinusCos), o[2] = horner(x, kThetaMinusSin); },
      [](T x, T (&o)[3]) {
        using std::cos, std::sin, std::sqrt;
        const T t = sqrt(x);
        const T inv = T(1) / t;  // one division for the three (they are latency-bound in the kernels)
        const T s = sin(T(0.5) * t), c = cos(T(0.5) * t);
        const T sine = T(2) * s * c;
        o[0] = sine * inv;
        o[1] = T(2) * (s * inv) * (s * inv);
        o[2] = (t - sine) * (inv * inv * inv);
      });
  sinc = out[0], one_minus_cos = out[1], theta_minus_sin = out[2];
}

// The SE(3) Q-matrix coefficients c2 = (t^2 + 2 cos t - 2)/(2 t^4), c3 = (2t - 3 sin t + t cos t)/(2 t^5)
// from the rotation's (1 - cos t)/t^2 and (t - sin t)/t^3 at the same angle, without another sqrt
// and sin/cos: t^2 + 2 cos t - 2 = t^2 (1 - 2 omc) and 2t - 3 sin t + t cos t = t^3 (3 tms - omc).
// Their cancellation just above the Taylor threshold (~30 eps / t^2 relative, plus that of tms) is
// below that of the direct forms (~250 eps / t^4, component_major/se3.py).
template <typename T>
TS_INLINE void se3_q_coefficients(T theta2, T one_minus_cos, T theta_minus_sin, T& c2, T& c3) {
  T out[2];
  guarded(
      theta2, out, [](T x, T (&o)[2]) { o[0] = horner(x, kSe3Q2), o[1] = horner(x, kSe3Q3); },
      [&](T x, T (&o)[2]) {
        const T half_inv = T(0.5) / x;
        o[0] = (T(1) - T(2) * one_minus_cos) * half_inv;
        o[1] = (T(3) * theta_minus_sin - one_minus_cos) * half_inv;
      });
  c2 = out[0], c3 = out[1];
}

// 1/t^2 - cot(t/2)/(2t) as a function of t^2: the phi^2 coefficient of J_l^-1(phi) (regular on (0, 2 pi)).
template <typename T>
TS_INLINE T jr_inv_coefficient(T theta2) {
  const T ts = small_angle<T>();
  if (theta2 < ts * ts) return horner(theta2, kJrInv);
  const T t = std::sqrt(theta2), half = T(0.5) * t;
  return T(1) / theta2 - std::cos(half) / (T(2) * t * std::sin(half));
}

template <typename T>
TS_INLINE void cross3(const T* a, const T* b, T* out) {
  const T x = a[1] * b[2] - a[2] * b[1];
  const T y = a[2] * b[0] - a[0] * b[2];
  const T z = a[0] * b[1] - a[1] * b[0];
  out[0] = x, out[1] = y, out[2] = z;
}

template <typename T>
TS_INLINE T dot3(const T* a, const T* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

// R v and R^T v for a 3x3 block with row stride `s` (3 for SO(3), 4 inside an SE(3) [R | p]).
template <typename T, int s>
TS_INLINE void matvec3(const T* R, const T* v, T* out) {
  const T x = R[0] * v[0] + R[1] * v[1] + R[2] * v[2];
  const T y = R[s] * v[0] + R[s + 1] * v[1] + R[s + 2] * v[2];
  const T z = R[2 * s] * v[0] + R[2 * s + 1] * v[1] + R[2 * s + 2] * v[2];
  out[0] = x, out[1] = y, out[2] = z;
}

template <typename T, int s>
TS_INLINE void matvec3_t(const T* R, const T* v, T* out) {
  const T x = R[0] * v[0] + R[s] * v[1] + R[2 * s] * v[2];
  const T y = R[1] * v[0] + R[s + 1] * v[1] + R[2 * s + 1] * v[2];
  const T z = R[2] * v[0] + R[s + 2] * v[1] + R[2 * s + 2] * v[2];
  out[0] = x, out[1] = y, out[2] = z;
}

// I + a phi^ + b phi^2 = (1 - b theta^2) I + b phi phi^T + a phi^, into a 3x3 block with row stride s.
template <typename T, int s>
TS_INLINE void rodrigues(T a, T b, const T* phi, T theta2, T* R) {
  const T x = phi[0], y = phi[1], z = phi[2];
  const T c = T(1) - b * theta2;
  const T bxy = b * x * y, bxz = b * x * z, byz = b * y * z;
  R[0] = c + b * x * x, R[1] = bxy - a * z, R[2] = bxz + a * y;
  R[s] = bxy + a * z, R[s + 1] = c + b * y * y, R[s + 2] = byz - a * x;
  R[2 * s] = bxz - a * y, R[2 * s + 1] = byz + a * x, R[2 * s + 2] = c + b * z * z;
}

// J_r(phi)^T y = J_l(phi) y = y + a phi x y + b phi x (phi x y), a = (1 - cos)/t^2, b = (t - sin)/t^3.
template <typename T>
TS_INLINE void so3_jr_t_with(const T* phi, const T* y, T a, T b, T* out) {
  T py[3], ppy[3];
  cross3(phi, y, py);
  cross3(phi, py, ppy);
  for (int i = 0; i < 3; ++i) out[i] = y[i] + a * py[i] + b * ppy[i];
}

template <typename T>
TS_INLINE void so3_jr_t(const T* phi, const T* y, T* out) {
  T sinc, a, b;
  rotation_coefficients(dot3(phi, phi), sinc, a, b);
  T py[3], ppy[3];
  cross3(phi, y, py);
  cross3(phi, py, ppy);
  for (int i = 0; i < 3; ++i) out[i] = y[i] + a * py[i] + b * ppy[i];
}

// (M - M^T)^v of M = R^T G for 3x3 blocks R (row stride sr) and G (row stride sg).
template <typename T, int sr, int sg>
TS_INLINE void skew_of_rt_g(const T* R, const T* G, T* out) {
  auto m = [&](int i, int j) { return R[i] * G[j] + R[sr + i] * G[sg + j] + R[2 * sr + i] * G[2 * sg + j]; };
  out[0] = m(2, 1) - m(1, 2);
  out[1] = m(0, 2) - m(2, 0);
  out[2] = m(1, 0) - m(0, 1);
}

// w^ R for a 3x3 block R with row stride sr, into a block with row stride so.
template <typename T, int sr, int so>
TS_INLINE void hat_times(const T* w, const T* R, T* out) {
  for (int j = 0; j < 3; ++j) {
    const T r0 = R[j], r1 = R[sr + j], r2 = R[2 * sr + j];
    out[j] = -w[2] * r1 + w[1] * r2;
    out[so + j] = w[2] * r0 - w[0] * r2;
    out[2 * so + j] = -w[1] * r0 + w[0] * r1;
  }
}

// Log of a 3x3 rotation block (row stride s), angle in [0, pi]: through the unit quaternion, as
// torchspline/lie/so3.py does (Shepperd's choice of the best-conditioned of four extractions, then
// phi = 2 atan2(|v|, w) v / |v| with w >= 0), which keeps full precision near 0 and near pi.
template <typename T, int s>
TS_INLINE void so3_log(const T* R, T* phi) {
  const T r00 = R[0], r01 = R[1], r02 = R[2], r10 = R[s], r11 = R[s + 1], r12 = R[s + 2];
  const T r20 = R[2 * s], r21 = R[2 * s + 1], r22 = R[2 * s + 2];
  const T args[4] = {T(1) + r00 + r11 + r22, T(1) + r00 - r11 - r22, T(1) - r00 + r11 - r22, T(1) - r00 - r11 + r22};
  int best = 0;
  for (int i = 1; i < 4; ++i)
    if (args[i] > args[best]) best = i;  // the first of equal maxima, as torch.argmax
  const T root = std::sqrt(args[best]) * T(0.5), inv4 = T(0.25) / root;
  const T sx = r21 - r12, sy = r02 - r20, sz = r10 - r01, axy = r01 + r10, axz = r02 + r20, ayz = r12 + r21;
  T q[4];
  switch (best) {
    case 0: q[0] = root, q[1] = sx * inv4, q[2] = sy * inv4, q[3] = sz * inv4; break;
    case 1: q[0] = sx * inv4, q[1] = root, q[2] = axy * inv4, q[3] = axz * inv4; break;
    case 2: q[0] = sy * inv4, q[1] = axy * inv4, q[2] = root, q[3] = ayz * inv4; break;
    default: q[0] = sz * inv4, q[1] = axz * inv4, q[2] = ayz * inv4, q[3] = root; break;
  }
  const T sign = q[0] < T(0) ? T(-1) : T(1);  // q and -q are the same rotation: w >= 0
  const T norm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  const T w = sign * q[0] / norm;
  const T v[3] = {sign * q[1] / norm, sign * q[2] / norm, sign * q[3] / norm};
  const T n2 = dot3(v, v);
  // atan2(|v|, w)/|v| is accurate for |v| > 0; |v| -> 0 (0/0) takes the series 2 atan(x)/(x w), x = |v|/w.
  T factor;
  if (n2 < T(1e-6)) {
    factor = T(2) / w * horner(n2 / (w * w), kAtan);
  } else {
    const T n = std::sqrt(n2);
    factor = T(2) * std::atan2(n, w) / n;
  }
  for (int i = 0; i < 3; ++i) phi[i] = factor * v[i];
}

// The angle of a 2x2 rotation [[r00, r01], [r10, r11]] in (-pi, pi]: atan2 of both columns (the
// nearest rotation's angle, as torchspline/lie/so2.py), with -pi moved to +pi.
template <typename T>
TS_INLINE void so2_angle(T r00, T r01, T r10, T r11, T& theta) {
  theta = std::atan2(r10 - r01, r00 + r11);
  if (theta <= T(-M_PI)) theta += T(2 * M_PI);
}

// The angle coefficients of one Exp, kept by the forward recursion so that the reverse one applies
// J_r(phi)^T at the same phi without another sqrt and sin/cos.
template <typename T>
struct AngleCoefficients {
  T sinc, one_minus_cos, theta_minus_sin;
};

template <typename T>
struct SO3 {
  static constexpr int D = 3, C = 9, N = 3;  // tangent size, stored entries, matrix size
  using Coefficients = AngleCoefficients<T>;

  static TS_INLINE void exp(const T* phi, T* X, Coefficients& k) {
    const T theta2 = dot3(phi, phi);
    rotation_coefficients(theta2, k.sinc, k.one_minus_cos, k.theta_minus_sin);
    rodrigues<T, 3>(k.sinc, k.one_minus_cos, phi, theta2, X);
  }
  static TS_INLINE void exp(const T* phi, T* X) {
    Coefficients k;
    exp(phi, X, k);
  }
  static TS_INLINE void compose(const T* A, const T* B, T* out) {
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) out[3 * i + j] = A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j];
  }
  static TS_INLINE void inverse(const T* X, T* out) {
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) out[3 * i + j] = X[3 * j + i];
  }
  static TS_INLINE void inverse_adjoint_apply(const T* X, const T* v, T* out) { matvec3_t<T, 3>(X, v, out); }
  static TS_INLINE void inverse_adjoint_transpose_apply(const T* X, const T* g, T* out) { matvec3<T, 3>(X, g, out); }
  static TS_INLINE void adjoint_transpose_apply(const T* X, const T* g, T* out) { matvec3_t<T, 3>(X, g, out); }
  static TS_INLINE void bracket(const T* a, const T* b, T* out) { cross3(a, b, out); }
  static TS_INLINE void ad_transpose_apply(const T* v, const T* g, T* out) { cross3(g, v, out); }
  static TS_INLINE void right_jacobian_transpose_apply(const T* phi, const T* y, T* out) { so3_jr_t(phi, y, out); }
  static TS_INLINE void right_jacobian_transpose_apply(const T* phi, const T* y, T* out, const Coefficients& k) {
    so3_jr_t_with(phi, y, k.one_minus_cos, k.theta_minus_sin, out);
  }
  // Cotangent of X Exp(eps) from the matrix gradient G (its first C entries, row-major n x n).
  static TS_INLINE void right_tangent_gradient(const T* X, const T* G, T* out) { skew_of_rt_g<T, 3, 3>(X, G, out); }
  // The tangential matrix gradient (full n x n) whose left cotangent is g: 1/2 g^ R.
  static TS_INLINE void tangential_gradient(const T* X, const T* g, T* G) {
    const T w[3] = {T(0.5) * g[0], T(0.5) * g[1], T(0.5) * g[2]};
    hat_times<T, 3, 3>(w, X, G);
  }
  static TS_INLINE void log(const T* X, T* phi) { so3_log<T, 3>(X, phi); }
  static TS_INLINE void write_matrix(const T* X, T* out) {
    for (int i = 0; i < 9; ++i) out[i] = X[i];
  }
};

template <typename T>
struct SE3 {
  static constexpr int D = 6, C = 12, N = 4;
  using Coefficients = AngleCoefficients<T>;

  static TS_INLINE void exp(const T* xi, T* X) {
    Coefficients k;
    exp(xi, X, k);
  }
  static TS_INLINE void exp(const T* xi, T* X, Coefficients& k) {
    const T* v = xi;
    const T* w = xi + 3;
    const T theta2 = dot3(w, w);
    rotation_coefficients(theta2, k.sinc, k.one_minus_cos, k.theta_minus_sin);
    const T a = k.sinc, b = k.one_minus_cos, c = k.theta_minus_sin;
    rodrigues<T, 4>(a, b, w, theta2, X);
    T wv[3], wwv[3];
    cross3(w, v, wv);
    cross3(w, wv, wwv);
    for (int i = 0; i < 3; ++i) X[4 * i + 3] = v[i] + b * wv[i] + c * wwv[i];
  }
  static TS_INLINE void compose(const T* A, const T* B, T* out) {
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 4; ++j) out[4 * i + j] = A[4 * i] * B[j] + A[4 * i + 1] * B[4 + j] + A[4 * i + 2] * B[8 + j];
      out[4 * i + 3] += A[4 * i + 3];
    }
  }
  static TS_INLINE void inverse(const T* X, T* out) {  // [R^T | -R^T p]
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) out[4 * i + j] = X[4 * j + i];
    const T p[3] = {X[3], X[7], X[11]};
    T q[3];
    matvec3_t<T, 4>(X, p, q);
    for (int i = 0; i < 3; ++i) out[4 * i + 3] = -q[i];
  }
  // Adj_{T^-1} [v; w] = [R^T (v - p x w); R^T w]
  static TS_INLINE void inverse_adjoint_apply(const T* X, const T* xi, T* out) {
    const T p[3] = {X[3], X[7], X[11]};
    T pw[3], u[3];
    cross3(p, xi + 3, pw);
    for (int i = 0; i < 3; ++i) u[i] = xi[i] - pw[i];
    T w[3];
    matvec3_t<T, 4>(X, xi + 3, w);
    matvec3_t<T, 4>(X, u, out);
    out[3] = w[0], out[4] = w[1], out[5] = w[2];
  }
  // Adj_{T^-1}^T g = [R g_v; p x (R g_v) + R g_w]
  static TS_INLINE void inverse_adjoint_transpose_apply(const T* X, const T* g, T* out) {
    const T p[3] = {X[3], X[7], X[11]};
    T gv[3], gw[3], pg[3];
    matvec3<T, 4>(X, g, gv);
    matvec3<T, 4>(X, g + 3, gw);
    cross3(p, gv, pg);
    for (int i = 0; i < 3; ++i) out[i] = gv[i], out[3 + i] = pg[i] + gw[i];
  }
  // Adj_T^T g = [R^T g_v; R^T (g_w - p x g_v)]
  static TS_INLINE void adjoint_transpose_apply(const T* X, const T* g, T* out) {
    const T p[3] = {X[3], X[7], X[11]};
    T pg[3], u[3], top[3];
    cross3(p, g, pg);
    for (int i = 0; i < 3; ++i) u[i] = g[3 + i] - pg[i];
    matvec3_t<T, 4>(X, g, top);
    matvec3_t<T, 4>(X, u, out + 3);
    out[0] = top[0], out[1] = top[1], out[2] = top[2];
  }
  // ad_a b = [w_a x v_b + v_a x w_b; w_a x w_b]
  static TS_INLINE void bracket(const T* a, const T* b, T* out) {
    T x[3], y[3], z[3];
    cross3(a + 3, b, x);
    cross3(a, b + 3, y);
    cross3(a + 3, b + 3, z);
    for (int i = 0; i < 3; ++i) out[i] = x[i] + y[i], out[3 + i] = z[i];
  }
  // ad_xi^T g = [g_v x w; g_v x v + g_w x w]
  static TS_INLINE void ad_transpose_apply(const T* xi, const T* g, T* out) {
    T x[3], y[3], z[3];
    cross3(g, xi + 3, x);
    cross3(g, xi, y);
    cross3(g + 3, xi + 3, z);
    for (int i = 0; i < 3; ++i) out[i] = x[i], out[3 + i] = y[i] + z[i];
  }
  // J_r(xi)^T y = [J_r(w)^T y_v; Q(xi) y_v + J_r(w)^T y_w] (see component_major/se3.py).
  static TS_INLINE void right_jacobian_transpose_apply(const T* xi, const T* y, T* out) {
    Coefficients k;
    rotation_coefficients(dot3(xi + 3, xi + 3), k.sinc, k.one_minus_cos, k.theta_minus_sin);
    right_jacobian_transpose_apply(xi, y, out, k);
  }
  static TS_INLINE void right_jacobian_transpose_apply(const T* xi, const T* y, T* out, const Coefficients& k) {
    const T* v = xi;
    const T* w = xi + 3;
    const T theta2 = dot3(w, w);
    const T omc = k.one_minus_cos, c1 = k.theta_minus_sin;
    T c2, c3;
    se3_q_coefficients(theta2, omc, c1, c2, c3);
    const T* yv = y;
    T vy[3], wy[3], wvy[3], vwy[3], wwy[3], wvwy[3], t1[3], t2[3], t3[3], t4[3];
    cross3(v, yv, vy);
    cross3(w, yv, wy);
    cross3(w, vy, wvy);
    cross3(v, wy, vwy);
    cross3(w, wy, wwy);
    cross3(w, vwy, wvwy);
    cross3(w, wvy, t1);   // w x (w x (v x y))
    cross3(v, wwy, t2);   // v x (w x (w x y))
    cross3(w, t2, t3);    // w x (v x (w x (w x y)))
    cross3(w, wvwy, t4);  // w x (w x (v x (w x y)))
    T top[3], rot[3];
    // J_r(w)^T y = y + omc w x y + c1 w x (w x y)
    for (int i = 0; i < 3; ++i) top[i] = yv[i] + omc * wy[i] + c1 * wwy[i];
    so3_jr_t_with(w, y + 3, omc, c1, rot);
    for (int i = 0; i < 3; ++i) {
      const T first = vwy[i] + wvy[i] + wvwy[i];
      const T second = t1[i] + t2[i] - T(3) * wvwy[i];
      const T third = t3[i] + t4[i];
      out[3 + i] = T(0.5) * vy[i] + c1 * first + c2 * second + c3 * third + rot[i];
      out[i] = top[i];
    }
  }
  // [R^T G_p; (M - M^T)^v], M = R^T G_R
  static TS_INLINE void right_tangent_gradient(const T* X, const T* G, T* out) {
    const T gp[3] = {G[3], G[7], G[11]};
    matvec3_t<T, 4>(X, gp, out);
    skew_of_rt_g<T, 4, 4>(X, G, out + 3);
  }
  // [[1/2 (g_w - p x g_v)^ R, g_v], [0, 0]]
  static TS_INLINE void tangential_gradient(const T* X, const T* g, T* G) {
    const T p[3] = {X[3], X[7], X[11]};
    T pg[3], w[3];
    cross3(p, g, pg);
    for (int i = 0; i < 3; ++i) w[i] = T(0.5) * (g[3 + i] - pg[i]);
    hat_times<T, 4, 4>(w, X, G);
    for (int i = 0; i < 3; ++i) G[4 * i + 3] = g[i];
    for (int j = 0; j < 4; ++j) G[12 + j] = T(0);
  }
  // [v; w] with w = Log(R) and v = J_l^-1(w) p = p - 1/2 w x p + c w x (w x p)
  static TS_INLINE void log(const T* X, T* xi) {
    T* w = xi + 3;
    so3_log<T, 4>(X, w);
    const T c = jr_inv_coefficient(dot3(w, w));
    const T p[3] = {X[3], X[7], X[11]};
    T wp[3], wwp[3];
    cross3(w, p, wp);
    cross3(w, wp, wwp);
    for (int i = 0; i < 3; ++i) xi[i] = p[i] - T(0.5) * wp[i] + c * wwp[i];
  }
  static TS_INLINE void write_matrix(const T* X, T* out) {
    for (int i = 0; i < 12; ++i) out[i] = X[i];
    out[12] = out[13] = out[14] = T(0), out[15] = T(1);
  }
};

template <typename T>
struct SO2 {
  static constexpr int D = 1, C = 4, N = 2;
  struct Coefficients {};

  static TS_INLINE void exp(const T* theta, T* X, Coefficients&) { exp(theta, X); }
  static TS_INLINE void right_jacobian_transpose_apply(const T*, const T* y, T* out, const Coefficients&) { out[0] = y[0]; }

  static TS_INLINE void exp(const T* theta, T* X) {
    using std::cos, std::sin;
    const T c = cos(theta[0]), s = sin(theta[0]);
    X[0] = c, X[1] = -s, X[2] = s, X[3] = c;
  }
  static TS_INLINE void compose(const T* A, const T* B, T* out) {
    const T a = A[0] * B[0] + A[1] * B[2], b = A[0] * B[1] + A[1] * B[3];
    const T c = A[2] * B[0] + A[3] * B[2], d = A[2] * B[1] + A[3] * B[3];
    out[0] = a, out[1] = b, out[2] = c, out[3] = d;
  }
  static TS_INLINE void inverse(const T* X, T* out) { out[0] = X[0], out[1] = X[2], out[2] = X[1], out[3] = X[3]; }
  // SO(2) is abelian: the adjoint actions and Jacobians are identities, the brackets vanish.
  static TS_INLINE void inverse_adjoint_apply(const T*, const T* v, T* out) { out[0] = v[0]; }
  static TS_INLINE void inverse_adjoint_transpose_apply(const T*, const T* g, T* out) { out[0] = g[0]; }
  static TS_INLINE void adjoint_transpose_apply(const T*, const T* g, T* out) { out[0] = g[0]; }
  static TS_INLINE void bracket(const T*, const T*, T* out) { out[0] = T(0); }
  static TS_INLINE void ad_transpose_apply(const T*, const T*, T* out) { out[0] = T(0); }
  static TS_INLINE void right_jacobian_transpose_apply(const T*, const T* y, T* out) { out[0] = y[0]; }
  // M10 - M01 with M = R^T G
  static TS_INLINE void right_tangent_gradient(const T* R, const T* G, T* out) {
    out[0] = (R[1] * G[0] + R[3] * G[2]) - (R[0] * G[1] + R[2] * G[3]);
  }
  // 1/2 g J R, J R = [[-r10, -r11], [r00, r01]]
  static TS_INLINE void tangential_gradient(const T* R, const T* g, T* G) {
    const T a = T(0.5) * g[0];
    G[0] = -a * R[2], G[1] = -a * R[3], G[2] = a * R[0], G[3] = a * R[1];
  }
  static TS_INLINE void log(const T* X, T* theta) { so2_angle(X[0], X[1], X[2], X[3], theta[0]); }
  static TS_INLINE void write_matrix(const T* X, T* out) {
    for (int i = 0; i < 4; ++i) out[i] = X[i];
  }
};

template <typename T>
struct SE2 {
  static constexpr int D = 3, C = 6, N = 3;
  using Coefficients = AngleCoefficients<T>;

  static TS_INLINE T cross2(T ax, T ay, T bx, T by) { return ax * by - ay * bx; }

  static TS_INLINE void exp(const T* xi, T* X) {
    Coefficients k;
    exp(xi, X, k);
  }
  static TS_INLINE void exp(const T* xi, T* X, Coefficients& k) {
    const T vx = xi[0], vy = xi[1], w = xi[2];
    rotation_coefficients(w * w, k.sinc, k.one_minus_cos, k.theta_minus_sin);
    const T sinc = k.sinc;
    const T b = w * k.one_minus_cos;  // V(w) = sinc I + b J
    using std::cos, std::sin;
    const T c = cos(w), s = sin(w);
    X[0] = c, X[1] = -s, X[2] = sinc * vx - b * vy;
    X[3] = s, X[4] = c, X[5] = sinc * vy + b * vx;
  }
  static TS_INLINE void compose(const T* A, const T* B, T* out) {
    T r[6];
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 3; ++j) r[3 * i + j] = A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j];
    r[2] += A[2], r[5] += A[5];
    for (int i = 0; i < 6; ++i) out[i] = r[i];
  }
  static TS_INLINE void inverse(const T* X, T* out) {  // [R^T | -R^T p]
    const T px = X[2], py = X[5];
    out[0] = X[0], out[1] = X[3], out[3] = X[1], out[4] = X[4];
    out[2] = -(X[0] * px + X[3] * py);
    out[5] = -(X[1] * px + X[4] * py);
  }
  // Adj_{T^-1} [v; w] = [R^T (v + w J p); w], J p = [-p_y, p_x]
  static TS_INLINE void inverse_adjoint_apply(const T* X, const T* xi, T* out) {
    const T ux = xi[0] - xi[2] * X[5], uy = xi[1] + xi[2] * X[2];
    const T w = xi[2];
    out[0] = X[0] * ux + X[3] * uy;
    out[1] = X[1] * ux + X[4] * uy;
    out[2] = w;
  }
  // Adj_{T^-1}^T g = [R g_v; p x (R g_v) + g_w]
  static TS_INLINE void inverse_adjoint_transpose_apply(const T* X, const T* g, T* out) {
    const T gx = X[0] * g[0] + X[1] * g[1], gy = X[3] * g[0] + X[4] * g[1];
    const T w = cross2(X[2], X[5], gx, gy) + g[2];
    out[0] = gx, out[1] = gy, out[2] = w;
  }
  // Adj_T^T g = [R^T g_v; g_w - p x g_v]
  static TS_INLINE void adjoint_transpose_apply(const T* X, const T* g, T* out) {
    const T w = g[2] - cross2(X[2], X[5], g[0], g[1]);
    const T x = X[0] * g[0] + X[3] * g[1], y = X[1] * g[0] + X[4] * g[1];
    out[0] = x, out[1] = y, out[2] = w;
  }
  // ad_a b = [w_b a_y - w_a b_y, w_a b_x - w_b a_x, 0]
  static TS_INLINE void bracket(const T* a, const T* b, T* out) {
    const T x = b[2] * a[1] - a[2] * b[1], y = a[2] * b[0] - b[2] * a[0];
    out[0] = x, out[1] = y, out[2] = T(0);
  }
  // ad_xi^T g = [w g_y, -w g_x, g_v x v]
  static TS_INLINE void ad_transpose_apply(const T* xi, const T* g, T* out) {
    const T x = xi[2] * g[1], y = -xi[2] * g[0], w = cross2(g[0], g[1], xi[0], xi[1]);
    out[0] = x, out[1] = y, out[2] = w;
  }
  // J_r(xi)^T y = [V(w) y_v; y_w + c2 w (v . y_v) + c1 (v x y_v)]
  static TS_INLINE void right_jacobian_transpose_apply(const T* xi, const T* y, T* out) {
    Coefficients k;
    rotation_coefficients(xi[2] * xi[2], k.sinc, k.one_minus_cos, k.theta_minus_sin);
    right_jacobian_transpose_apply(xi, y, out, k);
  }
  static TS_INLINE void right_jacobian_transpose_apply(const T* xi, const T* y, T* out, const Coefficients& k) {
    const T vx = xi[0], vy = xi[1], w = xi[2];
    const T sinc = k.sinc, omc = k.one_minus_cos, tms = k.theta_minus_sin;
    const T b = w * omc;
    const T x = sinc * y[0] - b * y[1], yy = sinc * y[1] + b * y[0];
    const T last = y[2] + w * tms * (vx * y[0] + vy * y[1]) + omc * cross2(vx, vy, y[0], y[1]);
    out[0] = x, out[1] = yy, out[2] = last;
  }
  // [R^T G_p; M10 - M01], M = R^T G_R
  static TS_INLINE void right_tangent_gradient(const T* X, const T* G, T* out) {
    const T px = X[0] * G[2] + X[3] * G[5], py = X[1] * G[2] + X[4] * G[5];
    const T m10 = X[1] * G[0] + X[4] * G[3], m01 = X[0] * G[1] + X[3] * G[4];
    out[0] = px, out[1] = py, out[2] = m10 - m01;
  }
  // [[a J R, g_v], [0, 0]], a = 1/2 (g_w - p x g_v)
  static TS_INLINE void tangential_gradient(const T* X, const T* g, T* G) {
    const T a = T(0.5) * (g[2] - cross2(X[2], X[5], g[0], g[1]));
    G[0] = -a * X[3], G[1] = -a * X[4], G[2] = g[0];
    G[3] = a * X[0], G[4] = a * X[1], G[5] = g[1];
    G[6] = G[7] = G[8] = T(0);
  }
  // [v; w] with w = Log(R) and v = V(w)^-1 p = [alpha px + w/2 py, alpha py - w/2 px], alpha = 1 - c w^2
  static TS_INLINE void log(const T* X, T* xi) {
    T w;
    so2_angle(X[0], X[1], X[3], X[4], w);
    const T alpha = T(1) - jr_inv_coefficient(w * w) * (w * w), half = T(0.5) * w;
    xi[0] = alpha * X[2] + half * X[5];
    xi[1] = alpha * X[5] - half * X[2];
    xi[2] = w;
  }
  static TS_INLINE void write_matrix(const T* X, T* out) {
    for (int i = 0; i < 6; ++i) out[i] = X[i];
    out[6] = out[7] = T(0), out[8] = T(1);
  }
};

}  // namespace native
}  // namespace torchspline
