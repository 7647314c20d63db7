// Exact scaled dot-product attention for x86 CPUs, XLA FFI custom calls: bf16 on AMX-BF16, float32 on AVX-512.
//
// q [B, N, H, D], k / v [B, M, H, D] (channel-last, as models/vggt/attention.py passes them), D a multiple of 32
// up to 256 -> out [B, N, H, D] in the inputs' dtype, lse [B, H, N] float32 (logsumexp of the scaled logits, for
// the VJP). bf16 numerics follow torch's CPU flash-attention kernel under autocast: q k^T in bf16 with float32
// accumulation, the 1/sqrt(D) scale, max and exp in float32, the probabilities rounded to bf16 for the p v
// matmul (float32 accumulation), the normalisation on the float32 output. The softmax sum (float32) adds the
// rounded probabilities, those the p v matmul uses, as the chunked XLA loop's ones column does (autocast_a
// fixture, worst layer error against autocast's: 1.04x, 1.05x summing the unrounded values; 0.99x since the exp
// became degree 5, which moves which probabilities round up).
//
// float32: every step in float32 FMA, p v summed in chunks of keys.
//
// Work (bf16): first k and v of every (batch, head) are repacked into AMX's pair-interleaved B-operand tiles; then
// each item, 32 queries of one (batch, head), computes its [32, M] float32 logits with AMX, the softmax with
// AVX-512 in place (the whole key range at once, no online rescaling), and p v with AMX. float32 alike with
// 64-query items, k packed 16 keys per vector, register-blocked FMA loops. Items run on XLA's intra-op thread
// pool.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include "amx.h"
#include "simd_math.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using vggt_occ::Exp;
using vggt_occ::kTile;
using vggt_occ::ParallelFor;
using vggt_occ::RequestAmx;

constexpr int kQueries = 32;     // queries per bf16 work item: two tile rows
constexpr int kQueriesF32 = 64;  // queries per float32 work item: each k / v block loaded serves 64 queries
constexpr int kKeys = 32;     // keys per step: two C tiles of logits, one k-chunk of the p v product
constexpr int kMaxDim = 256;

struct Dims {
  int64_t batch, queries, keys, heads, dim;
  int64_t keys_padded() const { return (keys + kKeys - 1) / kKeys * kKeys; }
  // where (batch, head) pair i = b * heads + h starts in q / out [B, N, H, D] and in k / v [B, M, H, D]
  int64_t query_offset(int64_t i) const { return (i / heads * queries * heads + i % heads) * dim; }
  int64_t key_offset(int64_t i) const { return (i / heads * keys * heads + i % heads) * dim; }
};

// Lanes of keys [j, j + 16) below `keys`.
inline __mmask16 Valid(int64_t j, int64_t keys) {
  return j + 16 <= keys ? 0xFFFF : (j < keys ? static_cast<__mmask16>((1u << (keys - j)) - 1) : 0);
}

// The softmax of rows [0, rows) of logits [., keys_padded] (keys beyond d.keys ignored): e = exp(scale s - max)
// in float32, stored as bf16 into probs (padded keys 0) when Prob is uint16_t, else in place of the logits.
// sums[m] = the float32 sum of the stored values, lse[m] = scale max + log(sum). Later rows are left as they are
// (the matmuls run them; their outputs are dropped).
template <typename Prob>
void SoftmaxRows(float* logits, const Dims& d, float scale, int64_t rows, Prob* probs, float* sums, float* lse) {
  const int64_t kpad = d.keys_padded();
  const __m512 vscale = _mm512_set1_ps(scale);
  for (int64_t m = 0; m < rows; ++m) {
    float* row = logits + m * kpad;
    Prob* prow = probs + m * kpad;
    __m512 vmax = _mm512_set1_ps(-INFINITY);
    for (int64_t j = 0; j < kpad; j += 16) {
      vmax = _mm512_mask_max_ps(vmax, Valid(j, d.keys), vmax, _mm512_loadu_ps(row + j));
    }
    const float mx = _mm512_reduce_max_ps(vmax) * scale;  // = the max of the scaled logits (rounding is monotonic)
    const __m512 vmx = _mm512_set1_ps(mx);
    __m512 vsum = _mm512_setzero_ps();
    for (int64_t j = 0; j < kpad; j += 16) {
      constexpr int kDegree = sizeof(Prob) == 2 ? 5 : 7;
      __m512 e = _mm512_fmsub_ps(_mm512_loadu_ps(row + j), vscale, vmx);
      e = _mm512_maskz_mov_ps(Valid(j, d.keys), Exp<kDegree>(e));
      if constexpr (sizeof(Prob) == 2) {
        const __m256bh eb = _mm512_cvtneps_pbh(e);
        e = _mm512_cvtpbh_ps(eb);
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(prow + j), (__m256i)eb);
      } else {
        _mm512_storeu_ps(prow + j, e);
      }
      vsum = _mm512_add_ps(vsum, e);
    }
    sums[m] = _mm512_reduce_add_ps(vsum);
    lse[m] = mx + std::log(sums[m]);
  }
}

// k of one (batch, head) -> [keys_padded / 16][dim / 32] B tiles: row r of a tile holds the dim pair
// (2r, 2r + 1) of 16 keys, i.e. a 16 x 16 transpose of 32-bit pairs. Padded keys are zero.
void PackKeys(const uint16_t* k, const Dims& d, uint32_t* out) {
  const int64_t chunks = d.dim / 32, stride = d.heads * d.dim / 2;  // in 32-bit pairs
  const uint32_t* k32 = reinterpret_cast<const uint32_t*>(k);
  for (int64_t kb = 0; kb < d.keys_padded() / kTile; ++kb) {
    for (int64_t c = 0; c < chunks; ++c) {
      uint32_t* tile = out + (kb * chunks + c) * kTile * kTile;
      for (int j = 0; j < kTile; ++j) {
        const int64_t key = kb * kTile + j;
        for (int r = 0; r < kTile; ++r) tile[r * kTile + j] = key < d.keys ? k32[key * stride + c * kTile + r] : 0;
      }
    }
  }
}

// v of one (batch, head) -> [keys_padded / 32][dim / 16] B tiles: row r of a tile holds keys (2r, 2r + 1) of
// 16 dims, interleaved. Padded keys are zero.
void PackValues(const uint16_t* v, const Dims& d, uint16_t* out) {
  const int64_t blocks = d.dim / kTile, stride = d.heads * d.dim;
  for (int64_t kc = 0; kc < d.keys_padded() / kKeys; ++kc) {
    for (int64_t cb = 0; cb < blocks; ++cb) {
      uint16_t* tile = out + (kc * blocks + cb) * kTile * kKeys;
      for (int r = 0; r < kTile; ++r) {
        for (int e = 0; e < 2; ++e) {
          const int64_t key = kc * kKeys + 2 * r + e;
          for (int j = 0; j < kTile; ++j) {
            tile[r * kKeys + 2 * j + e] = key < d.keys ? v[key * stride + cb * kTile + j] : 0;
          }
        }
      }
    }
  }
}

// Per-thread scratch of one item: logits [queries per item, keys_padded] float32 (the float32 kernel's
// probabilities in place), the bf16 kernel's probabilities, the query block, the output block (float32).
struct Scratch {
  std::vector<float> logits;
  std::vector<uint16_t> probs;  // bf16 kernel only
  alignas(64) uint16_t q[kQueries * kMaxDim];
  alignas(64) float qf[kQueriesF32 * kMaxDim];  // float32 kernel only
  alignas(64) float o[kQueriesF32 * kMaxDim];
};

// The bf16 kernel's item: queries [q0, q0 + 32) of one (batch, head), k and v packed by PackKeys / PackValues.
void AttendBlock(const uint16_t* q, const uint32_t* kp, const uint16_t* vp, const Dims& d, int64_t q0,
                 uint16_t* out, float* lse, Scratch& s) {
  const int64_t kpad = d.keys_padded(), chunks = d.dim / 32, blocks = d.dim / kTile;
  const int64_t rows = std::min<int64_t>(kQueries, d.queries - q0);
  const float scale = 1.0f / std::sqrt(static_cast<float>(d.dim));
  std::memset(s.q, 0, sizeof(uint16_t) * kQueries * d.dim);
  for (int64_t m = 0; m < rows; ++m) std::memcpy(s.q + m * d.dim, q + (q0 + m) * d.heads * d.dim, 2 * d.dim);
  s.logits.resize(kQueries * kpad);
  s.probs.resize(kQueries * kpad);
  float* logits = s.logits.data();
  uint16_t* probs = s.probs.data();

  // logits = q k^T: C tiles 0-3 = (query half, key half), A tiles 4-5 = query halves, B tiles 6-7 = key halves.
  for (int64_t kb = 0; kb < kpad / kKeys; ++kb) {
    _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
    for (int64_t c = 0; c < chunks; ++c) {
      _tile_loadd(4, s.q + c * 32, 2 * d.dim);
      _tile_loadd(5, s.q + kTile * d.dim + c * 32, 2 * d.dim);
      _tile_loadd(6, kp + ((2 * kb) * chunks + c) * kTile * kTile, 64);
      _tile_loadd(7, kp + ((2 * kb + 1) * chunks + c) * kTile * kTile, 64);
      _tile_dpbf16ps(0, 4, 6); _tile_dpbf16ps(1, 4, 7); _tile_dpbf16ps(2, 5, 6); _tile_dpbf16ps(3, 5, 7);
    }
    float* base = logits + kb * kKeys;
    _tile_stored(0, base, 4 * kpad);
    _tile_stored(1, base + kTile, 4 * kpad);
    _tile_stored(2, base + kTile * kpad, 4 * kpad);
    _tile_stored(3, base + kTile * kpad + kTile, 4 * kpad);
  }

  float sums[kQueries];
  SoftmaxRows(logits, d, scale, rows, probs, sums, lse + q0);
  // o = p v: C tiles 0-3 = (query half, dim block pair), A tiles 4-5 = query halves, B tiles 6-7 = dim blocks.
  for (int64_t cb = 0; cb < blocks; cb += 2) {
    _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
    for (int64_t kc = 0; kc < kpad / kKeys; ++kc) {
      _tile_loadd(4, probs + kc * kKeys, 2 * kpad);
      _tile_loadd(5, probs + kTile * kpad + kc * kKeys, 2 * kpad);
      _tile_loadd(6, vp + (kc * blocks + cb) * kTile * kKeys, 64);
      _tile_loadd(7, vp + (kc * blocks + cb + 1) * kTile * kKeys, 64);
      _tile_dpbf16ps(0, 4, 6); _tile_dpbf16ps(1, 4, 7); _tile_dpbf16ps(2, 5, 6); _tile_dpbf16ps(3, 5, 7);
    }
    float* base = s.o + cb * kTile;
    _tile_stored(0, base, 4 * d.dim);
    _tile_stored(1, base + kTile, 4 * d.dim);
    _tile_stored(2, base + kTile * d.dim, 4 * d.dim);
    _tile_stored(3, base + kTile * d.dim + kTile, 4 * d.dim);
  }
  for (int64_t m = 0; m < rows; ++m) {
    const __m512 inv = _mm512_set1_ps(1.0f / sums[m]);
    uint16_t* orow = out + (q0 + m) * d.heads * d.dim;
    for (int64_t j = 0; j < d.dim; j += 16) {
      const __m512 x = _mm512_mul_ps(_mm512_loadu_ps(s.o + m * d.dim + j), inv);
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(orow + j), (__m256i)_mm512_cvtneps_pbh(x));
    }
  }
}

// k of one (batch, head), float32 -> [keys_padded / 16][dim][16]: 16 keys side by side per dim, padded keys zero.
void PackKeysF32(const float* k, const Dims& d, float* out) {
  const int64_t stride = d.heads * d.dim;
  for (int64_t kb = 0; kb < d.keys_padded() / kTile; ++kb) {
    for (int j = 0; j < kTile; ++j) {
      const int64_t key = kb * kTile + j;
      for (int64_t c = 0; c < d.dim; ++c) out[(kb * d.dim + c) * kTile + j] = key < d.keys ? k[key * stride + c] : 0;
    }
  }
}

// o[rows r0..r0+4) x dims [c0, c0 + 16 W) += p v over keys [j0, j1), register-blocked: 4 rows x W vectors.
template <int W>
void ProbsTimesValues(const float* probs, const float* v, const Dims& d, int64_t r0, int64_t c0, int64_t j0,
                      int64_t j1, float* o) {
  const int64_t kpad = d.keys_padded(), stride = d.heads * d.dim;
  __m512 acc[4][W];
  for (auto& row : acc) for (auto& x : row) x = _mm512_setzero_ps();
  for (int64_t j = j0; j < j1; ++j) {
    __m512 vv[W];
    for (int w = 0; w < W; ++w) vv[w] = _mm512_loadu_ps(v + j * stride + c0 + 16 * w);
    for (int r = 0; r < 4; ++r) {
      const __m512 p = _mm512_set1_ps(probs[(r0 + r) * kpad + j]);
      for (int w = 0; w < W; ++w) acc[r][w] = _mm512_fmadd_ps(p, vv[w], acc[r][w]);
    }
  }
  for (int r = 0; r < 4; ++r) {
    for (int w = 0; w < W; ++w) {
      float* dst = o + (r0 + r) * d.dim + c0 + 16 * w;
      _mm512_store_ps(dst, _mm512_add_ps(_mm512_load_ps(dst), acc[r][w]));
    }
  }
}

// The float32 kernel's item: queries [q0, q0 + 64) of one (batch, head), k packed by PackKeysF32, v as given.
// Logits register-blocked 8 queries x 32 keys, softmax in place, p v 4 queries x 64 dims; all float32 FMA.
void AttendBlockF32(const float* q, const float* kt, const float* v, const Dims& d, int64_t q0, float* out,
                    float* lse, Scratch& s) {
  const int64_t kpad = d.keys_padded(), rows = std::min<int64_t>(kQueriesF32, d.queries - q0);
  std::memset(s.qf, 0, sizeof(float) * kQueriesF32 * d.dim);
  for (int64_t m = 0; m < rows; ++m) std::memcpy(s.qf + m * d.dim, q + (q0 + m) * d.heads * d.dim, 4 * d.dim);
  s.logits.resize(kQueriesF32 * kpad);
  float* logits = s.logits.data();
  for (int64_t kb = 0; kb < kpad / kKeys; ++kb) {  // each 32 keys' 8 KB (dim 64) stays in L1 for every query
    const float* k0 = kt + 2 * kb * d.dim * kTile;
    const float* k1 = k0 + d.dim * kTile;
    for (int64_t g = 0; g < rows; g += 8) {
      __m512 acc[8][2];
      for (auto& row : acc) row[0] = row[1] = _mm512_setzero_ps();
      for (int64_t c = 0; c < d.dim; ++c) {
        const __m512 a = _mm512_loadu_ps(k0 + c * kTile), b = _mm512_loadu_ps(k1 + c * kTile);
        for (int r = 0; r < 8; ++r) {
          const __m512 x = _mm512_set1_ps(s.qf[(g + r) * d.dim + c]);
          acc[r][0] = _mm512_fmadd_ps(x, a, acc[r][0]);
          acc[r][1] = _mm512_fmadd_ps(x, b, acc[r][1]);
        }
      }
      for (int r = 0; r < 8; ++r) {
        _mm512_storeu_ps(logits + (g + r) * kpad + kb * kKeys, acc[r][0]);
        _mm512_storeu_ps(logits + (g + r) * kpad + kb * kKeys + kTile, acc[r][1]);
      }
    }
  }
  float sums[kQueriesF32];
  SoftmaxRows(logits, d, 1.0f / std::sqrt(static_cast<float>(d.dim)), rows, logits, sums, lse + q0);
  // p v in chunks of kValueChunk keys (32 KB of v at dim 64, kept in L1 for every query), each chunk's sum added
  // into o: float32 rounding also grows with kValueChunk + keys / kValueChunk rather than with the key count.
  constexpr int64_t kValueChunk = 128;
  std::memset(s.o, 0, sizeof(float) * kQueriesF32 * d.dim);
  for (int64_t j0 = 0; j0 < d.keys; j0 += kValueChunk) {
    const int64_t j1 = std::min(d.keys, j0 + kValueChunk);
    for (int64_t g = 0; g < rows; g += 4) {
      int64_t c0 = 0;
      for (; c0 + 64 <= d.dim; c0 += 64) ProbsTimesValues<4>(logits, v, d, g, c0, j0, j1, s.o);
      if (c0 < d.dim) ProbsTimesValues<2>(logits, v, d, g, c0, j0, j1, s.o);
    }
  }
  for (int64_t m = 0; m < rows; ++m) {
    const __m512 inv = _mm512_set1_ps(1.0f / sums[m]);
    float* orow = out + (q0 + m) * d.heads * d.dim;
    for (int64_t j = 0; j < d.dim; j += 16) {
      _mm512_storeu_ps(orow + j, _mm512_mul_ps(_mm512_load_ps(s.o + m * d.dim + j), inv));
    }
  }
}

// q, k, v shapes -> Dims, or the error naming what is wrong.
ffi::ErrorOr<Dims> Shapes(ffi::AnyBuffer::Dimensions qd, ffi::AnyBuffer::Dimensions kd,
                          ffi::AnyBuffer::Dimensions vd) {
  if (qd.size() != 4 || kd.size() != 4 || vd.size() != 4 || !std::equal(kd.begin(), kd.end(), vd.begin())) {
    return ffi::Unexpected(
        ffi::Error::InvalidArgument("attention_cpu: q, k, v must be [B, N, H, D] with k and v alike"));
  }
  const Dims d{qd[0], qd[1], kd[1], qd[2], qd[3]};
  if (kd[0] != d.batch || kd[2] != d.heads || kd[3] != d.dim || d.dim % 32 != 0 || d.dim > kMaxDim) {
    return ffi::Unexpected(ffi::Error::InvalidArgument(
        "attention_cpu: k / v must match q's batch, heads and dim (dim % 32 == 0, <= 256)"));
  }
  return d;
}

ffi::Error AttentionBf16Impl(ffi::ThreadPool pool, ffi::Buffer<ffi::BF16> q, ffi::Buffer<ffi::BF16> k,
                             ffi::Buffer<ffi::BF16> v, ffi::ResultBuffer<ffi::BF16> out,
                             ffi::ResultBuffer<ffi::F32> lse) {
  const auto shapes = Shapes(q.dimensions(), k.dimensions(), v.dimensions());
  if (shapes.has_error()) return shapes.error();
  const Dims d = shapes.value();
  if (!RequestAmx()) return ffi::Error::Internal("attention_cpu: the kernel refused AMX tile state (arch_prctl)");
  const auto* qp = reinterpret_cast<const uint16_t*>(q.typed_data());
  const auto* kptr = reinterpret_cast<const uint16_t*>(k.typed_data());
  const auto* vptr = reinterpret_cast<const uint16_t*>(v.typed_data());
  auto* op = reinterpret_cast<uint16_t*>(out->typed_data());
  float* lp = lse->typed_data();

  const int64_t pairs = d.batch * d.heads, packed = d.keys_padded() * d.dim;
  std::vector<uint16_t> kpack(pairs * packed), vpack(pairs * packed);
  ParallelFor(pool, pairs, [&](int64_t i) {
    PackKeys(kptr + d.key_offset(i), d, reinterpret_cast<uint32_t*>(kpack.data() + i * packed));
    PackValues(vptr + d.key_offset(i), d, vpack.data() + i * packed);
  }, /*tiles=*/false);
  const int64_t qblocks = (d.queries + kQueries - 1) / kQueries;
  ParallelFor(pool, pairs * qblocks, [&](int64_t item) {
    thread_local std::unique_ptr<Scratch> scratch = std::make_unique<Scratch>();
    const int64_t i = item / qblocks, offset = d.query_offset(i);
    AttendBlock(qp + offset, reinterpret_cast<const uint32_t*>(kpack.data() + i * packed), vpack.data() + i * packed,
                d, (item % qblocks) * kQueries, op + offset, lp + i * d.queries, *scratch);
  });
  return ffi::Error::Success();
}

ffi::Error AttentionF32Impl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                            ffi::Buffer<ffi::F32> v, ffi::ResultBuffer<ffi::F32> out,
                            ffi::ResultBuffer<ffi::F32> lse) {
  const auto shapes = Shapes(q.dimensions(), k.dimensions(), v.dimensions());
  if (shapes.has_error()) return shapes.error();
  const Dims d = shapes.value();
  const int64_t pairs = d.batch * d.heads, packed = d.keys_padded() * d.dim;
  std::vector<float> kpack(pairs * packed);
  ParallelFor(pool, pairs, [&](int64_t i) {
    PackKeysF32(k.typed_data() + d.key_offset(i), d, kpack.data() + i * packed);
  }, /*tiles=*/false);
  const int64_t qblocks = (d.queries + kQueriesF32 - 1) / kQueriesF32;
  ParallelFor(pool, pairs * qblocks, [&](int64_t item) {
    thread_local std::unique_ptr<Scratch> scratch = std::make_unique<Scratch>();
    const int64_t i = item / qblocks, offset = d.query_offset(i);
    const float* vp = v.typed_data() + d.key_offset(i);
    AttendBlockF32(q.typed_data() + offset, kpack.data() + i * packed, vp, d, (item % qblocks) * kQueriesF32,
                   out->typed_data() + offset, lse->typed_data() + i * d.queries, *scratch);
  }, /*tiles=*/false);
  return ffi::Error::Success();
}

// Both handlers' signature: the thread pool, q, k, v in T -> out in T, lse float32.
template <ffi::DataType T>
auto AttentionBinding() {
  using Buffer = ffi::Buffer<T>;
  return ffi::Ffi::Bind()
      .Ctx<ffi::ThreadPool>()
      .template Arg<Buffer>()  // `template`: the binding's type depends on T from here on
      .template Arg<Buffer>()
      .template Arg<Buffer>()
      .template Ret<Buffer>()
      .template Ret<ffi::Buffer<ffi::F32>>();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(AttentionBf16, AttentionBf16Impl, AttentionBinding<ffi::BF16>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(AttentionF32, AttentionF32Impl, AttentionBinding<ffi::F32>());
