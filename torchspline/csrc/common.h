// What the operator files share: group ids and their dispatch, and the checks of every tensor
// argument (CPU, dtype) and of size products (overflow).
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/safe_numerics.h>

#include <optional>
#include <tuple>
#include <vector>

#include "groups.h"

namespace torchspline {
namespace native {

using at::Tensor;

enum GroupId : int64_t { kSO3 = 0, kSE3 = 1, kSO2 = 2, kSE2 = 3 };

// a · b, or a RuntimeError naming the product (sizes of the arguments, so never negative here).
inline int64_t checked_mul(int64_t a, int64_t b, const char* what) {
  int64_t out = 0;
  TORCH_CHECK(!c10::mul_overflows(a, b, &out), "torchspline native kernels: ", what, " = ", a, " · ", b, " overflows int64");
  return out;
}

inline void check_cpu_float(const Tensor& x, at::ScalarType dtype, const char* name) {
  TORCH_CHECK(x.device().is_cpu(), "torchspline native kernels: ", name, " must be on the CPU (other devices use the torch kernels)");
  TORCH_CHECK(x.scalar_type() == dtype, "torchspline native kernels: ", name, " must be ", dtype, ", got ", x.scalar_type());
}

template <template <typename> class Op>
auto dispatch_group(int64_t group, at::ScalarType dtype) {
  TORCH_CHECK(dtype == at::kDouble || dtype == at::kFloat, "torchspline native kernels: float32 or float64 only, got ", dtype);
  const bool f64 = dtype == at::kDouble;
  switch (group) {
    case kSO3: return f64 ? Op<SO3<double>>::fn : Op<SO3<float>>::fn;
    case kSE3: return f64 ? Op<SE3<double>>::fn : Op<SE3<float>>::fn;
    case kSO2: return f64 ? Op<SO2<double>>::fn : Op<SO2<float>>::fn;
    case kSE2: return f64 ? Op<SE2<double>>::fn : Op<SE2<float>>::fn;
    default: break;
  }
  TORCH_CHECK(false, "torchspline native kernels: unknown group id ", group);
  return Op<SO3<double>>::fn;  // not reached
}

template <class G> struct ScalarOf;
template <template <typename> class GT, typename T> struct ScalarOf<GT<T>> { using type = T; };

// The operators' CPU kernels, for the Python module's direct bindings (bindings.cpp): ops.cpp …
std::vector<Tensor> lie_forward(int64_t group, const Tensor& knots, const Tensor& differences, const Tensor& start, const Tensor& u,
                                const Tensor& coefficients, int64_t derivatives, int64_t batch, const Tensor& knot_map,
                                const Tensor& time_map);
std::tuple<Tensor, Tensor> lie_backward(int64_t group, const Tensor& knots, const Tensor& differences, const Tensor& start,
                                        const Tensor& u, const Tensor& coefficients, int64_t top,
                                        const std::optional<Tensor>& grad_value, const std::optional<Tensor>& grad_velocity,
                                        const std::optional<Tensor>& grad_acceleration, const std::optional<Tensor>& grad_jerk,
                                        bool need_u, bool need_knots, int64_t batch, const Tensor& knot_map, const Tensor& time_map);
std::vector<Tensor> rd_forward(const Tensor& points, const Tensor& start, const Tensor& u, const Tensor& coefficients,
                               int64_t derivatives, int64_t batch, const Tensor& knot_map, const Tensor& time_map);
std::tuple<Tensor, Tensor> rd_backward(const Tensor& points, const Tensor& start, const Tensor& u, const Tensor& coefficients,
                                       int64_t top, const std::vector<std::optional<Tensor>>& grads, bool need_u, bool need_knots,
                                       int64_t batch, const Tensor& knot_map, const Tensor& time_map);
// … and knot_ops.cpp.
std::tuple<Tensor, Tensor> locate(const Tensor& t, double t0, double dt, int64_t num_knots, int64_t order, double t_max, double slack,
                                  bool check);
Tensor lie_retract(int64_t group, const Tensor& delta, const std::optional<Tensor>& base);
Tensor lie_retract_backward(int64_t group, const Tensor& delta, const Tensor& knots, const Tensor& grad);
Tensor lie_differences(int64_t group, const Tensor& knots);
Tensor lie_check(int64_t group, const Tensor& knots);

}  // namespace native
}  // namespace torchspline
