// Lanes<S, W>: W queries side by side (structure of arrays), one SIMD register per scalar of the
// per-query code. The group operations (groups.h) and the recursions (lie_kernel.h) are templates
// on their scalar type; instantiated with Lanes they run W queries through the same instructions,
// which the compiler maps onto vector registers (GCC vector extensions; AVX2 / AVX-512 under
// -march=native). Every lane computes exactly what the scalar code computes for its query (the same
// operations in the same order, the same branch of each Taylor / closed-form choice), so a query's
// result does not depend on the lane or the block it runs in.
#pragma once

#include <cmath>
#include <type_traits>

namespace torchspline {
namespace native {

template <typename S, int W>
struct Lanes {
  typedef S Vector __attribute__((vector_size(sizeof(S) * W)));
  using Scalar = S;
  static constexpr int width = W;
  Vector v;

  Lanes() = default;
  Lanes(S x) : v(Vector{} + x) {}  // broadcast (implicit, like the scalar code's T(0.5))
  static Lanes of(Vector x) {
    Lanes r;
    r.v = x;
    return r;
  }
  S operator[](int l) const { return v[l]; }
  void set(int l, S x) { v[l] = x; }

  friend Lanes operator+(Lanes a, Lanes b) { return of(a.v + b.v); }
  friend Lanes operator-(Lanes a, Lanes b) { return of(a.v - b.v); }
  friend Lanes operator*(Lanes a, Lanes b) { return of(a.v * b.v); }
  friend Lanes operator/(Lanes a, Lanes b) { return of(a.v / b.v); }
  friend Lanes operator-(Lanes a) { return of(-a.v); }
  Lanes& operator+=(Lanes b) { return v += b.v, *this; }
  Lanes& operator-=(Lanes b) { return v -= b.v, *this; }
  Lanes& operator*=(Lanes b) { return v *= b.v, *this; }
};

template <typename T>
struct IsLanes : std::false_type {};
template <typename S, int W>
struct IsLanes<Lanes<S, W>> : std::true_type {};

// Element functions, lane by lane (found by argument-dependent lookup from the templates, which
// call them unqualified after `using std::sqrt` etc.).
template <typename S, int W>
inline Lanes<S, W> sqrt(Lanes<S, W> x) {
  Lanes<S, W> r;
  for (int l = 0; l < W; ++l) r.v[l] = std::sqrt(x.v[l]);
  return r;
}
template <typename S, int W>
inline Lanes<S, W> sin(Lanes<S, W> x) {
  Lanes<S, W> r;
  for (int l = 0; l < W; ++l) r.v[l] = std::sin(x.v[l]);
  return r;
}
template <typename S, int W>
inline Lanes<S, W> cos(Lanes<S, W> x) {
  Lanes<S, W> r;
  for (int l = 0; l < W; ++l) r.v[l] = std::cos(x.v[l]);
  return r;
}

// With glibc's vector math library (setup.py defines TORCHSPLINE_LIBMVEC and links libmvec where it
// finds it, on a machine with AVX-512 / AVX2), sin and cos of 8 lanes are one call each, not 8:
// the recursions' Exp costs mostly these. libmvec's results are within 4 ulp of the scalar libm's
// (the native kernels are tested against the torch ones to 1e-12), and lane-independent.
#if defined(TORCHSPLINE_LIBMVEC) && defined(__AVX512F__) && defined(__AVX2__)
#include <immintrin.h>
extern "C" __m512d _ZGVeN8v_sin(__m512d);
extern "C" __m512d _ZGVeN8v_cos(__m512d);
extern "C" __m256 _ZGVdN8v_sinf(__m256);
extern "C" __m256 _ZGVdN8v_cosf(__m256);

inline Lanes<double, 8> sin(Lanes<double, 8> x) {
  return Lanes<double, 8>::of(reinterpret_cast<Lanes<double, 8>::Vector>(_ZGVeN8v_sin(reinterpret_cast<__m512d>(x.v))));
}
inline Lanes<double, 8> cos(Lanes<double, 8> x) {
  return Lanes<double, 8>::of(reinterpret_cast<Lanes<double, 8>::Vector>(_ZGVeN8v_cos(reinterpret_cast<__m512d>(x.v))));
}
inline Lanes<float, 8> sin(Lanes<float, 8> x) {
  return Lanes<float, 8>::of(reinterpret_cast<Lanes<float, 8>::Vector>(_ZGVdN8v_sinf(reinterpret_cast<__m256>(x.v))));
}
inline Lanes<float, 8> cos(Lanes<float, 8> x) {
  return Lanes<float, 8>::of(reinterpret_cast<Lanes<float, 8>::Vector>(_ZGVdN8v_cosf(reinterpret_cast<__m256>(x.v))));
}
#endif

// The number of lanes with x < limit, and a lane-wise choice (mask from x < limit).
template <typename S, int W>
inline int count_below(Lanes<S, W> x, S limit) {
  int n = 0;
  for (int l = 0; l < W; ++l) n += x.v[l] < limit;
  return n;
}
template <typename S, int W>
inline Lanes<S, W> choose_below(Lanes<S, W> x, S limit, Lanes<S, W> below, Lanes<S, W> above) {
  Lanes<S, W> r;
  for (int l = 0; l < W; ++l) r.v[l] = x.v[l] < limit ? below.v[l] : above.v[l];
  return r;
}

template <typename T>
struct ScalarType {
  using type = T;
};
template <typename S, int W>
struct ScalarType<Lanes<S, W>> {
  using type = S;
};

}  // namespace native
}  // namespace torchspline
