// torch custom operator torchspline::normal_add: adds one residual block's Jᵀ W J and Jᵀ W r to
// the block-banded normal equations of torchspline/estimation/normal_equations.py, in place.
//
// Layout (float64, contiguous): band (kD, N·D) in LAPACK's lower band layout (band[i − j, j] = A[i, j]),
// B (N·D, E), C (E, E), g_knots (N·D), g_extra (E); per residual: start (M,) its first knot,
// J (M, k, m, D) its knot blocks, Je (M, m, E) its extra-parameter Jacobian (empty when E = 0),
// r (M, m), W (1 or M, m, m) symmetric. columns: the local columns j·D + d (increasing) that are
// not zero for every residual — e.g. a gyroscope on an SO(3)×R³ spline never touches the
// translation tangents — so that only their products are formed; empty: found by a scan of J.
//
// The arithmetic and the threads are those of normal_accumulate.h (shared with the fused residual
// kernels): only the products of the active columns, residuals of one segment summed before they
// touch the band, per-thread windows added in a fixed order (the same results from run to run).
//
// Bad input raises a RuntimeError naming the argument before anything is read or written: dtypes,
// devices, shapes (k ≥ 1, D ≥ 1, k·D without overflow), every start in 0 … N − k (tested as
// s ≤ N − k, which cannot overflow), the given columns, and no output overlapping another output
// or an input (tests/reliability/test_native_bounds.py).
#include <ATen/MemoryOverlap.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/zeros.h>
#include <c10/util/safe_numerics.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <tuple>
#include <type_traits>
#include <vector>

#include "normal_accumulate.h"

namespace torchspline {
namespace native {
namespace {

using at::Tensor;

void check_f64(const Tensor& x, int64_t dim, const char* name, const char* op = "normal_add") {
  TORCH_CHECK(x.device().is_cpu(), "torchspline ", op, ": ", name, " must be on the CPU");
  TORCH_CHECK(x.scalar_type() == at::kDouble, "torchspline ", op, ": ", name, " must be float64, got ", x.scalar_type());
  TORCH_CHECK(x.dim() == dim, "torchspline ", op, ": ", name, " must have ", dim, " dimensions, got ", x.dim());
  TORCH_CHECK(x.is_contiguous(), "torchspline ", op, ": ", name, " must be contiguous");
}

void check_long_vector(const Tensor& x, const char* name) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == at::kLong && x.dim() == 1 && x.is_contiguous(), "torchspline normal_add: ", name,
              " must be a contiguous CPU long vector, got ", x.scalar_type(), " ", x.sizes(), " on ", x.device());
}

// a · b of sizes (never negative here), or a RuntimeError naming the product.
int64_t checked_mul(int64_t a, int64_t b, const char* what) {
  int64_t out = 0;
  TORCH_CHECK(!c10::mul_overflows(a, b, &out), "torchspline normal_add: ", what, " = ", a, " · ", b, " overflows int64");
  return out;
}

// The outputs are written in place while the inputs are read: no output may share memory with
// another output (the sums would be added twice, or into each other) or with an input (read after
// it is written). Exact for contiguous tensors (ATen's overlap test of their storage ranges).
void check_no_overlap(const Tensor* const* outputs, const char* const* output_names, int n_out, const Tensor* const* inputs,
                      const char* const* input_names, int n_in) {
  for (int i = 0; i < n_out; ++i) {
    for (int j = i + 1; j < n_out; ++j)
      TORCH_CHECK(at::get_overlap_status(*outputs[i], *outputs[j]) == at::MemOverlapStatus::No, "torchspline normal_add: the outputs ",
                  output_names[i], " and ", output_names[j], " overlap in memory (each output must be a tensor of its own: clone() one)");
    for (int j = 0; j < n_in; ++j)
      TORCH_CHECK(at::get_overlap_status(*outputs[i], *inputs[j]) == at::MemOverlapStatus::No, "torchspline normal_add: the output ",
                  output_names[i], " and the input ", input_names[j], " overlap in memory (clone() the input)");
  }
}

void normal_add(Tensor band, Tensor B, Tensor C, Tensor g_knots, Tensor g_extra, const Tensor& start, const Tensor& J,
                const Tensor& Je, const Tensor& r, const Tensor& W, const Tensor& columns) {
  check_f64(band, 2, "band");
  check_f64(B, 2, "B");
  check_f64(C, 2, "C");
  check_f64(g_knots, 1, "g_knots");
  check_f64(g_extra, 1, "g_extra");
  check_f64(J, 4, "J");
  check_f64(r, 2, "r");
  check_f64(W, 3, "W");
  check_long_vector(start, "start");
  check_long_vector(columns, "columns");
  const int64_t M = J.size(0), k = J.size(1), m = J.size(2), D = J.size(3);
  TORCH_CHECK(k >= 1 && D >= 1, "torchspline normal_add: J must be (M, k, m, D) with the order k ≥ 1 and the tangent size D ≥ 1, got k = ", k,
              ", D = ", D);
  const int64_t kD = checked_mul(k, D, "J (M, k, m, D): k·D");
  const int64_t n = band.size(1), E = C.size(0);
  TORCH_CHECK(band.size(0) == kD && n % D == 0, "torchspline normal_add: band must be (k·D, N·D) = (", kD, ", N·", D, "), got ", band.sizes());
  TORCH_CHECK(B.size(0) == n && B.size(1) == E && C.size(1) == E && g_knots.size(0) == n && g_extra.size(0) == E,
              "torchspline normal_add: B (N·D, E), C (E, E), g_knots (N·D,), g_extra (E,) must match the band's N·D = ", n, " and E = C.size(0) = ",
              E, ", got B ", B.sizes(), ", C ", C.sizes(), ", g_knots ", g_knots.sizes(), ", g_extra ", g_extra.sizes());
  TORCH_CHECK(start.size(0) == M && r.size(0) == M && r.size(1) == m, "torchspline normal_add: start (M,) and r (M, m) must match J (M, k, m, D) = ",
              J.sizes(), ", got start ", start.sizes(), ", r ", r.sizes());
  TORCH_CHECK((W.size(0) == 1 || W.size(0) == M) && W.size(1) == m && W.size(2) == m, "torchspline normal_add: W must be (1 or M, m, m) with M = ", M,
              ", m = ", m, ", got ", W.sizes());
  const bool extra = E > 0 && Je.numel() > 0;
  if (extra) {
    check_f64(Je, 3, "Je");
    TORCH_CHECK(Je.size(0) == M && Je.size(1) == m && Je.size(2) == E, "torchspline normal_add: Je must be (M, m, E) = (", M, ", ", m, ", ", E,
                "), got ", Je.sizes());
  }
  {
    const Tensor* outputs[] = {&band, &B, &C, &g_knots, &g_extra};
    const char* output_names[] = {"band", "B", "C", "g_knots", "g_extra"};
    const Tensor* inputs[] = {&start, &J, &r, &W, &columns, &Je};  // Je last: read only with extra parameters
    const char* input_names[] = {"start", "J", "r", "W", "columns", "Je"};
    check_no_overlap(outputs, output_names, 5, inputs, input_names, extra ? 6 : 5);
  }
  const int64_t N = n / D;
  const int64_t* s = start.data_ptr<int64_t>();
  // Overflow-safe: N - k (not s + k, which wraps for a start near INT64_MAX), after N ≥ k.
  TORCH_CHECK(M == 0 || N >= k, "torchspline normal_add: the band has N = ", N, " knots, fewer than the order k = ", k,
              ": no residual fits");
  for (int64_t i = 0; i < M; ++i)
    TORCH_CHECK(s[i] >= 0 && s[i] <= N - k, "torchspline normal_add: residual ", i, " starts at knot ", s[i], ", outside 0 … ", N - k);
  const int64_t* given = columns.data_ptr<int64_t>();
  for (int64_t a = 0; a < columns.size(0); ++a)
    TORCH_CHECK(given[a] >= 0 && given[a] < kD && (a == 0 || given[a] > given[a - 1]),
                "torchspline normal_add: columns must be increasing in [0, k·D) = [0, ", kD, "), entry ", a, " is ", given[a]);
  if (M == 0 || m == 0) return;  // nothing to add (and no J entries to scan)
  // Every size product below is at most one of the tensors' sizes (validated above, M ≥ 1): the
  // local nc·m ≤ k·D·m ≤ J.numel(), nc·nc ≤ kD·kD ≤ band.numel() (N·D ≥ k·D), nc·E ≤ B.numel(),
  // and the windows' kD·(knots·D) ≤ band.numel(), (knots·D)·E ≤ B.numel(), as a window's knots ≤ N
  // once the starts are in range.

  // The active columns: given, or (columns empty) those with a nonzero entry in some residual —
  // a scan that stops at the first nonzero, so it reads the structurally zero columns only.
  std::vector<int64_t> active;
  if (columns.numel()) {
    active.assign(given, given + columns.size(0));
  } else {
    const double* Jq = J.data_ptr<double>();
    for (int64_t j = 0; j < k; ++j)
      for (int64_t d = 0; d < D; ++d) {
        bool used = false;
        for (int64_t i = 0; i < M && !used; ++i)
          for (int64_t c = 0; c < m && !used; ++c) used = Jq[((i * k + j) * m + c) * D + d] != 0.0;
        if (used) active.push_back(j * D + d);
      }
  }
  const int64_t nc = static_cast<int64_t>(active.size());
  const int64_t* col = active.data();

  const double* Jp = J.data_ptr<double>();
  const double* Jep = extra ? Je.data_ptr<double>() : nullptr;
  const double* rp = r.data_ptr<double>();
  const double* Wp = W.data_ptr<double>();
  const bool shared_W = W.size(0) == 1;
  std::vector<int64_t> extras;
  for (int64_t e = 0; e < (extra ? E : 0); ++e) extras.push_back(e);
  const NormalOutputs out{band.data_ptr<double>(), B.data_ptr<double>(), C.data_ptr<double>(), g_knots.data_ptr<double>(),
                          g_extra.data_ptr<double>(), n, E};
  const int64_t participants = participants_for(M / kResidualsPerParticipant + 1);
  accumulate_normal_any(out, s, M, k, D, m, active, extras, participants,
                        [&](int64_t, int64_t i, double* L, double* Jei, double* ri, double* Wi) {
                          const double* Ji = Jp + i * kD * m;  // (k, m, D)
                          for (int64_t a = 0; a < nc; ++a) {
                            const int64_t j = col[a] / D, d = col[a] % D;
                            for (int64_t c = 0; c < m; ++c) L[c * nc + a] = Ji[(j * m + c) * D + d];
                          }
                          std::copy(rp + i * m, rp + (i + 1) * m, ri);
                          const double* Wsrc = Wp + (shared_W ? 0 : i * m * m);
                          std::copy(Wsrc, Wsrc + m * m, Wi);
                          if (extra) std::copy(Jep + i * m * E, Jep + (i + 1) * m * E, Jei);
                        });
}

// ---- the banded Cholesky factorization and solve of the knot block ------------------------------
// The knot block A (n × n, lower bandwidth kd) of BandedNormalEquations, given in LAPACK's lower
// band layout band (kd + 1, n) (band[o, j] = A[j + o, j]), is factorized as A = L Lᵀ into the
// column layout factor (n, kd + 1) (factor[j, o] = L[j + o, j]), in which both the factorization's
// update and the substitutions run along contiguous rows — vectorized, unlike LAPACK's pbtrf/pbtrs
// on this narrow band (measured on 74,000 unknowns of bandwidth 29: factorization 55 → ~10 ms, 15
// right-hand sides 80 → ~15 ms). Returns (factor, info): info −1 on success, else the first column
// j whose pivot was not positive (A is not positive definite; factor is then incomplete).
std::tuple<Tensor, int64_t> band_cholesky(const Tensor& band) {
  check_f64(band, 2, "band", "band_cholesky");
  const int64_t w = band.size(0), n = band.size(1);
  TORCH_CHECK(w >= 1, "torchspline band_cholesky: band must have at least one row (the diagonal)");
  const int64_t kd = w - 1;
  Tensor factor = at::zeros({n, w}, band.options());
  const double* b = band.data_ptr<double>();
  double* f = factor.data_ptr<double>();
  for (int64_t o = 0; o < w; ++o)
    for (int64_t j = 0; j + o < n; ++j) f[j * w + o] = b[o * n + j];
  std::vector<double> l(w);  // column j of L (a copy: the updates below then cannot alias it)
  for (int64_t j = 0; j < n; ++j) {
    double* col = f + j * w;
    const double d = col[0];
    if (!(d > 0.0) || !std::isfinite(d)) return {factor, j};
    const double root = std::sqrt(d), inv = 1.0 / root;
    col[0] = root;
    const int64_t reach = std::min(kd, n - 1 - j);
    for (int64_t o = 1; o <= reach; ++o) l[o] = col[o] *= inv;
    // A[j + q, j + p] −= L[j + q, j] L[j + p, j] for 1 ≤ p ≤ q ≤ reach: row p of the trailing block.
    const double* __restrict__ lc = l.data();
    for (int64_t p = 1; p <= reach; ++p) {
      double* __restrict__ next = f + (j + p) * w - p;  // next[q] is A[j + q, j + p]
      const double lp = lc[p];
      for (int64_t q = p; q <= reach; ++q) next[q] -= lc[q] * lp;
    }
  }
  return {factor, -1};
}

// X = A⁻¹ Y for the factor of band_cholesky and Y (n, P): L Z = Y forward, then Lᵀ X = Z backward;
// `passes` 1: the forward substitution only (Z = L⁻¹ Y), 2: the backward one only (X = L⁻ᵀ Y), 3: both.
Tensor band_cholesky_solve(const Tensor& factor, const Tensor& rhs, int64_t passes) {
  check_f64(factor, 2, "factor", "band_cholesky_solve");
  check_f64(rhs, 2, "rhs", "band_cholesky_solve");
  const int64_t n = factor.size(0), w = factor.size(1), P = rhs.size(1);
  TORCH_CHECK(w >= 1 && rhs.size(0) == n, "torchspline band_cholesky_solve: rhs must be (n, P) with n = ", n, " (the factor's rows), got ",
              rhs.sizes());
  TORCH_CHECK(passes >= 1 && passes <= 3, "torchspline band_cholesky_solve: passes must be 1, 2 or 3, got ", passes);
  const int64_t kd = w - 1;
  Tensor x = rhs.clone();
  const double* f = factor.data_ptr<double>();
  double* X = x.data_ptr<double>();
  std::vector<double> buffer(P);
  double* __restrict__ t = buffer.data();
  for (int64_t j = 0; j < ((passes & 1) ? n : 0); ++j) {  // forward: z_j = (y_j − Σ_{i<j} L[j, i] z_i) / L[j, j], pushed to the rows below
    const double* col = f + j * w;
    double* xj = X + j * P;
    const double inv = 1.0 / col[0];
    for (int64_t c = 0; c < P; ++c) t[c] = xj[c] *= inv;
    const int64_t reach = std::min(kd, n - 1 - j);
    for (int64_t o = 1; o <= reach; ++o) {
      double* __restrict__ xi = X + (j + o) * P;
      const double l = col[o];
      for (int64_t c = 0; c < P; ++c) xi[c] -= l * t[c];
    }
  }
  for (int64_t j = (passes & 2) ? n - 1 : -1; j >= 0; --j) {  // backward: x_j = (z_j − Σ_{i>j} L[i, j] x_i) / L[j, j]
    const double* col = f + j * w;
    double* xj = X + j * P;
    for (int64_t c = 0; c < P; ++c) t[c] = xj[c];
    const int64_t reach = std::min(kd, n - 1 - j);
    for (int64_t o = 1; o <= reach; ++o) {
      const double* __restrict__ xi = X + (j + o) * P;
      const double l = col[o];
      for (int64_t c = 0; c < P; ++c) t[c] -= l * xi[c];
    }
    const double inv = 1.0 / col[0];
    for (int64_t c = 0; c < P; ++c) xj[c] = t[c] * inv;
  }
  return x;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(torchspline, m) {
  m.def(
      "normal_add(Tensor(a!) band, Tensor(b!) B, Tensor(c!) C, Tensor(d!) g_knots, Tensor(e!) g_extra, Tensor start, "
      "Tensor J, Tensor Je, Tensor r, Tensor W, Tensor columns) -> ()");
  m.def("band_cholesky(Tensor band) -> (Tensor, int)");
  m.def("band_cholesky_solve(Tensor factor, Tensor rhs, int passes=3) -> Tensor");
}

TORCH_LIBRARY_IMPL(torchspline, CPU, m) {
  m.impl("normal_add", &normal_add);
  m.impl("band_cholesky", &band_cholesky);
  m.impl("band_cholesky_solve", &band_cholesky_solve);
}

}  // namespace native
}  // namespace torchspline
