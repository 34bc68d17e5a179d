// The accumulation of residuals into block-banded normal equations, shared by normal_add (residual
// blocks given as tensors, normal_equations.cpp) and the fused residual kernels (each residual
// computed on the fly, residual_kernels.cpp).
//
// Outputs (float64, contiguous, in place): band (kD, N·D) in LAPACK's lower band layout
// (band[i − j, j] = A[i, j]), B (N·D, E), C (E, E), g_knots (N·D), g_extra (E). A residual i of size m
// starts at knot s[i] and is described by `fill`: its Jacobian w.r.t. the active local columns
// (L: m × |cols|, column cols[a] = j·D + d of knot s[i] + j), w.r.t. the active extra
// columns (Je: m × |extras|), its value r (m) and its weight W (m × m, symmetric). Only those
// products are formed: per residual m·|cols| for W J, |cols|²/2·m for Jᵀ W J, m·|cols|·|extras| for
// B, m·|extras|² for C — never a (M, kD, kD) intermediate. Residuals of one segment (same start:
// consecutive when the measurements are sorted by time) are summed into a small local block
// first, which is added to the band once per segment.
//
// Threads: each participant takes a fixed contiguous share of the residuals (in order of their
// first knot) and adds into the outputs directly, except for the ≤ k − 1 knots its share has in
// common with the share before, which it sums into a small private window added afterwards in
// participant order — so results are the same from run to run for a given thread count, and no
// participant allocates more than a few knots' worth of memory. The callers check every size and
// start first (s[i] in 0 … N − k).
#pragma once

#include <algorithm>
#include <cstdint>
#include <type_traits>
#include <vector>

#include "parallel.h"

namespace torchspline {
namespace native {

struct NormalOutputs {
  double *band, *B, *C, *g_knots, *g_extra;
  int64_t n, E;  // N·D, extra variables
};

// One participant's private sums: a window of the band (and of B and g_knots) of `knots` knots
// from knot `first`, and its own C and g_extra.
struct NormalWindow {
  int64_t first = 0, knots = 0;
  std::vector<double> band, B, g, C, ge;
};

// Residuals per participant before a second one is worth its window (allocation and final sum).
constexpr int64_t kResidualsPerParticipant = 2048;

// fill(participant, i, L, Je, r, W) writes residual i's data: L (m × |cols|, row c the Jacobian of
// component c over the active columns), Je (m × |extras|), r (m), W (m × m); none is cleared
// between residuals. Mc: m when known at
// compile time (unrolled loops), else 0.
template <int64_t Mc, class Fill>
void accumulate_normal(const NormalOutputs& out, const int64_t* s, int64_t M, int64_t k, int64_t D, int64_t m,
                       const std::vector<int64_t>& cols, const std::vector<int64_t>& extras, int64_t participants, Fill&& fill) {
  const int64_t kD = k * D, nc = static_cast<int64_t>(cols.size()), ne = static_cast<int64_t>(extras.size());
  const int64_t E = out.E, n = out.n;
  const int64_t mm = Mc ? Mc : m;
  if (M == 0 || mm == 0 || (nc == 0 && ne == 0)) {
    return;
  }
  const int64_t* col = cols.data();
  const int64_t* ecol = extras.data();
  // The residuals in order of their first knot (they usually are already: measurements sorted in
  // time), so that each participant's contiguous share touches a contiguous range of knots.
  std::vector<int64_t> order(M);
  for (int64_t i = 0; i < M; ++i) order[i] = i;
  if (!std::is_sorted(s, s + M)) std::stable_sort(order.begin(), order.end(), [&](int64_t x, int64_t y) { return s[x] < s[y]; });
  // Participant p adds straight into the outputs, except for the knots it shares with the shares
  // before it (at most k − 1 of them: from its first start to the previous share's last start +
  // k − 1), which it sums into a private window added afterwards — so no two participants write
  // the same memory at the same time, and the sums do not depend on the scheduling.
  std::vector<NormalWindow> windows(participants);
  int64_t previous_last = -1;  // the last start of the shares before p (−1: none)
  for (int64_t p = 0; p < participants; ++p) {
    const int64_t lo = p * M / participants, hi = (p + 1) * M / participants;
    NormalWindow& w = windows[p];
    if (lo < hi) {
      const int64_t first = s[order[lo]], last = s[order[hi - 1]];
      w.first = first;
      w.knots = previous_last < 0 ? 0 : std::max<int64_t>(0, std::min(previous_last, last) + k - first);
      previous_last = last;
    }
    w.band.assign(kD * w.knots * D, 0.0);
    w.B.assign(w.knots * D * E, 0.0);
    w.g.assign(w.knots * D, 0.0);
    w.C.assign(E * E, 0.0);
    w.ge.assign(E, 0.0);
  }
  run_blocks_static(participants, [&](int64_t, int64_t p) {
    const int64_t lo = p * M / participants, hi = (p + 1) * M / participants;
    NormalWindow& w = windows[p];
    const int64_t width = w.knots * D;  // columns of the window
    // L / WL: the residual's m components (rows) × its active columns, so that the inner loops run
    // along contiguous rows of columns (vectorized).
    std::vector<double> L(mm * nc, 0.0), WL(mm * nc), r(mm, 0.0), W(mm * mm, 0.0), wr(mm), Je(mm * ne, 0.0), WJe(mm * ne);
    std::vector<double> H(nc * nc, 0.0), gk(nc, 0.0), Bk(nc * ne, 0.0);
    int64_t current = -1;
    auto flush = [&]() {
      if (current < 0) return;
      for (int64_t b = 0; b < nc; ++b) {
        // Column j of the band (and row j of B, entry j of g) goes to the window when its knot is
        // one the share before may touch, else straight to the outputs.
        const int64_t knot = current + col[b] / D;
        const bool private_column = knot < w.first + w.knots;
        double* band = private_column ? w.band.data() : out.band;
        double* Bp = private_column ? w.B.data() : out.B;
        double* g = private_column ? w.g.data() : out.g_knots;
        const int64_t stride = private_column ? width : n;
        const int64_t j = (current - (private_column ? w.first : 0)) * D + col[b];
        for (int64_t a = b; a < nc; ++a) band[(col[a] - col[b]) * stride + j] += H[a * nc + b];
        g[j] += gk[b];
        for (int64_t e = 0; e < ne; ++e) Bp[j * E + ecol[e]] += Bk[b * ne + e];
      }
      std::fill(H.begin(), H.end(), 0.0);
      std::fill(gk.begin(), gk.end(), 0.0);
      std::fill(Bk.begin(), Bk.end(), 0.0);
    };
    for (int64_t position = lo; position < hi; ++position) {
      const int64_t i = order[position];
      if (s[i] != current) {
        flush();
        current = s[i];
      }
      fill(p, i, L.data(), Je.data(), r.data(), W.data());
      const double* Wi = W.data();
      for (int64_t c = 0; c < mm; ++c) {
        double acc = 0.0;
        for (int64_t e = 0; e < mm; ++e) acc += Wi[c * mm + e] * r[e];
        wr[c] = acc;
      }
      for (int64_t c = 0; c < mm; ++c) {
        double* WLc = &WL[c * nc];
        for (int64_t b = 0; b < nc; ++b) WLc[b] = 0.0;
        for (int64_t e = 0; e < mm; ++e) {
          const double we = Wi[c * mm + e];
          if (we == 0.0) continue;  // a diagonal weight: one row instead of m
          const double* Le = &L[e * nc];
          for (int64_t b = 0; b < nc; ++b) WLc[b] += we * Le[b];
        }
      }
      // H[a][b] += Σ_c L[c][a] WL[c][b] for b ≤ a (the lower triangle), g[a] += Σ_c L[c][a] wr[c]:
      // all m components in one read-modify-write of each entry, the b loop vectorized.
      constexpr int64_t kMaxM = 8;
      double la[kMaxM];
      for (int64_t a = 0; a < nc; ++a) {
        double g = 0.0;
        bool any = false;
        for (int64_t c = 0; c < mm; ++c) {
          const double x = L[c * nc + a];
          if (c < kMaxM) la[c] = x;
          any |= x != 0.0;
          g += x * wr[c];
        }
        if (!any) continue;  // structurally sparse columns (e.g. a position's translation block)
        gk[a] += g;
        double* Ha = &H[a * nc];
        if (mm <= kMaxM) {
          for (int64_t b = 0; b <= a; ++b) {
            double v = 0.0;
            for (int64_t c = 0; c < mm; ++c) v += la[c] * WL[c * nc + b];
            Ha[b] += v;
          }
        } else {
          for (int64_t c = 0; c < mm; ++c)
            for (int64_t b = 0; b <= a; ++b) Ha[b] += L[c * nc + a] * WL[c * nc + b];
        }
      }
      if (ne) {
        for (int64_t c = 0; c < mm; ++c)
          for (int64_t e = 0; e < ne; ++e) {
            double v = 0.0;
            for (int64_t f = 0; f < mm; ++f) v += Wi[c * mm + f] * Je[f * ne + e];
            WJe[c * ne + e] = v;
          }
        // B[a][e] += Σ_c WL[c][a] Je[c][e], C[e][f] += Σ_c Je[c][e] WJe[c][f], g_e += Σ_c Je[c][e] wr[c].
        for (int64_t a = 0; a < nc; ++a) {
          double* Ba = &Bk[a * ne];
          for (int64_t c = 0; c < mm; ++c) {
            const double v = WL[c * nc + a];
            if (v == 0.0) continue;
            const double* Jc = &Je[c * ne];
            for (int64_t e = 0; e < ne; ++e) Ba[e] += v * Jc[e];
          }
        }
        for (int64_t e = 0; e < ne; ++e) {
          for (int64_t f = 0; f < ne; ++f) {
            double v = 0.0;
            for (int64_t c = 0; c < mm; ++c) v += Je[c * ne + e] * WJe[c * ne + f];
            w.C[ecol[e] * E + ecol[f]] += v;
          }
          double v = 0.0;
          for (int64_t c = 0; c < mm; ++c) v += Je[c * ne + e] * wr[c];
          w.ge[ecol[e]] += v;
        }
      }
    }
    flush();
  });
  for (const NormalWindow& w : windows) {
    const int64_t width = w.knots * D, base = w.first * D;
    for (int64_t o = 0; o < kD; ++o) {
      // Offset o of window column c is A[base + c + o, base + c]; entries past the matrix are zero.
      const int64_t count = std::min(width, n - base);
      for (int64_t c = 0; c < count; ++c) out.band[o * n + base + c] += w.band[o * width + c];
    }
    for (int64_t c = 0; c < width; ++c) {
      out.g_knots[base + c] += w.g[c];
      for (int64_t e = 0; e < E; ++e) out.B[(base + c) * E + e] += w.B[c * E + e];
    }
    for (int64_t e = 0; e < E * E; ++e) out.C[e] += w.C[e];
    for (int64_t e = 0; e < E; ++e) out.g_extra[e] += w.ge[e];
  }
}

// accumulate_normal with m unrolled for the common residual sizes.
template <class Fill>
void accumulate_normal_any(const NormalOutputs& out, const int64_t* s, int64_t M, int64_t k, int64_t D, int64_t m,
                           const std::vector<int64_t>& cols, const std::vector<int64_t>& extras, int64_t participants, Fill&& fill) {
  switch (m) {
    case 1: accumulate_normal<1>(out, s, M, k, D, m, cols, extras, participants, fill); break;
    case 3: accumulate_normal<3>(out, s, M, k, D, m, cols, extras, participants, fill); break;
    case 6: accumulate_normal<6>(out, s, M, k, D, m, cols, extras, participants, fill); break;
    default: accumulate_normal<0>(out, s, M, k, D, m, cols, extras, participants, fill); break;
  }
}

}  // namespace native
}  // namespace torchspline
