// Fused LayerNorm + affine + activation kernels for the CPU, forward and backward (tdmpc2.kernels builds and loads
// this file): ln_mish (every hidden layer: Linear -> LayerNorm -> Mish) and ln_simnorm (the latent outputs of the
// encoder and the dynamics: Linear -> LayerNorm -> SimNorm).
//
// Why: inductor splits LayerNorm + Mish into four or five passes over the activations (mean, variance, normalise,
// Mish), each an OpenMP loop with a barrier, and costs about 1.1 ns per element on a 2-core AVX-512 CPU; LayerNorm +
// SimNorm takes seven passes (its group-of-8 softmax runs one masked 16-lane vector per group) at 3-4 ns per element.
// These kernels do one row at a time while the row sits in L1 (about 0.3-0.5 ns per element), BENCHMARKS.md. The
// vector path exists for AVX-512 (16 lanes) and AVX2 + FMA (8 lanes, through the same v* wrappers); elsewhere the
// portable scalar loops run (correct, but slower than inductor's code: tdmpc2.kernels.vectorized() is false).
//
// x: (G, R, D) float32 or bfloat16 with contiguous rows (stride 1 in D, any strides in G and R, so the transposed
// output of the shared-input Q layer needs no copy); weight, bias: (G, D) float32 (one LayerNorm affine per group:
// G = 1 for a plain layer, G = ensemble members for the fused Q-functions). Outputs are contiguous. Statistics and
// activations are computed in float32; ln_mish's output has x's dtype, ln_simnorm's is float32 (as LayerNorm and
// softmax under autocast). eps = 1e-5 (torch.nn.LayerNorm's default).
//
// Optional: x_bias (G, D), the preceding Linear's bias, added here (so the matmul runs without its bias epilogue and
// no separate pass adds it), and, for ln_mish, dropout before the LayerNorm (the first Q layer, spec §2.1): element
// c of x is kept with probability 1 - p and scaled by 1 / (1 - p); the mask is a counter-based hash of (c, seed), so
// the backward regenerates it instead of storing it, and no mask tensor is drawn at all (torch's CPU generator costs
// ~4.6 ns per element, which was about a sixth of a model_size=1 update). The seed is a 64-bit integer tensor drawn
// from torch's generator per call.
//
// Mish(v) = v * tanh(softplus(v)) = v * n / (n + 2) with n = e (e + 2), e = exp(min(v, 20)); its derivative is
// n / (n + 2) + 4 v e (e + 1) / (n + 2)^2 (same algebra as tdmpc2.nn.mish). SimNorm(v) = softmax within consecutive
// groups of `group` features (paper Eq. 4), vectorised for the default group of 8.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

// The hand-vectorised path: AVX-512 (16 lanes) or AVX2 + FMA (8 lanes); otherwise portable scalar loops only.
#if defined(__AVX512F__) && defined(__AVX512BW__)
#define TDMPC2_VEC 512
#elif defined(__AVX2__) && defined(__FMA__)
#define TDMPC2_VEC 256
#else
#define TDMPC2_VEC 0
#endif
#if TDMPC2_VEC
#include <immintrin.h>
#endif

#include <algorithm>
#include <cmath>
#include <type_traits>
#include <vector>

namespace {

constexpr float kEps = 1e-5f;

// Dropout mask: lowbias32 (C. Wellons' 32-bit integer hash, two rounds keyed by the seed's halves) of the element's
// flat index; kept where the hash >= p * 2^32.
struct Dropout {
  uint32_t k0 = 0, k1 = 0, thresh = 0;
  float scale = 1.0f;
  bool on = false;
};
inline uint32_t hash32(uint32_t x) {
  x ^= x >> 16;
  x *= 0x7feb352dU;
  x ^= x >> 15;
  x *= 0x846ca68bU;
  x ^= x >> 16;
  return x;
}
inline uint32_t mask_bits(const Dropout& d, uint64_t c) {
  return hash32(hash32(static_cast<uint32_t>(c) ^ d.k0) ^ (d.k1 + static_cast<uint32_t>(c >> 32) * 0x9e3779b9U));
}
inline float drop_s(const Dropout& d, uint64_t c, float v) { return mask_bits(d, c) >= d.thresh ? v * d.scale : 0.0f; }

Dropout make_dropout(double p, const c10::optional<at::Tensor>& seed) {
  Dropout d;
  if (p <= 0.0) return d;
  TORCH_CHECK(p < 1.0, "dropout probability must be < 1");
  TORCH_CHECK(seed.has_value() && seed->numel() == 1, "dropout needs a one-element seed tensor");
  const uint64_t s = static_cast<uint64_t>(seed->to(at::kLong).item<int64_t>());
  d.k0 = static_cast<uint32_t>(s);
  d.k1 = static_cast<uint32_t>(s >> 32);
  d.thresh = static_cast<uint32_t>(std::min(p * 4294967296.0, 4294967295.0));
  d.scale = static_cast<float>(1.0 / (1.0 - p));
  d.on = true;
  return d;
}

// ---- per-element helpers (scalar; the vector path below has twins) ----
inline float to_f(float v) { return v; }
inline float to_f(at::BFloat16 v) { return static_cast<float>(v); }
template <typename T> inline T from_f(float v) { return static_cast<T>(v); }

inline float mish_s(float v) {
  const float e = std::exp(std::min(v, 20.0f));
  const float n = e * (e + 2.0f);
  return v * n / (n + 2.0f);
}
inline float dmish_s(float v) {
  const float e = std::exp(std::min(v, 20.0f));
  const float n = e * (e + 2.0f);
  const float q = 1.0f / (n + 2.0f);
  return n * q + 4.0f * v * e * (e + 1.0f) * q * q;
}

// Element-wise wrappers the row functions below are written in, one per instruction, for either vector width
// (the intrinsics share their names after the _mm512 / _mm256 prefix). vfnma(a, b, c) = c - a * b.
#define TDMPC2_WRAPPERS(P)                                                   \
  inline vf vset(float x) { return P##_set1_ps(x); }                         \
  inline vf vzero() { return P##_setzero_ps(); }                             \
  inline vf vadd(vf a, vf b) { return P##_add_ps(a, b); }                    \
  inline vf vsub(vf a, vf b) { return P##_sub_ps(a, b); }                    \
  inline vf vmul(vf a, vf b) { return P##_mul_ps(a, b); }                    \
  inline vf vmin(vf a, vf b) { return P##_min_ps(a, b); }                    \
  inline vf vmax(vf a, vf b) { return P##_max_ps(a, b); }                    \
  inline vf vfma(vf a, vf b, vf c) { return P##_fmadd_ps(a, b, c); }         \
  inline vf vfnma(vf a, vf b, vf c) { return P##_fnmadd_ps(a, b, c); }       \
  inline vf vloadu(const float* p) { return P##_loadu_ps(p); }               \
  inline void vstoreu(float* p, vf v) { P##_storeu_ps(p, v); }

// lowbias32 on each lane (hash32 above, vectorised).
#define TDMPC2_HASH32_V                                          \
  inline vi hash32_v(vi x) {                                     \
    return ixor_shr(imul(ixor_shr(imul(ixor_shr(x, 16), 0x7feb352dU), 15), 0x846ca68bU), 16); \
  }

#if TDMPC2_VEC == 512
constexpr int64_t W = 16;
using vf = __m512;
TDMPC2_WRAPPERS(_mm512)
inline vf vrcp_lo(vf x) { return _mm512_rcp14_ps(x); }  // 14-bit reciprocal estimate
inline vf vround(vf x) { return _mm512_roundscale_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC); }
inline vf vscale2(vf p, vf k) { return _mm512_scalef_ps(p, k); }  // p * 2^k
inline __m512 load_v(const at::BFloat16* p) {
  const __m256i v = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(p));
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(v), 16));
}
inline void store_v(at::BFloat16* p, __m512 v) {
#if defined(__AVX512BF16__)
  // One instruction (round to nearest even, as torch's conversion).
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(p), reinterpret_cast<__m256i>(_mm512_cvtneps_pbh(v)));
#else
  // Round to nearest even (as torch's float -> bfloat16 conversion); NaN stays NaN.
  const __m512i u = _mm512_castps_si512(v);
  const __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(u, 16), _mm512_set1_epi32(1));
  __m512i r = _mm512_add_epi32(u, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7fff)));
  const __mmask16 nan = _mm512_cmp_ps_mask(v, v, _CMP_UNORD_Q);
  r = _mm512_mask_mov_epi32(r, nan, _mm512_set1_epi32(0x7fc00000));
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(p), _mm512_cvtepi32_epi16(_mm512_srli_epi32(r, 16)));
#endif
}
inline float hsum(__m512 v) { return _mm512_reduce_add_ps(v); }
using vi = __m512i;
inline vi ixor_shr(vi x, int n) { return _mm512_xor_si512(x, _mm512_srli_epi32(x, n)); }  // x ^ (x >> n)
inline vi imul(vi x, uint32_t m) { return _mm512_mullo_epi32(x, _mm512_set1_epi32(static_cast<int>(m))); }
TDMPC2_HASH32_V
// x * mask * scale for the 16 elements with flat indices c .. c + 15 (same bits as mask_bits).
inline __m512 drop_v(const Dropout& d, uint64_t c, __m512 v) {
  const __m512i idx = _mm512_add_epi32(_mm512_set1_epi32(static_cast<int>(static_cast<uint32_t>(c))),
                                       _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15));
  // The high word of c + lane: lanes past a 2^32 boundary carry (idx wrapped below the start).
  const __m512i hi = _mm512_add_epi32(
      _mm512_set1_epi32(static_cast<int>(static_cast<uint32_t>(c >> 32))),
      _mm512_maskz_set1_epi32(_mm512_cmplt_epu32_mask(idx, _mm512_set1_epi32(static_cast<int>(static_cast<uint32_t>(c)))), 1));
  const __m512i k1 = _mm512_add_epi32(_mm512_set1_epi32(static_cast<int>(d.k1)),
                                      _mm512_mullo_epi32(hi, _mm512_set1_epi32(static_cast<int>(0x9e3779b9U))));
  const __m512i h = hash32_v(_mm512_xor_si512(hash32_v(_mm512_xor_si512(idx, _mm512_set1_epi32(static_cast<int>(d.k0)))), k1));
  const __mmask16 keep = _mm512_cmpge_epu32_mask(h, _mm512_set1_epi32(static_cast<int>(d.thresh)));
  return _mm512_maskz_mul_ps(keep, v, _mm512_set1_ps(d.scale));
}
#elif TDMPC2_VEC == 256
constexpr int64_t W = 8;
using vf = __m256;
TDMPC2_WRAPPERS(_mm256)
inline vf vrcp_lo(vf x) { return _mm256_rcp_ps(x); }  // 12-bit reciprocal estimate (still < bf16's 2^-8 / 8)
inline vf vround(vf x) { return _mm256_round_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC); }
// p * 2^k for integral k in [-126, 29] (exp's clamp): the exponent bits built directly (AVX2 has no scalef).
inline vf vscale2(vf p, vf k) {
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(k), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(p, _mm256_castsi256_ps(e));
}
inline vf load_v(const at::BFloat16* p) {
  const __m128i v = _mm_loadu_si128(reinterpret_cast<const __m128i*>(p));
  return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(v), 16));
}
inline void store_v(at::BFloat16* p, vf v) {
  // Round to nearest even (as torch's float -> bfloat16 conversion); NaN stays NaN.
  const __m256i u = _mm256_castps_si256(v);
  const __m256i lsb = _mm256_and_si256(_mm256_srli_epi32(u, 16), _mm256_set1_epi32(1));
  __m256i r = _mm256_add_epi32(u, _mm256_add_epi32(lsb, _mm256_set1_epi32(0x7fff)));
  const __m256i nan = _mm256_castps_si256(_mm256_cmp_ps(v, v, _CMP_UNORD_Q));
  r = _mm256_srli_epi32(_mm256_blendv_epi8(r, _mm256_set1_epi32(0x7fc00000), nan), 16);
  // Pack the eight 16-bit values (packus works per 128-bit lane; the permute joins the two halves).
  const __m256i packed = _mm256_permute4x64_epi64(_mm256_packus_epi32(r, r), 0x08);
  _mm_storeu_si128(reinterpret_cast<__m128i*>(p), _mm256_castsi256_si128(packed));
}
inline float hsum(vf v) {
  __m128 x = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  x = _mm_hadd_ps(x, x);
  return _mm_cvtss_f32(_mm_hadd_ps(x, x));
}
using vi = __m256i;
inline vi ixor_shr(vi x, int n) { return _mm256_xor_si256(x, _mm256_srli_epi32(x, n)); }  // x ^ (x >> n)
inline vi imul(vi x, uint32_t m) { return _mm256_mullo_epi32(x, _mm256_set1_epi32(static_cast<int>(m))); }
TDMPC2_HASH32_V
// Unsigned a >= b per lane (all ones / zero); AVX2 has no unsigned compare.
inline __m256i ge_epu32(__m256i a, __m256i b) { return _mm256_cmpeq_epi32(_mm256_max_epu32(a, b), a); }
// x * mask * scale for the 8 elements with flat indices c .. c + 7 (same bits as mask_bits).
inline vf drop_v(const Dropout& d, uint64_t c, vf v) {
  const __m256i lo = _mm256_set1_epi32(static_cast<int>(static_cast<uint32_t>(c)));
  const __m256i idx = _mm256_add_epi32(lo, _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
  // The high word of c + lane: lanes past a 2^32 boundary carry (idx wrapped below the start).
  const __m256i carry = _mm256_andnot_si256(ge_epu32(idx, lo), _mm256_set1_epi32(1));
  const __m256i hi = _mm256_add_epi32(_mm256_set1_epi32(static_cast<int>(static_cast<uint32_t>(c >> 32))), carry);
  const __m256i k1 = _mm256_add_epi32(_mm256_set1_epi32(static_cast<int>(d.k1)),
                                      _mm256_mullo_epi32(hi, _mm256_set1_epi32(static_cast<int>(0x9e3779b9U))));
  const __m256i h = hash32_v(_mm256_xor_si256(hash32_v(_mm256_xor_si256(idx, _mm256_set1_epi32(static_cast<int>(d.k0)))), k1));
  const __m256i keep = ge_epu32(h, _mm256_set1_epi32(static_cast<int>(d.thresh)));
  return _mm256_and_ps(_mm256_castsi256_ps(keep), vmul(v, vset(d.scale)));
}
#endif

#if TDMPC2_VEC
// load_v / store_v: float32 or bfloat16 memory <-> a float32 vector (the bf16 ones are per ISA above).
inline vf load_v(const float* p) { return vloadu(p); }
inline void store_v(float* p, vf v) { vstoreu(p, v); }

// exp on [-87, 20] (clamped here): 2^k * p(r), |r| <= ln2 / 2, Cephes' degree-6 polynomial (about 1 ulp).
inline vf exp_v(vf x) {
  x = vmin(vmax(x, vset(-87.0f)), vset(20.0f));
  const vf k = vround(vmul(x, vset(1.44269504088896341f)));
  vf r = vfnma(k, vset(0.693359375f), x);
  r = vfnma(k, vset(-2.12194440e-4f), r);
  vf p = vset(1.9875691500e-4f);
  p = vfma(p, r, vset(1.3981999507e-3f));
  p = vfma(p, r, vset(8.3334519073e-3f));
  p = vfma(p, r, vset(4.1665795894e-2f));
  p = vfma(p, r, vset(1.6666665459e-1f));
  p = vfma(p, r, vset(5.0000001201e-1f));
  p = vfma(p, vmul(r, r), vadd(r, vset(1.0f)));
  return vscale2(p, k);
}
// exp to about 4e-5 relative error (degree-4 Taylor polynomial, one-constant range reduction): for bfloat16
// outputs, whose spacing is 2^-8, at two thirds of exp_v's instructions.
inline vf exp_bf16_v(vf x) {
  x = vmin(vmax(x, vset(-87.0f)), vset(20.0f));
  const vf k = vround(vmul(x, vset(1.44269504088896341f)));
  const vf r = vfnma(k, vset(0.693147180559945f), x);
  vf p = vset(1.0f / 24.0f);
  p = vfma(p, r, vset(1.0f / 6.0f));
  p = vfma(p, r, vset(0.5f));
  p = vfma(p, r, vset(1.0f));
  p = vfma(p, r, vset(1.0f));
  return vscale2(p, k);
}
// 1 / x from the reciprocal estimate and one Newton step (~1 ulp away from a division, at a fraction of its cost).
inline vf rcp_v(vf x) {
  const vf r = vrcp_lo(x);
  return vmul(r, vfnma(x, r, vset(2.0f)));
}
#else
constexpr int64_t W = 0;  // no vector path: the scalar loops below do all elements (gcc vectorises some)
#endif

// Mean and 1/std of row x in one pass: sums of (x - x[0]) and its square. The shift by the row's first element keeps
// E[d^2] - E[d]^2 free of cancellation when |mean| >> std (agrees with ATen's Welford to ~1e-7 in float32, tested).
template <typename T>
inline void row_stats(const T* x, int64_t D, float& mean, float& rstd) {
  const float k = to_f(x[0]);
  int64_t j = 0;
  float s = 0.0f, ss = 0.0f;
#if TDMPC2_VEC
  const vf vk = vset(k);
  vf a = vzero(), a2 = vzero();
  for (; j + W <= D; j += W) {
    const vf d = vsub(load_v(x + j), vk);
    a = vadd(a, d);
    a2 = vfma(d, d, a2);
  }
  s = hsum(a);
  ss = hsum(a2);
#endif
  for (; j < D; ++j) {
    const float d = to_f(x[j]) - k;
    s += d;
    ss += d * d;
  }
  const float inv_d = 1.0f / static_cast<float>(D);
  const float m = s * inv_d;
  mean = k + m;
  rstd = 1.0f / std::sqrt(std::max(ss * inv_d - m * m, 0.0f) + kEps);
}

// The LayerNorm input of a row, (x + x_bias) * mask * scale (either part optional), into a float32 buffer. Flat
// indices c0 .. c0 + D - 1 of the logical (G, R, D) layout key the mask.
template <typename T>
inline void stage_row(const Dropout& d, const T* xr, const float* xb, uint64_t c0, int64_t D, float* out) {
  int64_t j = 0;
#if TDMPC2_VEC
  for (; j + W <= D; j += W) {
    vf v = load_v(xr + j);
    if (xb != nullptr) v = vadd(v, vloadu(xb + j));
    store_v(out + j, d.on ? drop_v(d, c0 + j, v) : v);
  }
#endif
  for (; j < D; ++j) {
    const float v = to_f(xr[j]) + (xb != nullptr ? xb[j] : 0.0f);
    out[j] = d.on ? drop_s(d, c0 + j, v) : v;
  }
}

// stage_row into buf for row i (group grp) of the (G, R, D) layout; returns buf.
template <typename T>
inline const float* xs_stage(const Dropout& d, const T* xr, const float* xbp, int64_t grp, uint64_t c0, int64_t D,
                             float* buf) {
  stage_row(d, xr, xbp != nullptr ? xbp + grp * D : nullptr, c0, D, buf);
  return buf;
}

// One row of the forward: yr = mish(layer_norm(xr) * wg + bg).
template <typename TI, typename TO>
inline void forward_row(const TI* xr, TO* yr, const float* wg, const float* bg, int64_t D) {
  float mean, rstd;
  row_stats(xr, D, mean, rstd);
  int64_t j = 0;
#if TDMPC2_VEC
  const vf vm = vset(mean), vr = vset(rstd), two = vset(2.0f);
  for (; j + W <= D; j += W) {
    const vf xh = vmul(vsub(load_v(xr + j), vm), vr);
    const vf v = vfma(xh, load_v(wg + j), load_v(bg + j));
    if constexpr (std::is_same_v<TO, at::BFloat16>) {
      // Rounded to bfloat16 next: the short exp and the bare 14-bit reciprocal (errors ~1e-4 against a spacing of
      // 2^-8; the float32 path below stays within about 1 ulp of torch).
      const vf e = exp_bf16_v(v);
      const vf n = vmul(e, vadd(e, two));
      store_v(yr + j, vmul(vmul(v, n), vrcp_lo(vadd(n, two))));
    } else {
      const vf e = exp_v(v);
      const vf n = vmul(e, vadd(e, two));
      store_v(yr + j, vmul(vmul(v, n), rcp_v(vadd(n, two))));
    }
  }
#endif
  for (; j < D; ++j) yr[j] = from_f<TO>(mish_s((to_f(xr[j]) - mean) * rstd * wg[j] + bg[j]));
}

// What a backward row leaves for the LayerNorm input gradient: xhat in xh, dxhat in dxh, and these.
struct RowGrad {
  float s1, s2, rstd;  // sums of dxhat and dxhat * xhat over the row; 1 / std
};

// LayerNorm's input gradient (dxhat - mean(dxhat) - xhat * mean(dxhat * xhat)) * rstd into out (type TO; may alias
// dxh), also added to gxb where that is given (the Linear bias's gradient, per-thread partial sums).
template <typename TO>
inline void layer_norm_input_grad(const float* xh, const float* dxh, const RowGrad& g, int64_t D, TO* out,
                                  float* gxb) {
  const float m1 = g.s1 / static_cast<float>(D), m2 = g.s2 / static_cast<float>(D), rstd = g.rstd;
  int64_t j = 0;
#if TDMPC2_VEC
  const vf vm1 = vset(m1), vm2 = vset(m2), vr = vset(rstd);
  for (; j + W <= D; j += W) {
    const vf d = vsub(vsub(load_v(dxh + j), vm1), vmul(load_v(xh + j), vm2));
    const vf v = vmul(d, vr);
    store_v(out + j, v);
    if (gxb != nullptr) vstoreu(gxb + j, vadd(vloadu(gxb + j), v));
  }
#endif
  for (; j < D; ++j) {
    const float v = (dxh[j] - m1 - xh[j] * m2) * rstd;
    out[j] = from_f<TO>(v);
    if (gxb != nullptr) gxb[j] += v;
  }
}

// One row of the backward up to dxhat (see RowGrad), accumulating dweight / dbias into gwg, gbg.
template <typename TI, typename TG>
inline RowGrad backward_row(const TI* xr, const TG* gr, const float* wg, const float* bg, float* gwg, float* gbg,
                            float* xh, float* dxh, int64_t D) {
  float mean, rstd;
  row_stats(xr, D, mean, rstd);
  float s1 = 0.0f, s2 = 0.0f;  // sums of dxhat and dxhat * xhat over the row
  int64_t j = 0;
#if TDMPC2_VEC
  const vf vm = vset(mean), vr = vset(rstd);
  const vf one = vset(1.0f), two = vset(2.0f), four = vset(4.0f);
  vf a1 = vzero(), a2 = vzero();
  for (; j + W <= D; j += W) {
    const vf xhat = vmul(vsub(load_v(xr + j), vm), vr);
    const vf wv = load_v(wg + j);
    const vf v = vfma(xhat, wv, load_v(bg + j));
    // A bfloat16 gradient carries 2^-9 relative rounding already: the short exp and bare reciprocal suffice.
    constexpr bool lo = std::is_same_v<TG, at::BFloat16>;
    const vf e = lo ? exp_bf16_v(v) : exp_v(v);
    const vf n = vmul(e, vadd(e, two));
    const vf q = lo ? vrcp_lo(vadd(n, two)) : rcp_v(vadd(n, two));
    const vf t = vmul(vmul(four, v), vmul(e, vadd(e, one)));
    const vf dm = vfma(t, vmul(q, q), vmul(n, q));
    const vf dv = vmul(load_v(gr + j), dm);
    store_v(gwg + j, vfma(dv, xhat, load_v(gwg + j)));
    store_v(gbg + j, vadd(dv, load_v(gbg + j)));
    const vf d = vmul(dv, wv);
    a1 = vadd(a1, d);
    a2 = vfma(d, xhat, a2);
    store_v(xh + j, xhat);
    store_v(dxh + j, d);
  }
  s1 = hsum(a1);
  s2 = hsum(a2);
#endif
  for (; j < D; ++j) {
    const float xhat = (to_f(xr[j]) - mean) * rstd;
    const float v = xhat * wg[j] + bg[j];
    const float dv = to_f(gr[j]) * dmish_s(v);
    gwg[j] += dv * xhat;
    gbg[j] += dv;
    xh[j] = xhat;
    dxh[j] = dv * wg[j];
    s1 += dxh[j];
    s2 += dxh[j] * xhat;
  }
  return {s1, s2, rstd};
}

// ---- LayerNorm + affine + SimNorm (the latent outputs of the encoder and the dynamics) ----
#if TDMPC2_VEC == 512
// Max / sum over each aligned group of 8 lanes, broadcast to the group's lanes (SimNorm's default group size).
inline __m512 group8_max(__m512 v) {
  v = _mm512_max_ps(v, _mm512_permute_ps(v, 0xB1));           // swap neighbours
  v = _mm512_max_ps(v, _mm512_permute_ps(v, 0x4E));           // swap pairs
  return _mm512_max_ps(v, _mm512_shuffle_f32x4(v, v, 0xB1));  // swap the 128-bit quarters of each half
}
inline __m512 group8_sum(__m512 v) {
  v = _mm512_add_ps(v, _mm512_permute_ps(v, 0xB1));
  v = _mm512_add_ps(v, _mm512_permute_ps(v, 0x4E));
  return _mm512_add_ps(v, _mm512_shuffle_f32x4(v, v, 0xB1));
}
#elif TDMPC2_VEC == 256
// The 8 lanes are one group: reductions over the whole vector.
inline __m256 group8_max(__m256 v) {
  v = _mm256_max_ps(v, _mm256_permute_ps(v, 0xB1));
  v = _mm256_max_ps(v, _mm256_permute_ps(v, 0x4E));
  return _mm256_max_ps(v, _mm256_permute2f128_ps(v, v, 0x01));  // swap the 128-bit halves
}
inline __m256 group8_sum(__m256 v) {
  v = _mm256_add_ps(v, _mm256_permute_ps(v, 0xB1));
  v = _mm256_add_ps(v, _mm256_permute_ps(v, 0x4E));
  return _mm256_add_ps(v, _mm256_permute2f128_ps(v, v, 0x01));
}
#endif

// In place: softmax within consecutive groups of `group` elements of v (D a multiple of group).
inline void softmax_groups(float* v, int64_t D, int64_t group) {
  int64_t j = 0;
#if TDMPC2_VEC
  if (group == 8) {
    for (; j + W <= D; j += W) {
      const vf x = vloadu(v + j);
      const vf e = exp_v(vsub(x, group8_max(x)));
      vstoreu(v + j, vmul(e, rcp_v(group8_sum(e))));
    }
  }
#endif
  for (; j < D; j += group) {
    float m = v[j], s = 0.0f;
    for (int64_t k = 1; k < group; ++k) m = std::max(m, v[j + k]);
    for (int64_t k = 0; k < group; ++k) s += (v[j + k] = std::exp(v[j + k] - m));
    const float inv = 1.0f / s;
    for (int64_t k = 0; k < group; ++k) v[j + k] *= inv;
  }
}

// One row of the forward: yr = simnorm(layer_norm(xr) * wg + bg), float32.
template <typename TI>
inline void simnorm_forward_row(const TI* xr, float* yr, const float* wg, const float* bg, int64_t D, int64_t group) {
  float mean, rstd;
  row_stats(xr, D, mean, rstd);
  int64_t j = 0;
#if TDMPC2_VEC
  const vf vm = vset(mean), vr = vset(rstd);
  for (; j + W <= D; j += W) {
    const vf xh = vmul(vsub(load_v(xr + j), vm), vr);
    vstoreu(yr + j, vfma(xh, load_v(wg + j), load_v(bg + j)));
  }
#endif
  for (; j < D; ++j) yr[j] = (to_f(xr[j]) - mean) * rstd * wg[j] + bg[j];
  softmax_groups(yr, D, group);
}

// One row of the backward (gradient gr of the float32 output): as backward_row, with SimNorm's Jacobian
// ds -> s * (ds - sum_group(ds * s)) in place of Mish's derivative.
template <typename TI>
inline RowGrad simnorm_backward_row(const TI* xr, const float* gr, const float* wg, const float* bg, float* gwg,
                                    float* gbg, float* xh, float* dxh, int64_t D, int64_t group) {
  float mean, rstd;
  row_stats(xr, D, mean, rstd);
  for (int64_t j = 0; j < D; ++j) {  // gcc vectorises this loop
    xh[j] = (to_f(xr[j]) - mean) * rstd;
    dxh[j] = xh[j] * wg[j] + bg[j];
  }
  softmax_groups(dxh, D, group);  // dxh = s
  float s1 = 0.0f, s2 = 0.0f;
  int64_t j = 0;
#if TDMPC2_VEC
  if (group == 8) {
    vf a1 = vzero(), a2 = vzero();
    for (; j + W <= D; j += W) {
      const vf s = vloadu(dxh + j), g = vloadu(gr + j), xhat = vloadu(xh + j);
      const vf dv = vmul(s, vsub(g, group8_sum(vmul(g, s))));
      vstoreu(gwg + j, vfma(dv, xhat, vloadu(gwg + j)));
      vstoreu(gbg + j, vadd(dv, vloadu(gbg + j)));
      const vf d = vmul(dv, vloadu(wg + j));
      a1 = vadd(a1, d);
      a2 = vfma(d, xhat, a2);
      vstoreu(dxh + j, d);
    }
    s1 = hsum(a1);
    s2 = hsum(a2);
  }
#endif
  for (; j < D; j += group) {
    float dot = 0.0f;
    for (int64_t k = j; k < j + group; ++k) dot += gr[k] * dxh[k];
    for (int64_t k = j; k < j + group; ++k) {
      const float dv = dxh[k] * (gr[k] - dot);
      gwg[k] += dv * xh[k];
      gbg[k] += dv;
      dxh[k] = dv * wg[k];
      s1 += dxh[k];
      s2 += dxh[k] * xh[k];
    }
  }
  return {s1, s2, rstd};
}

// The row functions the two kernels plug into forward_impl / backward_impl.
struct MishRows {
  template <typename TI, typename TO>
  void forward(const TI* xr, TO* yr, const float* wg, const float* bg, int64_t D) const {
    forward_row(xr, yr, wg, bg, D);
  }
  template <typename TI, typename TG>
  RowGrad backward(const TI* xr, const TG* gr, const float* wg, const float* bg, float* gwg, float* gbg, float* xh,
                   float* dxh, int64_t D) const {
    return backward_row(xr, gr, wg, bg, gwg, gbg, xh, dxh, D);
  }
};
struct SimNormRows {
  int64_t group;
  template <typename TI>
  void forward(const TI* xr, float* yr, const float* wg, const float* bg, int64_t D) const {
    simnorm_forward_row(xr, yr, wg, bg, D, group);
  }
  template <typename TI>
  RowGrad backward(const TI* xr, const float* gr, const float* wg, const float* bg, float* gwg, float* gbg,
                   float* xh, float* dxh, int64_t D) const {
    return simnorm_backward_row(xr, gr, wg, bg, gwg, gbg, xh, dxh, D, group);
  }
};

template <typename T, typename TO, typename Rows>
void forward_impl(const at::Tensor& x, const float* xbp, const at::Tensor& w, const at::Tensor& b,
                  const Dropout& drop, at::Tensor& y, const Rows& rows) {
  const int64_t G = x.size(0), R = x.size(1), D = x.size(2), sg = x.stride(0), sr = x.stride(1);
  const T* xp = x.const_data_ptr<T>();
  TO* yp = y.mutable_data_ptr<TO>();
  const float* wp = w.const_data_ptr<float>();
  const float* bp = b.const_data_ptr<float>();
  const bool stage = drop.on || xbp != nullptr;
  at::parallel_for(0, G * R, std::max<int64_t>(1, 8192 / D), [&](int64_t begin, int64_t end) {
    std::vector<float> buf(stage ? D : 0);
    for (int64_t i = begin; i < end; ++i) {
      const int64_t grp = i / R;
      const T* xr = xp + grp * sg + (i % R) * sr;
      const uint64_t c0 = static_cast<uint64_t>(i * D);
      if (stage) {
        rows.forward(xs_stage(drop, xr, xbp, grp, c0, D, buf.data()), yp + i * D, wp + grp * D, bp + grp * D, D);
      } else {
        rows.forward(xr, yp + i * D, wp + grp * D, bp + grp * D, D);
      }
    }
  });
}

// Partial sums (per thread) of dweight, dbias and, with an x_bias, of dx_bias: gw/gb/gxb_part (threads, G, D).
// The output gradient gy has type TG (x's dtype for Mish, float32 for SimNorm).
template <typename T, typename TG, typename Rows>
void backward_impl(const at::Tensor& gy, const at::Tensor& x, const float* xbp, const at::Tensor& w,
                   const at::Tensor& b, const Dropout& drop, at::Tensor& gx, at::Tensor& gw_part,
                   at::Tensor& gb_part, float* gxbp, const Rows& rows) {
  const int64_t G = x.size(0), R = x.size(1), D = x.size(2), sg = x.stride(0), sr = x.stride(1);
  const int64_t gsg = gy.stride(0), gsr = gy.stride(1);
  const TG* gyp = gy.const_data_ptr<TG>();
  const T* xp = x.const_data_ptr<T>();
  T* gxp = gx.mutable_data_ptr<T>();
  const float* wp = w.const_data_ptr<float>();
  const float* bp = b.const_data_ptr<float>();
  float* gwp = gw_part.mutable_data_ptr<float>();  // zero-initialised
  float* gbp = gb_part.mutable_data_ptr<float>();
  const bool stage = drop.on || xbp != nullptr;
  at::parallel_for(0, G * R, std::max<int64_t>(1, 8192 / D), [&](int64_t begin, int64_t end) {
    const int64_t tid = at::get_thread_num();
    std::vector<float> buf((stage ? 3 : 2) * D);
    float* xh = buf.data();  // xhat of the row
    float* dxh = xh + D;     // dxhat, then the gradient of the LayerNorm input, then of x
    float* xs = dxh + D;     // the staged LayerNorm input
    for (int64_t i = begin; i < end; ++i) {
      const int64_t grp = i / R, r = i % R;
      const float* wg = wp + grp * D;
      const float* bg = bp + grp * D;
      float* gwg = gwp + (tid * G + grp) * D;
      float* gbg = gbp + (tid * G + grp) * D;
      const T* xr = xp + grp * sg + r * sr;
      const TG* gr = gyp + grp * gsg + r * gsr;
      const uint64_t c0 = static_cast<uint64_t>(i * D);
      const RowGrad rg = stage ? rows.backward(xs_stage(drop, xr, xbp, grp, c0, D, xs), gr, wg, bg, gwg, gbg, xh, dxh, D)
                               : rows.backward(xr, gr, wg, bg, gwg, gbg, xh, dxh, D);
      T* gxr = gxp + i * D;
      float* gxbg = gxbp != nullptr ? gxbp + (tid * G + grp) * D : nullptr;
      if (!drop.on) {
        layer_norm_input_grad(xh, dxh, rg, D, gxr, gxbg);  // one pass: dx, and the bias gradient
        continue;
      }
      layer_norm_input_grad(xh, dxh, rg, D, dxh, static_cast<float*>(nullptr));
      stage_row(drop, static_cast<const float*>(dxh), nullptr, c0, D, dxh);  // the same mask and scale
      int64_t j = 0;
#if TDMPC2_VEC
      for (; j + W <= D; j += W) {
        const vf v = load_v(dxh + j);
        store_v(gxr + j, v);
        if (gxbg != nullptr) store_v(gxbg + j, vadd(load_v(gxbg + j), v));
      }
#endif
      for (; j < D; ++j) {
        gxr[j] = from_f<T>(dxh[j]);
        if (gxbg != nullptr) gxbg[j] += dxh[j];
      }
    }
  });
}

void check_inputs(const at::Tensor& x, const at::Tensor& w, const at::Tensor& b) {
  TORCH_CHECK(x.device().is_cpu(), "tdmpc2 kernels are CPU kernels");
  TORCH_CHECK(x.dim() == 3 && (x.stride(2) == 1 || x.size(2) == 1), "tdmpc2 kernels expect (G, R, D) with contiguous rows");
  TORCH_CHECK(x.scalar_type() == at::kFloat || x.scalar_type() == at::kBFloat16,
              "tdmpc2 kernels support float32 and bfloat16 inputs");
  TORCH_CHECK(w.scalar_type() == at::kFloat && b.scalar_type() == at::kFloat, "LayerNorm weight/bias must be float32");
  TORCH_CHECK(w.is_contiguous() && b.is_contiguous() && w.dim() == 2 && b.sizes() == w.sizes() &&
                  w.size(0) == x.size(0) && w.size(1) == x.size(2),
              "LayerNorm weight/bias must be contiguous (G, D) matching the input");
}

const float* check_x_bias(const c10::optional<at::Tensor>& xb, const at::Tensor& w) {
  if (!xb.has_value()) return nullptr;
  TORCH_CHECK(xb->scalar_type() == at::kFloat && xb->is_contiguous() && xb->sizes() == w.sizes(),
              "x_bias must be a contiguous float32 (G, D) tensor");
  return xb->const_data_ptr<float>();
}

// Shared backward driver: dx (x's dtype), dweight, dbias and dx_bias (an empty tensor without x_bias). The output
// gradient is read in float32 where the op's output is float32 (float_grad: SimNorm), else in x's dtype (Mish).
template <bool float_grad, typename Rows>
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> backward_common(
    const at::Tensor& grad, const at::Tensor& x, const float* xbp, const at::Tensor& weight, const at::Tensor& bias,
    const Dropout& drop, const Rows& rows) {
  at::Tensor gy = grad.to(float_grad ? at::kFloat : x.scalar_type());
  if (gy.size(2) > 1 && gy.stride(2) != 1) gy = gy.contiguous();  // rows must be contiguous
  TORCH_CHECK(gy.sizes() == x.sizes(), "gradient and input shapes differ");
  at::Tensor gx = at::empty(x.sizes(), x.options());
  const int64_t T = at::get_num_threads();
  at::Tensor gw = at::zeros({T, weight.size(0), weight.size(1)}, weight.options());
  at::Tensor gb = at::zeros({T, weight.size(0), weight.size(1)}, weight.options());
  at::Tensor gxb = xbp != nullptr ? at::zeros({T, weight.size(0), weight.size(1)}, weight.options())
                                  : at::empty({0}, weight.options());
  float* gxbp = xbp != nullptr ? gxb.mutable_data_ptr<float>() : nullptr;
  if (x.scalar_type() == at::kFloat) {
    backward_impl<float, float>(gy, x, xbp, weight, bias, drop, gx, gw, gb, gxbp, rows);
  } else {
    using TG = std::conditional_t<float_grad, float, at::BFloat16>;
    backward_impl<at::BFloat16, TG>(gy, x, xbp, weight, bias, drop, gx, gw, gb, gxbp, rows);
  }
  return {gx, gw.sum(0), gb.sum(0), xbp != nullptr ? gxb.sum(0) : gxb};
}

at::Tensor ln_mish(const at::Tensor& x, const c10::optional<at::Tensor>& x_bias, const at::Tensor& weight,
                   const at::Tensor& bias, double p, const c10::optional<at::Tensor>& seed) {
  check_inputs(x, weight, bias);
  const float* xbp = check_x_bias(x_bias, weight);
  const Dropout drop = make_dropout(p, seed);
  at::Tensor y = at::empty(x.sizes(), x.options());
  if (x.scalar_type() == at::kFloat) {
    forward_impl<float, float>(x, xbp, weight, bias, drop, y, MishRows{});
  } else {
    forward_impl<at::BFloat16, at::BFloat16>(x, xbp, weight, bias, drop, y, MishRows{});
  }
  return y;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> ln_mish_backward(
    const at::Tensor& grad, const at::Tensor& x, const c10::optional<at::Tensor>& x_bias, const at::Tensor& weight,
    const at::Tensor& bias, double p, const c10::optional<at::Tensor>& seed) {
  check_inputs(x, weight, bias);
  const float* xbp = check_x_bias(x_bias, weight);
  return backward_common<false>(grad, x, xbp, weight, bias, make_dropout(p, seed), MishRows{});
}

void check_group(const at::Tensor& x, int64_t group) {
  TORCH_CHECK(group > 0 && x.size(2) % group == 0, "SimNorm group size ", group, " does not divide ", x.size(2));
}

// Float32 output whatever x's dtype (as LayerNorm and softmax under autocast).
at::Tensor ln_simnorm(const at::Tensor& x, const c10::optional<at::Tensor>& x_bias, const at::Tensor& weight,
                      const at::Tensor& bias, int64_t group) {
  check_inputs(x, weight, bias);
  check_group(x, group);
  const float* xbp = check_x_bias(x_bias, weight);
  at::Tensor y = at::empty(x.sizes(), x.options().dtype(at::kFloat));
  if (x.scalar_type() == at::kFloat) {
    forward_impl<float, float>(x, xbp, weight, bias, Dropout{}, y, SimNormRows{group});
  } else {
    forward_impl<at::BFloat16, float>(x, xbp, weight, bias, Dropout{}, y, SimNormRows{group});
  }
  return y;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> ln_simnorm_backward(
    const at::Tensor& grad, const at::Tensor& x, const c10::optional<at::Tensor>& x_bias, const at::Tensor& weight,
    const at::Tensor& bias, int64_t group) {
  check_inputs(x, weight, bias);
  check_group(x, group);
  const float* xbp = check_x_bias(x_bias, weight);
  return backward_common<true>(grad, x, xbp, weight, bias, Dropout{}, SimNormRows{group});
}

// Elements per vector of the hand-vectorised path; 0 where only the portable scalar loops were compiled.
int64_t vector_width() { return W; }

}  // namespace

TORCH_LIBRARY(tdmpc2, m) {
  m.def("vector_width() -> int", &vector_width);
  m.def("ln_mish(Tensor x, Tensor? x_bias, Tensor weight, Tensor bias, float p, Tensor? seed) -> Tensor");
  m.def("ln_mish_backward(Tensor grad, Tensor x, Tensor? x_bias, Tensor weight, Tensor bias, float p, "
        "Tensor? seed) -> (Tensor, Tensor, Tensor, Tensor)");
  m.def("ln_simnorm(Tensor x, Tensor? x_bias, Tensor weight, Tensor bias, int group) -> Tensor");
  m.def("ln_simnorm_backward(Tensor grad, Tensor x, Tensor? x_bias, Tensor weight, Tensor bias, int group) "
        "-> (Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(tdmpc2, CPU, m) {
  m.impl("ln_mish", &ln_mish);
  m.impl("ln_mish_backward", &ln_mish_backward);
  m.impl("ln_simnorm", &ln_simnorm);
  m.impl("ln_simnorm_backward", &ln_simnorm_backward);
}
