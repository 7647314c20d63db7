// Vector math for the CPU kernels (AVX-512, 16 float32 lanes): e^x and the exact GELU.
#ifndef VGGT_OCC_SIMD_MATH_H_
#define VGGT_OCC_SIMD_MATH_H_

#include <immintrin.h>

namespace vggt_occ {

// e^x for x <= 0: x = n ln2 + r, |r| <= ln2 / 2, e^r by its Taylor polynomial of degree `Degree`: 7 keeps
// float32 (~1 ulp; truncation 5e-9 relative), 5 suffices for probabilities rounded to bf16 (2.4e-6 against the
// rounding's 2^-9 = 2e-3).
template <int Degree>
inline __m512 Exp(__m512 x) {
  static_assert(Degree == 5 || Degree == 7);
  x = _mm512_max_ps(x, _mm512_set1_ps(-87.0f));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 p = _mm512_set1_ps(1.0f / 120);
  if constexpr (Degree == 7) {
    p = _mm512_set1_ps(1.0f / 5040);
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 720));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 120));
  }
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 24));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 6));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.5f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f));
  return _mm512_scalef_ps(p, n);
}

// GELU(x) = x / 2 (1 + erf(x / sqrt 2)) (torch's nn.GELU()), 1 + erf(z) taken as erfc(-z) for z < 0 and
// 2 - erfc(z) for z >= 0 (no cancellation in the negative tail), erfc(|z|) = t P(t) e^(-z^2), t = 1 / (1 + p |z|),
// by Abramowitz & Stegun 7.1.26 (|error| <= 1.5e-7; the kernels round the result to bf16, 2^-9 relative).
inline __m512 Gelu(__m512 x) {
  const __m512 z = _mm512_mul_ps(_mm512_abs_ps(x), _mm512_set1_ps(0.70710678f));
  const __m512 d = _mm512_fmadd_ps(z, _mm512_set1_ps(0.3275911f), _mm512_set1_ps(1.0f));
  __m512 t = _mm512_rcp14_ps(d);  // one Newton step: ~2^-28 relative
  t = _mm512_mul_ps(t, _mm512_fnmadd_ps(d, t, _mm512_set1_ps(2.0f)));
  __m512 p = _mm512_set1_ps(1.061405429f);
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(-1.453152027f));
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(1.421413741f));
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(-0.284496736f));
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(0.254829592f));
  const __m512 minus_z2 = _mm512_mul_ps(_mm512_sub_ps(_mm512_setzero_ps(), z), z);
  const __m512 erfc = _mm512_mul_ps(_mm512_mul_ps(p, t), Exp<7>(minus_z2));
  const __mmask16 negative = _mm512_cmp_ps_mask(x, _mm512_setzero_ps(), _CMP_LT_OQ);
  const __m512 one_plus_erf = _mm512_mask_mov_ps(_mm512_sub_ps(_mm512_set1_ps(2.0f), erfc), negative, erfc);
  return _mm512_mul_ps(_mm512_mul_ps(x, _mm512_set1_ps(0.5f)), one_plus_erf);
}

}  // namespace vggt_occ

#endif  // VGGT_OCC_SIMD_MATH_H_
