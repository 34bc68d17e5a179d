// torch custom operators on knots and query times, the per-call work around the per-query kernels
// (ops.cpp) that the Python layer used to do with dozens of small torch ops:
//
//   locate(t, t0, dt, num_knots, order, t_max, slack, check) -> (start, u)
//       segment index and unit time of every query time, with the time checks (finite; inside
//       [t0 - slack, t_max + slack] when `check`) in the same pass;
//   lie_retract(group, delta, base?) -> knots          X_n = Exp(delta_n) X̄_n (X̄ absent: Exp(delta_n))
//   lie_retract_backward(group, delta, knots, grad) -> grad_delta
//   lie_differences(group, knots) -> differences       d_n = Log(X_n^-1 X_{n+1})
//   lie_check(group, knots) -> (4,) float64            [non-finite entries, max |R^T R - I|, min det R,
//                                                       max |last row - [0 .. 0 1]|] (the last 0 for SO(n))
//
// Layout as in ops.cpp: knots (Bk, N, n, n), tangents (Bk, N, D), contiguous CPU float32/float64.
// Every size is checked before any data is read; a bad argument raises a RuntimeError naming it, a
// bad time a ValueError (the Python layer re-raises the latter with the message of its own checks).
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <optional>
#include <tuple>

#include "common.h"
#include "groups.h"
#include "parallel.h"

namespace torchspline {
namespace native {
namespace {

constexpr int64_t kKnotBlock = 512;  // knots per block of work

// (Bk, N) of a contiguous (Bk, N, n, n) knot tensor in `dtype`, or a RuntimeError naming `name`.
std::pair<int64_t, int64_t> check_knot_tensor(const Tensor& x, int n, at::ScalarType dtype, const char* op, const char* name) {
  check_cpu_float(x, dtype, name);
  TORCH_CHECK(x.dim() == 4 && x.size(2) == n && x.size(3) == n && x.is_contiguous(), "torchspline::", op, ": ", name,
              " must be contiguous (Bk, N, ", n, ", ", n, "), got ", x.sizes(), x.is_contiguous() ? "" : " (not contiguous)");
  return {x.size(0), x.size(1)};
}

void check_tangents(const Tensor& x, int64_t Bk, int64_t N, int D, at::ScalarType dtype, const char* op, const char* name) {
  check_cpu_float(x, dtype, name);
  TORCH_CHECK(x.dim() == 3 && x.size(0) == Bk && x.size(1) == N && x.size(2) == D && x.is_contiguous(), "torchspline::", op, ": ",
              name, " must be contiguous (Bk, N, D) = (", Bk, ", ", N, ", ", D, "), got ", x.sizes(),
              x.is_contiguous() ? "" : " (not contiguous)");
}

// f(i) for i in [0, count), in blocks over torch's intra-op threads.
template <class F>
void for_each_knot(int64_t count, F&& f) {
  run_blocks((count + kKnotBlock - 1) / kKnotBlock, [&](int64_t, int64_t block) {
    for (int64_t i = block * kKnotBlock, end = std::min(count, i + kKnotBlock); i < end; ++i) f(i);
  });
}

// ---- query location -----------------------------------------------------------------------------
// s = (t - t0) / dt in the times' dtype, start = clamp(floor(s), 0, N - k), u = clamp(s - start, 0, 1):
// the same operations, in the same precision, as TimeGrid.segment_start / normalized_time.
template <typename T>
std::tuple<Tensor, Tensor> locate_impl(const Tensor& times, double t0, double dt, int64_t last, double low, double high, bool check) {
  const Tensor t = times.contiguous();
  const int64_t count = t.numel();
  Tensor start = at::empty(t.sizes(), t.options().dtype(at::kLong));
  Tensor u = at::empty(t.sizes(), t.options());
  const T* tp = t.data_ptr<T>();
  int64_t* sp = start.data_ptr<int64_t>();
  T* up = u.data_ptr<T>();
  const T t0_ = static_cast<T>(t0), dt_ = static_cast<T>(dt), last_ = static_cast<T>(last);
  std::atomic<int64_t> nonfinite{0}, outside{0};
  for_each_knot(count, [&](int64_t i) {
    const T x = tp[i];
    if (!std::isfinite(x)) {  // counted, and given a valid segment so that nothing reads out of range
      nonfinite.fetch_add(1, std::memory_order_relaxed);
      sp[i] = 0, up[i] = T(0);
      return;
    }
    if (check && (static_cast<double>(x) < low || static_cast<double>(x) > high)) outside.fetch_add(1, std::memory_order_relaxed);
    const T s = (x - t0_) / dt_;
    const T first = std::min(std::max(std::floor(s), T(0)), last_);
    sp[i] = static_cast<int64_t>(first);
    up[i] = std::min(std::max(s - first, T(0)), T(1));
  });
  TORCH_CHECK_VALUE(nonfinite.load() == 0, "query times t contains ", nonfinite.load(), " non-finite values");
  TORCH_CHECK_VALUE(outside.load() == 0, "query times must lie in [t0, t_max]: ", outside.load(), " outside [", low, ", ", high, "]");
  return {start, u};
}

}  // namespace

std::tuple<Tensor, Tensor> locate(const Tensor& t, double t0, double dt, int64_t num_knots, int64_t order, double t_max, double slack,
                                  bool check) {
  TORCH_CHECK(t.device().is_cpu() && (t.scalar_type() == at::kDouble || t.scalar_type() == at::kFloat),
              "torchspline::locate: t must be a float32 or float64 CPU tensor, got ", t.scalar_type(), " on ", t.device());
  TORCH_CHECK(order >= 2 && num_knots >= order, "torchspline::locate: ", num_knots, " knots, order ", order);
  TORCH_CHECK(std::isfinite(dt) && dt > 0 && std::isfinite(t0), "torchspline::locate: dt must be positive and t0 finite");
  const double low = t0 - slack, high = t_max + slack;
  if (t.scalar_type() == at::kDouble) return locate_impl<double>(t, t0, dt, num_knots - order, low, high, check);
  return locate_impl<float>(t, t0, dt, num_knots - order, low, high, check);
}

namespace {

// ---- per-knot group operations -------------------------------------------------------------------
template <class G, typename T>
Tensor retract_impl(const Tensor& delta, const std::optional<Tensor>& base) {
  constexpr int D = G::D, n = G::N, C = G::C;
  check_cpu_float(delta, delta.scalar_type(), "delta");
  TORCH_CHECK(delta.dim() == 3 && delta.size(2) == D && delta.is_contiguous(), "torchspline::lie_retract: delta must be contiguous (Bk, N, ",
              D, "), got ", delta.sizes());
  const int64_t Bk = delta.size(0), N = delta.size(1);
  const bool has_base = base.has_value() && base->defined();
  if (has_base) {
    const auto [bb, bn] = check_knot_tensor(*base, n, delta.scalar_type(), "lie_retract", "base");
    TORCH_CHECK(bb == Bk && bn == N, "torchspline::lie_retract: base ", base->sizes(), " does not match delta ", delta.sizes());
  }
  Tensor out = at::empty({Bk, N, n, n}, delta.options());
  const T* dp = delta.data_ptr<T>();
  const T* bp = has_base ? base->data_ptr<T>() : nullptr;
  T* op = out.data_ptr<T>();
  for_each_knot(checked_mul(Bk, N, "Bk · N"), [&](int64_t i) {
    T A[C], X[C];
    G::exp(dp + i * D, A);
    if (bp) {
      G::compose(A, bp + i * n * n, X);
      G::write_matrix(X, op + i * n * n);
    } else {
      G::write_matrix(A, op + i * n * n);
    }
  });
  return out;
}

// X = Exp(delta) X̄ moves by the left step J_l(delta) h for delta + h, so the cotangent of delta is
// J_l(delta)^T l = J_r(-delta)^T l, with l = Adj_{X^-1}^T (the right cotangent of X) the left one.
template <class G, typename T>
Tensor retract_backward_impl(const Tensor& delta, const Tensor& knots, const Tensor& grad) {
  constexpr int D = G::D, n = G::N;
  const auto dtype = delta.scalar_type();
  const auto [Bk, N] = check_knot_tensor(knots, n, dtype, "lie_retract_backward", "knots");
  check_tangents(delta, Bk, N, D, dtype, "lie_retract_backward", "delta");
  check_cpu_float(grad, dtype, "grad");
  TORCH_CHECK(grad.sizes() == knots.sizes(), "torchspline::lie_retract_backward: grad ", grad.sizes(), " must be shaped like knots ",
              knots.sizes());
  const Tensor g = grad.contiguous();
  Tensor out = at::empty({Bk, N, D}, delta.options());
  const T* dp = delta.data_ptr<T>();
  const T* xp = knots.data_ptr<T>();
  const T* gp = g.data_ptr<T>();
  T* op = out.data_ptr<T>();
  for_each_knot(checked_mul(Bk, N, "Bk · N"), [&](int64_t i) {
    T right[D], left[D], minus[D];
    G::right_tangent_gradient(xp + i * n * n, gp + i * n * n, right);
    G::inverse_adjoint_transpose_apply(xp + i * n * n, right, left);
    for (int c = 0; c < D; ++c) minus[c] = -dp[i * D + c];
    G::right_jacobian_transpose_apply(minus, left, op + i * D);
  });
  return out;
}

template <class G, typename T>
Tensor differences_impl(const Tensor& knots) {
  constexpr int D = G::D, n = G::N, C = G::C;
  const auto [Bk, N] = check_knot_tensor(knots, n, knots.scalar_type(), "lie_differences", "knots");
  TORCH_CHECK(N >= 1, "torchspline::lie_differences: no knots");
  Tensor out = at::empty({Bk, N - 1, D}, knots.options());
  const T* xp = knots.data_ptr<T>();
  T* op = out.data_ptr<T>();
  for_each_knot(checked_mul(Bk, N - 1, "Bk · (N - 1)"), [&](int64_t i) {
    const int64_t kb = i / (N - 1), m = i - kb * (N - 1);
    const T* Xm = xp + (kb * N + m) * n * n;
    T inv[C], rel[C];
    G::inverse(Xm, inv);
    G::compose(inv, Xm + n * n, rel);
    G::log(rel, op + i * D);
  });
  return out;
}

template <int n, typename T>
double determinant(const T* R, int stride) {
  auto r = [&](int i, int j) { return static_cast<double>(R[i * stride + j]); };
  if (n == 2) return r(0, 0) * r(1, 1) - r(0, 1) * r(1, 0);
  return (r(0, 1) * r(1, 2) - r(0, 2) * r(1, 1)) * r(2, 0) + (r(0, 2) * r(1, 0) - r(0, 0) * r(1, 2)) * r(2, 1) +
         (r(0, 0) * r(1, 1) - r(0, 1) * r(1, 0)) * r(2, 2);
}

// The knot value checks in one pass (see the file comment); a NaN entry counts as non-finite and
// leaves the other three as computed over the finite matrices.
template <class G, typename T>
Tensor check_impl(const Tensor& knots) {
  constexpr int n = G::N;
  constexpr bool has_last_row = G::C < n * n;  // SE(n): [[R, p], [0, 1]]
  constexpr int r = has_last_row ? n - 1 : n;
  const auto [Bk, N] = check_knot_tensor(knots, n, knots.scalar_type(), "lie_check", "knots");
  const T* xp = knots.data_ptr<T>();
  const int64_t count = checked_mul(Bk, N, "Bk · N");
  int64_t nonfinite = 0;
  double ortho = 0, det_min = std::numeric_limits<double>::infinity(), last_row = 0;
  for (int64_t i = 0; i < count; ++i) {  // a few flops per knot: one thread keeps it simple and exact
    const T* X = xp + i * n * n;
    bool finite = true;
    for (int e = 0; e < n * n; ++e) finite = finite && std::isfinite(X[e]);
    if (!finite) {
      ++nonfinite;
      continue;
    }
    for (int a = 0; a < r; ++a)
      for (int b = 0; b < r; ++b) {
        double s = a == b ? -1.0 : 0.0;
        for (int c = 0; c < r; ++c) s += static_cast<double>(X[c * n + a]) * X[c * n + b];
        ortho = std::max(ortho, std::abs(s));
      }
    det_min = std::min(det_min, determinant<r>(X, n));
    if (has_last_row)
      for (int j = 0; j < n; ++j) last_row = std::max(last_row, std::abs(static_cast<double>(X[r * n + j]) - (j == r ? 1.0 : 0.0)));
  }
  Tensor out = at::empty({4}, knots.options().dtype(at::kDouble));
  double* op = out.data_ptr<double>();
  op[0] = static_cast<double>(nonfinite), op[1] = ortho, op[2] = count ? det_min : 1.0, op[3] = last_row;
  return out;
}

template <class G> struct RetractOp { static constexpr auto fn = &retract_impl<G, typename ScalarOf<G>::type>; };
template <class G> struct RetractBackwardOp { static constexpr auto fn = &retract_backward_impl<G, typename ScalarOf<G>::type>; };
template <class G> struct DifferencesOp { static constexpr auto fn = &differences_impl<G, typename ScalarOf<G>::type>; };
template <class G> struct CheckOp { static constexpr auto fn = &check_impl<G, typename ScalarOf<G>::type>; };

}  // namespace

Tensor lie_retract(int64_t group, const Tensor& delta, const std::optional<Tensor>& base) {
  return dispatch_group<RetractOp>(group, delta.scalar_type())(delta, base);
}

Tensor lie_retract_backward(int64_t group, const Tensor& delta, const Tensor& knots, const Tensor& grad) {
  return dispatch_group<RetractBackwardOp>(group, delta.scalar_type())(delta, knots, grad);
}

Tensor lie_differences(int64_t group, const Tensor& knots) {
  return dispatch_group<DifferencesOp>(group, knots.scalar_type())(knots);
}

Tensor lie_check(int64_t group, const Tensor& knots) { return dispatch_group<CheckOp>(group, knots.scalar_type())(knots); }

TORCH_LIBRARY_IMPL(torchspline, CPU, m) {
  m.impl("locate", &locate);
  m.impl("lie_retract", &lie_retract);
  m.impl("lie_retract_backward", &lie_retract_backward);
  m.impl("lie_differences", &lie_differences);
  m.impl("lie_check", &lie_check);
}

}  // namespace native
}  // namespace torchspline
