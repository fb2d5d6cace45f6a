// What the kernels share: SIMD vector types (one lane per track), lane-wise loads and stores of
// a block of tracks, vectorised exp, and the split of the tracks over threads.
//
// Portable: the vectors are GCC/Clang vector extensions, which compile to AVX-512, AVX2 or SSE
// on x86-64 and to NEON on aarch64 (a 32-byte vector is two NEON registers); the only
// instruction-set code, the streaming stores, is guarded, with a plain store elsewhere.
#pragma once

#include "kernels.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#if defined(__x86_64__) || defined(_M_X64)
#include <immintrin.h>
#endif
#include <limits>
#include <atomic>
#include <type_traits>
#include <vector>

namespace {

#if defined(__AVX512F__)
constexpr int kVectorBytes = 64;
#else
constexpr int kVectorBytes = 32;
#endif
constexpr int kMaxLanes = kVectorBytes / sizeof(float);

typedef float vfloat __attribute__((vector_size(kVectorBytes)));
typedef double vdouble __attribute__((vector_size(kVectorBytes)));
template <typename S> struct Simd;
template <> struct Simd<float> { using V = vfloat; static constexpr int kMantissa = 23, kBias = 127; };
template <> struct Simd<double> { using V = vdouble; static constexpr int kMantissa = 52, kBias = 1023; };
template <typename S> constexpr int lanes() { return kVectorBytes / sizeof(S); }

template <typename V> using Scalar = std::remove_cv_t<std::remove_reference_t<decltype(V{}[0])>>;
template <typename V> constexpr int width() { return sizeof(V) / sizeof(Scalar<V>); }
template <typename V> inline V splat(double value) { return V{} + Scalar<V>(value); }

template <typename V, typename F> inline V lanewise(V x, F f) {
  V out = {};
  for (int l = 0; l < width<V>(); ++l) out[l] = f(x[l]);
  return out;
}
template <typename V> inline V vsqrt(V x) { return lanewise(x, [](auto a) { return std::sqrt(a); }); }
template <typename V> inline V vlog(V x) { return lanewise(x, [](auto a) { return std::log(a); }); }
template <typename V> inline V vmax(V a, V b) { return a > b ? a : b; }

// exp on whole vectors: e^x = 2^n e^r with n = round(x / ln 2) and |r| <= ln(2)/2, e^r by its
// Taylor polynomial (degree 7 for float, 13 for double: truncation below half an ulp), 2^n
// written into the exponent bits. Within about 2 ulp of std::exp on the clamped range; the
// clamp keeps 2^n a normal number (exp(-inf) gives the smallest normal, not 0), NaN stays NaN.
template <typename V> inline V vexp(V x) {
  using S = Scalar<V>;
  using T = Simd<S>;
  typedef typename std::conditional<sizeof(S) == 4, int32_t, int64_t>::type Int;
  typedef Int I __attribute__((vector_size(sizeof(V))));  // the lanes of V as integers
  constexpr bool single = sizeof(S) == 4;
  constexpr double lo = single ? -87.3 : -708.3, hi = single ? 88.3 : 709.0;
  constexpr double ln2_hi = single ? 0.693145751953125 : 0.693147180369123816490;
  constexpr double ln2_lo = single ? 1.428606765330187e-06 : 1.90821492927058770002e-10;
  constexpr double shifter = single ? 12582912.0 : 6755399441055744.0;  // 1.5 * 2^mantissa: adding it rounds
  x = x < S(lo) ? splat<V>(lo) : x;
  x = x > S(hi) ? splat<V>(hi) : x;
  const V n = (x * S(1.4426950408889634) + S(shifter)) - S(shifter);
  const V r = (x - n * S(ln2_hi)) - n * S(ln2_lo);
  constexpr int degree = single ? 7 : 13;
  V p = splat<V>(1.0);
#pragma GCC unroll 14
  for (int k = degree; k >= 1; --k) p = p * r * S(1.0 / k) + S(1.0);  // Horner: 1 + r (1 + r/2 (1 + r/3 (...)))
  const I exponent = (__builtin_convertvector(n, I) + I{} + T::kBias) << T::kMantissa;
  V scale;
  std::memcpy(&scale, &exponent, sizeof(V));
  return p * scale;
}

// Unrolled Cholesky L L^T = S (no pivoting), with the reciprocal pivots 1/L[j][j]; returns
// the lanes whose every pivot is positive (a NaN pivot compares false).
template <int D, typename V> inline auto cholesky(const V S[D][D], V L[D][D], V inverse_diagonal[D]) {
  auto ok = V{} == V{};
  for (int j = 0; j < D; ++j) {
    V pivot = S[j][j];
    for (int k = 0; k < j; ++k) pivot -= L[j][k] * L[j][k];
    ok = ok & (pivot > 0);
    L[j][j] = vsqrt(pivot);
    inverse_diagonal[j] = splat<V>(1) / L[j][j];
    for (int i = j + 1; i < D; ++i) {
      V total = S[i][j];
      for (int k = 0; k < j; ++k) total -= L[i][k] * L[j][k];
      L[i][j] = total * inverse_diagonal[j];
    }
  }
  return ok;
}

// log N(r; 0, L L^T) of a 4-D residual from the factor and its reciprocal pivots.
template <typename V> inline V log_likelihood4(const V L[4][4], const V inverse_diagonal[4], const V residual[4]) {
  constexpr double kLog2Pi = 1.8378770664093453;
  V whitened[4], square = V{};
  for (int a = 0; a < 4; ++a) {
    V total = residual[a];
    for (int k = 0; k < a; ++k) total -= L[a][k] * whitened[k];
    whitened[a] = total * inverse_diagonal[a];
    square += whitened[a] * whitened[a];
  }
  // log det S = 2 sum log L_aa, two logs of pairs (a pair of float32 std's cannot underflow).
  const V log_det = splat<V>(2) * (vlog(L[0][0] * L[1][1]) + vlog(L[2][2] * L[3][3]));
  return splat<V>(-0.5) * (square + log_det + splat<V>(4 * kLog2Pi));
}

// A whole-vector store that bypasses the caches (no read for ownership), for large arrays
// written now and read much later; `p` must be aligned to the vector. Call stream_fence()
// before another thread reads them.
template <typename V> inline void stream(void* p, V v) {
#if defined(__AVX512F__)
  if constexpr (sizeof(Scalar<V>) == 4) _mm512_stream_ps(static_cast<float*>(p), (__m512)v);
  else _mm512_stream_pd(static_cast<double*>(p), (__m512d)v);
#elif defined(__AVX__)
  if constexpr (sizeof(Scalar<V>) == 4) _mm256_stream_ps(static_cast<float*>(p), (__m256)v);
  else _mm256_stream_pd(static_cast<double*>(p), (__m256d)v);
#else
  std::memcpy(p, &v, sizeof(V));
#endif
}
// memcpy through stream() (kb_stream_copy): the bytes before the first and after the last
// aligned vector of `to` by plain stores.
inline void stream_copy(void* to, const void* from, size_t bytes) {
  char* d = static_cast<char*>(to);
  const char* s = static_cast<const char*>(from);
  const size_t head = std::min(bytes, (kVectorBytes - reinterpret_cast<uintptr_t>(d) % kVectorBytes) % kVectorBytes);
  std::memcpy(d, s, head);
  d += head, s += head, bytes -= head;
  for (; bytes >= size_t(kVectorBytes); d += kVectorBytes, s += kVectorBytes, bytes -= kVectorBytes) {
    vfloat v;
    std::memcpy(&v, s, sizeof(v));
    stream(d, v);
  }
  std::memcpy(d, s, bytes);
}
inline void stream_fence() {
#if defined(__x86_64__) || defined(_M_X64)
  _mm_sfence();  // streaming stores are weakly ordered
#else
  std::atomic_thread_fence(std::memory_order_release);
#endif
}

// Lane l of a block is track idx[l]; idx is padded to the full width by repeating its last
// track, so every lane holds real, finite numbers. Stores write the first `count` lanes.
struct Block {
  const int64_t* idx;
  int count;
};

template <typename V, typename IO> inline V load(const IO* base, int64_t stride, int64_t offset, Block b) {
  V v;
  for (int l = 0; l < width<V>(); ++l) v[l] = base[b.idx[l] * stride + offset];
  return v;
}
template <typename V, typename IO> inline void store(IO* base, int64_t stride, int64_t offset, Block b, V v) {
  for (int l = 0; l < b.count; ++l) base[b.idx[l] * stride + offset] = IO(v[l]);
}
template <typename V> inline auto load_flag(const uint8_t* base, int64_t stride, int64_t offset, Block b) {
  V v;
  for (int l = 0; l < width<V>(); ++l) v[l] = base[b.idx[l] * stride + offset] ? 1 : 0;
  return v > 0;
}
template <typename M> inline void store_flag(uint8_t* base, int64_t stride, int64_t offset, Block b, M m) {
  for (int l = 0; l < b.count; ++l) base[b.idx[l] * stride + offset] = m[l] != 0;
}

// Blocks of L consecutive tracks of [begin, end), padded as Block says.
template <int L, typename Fn> inline void for_each_block(int64_t begin, int64_t end, Fn fn) {
  int64_t idx[L];
  for (int64_t start = begin; start < end; start += L) {
    const int count = int(std::min<int64_t>(L, end - start));
    for (int l = 0; l < L; ++l) idx[l] = start + std::min(l, count - 1);
    fn(Block{idx, count});
  }
}

// fn(part, begin, end) on `parts` contiguous ranges of [0, n) that start at multiples of L, on
// torch's intra-op threads (kb_parallel).
template <int L, typename Fn> inline void parallel_parts(int64_t n, int64_t parts, Fn fn) {
  const int64_t blocks = (n + L - 1) / L;
  parts = std::max<int64_t>(1, std::min(parts, blocks));
  auto bound = [&](int64_t part) { return std::min(n, blocks * part / parts * L); };
  auto run = [&](int64_t part) { fn(part, bound(part), bound(part + 1)); };
  if (parts == 1) return run(0);
  kb_parallel(parts, [](void* context, int64_t part) { (*static_cast<decltype(run)*>(context))(part); }, &run);
}

}  // namespace
