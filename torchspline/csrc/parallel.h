// Thread scheduling shared by the native operators (ops.cpp, normal_equations.cpp).
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cstdint>

namespace torchspline {
namespace native {

// Runs f(participant, block) for every block in [0, blocks); participants take blocks dynamically.
template <class F>
inline void run_blocks(int64_t blocks, F&& f) {
  const int64_t participants = std::min<int64_t>(at::get_num_threads(), blocks);
  if (participants <= 1 || at::in_parallel_region()) {
    for (int64_t i = 0; i < blocks; ++i) f(0, i);
    return;
  }
  std::atomic<int64_t> next{0};
  at::parallel_for(0, participants, 1, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p)
      for (int64_t i = next.fetch_add(1, std::memory_order_relaxed); i < blocks; i = next.fetch_add(1, std::memory_order_relaxed))
        f(p, i);
  });
}

// Runs f(participant, block) with participant p taking the p-th contiguous share of the blocks: for
// sums into per-participant accumulators, whose order must not depend on the scheduling (bit-identical
// results from run to run), at the cost of the dynamic balance of run_blocks.
template <class F>
inline void run_blocks_static(int64_t blocks, F&& f) {
  const int64_t participants = std::min<int64_t>(at::get_num_threads(), blocks);
  if (participants <= 1 || at::in_parallel_region()) {
    for (int64_t i = 0; i < blocks; ++i) f(0, i);
    return;
  }
  at::parallel_for(0, participants, 1, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p)
      for (int64_t i = p * blocks / participants, stop = (p + 1) * blocks / participants; i < stop; ++i) f(p, i);
  });
}

inline int64_t participants_for(int64_t blocks) {
  if (at::in_parallel_region()) return 1;
  return std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), blocks));
}

}  // namespace native
}  // namespace torchspline
