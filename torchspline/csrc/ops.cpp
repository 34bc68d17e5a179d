// torch custom operators torchspline::lie_forward / lie_backward / lie_jacobians / rd_forward /
// rd_backward: the native CPU kernels behind ts.set_kernels("native") (torchspline/splines/_native.py).
//
// Layout: knots (Bk, N, n, n) or points (Bk, N, d) and knot differences (Bk, N-1, D), contiguous;
// segment indices and unit times (Bq, M); outputs (batch, M, ...). Output batch entry b reads the
// knots of knot_batch[b] and the times of time_batch[b]; an empty map means b itself, or 0 when that
// side has a single batch entry (shared times, shared knots).
//
// Threads: one parallel region per phase (per call: one for a forward, two for a backward), over
// blocks of queries that the threads take from a shared counter, so a thread that the OS deschedules
// (another process on the machine) delays its current block only, not a static share of the call.
// The exception is a backward whose queries of one trajectory are spread over the threads: there
// each thread sums a fixed share into its own accumulator, so that results are bit-identical from
// run to run. Small calls (below one block) run on the calling thread with no region at all.
// Within a block, the forward and backward take the queries kLanes at a time (LaneBlock, lanes.h).
//
// Bad input raises a RuntimeError naming the argument, before any query runs: devices, dtypes and
// shapes of every tensor (the pullback's (Bk, N-1, D, D) included), `batch` tied to the tensors
// (check_queries), batch · M · per checked for overflow, segment indices in range. A raw call that
// autograd would record is refused (refuse_recorded_calls). The fake (Meta) kernels in
// splines/_native.py check devices and dtypes the same way. Regressions:
// tests/reliability/test_native_bounds.py.
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/core/stack.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <c10/core/DispatchKeySet.h>
#include <c10/core/GradMode.h>
#include <c10/util/safe_numerics.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <optional>
#include <string>
#include <vector>

#include "common.h"
#include "groups.h"
#include "lie_kernel.h"
#include "parallel.h"

namespace torchspline {
namespace native {
namespace {

using at::Tensor;

constexpr int64_t kBlock = 256;  // queries per block of work

// Which knot / time batch entry output batch entry b uses.
struct BatchMap {
  const int64_t* map = nullptr;
  int64_t size = 1;
  int64_t operator()(int64_t b) const { return map ? map[b] : (size == 1 ? 0 : b); }
  bool identity(int64_t batch) const { return map == nullptr && size == batch; }
};

// `name`: the map argument (knot_batch, time_batch); `side`: where its batch size comes from.
BatchMap batch_map(const Tensor& map, int64_t size, int64_t batch, const char* name, const char* what, const char* side) {
  BatchMap m;
  m.size = size;
  if (map.numel()) {
    TORCH_CHECK(map.device().is_cpu() && map.scalar_type() == at::kLong && map.dim() == 1 && map.size(0) == batch && map.is_contiguous(),
                "torchspline native kernels: the ", name, " map must be a contiguous CPU long tensor of length batch = ", batch,
                ", got ", map.scalar_type(), " ", map.sizes(), " on ", map.device());
    m.map = map.data_ptr<int64_t>();
    for (int64_t b = 0; b < batch; ++b)
      TORCH_CHECK(m.map[b] >= 0 && m.map[b] < size, "torchspline native kernels: ", name, " map entry out of range: entry ", b,
                  " is ", m.map[b], ", outside [0, ", size, ") (", side, ")");
  } else {
    TORCH_CHECK(size == 1 || size == batch, "torchspline native kernels: ", what, " batch ", size, " (", side,
                ") does not match the output batch ", batch, " (without a ", name, " map it must be 1 or batch)");
  }
  return m;
}

struct Queries {
  const int64_t* start;
  int64_t M, batch, total;  // total = batch · M queries
  BatchMap knots, times;
};

// batch is tied to the tensors: with a map, the map's length; without maps, the knot batch or the
// time batch (each 1 or batch, so the larger of the two but for an empty batch); and batch · M
// fits in int64. An unbacked batch would otherwise run batch · M queries over one knot and time
// entry (a hang), or wrap the cotangent size checks around.
Queries check_queries(const Tensor& start, const Tensor& u, int64_t knot_batch, int64_t batch, const Tensor& knot_map,
                      const Tensor& time_map, const char* knots_name) {
  TORCH_CHECK(start.dim() == 2 && start.scalar_type() == at::kLong && start.is_contiguous() && start.device().is_cpu(),
              "torchspline native kernels: start must be a contiguous CPU long tensor (Bq, M), got ", start.scalar_type(), " ",
              start.sizes(), " on ", start.device());
  TORCH_CHECK(u.sizes() == start.sizes() && u.is_contiguous(), "torchspline native kernels: u must be contiguous, shaped like start ",
              start.sizes(), ", got ", u.sizes());
  TORCH_CHECK(batch >= 0, "torchspline native kernels: negative batch ", batch);
  const std::string knot_side = std::string(knots_name) + ".size(0)";
  Queries q;
  q.start = start.data_ptr<int64_t>();
  q.M = start.size(1);
  q.batch = batch;
  q.knots = batch_map(knot_map, knot_batch, batch, "knot_batch", "knot", knot_side.c_str());
  q.times = batch_map(time_map, start.size(0), batch, "time_batch", "time", "start.size(0)");
  if (!knot_map.numel() && !time_map.numel())
    TORCH_CHECK(batch == knot_batch || batch == start.size(0), "torchspline native kernels: batch ", batch, " is neither the knot batch ",
                knot_batch, " (", knot_side, ") nor the time batch ", start.size(0),
                " (start.size(0)); without knot_batch / time_batch maps batch must be the larger of the two");
  q.total = checked_mul(batch, q.M, "batch · M");
  return q;
}

int check_order(const Tensor& coefficients, int64_t rows_needed, at::ScalarType dtype) {
  check_cpu_float(coefficients, dtype, "coefficients");
  TORCH_CHECK(coefficients.dim() == 3 && coefficients.size(1) == coefficients.size(2) && coefficients.is_contiguous(),
              "torchspline native kernels: coefficients must be a contiguous (R+1, k, k) stack");
  const int64_t k = coefficients.size(1);
  TORCH_CHECK(k >= 2 && k <= kMaxOrder, "torchspline native kernels: order ", k, " outside 2..", kMaxOrder);
  TORCH_CHECK(coefficients.size(0) >= rows_needed && rows_needed <= kMaxRows,
              "torchspline native kernels: the coefficient stack needs ", rows_needed, " rows");
  return static_cast<int>(k);
}

// The checks every operator makes of its times and blending stack: u on the CPU in the knots' dtype,
// a (rows, k, k) stack, at least k knots, start/u/batch maps consistent. Returns k, the queries and
// the last valid segment index N - k.
struct CallShape {
  int k;
  Queries q;
  int64_t last;
};

CallShape check_call(int64_t knot_batch, int64_t N, const Tensor& start, const Tensor& u, const Tensor& coefficients,
                     int64_t rows, at::ScalarType dtype, int64_t batch, const Tensor& knot_map, const Tensor& time_map,
                     const char* knots_name) {
  check_cpu_float(u, dtype, "u");
  const int k = check_order(coefficients, rows, dtype);
  TORCH_CHECK(N >= k, "torchspline native kernels: ", N, " knots, order ", k);
  return {k, check_queries(start, u, knot_batch, batch, knot_map, time_map, knots_name), N - k};
}

// The number of entries a cotangent of `per` entries per query must have: batch · M · per.
int64_t cotangent_numel(const Queries& q, int64_t per) { return checked_mul(q.total, per, "batch · M · (entries per query)"); }

// The segment index of query (b, m), or -1 (counted in `bad`) outside [0, N - k].
inline int64_t segment(const Queries& q, int64_t b, int64_t m, int64_t last, std::atomic<int64_t>& bad) {
  const int64_t s = q.start[q.times(b) * q.M + m];
  if (s < 0 || s > last) {
    bad.fetch_add(1, std::memory_order_relaxed);
    return -1;
  }
  return s;
}

void check_segments(const std::atomic<int64_t>& bad, int64_t last) {
  TORCH_CHECK(bad.load() == 0, "torchspline native kernels: ", bad.load(), " segment indices outside [0, ", last, "]");
}

// For calls whose queries have no output entries (points (Bk, N, 0)): the segment indices of the
// time rows that some output batch entry reads, checked once each — start.numel() entries at most,
// never batch · M queries (an R^0 knot batch takes no memory, so batch can be any size).
void check_segments_only(const Queries& q, int64_t rows, int64_t last) {
  if (q.M == 0) return;  // (then rows ≤ start.numel())
  std::vector<char> used(static_cast<size_t>(rows), q.batch > 0 && q.times.map == nullptr);
  if (q.times.map)
    for (int64_t b = 0; b < q.batch; ++b) used[q.times.map[b]] = 1;
  int64_t bad = 0;
  for (int64_t row = 0; row < rows; ++row)
    if (used[row])
      for (int64_t m = 0; m < q.M; ++m) {
        const int64_t s = q.start[row * q.M + m];
        bad += s < 0 || s > last;
      }
  TORCH_CHECK(bad == 0, "torchspline native kernels: ", bad, " segment indices outside [0, ", last, "]");
}

Tensor optional_contiguous(const std::optional<Tensor>& g, at::ScalarType dtype, const char* name) {
  if (!g.has_value() || !g->defined()) return Tensor();
  check_cpu_float(*g, dtype, name);
  return g->contiguous();
}

// ---- Lie groups ---------------------------------------------------------------------------------
struct LieInputs {
  Tensor knots, differences;
  int64_t knot_batch, N;
};

template <class G>
LieInputs check_lie(const Tensor& knots, const Tensor& differences, at::ScalarType dtype) {
  check_cpu_float(knots, dtype, "knots");
  check_cpu_float(differences, dtype, "differences");
  TORCH_CHECK(knots.dim() == 4 && knots.size(2) == G::N && knots.size(3) == G::N && knots.is_contiguous(),
              "torchspline native kernels: knots must be contiguous (Bk, N, ", G::N, ", ", G::N, "), got ", knots.sizes(),
              knots.is_contiguous() ? "" : " (not contiguous)");
  const int64_t Bk = knots.size(0), N = knots.size(1);
  TORCH_CHECK(differences.dim() == 3 && differences.size(0) == Bk && differences.size(1) == N - 1 && differences.size(2) == G::D &&
                  differences.is_contiguous(),
              "torchspline native kernels: differences must be contiguous (Bk, N-1, ", G::D, ") = (", Bk, ", ", N - 1, ", ", G::D,
              "), got ", differences.sizes(), differences.is_contiguous() ? "" : " (not contiguous)");
  return {knots, differences, Bk, N};
}

// Where query o of a call reads its window: segment s, knot batch entry kb, first knot X0, the k-1
// differences d, and its cumulative weights (`rows` derivative rows). false (counted in `bad`) for a
// segment index outside [0, N - k].
template <class G, typename T>
struct LieWindows {
  const Queries& q;
  const T *X, *differences, *u, *coefficients;
  int k;
  int64_t N, last;
  std::atomic<int64_t>& bad;

  // The window of query o and its unit time; false for a segment index out of range.
  bool locate(int64_t o, int64_t& s, int64_t& kb, const T*& X0, const T*& d, T& uu) const {
    const int64_t b = o / q.M, m = o - b * q.M;
    s = segment(q, b, m, last, bad);
    if (s < 0) return false;
    kb = q.knots(b);
    uu = u[q.times(b) * q.M + m];
    X0 = X + (kb * N + s) * G::N * G::N;
    d = differences + (kb * (N - 1) + s) * G::D;
    return true;
  }

  bool load(int64_t o, int rows, Weights<T>& w, int64_t& s, int64_t& kb, const T*& X0, const T*& d) const {
    T uu;
    if (!locate(o, s, kb, X0, d, uu)) return false;
    blend_weights(coefficients, k, rows, 1, uu, w);
    return true;
  }
};

// The group G's operations on Lanes of its scalar (SO3<double> -> SO3<Lanes<double, W>>).
template <class G, typename L>
struct Rebind;
template <template <typename> class GT, typename T, typename L>
struct Rebind<GT<T>, L> {
  using type = GT<L>;
};

// Queries run kLanes at a time through the recursions (lanes.h): 8 float64 or float32 lanes, one
// AVX-512 register of doubles.
constexpr int kLanes = 8;

// Up to kLanes consecutive queries o, o+1, … loaded side by side: each lane's first knot, knot
// differences and weights, and which lanes hold a query (a lane past `end` or with a segment index
// out of range holds the inputs of the previous one and is not written back).
template <class G, typename T>
struct LaneBlock {
  using L = Lanes<T, kLanes>;
  static constexpr int D = G::D, C = G::C;
  L X0[C], d[(kMaxOrder - 1) * D];
  Weights<L> w;
  bool ok[kLanes];
  int64_t s[kLanes], kb[kLanes];
  const T* first[kLanes];

  LaneBlock() {
    for (auto& x : X0) x = L(T(0));
    for (auto& x : d) x = L(T(0));
    for (auto& row : w.lam)
      for (auto& x : row) x = L(T(0));
  }

  // Returns the number of lanes that hold a query; the weights are blended in lanes.
  int load(const LieWindows<G, T>& windows, int64_t o, int64_t end, int rows) {
    const T* dp;
    L u(T(0));
    int count = 0;
    const int k = windows.k;
    for (int l = 0; l < kLanes; ++l) {
      T ul;
      ok[l] = o + l < end && windows.locate(o + l, s[l], kb[l], first[l], dp, ul);
      if (!ok[l]) continue;
      ++count;
      u.set(l, ul);
      for (int c = 0; c < C; ++c) X0[c].set(l, first[l][c]);
      for (int i = 0; i < (k - 1) * D; ++i) d[i].set(l, dp[i]);
    }
    if (count) blend_weights(windows.coefficients, k, rows, 1, u, w);
    return count;
  }
};

template <class G, typename T>
std::vector<Tensor> lie_forward_impl(const Tensor& knots, const Tensor& differences, const Tensor& start, const Tensor& u,
                                     const Tensor& coefficients, int64_t R, int64_t batch, const Tensor& knot_map,
                                     const Tensor& time_map) {
  constexpr int D = G::D, n = G::N;
  const auto dtype = knots.scalar_type();
  auto in = check_lie<G>(knots, differences, dtype);
  TORCH_CHECK(R >= 0 && R <= 3, "torchspline native kernels: derivatives must be 0..3");
  const auto [k, q, last] = check_call(in.knot_batch, in.N, start, u, coefficients, R + 1, dtype, batch, knot_map, time_map, "knots");
  const int64_t M = q.M;
  std::vector<Tensor> outputs;
  outputs.push_back(at::empty({batch, M, n, n}, knots.options()));
  for (int64_t r = 1; r <= R; ++r) outputs.push_back(at::empty({batch, M, D}, knots.options()));
  const T* X = knots.data_ptr<T>();
  const T* dd = differences.data_ptr<T>();
  const T* uu = u.data_ptr<T>();
  const T* coef = coefficients.data_ptr<T>();
  T* value = outputs[0].data_ptr<T>();
  T* deriv[4] = {nullptr, nullptr, nullptr, nullptr};
  for (int64_t r = 1; r <= R; ++r) deriv[r] = outputs[r].data_ptr<T>();
  const int64_t total = q.total, blocks = (total + kBlock - 1) / kBlock;
  std::atomic<int64_t> bad{0};
  const LieWindows<G, T> windows{q, X, dd, uu, coef, k, in.N, last, bad};
  using L = Lanes<T, kLanes>;
  using GL = typename Rebind<G, L>::type;
  run_blocks(blocks, [&](int64_t, int64_t block) {
    LieState<GL, L> st;
    LaneBlock<G, T> lanes;
    for (int64_t o = block * kBlock, end = std::min(total, o + kBlock); o < end; o += kLanes) {
      if (!lanes.load(windows, o, end, static_cast<int>(R) + 1)) continue;
      lie_forward_query<GL, L, false>(k, static_cast<int>(R), lanes.X0, lanes.d, lanes.w, st);
      for (int l = 0; l < kLanes; ++l) {
        if (!lanes.ok[l]) continue;
        T v[G::C];
        for (int c = 0; c < G::C; ++c) v[c] = st.value[c][l];
        G::write_matrix(v, value + (o + l) * n * n);
        for (int64_t r = 1; r <= R; ++r)
          for (int i = 0; i < D; ++i) deriv[r][(o + l) * D + i] = st.out[r][i][l];
      }
    }
  });
  check_segments(bad, last);
  return outputs;
}

// Gathers the per-query cotangents of the knot differences and of the first window knots, then
// maps them to the knots: z_m = Adj_{X_{m+1}^-1}^T J_r^-T(d_m) g_m (Sommer et al. eq. 47), left
// cotangent of knot n = z_{n-1} - z_n + g_first_n, returned as the tangential matrix gradient.
template <class G, typename T>
std::tuple<Tensor, Tensor> lie_backward_impl(const Tensor& knots, const Tensor& differences, const Tensor& start, const Tensor& u, const Tensor& coefficients, int64_t top,
                                             const std::optional<Tensor>& grad_value, const std::optional<Tensor>& grad_velocity,
                                             const std::optional<Tensor>& grad_acceleration,
                                             const std::optional<Tensor>& grad_jerk, bool need_u, bool need_knots, int64_t batch,
                                             const Tensor& knot_map, const Tensor& time_map) {
  constexpr int D = G::D, n = G::N;
  const auto dtype = knots.scalar_type();
  auto in = check_lie<G>(knots, differences, dtype);
  TORCH_CHECK(top >= 0 && top <= 3, "torchspline native kernels: top must be 0..3");
  const auto [k, q, last] = check_call(in.knot_batch, in.N, start, u, coefficients, top + 2, dtype, batch, knot_map, time_map, "knots");
  const int64_t M = q.M, N = in.N, Bk = in.knot_batch;
  Tensor g[4] = {optional_contiguous(grad_value, dtype, "grad_value"), optional_contiguous(grad_velocity, dtype, "grad_velocity"),
                 optional_contiguous(grad_acceleration, dtype, "grad_acceleration"), optional_contiguous(grad_jerk, dtype, "grad_jerk")};
  bool has[4];
  const T* gp[4];
  for (int r = 0; r < 4; ++r) {
    has[r] = g[r].defined() && r <= top;
    gp[r] = has[r] ? g[r].data_ptr<T>() : nullptr;
    if (has[r]) {
      static const char* names[4] = {"grad_value", "grad_velocity", "grad_acceleration", "grad_jerk"};
      const int64_t expected = cotangent_numel(q, r == 0 ? n * n : D);
      TORCH_CHECK(g[r].numel() == expected, "torchspline native kernels: cotangent ", r, " (", names[r], ") has ", g[r].numel(),
                  " entries, expected batch · M · ", (r == 0 ? n * n : D), " = ", expected);
    }
  }
  Tensor grad_u = need_u ? at::empty({batch, M}, knots.options()) : at::empty({0}, knots.options());
  T* gu = need_u ? grad_u.data_ptr<T>() : nullptr;
  const T* X = knots.data_ptr<T>();
  const T* dd = differences.data_ptr<T>();
  const T* uu = u.data_ptr<T>();
  const T* coef = coefficients.data_ptr<T>();
  const int64_t total = q.total;
  const int64_t per_knot_batch = (N - 1) * D + N * D;  // accumulators: differences, then first knots
  // Whole trajectories per block when there are many (no two blocks share knots), else query blocks
  // with one accumulator per participant, summed afterwards.
  const bool by_trajectory = q.knots.identity(batch) && batch >= 8 * at::get_num_threads();
  const int64_t blocks = by_trajectory ? batch : (total + kBlock - 1) / kBlock;
  const int64_t copies = (!need_knots || by_trajectory) ? 1 : participants_for(blocks);
  Tensor acc = need_knots ? at::zeros({copies, Bk, per_knot_batch}, knots.options()) : Tensor();
  T* acc_base = need_knots ? acc.data_ptr<T>() : nullptr;
  std::atomic<int64_t> bad{0};
  const LieWindows<G, T> windows{q, X, dd, uu, coef, k, N, last, bad};
  using L = Lanes<T, kLanes>;
  using GL = typename Rebind<G, L>::type;
  // Queries o … o + kLanes - 1 (those before `end`) side by side; each lane's cotangents go to the
  // accumulators in query order, as a query-by-query loop would add them.
  auto lane_queries = [&](int64_t p, int64_t o, int64_t end, LieState<GL, L>& st, LaneBlock<G, T>& lanes) {
    if (!lanes.load(windows, o, end, static_cast<int>(top) + 2)) return;
    lie_forward_query<GL, L>(k, static_cast<int>(top), lanes.X0, lanes.d, lanes.w, st);
    L cot[4][D] = {};
    for (int l = 0; l < kLanes; ++l) {
      if (!lanes.ok[l]) continue;
      if (has[0]) {
        T value[G::C], c0[D];
        for (int c = 0; c < G::C; ++c) value[c] = st.value[c][l];
        G::right_tangent_gradient(value, gp[0] + (o + l) * n * n, c0);
        for (int i = 0; i < D; ++i) cot[0][i].set(l, c0[i]);
      }
      for (int r = 1; r <= top; ++r)
        if (has[r])
          for (int i = 0; i < D; ++i) cot[r][i].set(l, gp[r][(o + l) * D + i]);
    }
    L g_d[kMaxOrder * D], g_eta[D], first[D];
    const L du = lie_backward_query<GL, L>(k, static_cast<int>(top), lanes.d, lanes.w, st, cot, has, need_u, g_d, g_eta);
    if (has[0] && need_knots) GL::inverse_adjoint_transpose_apply(lanes.X0, g_eta, first);
    for (int l = 0; l < kLanes; ++l) {
      if (!lanes.ok[l]) continue;
      if (need_u) gu[o + l] = du[l];
      if (!need_knots) continue;
      T* a = acc_base + (p * Bk + lanes.kb[l]) * per_knot_batch;
      T* a_diff = a + lanes.s[l] * D;
      for (int i = 0; i < (k - 1) * D; ++i) a_diff[i] += g_d[i][l];
      if (has[0]) {
        T* a_first = a + (N - 1) * D + lanes.s[l] * D;
        for (int i = 0; i < D; ++i) a_first[i] += first[i][l];
      }
    }
  };
  // Per trajectory: one thread sums each trajectory's queries in order, so the blocks may be taken
  // dynamically; per query block: fixed shares, so each accumulator sums in a fixed order.
  auto each_block = [&](int64_t p, int64_t block) {
    LieState<GL, L> st;
    LaneBlock<G, T> lanes;
    if (by_trajectory) {
      for (int64_t o = block * M, end = o + M; o < end; o += kLanes) lane_queries(0, o, end, st, lanes);
    } else {
      for (int64_t o = block * kBlock, end = std::min(total, o + kBlock); o < end; o += kLanes) lane_queries(p, o, end, st, lanes);
    }
  };
  if (by_trajectory || !need_knots)
    run_blocks(blocks, each_block);
  else
    run_blocks_static(blocks, each_block);
  check_segments(bad, last);
  if (!need_knots) return {at::empty({0}, knots.options()), grad_u};
  // Sum the participants' accumulators, then the O(N) map to the knots, in parallel over knots.
  Tensor grad_knots = at::empty({Bk, N, n, n}, knots.options());
  T* gk = grad_knots.data_ptr<T>();
  const int64_t knot_total = Bk * N, knot_blocks = (knot_total + kBlock - 1) / kBlock;
  auto z = [&](int64_t kb, int64_t m, T* out) {  // Adj_{X_{m+1}^-1}^T J_r^-T(d_m) (sum over copies of g_diff_m)
    T gsum[D] = {}, x[D];
    for (int64_t c = 0; c < copies; ++c) {
      const T* a = acc_base + (c * Bk + kb) * per_knot_batch + m * D;
      for (int i = 0; i < D; ++i) gsum[i] += a[i];
    }
    right_jacobian_inverse_transpose_apply<G, T>(dd + (kb * (N - 1) + m) * D, gsum, x);
    G::inverse_adjoint_transpose_apply(X + (kb * N + m + 1) * n * n, x, out);
  };
  run_blocks(knot_blocks, [&](int64_t, int64_t block) {
    for (int64_t i = block * kBlock, end = std::min(knot_total, i + kBlock); i < end; ++i) {
      const int64_t kb = i / N, j = i - kb * N;
      T left[D] = {}, zz[D];
      if (j >= 1) {
        z(kb, j - 1, zz);
        for (int c = 0; c < D; ++c) left[c] += zz[c];
      }
      if (j <= N - 2) {
        z(kb, j, zz);
        for (int c = 0; c < D; ++c) left[c] -= zz[c];
      }
      for (int64_t c = 0; c < copies; ++c) {
        const T* a = acc_base + (c * Bk + kb) * per_knot_batch + (N - 1) * D + j * D;
        for (int e = 0; e < D; ++e) left[e] += a[e];
      }
      G::tangential_gradient(X + i * n * n, left, gk + i * n * n);
    }
  });
  return {grad_knots, grad_u};
}

// Blocks (batch, M, k, D, D) of value (left error), d/du, ... w.r.t. left perturbations of the k
// window knots: one reverse pass per output component (probe e_a; the value's probes are the rows
// of Adj_X, as the left error is Adj_X times the right one), mapped to the window knots with K.
template <class G, typename T>
std::vector<Tensor> lie_jacobians_impl(const Tensor& knots, const Tensor& differences, const Tensor& pullback,
                                       const Tensor& start, const Tensor& u, const Tensor& coefficients, int64_t R,
                                       int64_t batch, const Tensor& knot_map, const Tensor& time_map) {
  constexpr int D = G::D;
  const auto dtype = knots.scalar_type();
  auto in = check_lie<G>(knots, differences, dtype);
  check_cpu_float(pullback, dtype, "pullback");
  TORCH_CHECK(R >= 0 && R <= 3, "torchspline native kernels: derivatives must be 0..3");
  const auto [k, q, last] = check_call(in.knot_batch, in.N, start, u, coefficients, R + 1, dtype, batch, knot_map, time_map, "knots");
  const int64_t N = in.N, M = q.M;
  TORCH_CHECK(pullback.dim() == 4 && pullback.size(0) == in.knot_batch && pullback.size(1) == N - 1 && pullback.size(2) == D &&
                  pullback.size(3) == D && pullback.is_contiguous(),
              "torchspline native kernels: pullback must be contiguous (Bk, N-1, D, D) = (", in.knot_batch, ", ", N - 1, ", ", D, ", ",
              D, "), got ", pullback.sizes(), pullback.is_contiguous() ? "" : " (not contiguous)");
  std::vector<Tensor> blocks_out;
  std::vector<T*> out;
  for (int64_t r = 0; r <= R; ++r) {
    blocks_out.push_back(at::empty({batch, M, k, D, D}, knots.options()));
    out.push_back(blocks_out.back().template data_ptr<T>());
  }
  const T* X = knots.data_ptr<T>();
  const T* dd = differences.data_ptr<T>();
  const T* K = pullback.data_ptr<T>();
  const T* uu = u.data_ptr<T>();
  const T* coef = coefficients.data_ptr<T>();
  const int64_t total = q.total, nblocks = (total + kBlock - 1) / kBlock;
  std::atomic<int64_t> bad{0};
  const LieWindows<G, T> windows{q, X, dd, uu, coef, k, N, last, bad};
  run_blocks(nblocks, [&](int64_t, int64_t block) {
    LieState<G, T> st;
    Weights<T> w;
    int64_t s, kb;
    const T *X0, *d;
    for (int64_t o = block * kBlock, end = std::min(total, o + kBlock); o < end; ++o) {
      if (!windows.load(o, static_cast<int>(R) + 1, w, s, kb, X0, d)) continue;
      lie_forward_query<G, T>(k, static_cast<int>(R), X0, d, w, st);
      const T* Kw = K + (kb * (N - 1) + s) * D * D;
      const bool want[4] = {true, true, true, true};
      T* blocks[4];
      for (int64_t r = 0; r <= R; ++r) blocks[r] = out[r] + o * k * D * D;
      lie_jacobian_query<G, T>(static_cast<int>(k), static_cast<int>(R), want, X0, d, Kw, w, st, blocks);
    }
  });
  check_segments(bad, last);
  return blocks_out;
}

template <class G> struct ForwardOp { static constexpr auto fn = &lie_forward_impl<G, typename ScalarOf<G>::type>; };
template <class G> struct BackwardOp { static constexpr auto fn = &lie_backward_impl<G, typename ScalarOf<G>::type>; };
template <class G> struct JacobiansOp { static constexpr auto fn = &lie_jacobians_impl<G, typename ScalarOf<G>::type>; };

}  // namespace

std::vector<Tensor> lie_forward(int64_t group, const Tensor& knots, const Tensor& differences, const Tensor& start, const Tensor& u,
                                const Tensor& coefficients, int64_t derivatives, int64_t batch, const Tensor& knot_map,
                                const Tensor& time_map) {
  return dispatch_group<ForwardOp>(group, knots.scalar_type())(knots, differences, start, u, coefficients, derivatives, batch,
                                                                knot_map, time_map);
}

std::tuple<Tensor, Tensor> lie_backward(int64_t group, const Tensor& knots, const Tensor& differences, const Tensor& start, const Tensor& u, const Tensor& coefficients, int64_t top,
                                        const std::optional<Tensor>& grad_value, const std::optional<Tensor>& grad_velocity,
                                        const std::optional<Tensor>& grad_acceleration, const std::optional<Tensor>& grad_jerk,
                                        bool need_u, bool need_knots, int64_t batch, const Tensor& knot_map,
                                        const Tensor& time_map) {
  return dispatch_group<BackwardOp>(group, knots.scalar_type())(knots, differences, start, u, coefficients, top,
                                                                 grad_value, grad_velocity, grad_acceleration, grad_jerk, need_u,
                                                                 need_knots, batch, knot_map, time_map);
}

std::vector<Tensor> lie_jacobians(int64_t group, const Tensor& knots, const Tensor& differences, const Tensor& pullback,
                                  const Tensor& start, const Tensor& u, const Tensor& coefficients, int64_t derivatives,
                                  int64_t batch, const Tensor& knot_map, const Tensor& time_map) {
  return dispatch_group<JacobiansOp>(group, knots.scalar_type())(knots, differences, pullback, start, u, coefficients, derivatives,
                                                                  batch, knot_map, time_map);
}

namespace {

// ---- R^d ----------------------------------------------------------------------------------------
// p^(r)(u) = sum_j w_j^(r)(u) p_{i+j}; the backward is the transposed blend.
template <typename T>
std::vector<Tensor> rd_forward_impl(const Tensor& points, const Tensor& start, const Tensor& u, const Tensor& coefficients, int64_t R,
                                    int64_t batch, const Tensor& knot_map, const Tensor& time_map) {
  const auto dtype = points.scalar_type();
  check_cpu_float(points, dtype, "points");
  TORCH_CHECK(points.dim() == 3 && points.is_contiguous(), "torchspline native kernels: points must be contiguous (Bk, N, d)");
  TORCH_CHECK(R >= 0 && R <= 3, "torchspline native kernels: derivatives must be 0..3");
  const int64_t N = points.size(1), dim = points.size(2);
  const auto [k, q, last] = check_call(points.size(0), N, start, u, coefficients, R + 1, dtype, batch, knot_map, time_map, "points");
  const int64_t M = q.M;
  std::vector<Tensor> outputs;
  std::vector<T*> out;
  for (int64_t r = 0; r <= R; ++r) {
    outputs.push_back(at::empty({batch, M, dim}, points.options()));
    out.push_back(outputs.back().template data_ptr<T>());
  }
  if (dim == 0) {  // nothing to blend: check the segments only (see check_segments_only)
    check_segments_only(q, start.size(0), last);
    return outputs;
  }
  const T* P = points.data_ptr<T>();
  const T* uu = u.data_ptr<T>();
  const T* coef = coefficients.data_ptr<T>();
  const int64_t total = q.total, blocks = (total + kBlock - 1) / kBlock;
  std::atomic<int64_t> bad{0};
  run_blocks(blocks, [&](int64_t, int64_t block) {
    Weights<T> w;
    for (int64_t o = block * kBlock, end = std::min(total, o + kBlock); o < end; ++o) {
      const int64_t b = o / M, m = o - b * M;
      const int64_t s = segment(q, b, m, last, bad);
      if (s < 0) continue;
      blend_weights(coef, k, static_cast<int>(R) + 1, 0, uu[q.times(b) * M + m], w);
      const T* window = P + (q.knots(b) * N + s) * dim;
      for (int64_t r = 0; r <= R; ++r) {
        T* y = out[r] + o * dim;
        for (int64_t c = 0; c < dim; ++c) {
          T acc = T(0);
          for (int j = 0; j < k; ++j) acc += w.lam[r][j] * window[j * dim + c];
          y[c] = acc;
        }
      }
    }
  });
  check_segments(bad, last);
  return outputs;
}

template <typename T>
std::tuple<Tensor, Tensor> rd_backward_impl(const Tensor& points, const Tensor& start, const Tensor& u, const Tensor& coefficients,
                                            int64_t top, const std::vector<std::optional<Tensor>>& grads, bool need_u,
                                            bool need_knots, int64_t batch, const Tensor& knot_map, const Tensor& time_map) {
  const auto dtype = points.scalar_type();
  check_cpu_float(points, dtype, "points");
  TORCH_CHECK(points.dim() == 3 && points.is_contiguous(), "torchspline native kernels: points must be contiguous (Bk, N, d)");
  TORCH_CHECK(top >= 0 && top <= 3 && static_cast<int64_t>(grads.size()) >= top + 1,
              "torchspline native kernels: top must be 0..3 with a cotangent slot for each output");
  const int64_t N = points.size(1), dim = points.size(2), Bk = points.size(0);
  const auto [k, q, last] = check_call(Bk, N, start, u, coefficients, top + 2, dtype, batch, knot_map, time_map, "points");
  const int64_t M = q.M;
  std::vector<Tensor> g;
  std::vector<const T*> gp;
  const int64_t expected = cotangent_numel(q, dim);
  for (int64_t r = 0; r <= top; ++r) {
    const std::string name = "grads[" + std::to_string(r) + "]";
    g.push_back(optional_contiguous(grads[r], dtype, name.c_str()));
    if (g.back().defined())
      TORCH_CHECK(g.back().numel() == expected, "torchspline native kernels: cotangent ", r, " (", name, ") has ", g.back().numel(),
                  " entries, expected batch · M · d = ", batch, " · ", M, " · ", dim, " = ", expected);
    gp.push_back(g.back().defined() ? g.back().template data_ptr<T>() : nullptr);
  }
  if (dim == 0) {  // no cotangent entries: zero gradients; check the segments only (see check_segments_only)
    check_segments_only(q, start.size(0), last);
    return {need_knots ? at::zeros({Bk, N, 0}, points.options()) : at::empty({0}, points.options()),
            need_u ? at::zeros({batch, M}, points.options()) : at::empty({0}, points.options())};
  }
  Tensor grad_u = need_u ? at::empty({batch, M}, points.options()) : at::empty({0}, points.options());
  T* gu = need_u ? grad_u.data_ptr<T>() : nullptr;
  const T* P = points.data_ptr<T>();
  const T* uu = u.data_ptr<T>();
  const T* coef = coefficients.data_ptr<T>();
  const int64_t total = q.total;
  const bool by_trajectory = q.knots.identity(batch) && batch >= 8 * at::get_num_threads();
  const int64_t blocks = by_trajectory ? batch : (total + kBlock - 1) / kBlock;
  const int64_t copies = (!need_knots || by_trajectory) ? 1 : participants_for(blocks);
  Tensor acc = need_knots ? at::zeros({copies, Bk, N, dim}, points.options()) : Tensor();
  T* acc_base = need_knots ? acc.data_ptr<T>() : nullptr;
  std::atomic<int64_t> bad{0};
  auto query = [&](int64_t p, int64_t o, Weights<T>& w) {
    const int64_t b = o / M, m = o - b * M;
    const int64_t s = segment(q, b, m, last, bad);
    if (s < 0) return;
    const int64_t kb = q.knots(b);
    blend_weights(coef, k, static_cast<int>(top) + 2, 0, uu[q.times(b) * M + m], w);
    const T* window = P + (kb * N + s) * dim;
    T du = T(0);
    T* a = need_knots ? acc_base + ((p * Bk + kb) * N + s) * dim : nullptr;
    for (int64_t r = 0; r <= top; ++r) {
      if (!gp[r]) continue;
      const T* gr = gp[r] + o * dim;
      for (int j = 0; j < k; ++j) {
        if (need_u) {
          T pg = T(0);
          for (int64_t c = 0; c < dim; ++c) pg += window[j * dim + c] * gr[c];
          du += w.lam[r + 1][j] * pg;
        }
        if (a)
          for (int64_t c = 0; c < dim; ++c) a[j * dim + c] += w.lam[r][j] * gr[c];
      }
    }
    if (need_u) gu[o] = du;
  };
  auto each_block = [&](int64_t p, int64_t block) {
    Weights<T> w;
    if (by_trajectory) {
      for (int64_t o = block * M, end = o + M; o < end; ++o) query(0, o, w);
    } else {
      for (int64_t o = block * kBlock, end = std::min(total, o + kBlock); o < end; ++o) query(p, o, w);
    }
  };
  if (by_trajectory || !need_knots)  // see lie_backward_impl
    run_blocks(blocks, each_block);
  else
    run_blocks_static(blocks, each_block);
  check_segments(bad, last);
  if (!need_knots) return {at::empty({0}, points.options()), grad_u};
  if (copies == 1) return {acc[0], grad_u};
  return {acc.sum(0), grad_u};
}

}  // namespace

std::vector<Tensor> rd_forward(const Tensor& points, const Tensor& start, const Tensor& u, const Tensor& coefficients,
                               int64_t derivatives, int64_t batch, const Tensor& knot_map, const Tensor& time_map) {
  TORCH_CHECK(points.scalar_type() == at::kDouble || points.scalar_type() == at::kFloat,
              "torchspline native kernels: float32 or float64 only");
  if (points.scalar_type() == at::kDouble)
    return rd_forward_impl<double>(points, start, u, coefficients, derivatives, batch, knot_map, time_map);
  return rd_forward_impl<float>(points, start, u, coefficients, derivatives, batch, knot_map, time_map);
}

std::tuple<Tensor, Tensor> rd_backward(const Tensor& points, const Tensor& start, const Tensor& u, const Tensor& coefficients,
                                       int64_t top, const std::vector<std::optional<Tensor>>& grads, bool need_u, bool need_knots,
                                       int64_t batch, const Tensor& knot_map, const Tensor& time_map) {
  TORCH_CHECK(points.scalar_type() == at::kDouble || points.scalar_type() == at::kFloat,
              "torchspline native kernels: float32 or float64 only");
  if (points.scalar_type() == at::kDouble)
    return rd_backward_impl<double>(points, start, u, coefficients, top, grads, need_u, need_knots, batch, knot_map, time_map);
  return rd_backward_impl<float>(points, start, u, coefficients, top, grads, need_u, need_knots, batch, knot_map, time_map);
}

namespace {

// The Autograd kernel of every torchspline operator: the operators have no derivative of their own
// (the spline's autograd.Function differentiates them, calling them with grad mode off), so a call
// that autograd would record — grad mode on and a tensor argument that requires grad — raises,
// instead of returning outputs whose gradients come back as None with only a warning. Any other
// call goes on to the CPU (or Meta) kernel, as torch's own not-implemented fallback would.
void refuse_recorded_calls(const c10::OperatorHandle& op, c10::DispatchKeySet keys, torch::jit::Stack* stack) {
  if (c10::GradMode::is_enabled()) {
    const auto& arguments = op.schema().arguments();
    const auto values = torch::jit::last(*stack, arguments.size());
    auto requires_grad = [](const c10::IValue& v) { return v.isTensor() && v.toTensor().defined() && v.toTensor().requires_grad(); };
    for (size_t i = 0; i < arguments.size(); ++i) {
      bool any = requires_grad(values[i]);
      if (values[i].isList())
        for (const c10::IValue& entry : values[i].toListRef()) any = any || requires_grad(entry);
      TORCH_CHECK(!any, op.schema().name(), ": ", arguments[i].name(),
                  " requires grad, but the native operators have no derivative of their own (autograd would return None "
                  "gradients): call them under torch.no_grad() or on detached tensors; the spline classes differentiate "
                  "them (ts.set_kernels(\"native\"))");
    }
  }
  op.redispatchBoxed(keys & c10::after_autograd_keyset, stack);
}

}  // namespace

TORCH_LIBRARY(torchspline, m) {
  m.def(
      "lie_forward(int group, Tensor knots, Tensor differences, Tensor start, Tensor u, Tensor coefficients, int derivatives, "
      "int batch, Tensor knot_batch, Tensor time_batch) -> Tensor[]");
  m.def(
      "lie_backward(int group, Tensor knots, Tensor differences, Tensor start, Tensor u, Tensor coefficients, "
      "int top, Tensor? grad_value, Tensor? grad_velocity, Tensor? grad_acceleration, Tensor? grad_jerk, bool need_u, "
      "bool need_knots, int batch, Tensor knot_batch, Tensor time_batch) -> (Tensor, Tensor)");
  m.def(
      "lie_jacobians(int group, Tensor knots, Tensor differences, Tensor pullback, Tensor start, Tensor u, Tensor coefficients, "
      "int derivatives, int batch, Tensor knot_batch, Tensor time_batch) -> Tensor[]");
  m.def(
      "rd_forward(Tensor points, Tensor start, Tensor u, Tensor coefficients, int derivatives, int batch, Tensor knot_batch, "
      "Tensor time_batch) -> Tensor[]");
  m.def(
      "rd_backward(Tensor points, Tensor start, Tensor u, Tensor coefficients, int top, Tensor?[] grads, bool need_u, "
      "bool need_knots, int batch, Tensor knot_batch, Tensor time_batch) -> (Tensor, Tensor)");
  // knot_ops.cpp
  m.def("locate(Tensor t, float t0, float dt, int num_knots, int order, float t_max, float slack, bool check) -> (Tensor, Tensor)");
  m.def("lie_retract(int group, Tensor delta, Tensor? base) -> Tensor");
  m.def("lie_retract_backward(int group, Tensor delta, Tensor knots, Tensor grad) -> Tensor");
  m.def("lie_differences(int group, Tensor knots) -> Tensor");
  m.def("lie_check(int group, Tensor knots) -> Tensor");
}

TORCH_LIBRARY_IMPL(torchspline, CPU, m) {
  m.impl("lie_forward", &lie_forward);
  m.impl("lie_backward", &lie_backward);
  m.impl("lie_jacobians", &lie_jacobians);
  m.impl("rd_forward", &rd_forward);
  m.impl("rd_backward", &rd_backward);
}

// normal_add and the banded Cholesky (normal_equations.cpp), the residual kernels
// (residual_kernels.cpp) and the knot operators (knot_ops.cpp) have their CPU kernels there; their
// Autograd kernels are registered here with the others.
TORCH_LIBRARY_IMPL(torchspline, Autograd, m) {
  for (const char* name : {"lie_forward", "lie_backward", "lie_jacobians", "rd_forward", "rd_backward", "normal_add", "locate",
                           "lie_retract", "lie_retract_backward", "lie_differences", "lie_check",
                           "rigid_residual_add", "rigid_residual_misfit", "band_cholesky", "band_cholesky_solve"})
    m.impl(name, torch::CppFunction::makeFromBoxedFunction<&refuse_recorded_calls>());
}

}  // namespace native
}  // namespace torchspline
