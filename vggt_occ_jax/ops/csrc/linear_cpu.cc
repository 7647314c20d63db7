// Linear layers for x86 CPUs, XLA FFI custom calls: bf16 on AMX-BF16 (torch autocast's nn.Linear) and float32
// on AVX-512.
//
// bf16: x [M, K], w [K, N], bias [N] bf16, K and N multiples of 32 -> y [M, N] bf16 = bf16(x w + bias), the
// product accumulated in float32, the bias added in float32, one rounding at the end; with the `gelu` attribute
// y = bf16(GELU(that)), the exact GELU in float32 (an MLP's fc1 and activation in one pass over y). w is repacked
// into AMX's pair-interleaved B-operand tiles ([N / 16][K / 32] tiles of 16 k-pairs x 16 columns), then each item,
// 32 rows x up to 256 columns of y, runs 2 x 2 C tiles per 32 columns over K in steps of 32 (two A tiles straight
// from x's rows, two B tiles).
//
// float32: the same shapes, N a multiple of 32 (K any) -> y = x w + bias, each entry one FMA chain over K
// started from the bias. A GotoBLAS-style GEMM: w is repacked into [N / 32] panels of K x 32 (one cache-line
// pair per k), each item takes 56 rows of x, transposes them into 4 panels of K x 14, and runs every w panel
// over them with 14 x 32 register blocks (28 accumulators; 14 broadcasts and 2 loads per 28 FMAs). The item's
// x panels (56 x K) stay in L2 across the w panels, each w panel in L1 / L2 across the 4 x panels; K is not
// split, so y is written once. 2 Sapphire Rapids cores, bench/linear.py: 257-281 GFLOP/s at VGGT-1B's shapes
// against XLA's dot's 215-242 and MKL's 269-301.
//
// Items run on XLA's intra-op thread pool.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <new>
#include <vector>

#include "amx.h"
#include "simd_math.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using vggt_occ::Gelu;
using vggt_occ::kTile;
using vggt_occ::ParallelFor;
using vggt_occ::RequestAmx;

constexpr int kRows = 32;     // bf16: rows of y per item, two tile rows
constexpr int kCols = 256;    // bf16: columns of y per item (at most)
constexpr int kF32Rows = 14;  // float32: rows of a register block
constexpr int kF32Cols = 32;  // float32: columns of a register block, two vectors
constexpr int kF32Panels = 4;  // float32: register-block rows per item (56 rows of y)

// Whether x, w, bias are [M, K], [K, N], [N] (both kernels' operands).
bool LinearShapes(ffi::Span<const int64_t> x, ffi::Span<const int64_t> w, ffi::Span<const int64_t> bias) {
  return x.size() == 2 && w.size() == 2 && bias.size() == 1 && x[1] == w[0] && bias[0] == w[1];
}

// Columns [16 nb, 16 nb + 16) of w [K, N] -> K / 32 B tiles: row r of tile c holds rows 32 c + 2r and
// 32 c + 2r + 1 of those columns, interleaved.
void PackColumns(const uint16_t* w, int64_t k, int64_t n, int64_t nb, uint16_t* out) {
  alignas(64) uint16_t lanes[32];  // lane 2j + e of a tile row takes word j of the even (e = 0) or odd row
  for (int j = 0; j < 32; ++j) lanes[j] = static_cast<uint16_t>(j % 2 * kTile + j / 2);
  const __m512i interleave = _mm512_load_si512(lanes);
  for (int64_t c = 0; c < k / 32; ++c) {
    uint16_t* tile = out + c * kTile * 32;
    for (int r = 0; r < kTile; ++r) {
      const uint16_t* even = w + (32 * c + 2 * r) * n + nb * kTile;
      const __m512i rows = _mm512_inserti64x4(
          _mm512_castsi256_si512(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(even))),
          _mm256_loadu_si256(reinterpret_cast<const __m256i*>(even + n)), 1);
      _mm512_storeu_si512(tile + r * 32, _mm512_permutexvar_epi16(interleave, rows));
    }
  }
}

// y[m0:m0+rows, n0:n0+cols] for rows <= 32 (x rows read from `x`, zero-padded beyond `rows` by the caller).
void Block(const uint16_t* x, int64_t x_stride, const uint16_t* wp, const uint16_t* bias, int64_t k, int64_t n,
           int64_t rows, int64_t n0, int64_t cols, bool gelu, uint16_t* y) {
  alignas(64) float c[kRows * 32];
  const int64_t chunks = k / 32, tile_elems = kTile * 32;
  for (int64_t j0 = n0; j0 < n0 + cols; j0 += 32) {
    const uint16_t* b0 = wp + (j0 / kTile) * chunks * tile_elems;
    const uint16_t* b1 = b0 + chunks * tile_elems;
    _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
    for (int64_t kc = 0; kc < chunks; ++kc) {
      _tile_loadd(4, x + kc * 32, 2 * x_stride);
      _tile_loadd(5, x + kTile * x_stride + kc * 32, 2 * x_stride);
      _tile_loadd(6, b0 + kc * tile_elems, 64);
      _tile_loadd(7, b1 + kc * tile_elems, 64);
      _tile_dpbf16ps(0, 4, 6); _tile_dpbf16ps(1, 4, 7); _tile_dpbf16ps(2, 5, 6); _tile_dpbf16ps(3, 5, 7);
    }
    _tile_stored(0, c, 128);
    _tile_stored(1, c + kTile, 128);
    _tile_stored(2, c + kTile * 32, 128);
    _tile_stored(3, c + kTile * 32 + kTile, 128);
    const __m512 bias0 = _mm512_cvtpbh_ps((__m256bh)_mm256_loadu_si256(reinterpret_cast<const __m256i*>(bias + j0)));
    const __m512 bias1 =
        _mm512_cvtpbh_ps((__m256bh)_mm256_loadu_si256(reinterpret_cast<const __m256i*>(bias + j0 + kTile)));
    for (int64_t m = 0; m < rows; ++m) {
      uint16_t* out = y + m * n + j0;
      __m512 lo = _mm512_add_ps(_mm512_load_ps(c + m * 32), bias0);
      __m512 hi = _mm512_add_ps(_mm512_load_ps(c + m * 32 + kTile), bias1);
      if (gelu) {  // of the bf16-rounded output, as the unfused layer computes it
        lo = Gelu(_mm512_cvtpbh_ps(_mm512_cvtneps_pbh(lo)));
        hi = Gelu(_mm512_cvtpbh_ps(_mm512_cvtneps_pbh(hi)));
      }
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(out), (__m256i)_mm512_cvtneps_pbh(lo));
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(out + kTile), (__m256i)_mm512_cvtneps_pbh(hi));
    }
  }
}

ffi::Error LinearBf16Impl(ffi::ThreadPool pool, ffi::Buffer<ffi::BF16> x, ffi::Buffer<ffi::BF16> w,
                          ffi::Buffer<ffi::BF16> bias, bool gelu, ffi::ResultBuffer<ffi::BF16> y) {
  const auto xd = x.dimensions(), wd = w.dimensions(), bd = bias.dimensions();
  if (!LinearShapes(xd, wd, bd)) {
    return ffi::Error::InvalidArgument("linear_cpu: expected x [M, K], w [K, N], bias [N]");
  }
  const int64_t m = xd[0], k = xd[1], n = wd[1];
  if (k % 32 != 0 || n % 32 != 0) {
    return ffi::Error::InvalidArgument("linear_cpu: K and N must be multiples of 32");
  }
  if (!RequestAmx()) return ffi::Error::Internal("linear_cpu: the kernel refused AMX tile state (arch_prctl)");
  const auto* xp = reinterpret_cast<const uint16_t*>(x.typed_data());
  const auto* wptr = reinterpret_cast<const uint16_t*>(w.typed_data());
  const auto* bp = reinterpret_cast<const uint16_t*>(bias.typed_data());
  auto* yp = reinterpret_cast<uint16_t*>(y->typed_data());

  std::vector<uint16_t> wpack(k * n);
  ParallelFor(pool, n / kTile, [&](int64_t nb) { PackColumns(wptr, k, n, nb, wpack.data() + nb * k * kTile); },
              /*tiles=*/false);
  const int64_t row_blocks = (m + kRows - 1) / kRows, col_blocks = (n + kCols - 1) / kCols;
  ParallelFor(pool, row_blocks * col_blocks, [&](int64_t item) {
    // column-block major: consecutive items share one w panel (256 columns, 512 KB at K 1024) in L2
    const int64_t m0 = (item % row_blocks) * kRows, n0 = (item / row_blocks) * kCols;
    const int64_t rows = std::min<int64_t>(kRows, m - m0), cols = std::min<int64_t>(kCols, n - n0);
    if (rows == kRows) {
      Block(xp + m0 * k, k, wpack.data(), bp, k, n, rows, n0, cols, gelu, yp + m0 * n);
      return;
    }
    thread_local std::vector<uint16_t> tail;  // the last rows, zero-padded to 32 (tile loads read 16-row tiles)
    tail.assign(kRows * k, 0);
    std::memcpy(tail.data(), xp + m0 * k, 2 * rows * k);
    Block(tail.data(), k, wpack.data(), bp, k, n, rows, n0, cols, gelu, yp + m0 * n);
  });
  return ffi::Error::Success();
}

// A float32 buffer on 64-byte boundaries, left uninitialised.
struct AlignedFloats {
  explicit AlignedFloats(int64_t size) : data(new (std::align_val_t(64)) float[size]) {}
  ~AlignedFloats() { ::operator delete[](data, std::align_val_t(64)); }
  float* const data;
};

// Columns [32 jp, 32 jp + 32) of w [K, N] -> one panel [K][32].
void PackF32Columns(const float* w, int64_t k, int64_t n, int64_t jp, float* out) {
  for (int64_t r = 0; r < k; ++r) {
    const float* src = w + r * n + jp * kF32Cols;
    _mm512_store_ps(out + r * kF32Cols, _mm512_loadu_ps(src));
    _mm512_store_ps(out + r * kF32Cols + 16, _mm512_loadu_ps(src + 16));
  }
}

// Rows [r0, r0 + 14) of x [M, K] -> one panel [K][14], rows past M as zeros.
void PackF32Rows(const float* x, int64_t m, int64_t k, int64_t r0, float* out) {
  for (int i = 0; i < kF32Rows; ++i) {
    if (r0 + i >= m) {
      for (int64_t r = 0; r < k; ++r) out[r * kF32Rows + i] = 0.0f;
      continue;
    }
    const float* src = x + (r0 + i) * k;  // formed only for rows that exist
    for (int64_t r = 0; r < k; ++r) out[r * kF32Rows + i] = src[r];
  }
}

// c[14, 32] (row stride ldc) = bias[32] + a b over K, a one x panel [K][14], b one w panel [K][32].
void F32Block(int64_t k, const float* __restrict a, const float* __restrict b, const float* bias, float* c,
              int64_t ldc) {
  __m512 lo[kF32Rows], hi[kF32Rows];
  const __m512 bias_lo = _mm512_loadu_ps(bias), bias_hi = _mm512_loadu_ps(bias + 16);
#pragma GCC unroll 14
  for (int i = 0; i < kF32Rows; ++i) {
    lo[i] = bias_lo;
    hi[i] = bias_hi;
  }
  for (int64_t r = 0; r < k; ++r) {
    const __m512 b_lo = _mm512_load_ps(b + r * kF32Cols), b_hi = _mm512_load_ps(b + r * kF32Cols + 16);
    // the panel row 8 steps ahead into L1 (+7 % at VGGT-1B's fc1; past the end it is a harmless hint)
    _mm_prefetch(reinterpret_cast<const char*>(b + (r + 8) * kF32Cols), _MM_HINT_T0);
    _mm_prefetch(reinterpret_cast<const char*>(b + (r + 8) * kF32Cols + 16), _MM_HINT_T0);
#pragma GCC unroll 14
    for (int i = 0; i < kF32Rows; ++i) {
      const __m512 ai = _mm512_set1_ps(a[r * kF32Rows + i]);
      lo[i] = _mm512_fmadd_ps(ai, b_lo, lo[i]);
      hi[i] = _mm512_fmadd_ps(ai, b_hi, hi[i]);
    }
  }
#pragma GCC unroll 14
  for (int i = 0; i < kF32Rows; ++i) {
    _mm512_storeu_ps(c + i * ldc, lo[i]);
    _mm512_storeu_ps(c + i * ldc + 16, hi[i]);
  }
}

ffi::Error LinearF32Impl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w,
                         ffi::Buffer<ffi::F32> bias, ffi::ResultBuffer<ffi::F32> y) {
  const auto xd = x.dimensions(), wd = w.dimensions(), bd = bias.dimensions();
  if (!LinearShapes(xd, wd, bd)) {
    return ffi::Error::InvalidArgument("linear_cpu float32: expected x [M, K], w [K, N], bias [N]");
  }
  const int64_t m = xd[0], k = xd[1], n = wd[1];
  if (n % kF32Cols != 0) return ffi::Error::InvalidArgument("linear_cpu float32: N must be a multiple of 32");
  const float* xp = x.typed_data();
  const float* bp = bias.typed_data();
  float* yp = y->typed_data();

  AlignedFloats wpack(k * n);
  ParallelFor(pool, n / kF32Cols,
              [&](int64_t jp) { PackF32Columns(w.typed_data(), k, n, jp, wpack.data + jp * k * kF32Cols); },
              /*tiles=*/false);
  constexpr int64_t item_rows = kF32Panels * kF32Rows;
  ParallelFor(pool, (m + item_rows - 1) / item_rows, [&](int64_t item) {
    const int64_t m0 = item * item_rows;
    const int panels = static_cast<int>(std::min<int64_t>(kF32Panels, (m - m0 + kF32Rows - 1) / kF32Rows));
    thread_local std::vector<float> xpack;
    xpack.resize(kF32Panels * kF32Rows * k);
    for (int p = 0; p < panels; ++p) PackF32Rows(xp, m, k, m0 + p * kF32Rows, xpack.data() + p * kF32Rows * k);
    alignas(64) float tail[kF32Rows * kF32Cols];  // the last rows' block, when fewer than 14 remain
    for (int64_t jp = 0; jp < n / kF32Cols; ++jp) {
      const float* panel = wpack.data + jp * k * kF32Cols;
      for (int p = 0; p < panels; ++p) {
        const int64_t r0 = m0 + p * kF32Rows, rows = std::min<int64_t>(kF32Rows, m - r0);
        float* out = yp + r0 * n + jp * kF32Cols;
        const float* a = xpack.data() + p * kF32Rows * k;
        if (rows == kF32Rows) {
          F32Block(k, a, panel, bp + jp * kF32Cols, out, n);
          continue;
        }
        F32Block(k, a, panel, bp + jp * kF32Cols, tail, kF32Cols);
        for (int64_t i = 0; i < rows; ++i) std::memcpy(out + i * n, tail + i * kF32Cols, sizeof(float) * kF32Cols);
      }
    }
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(LinearBf16, LinearBf16Impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::BF16>>()
                                  .Arg<ffi::Buffer<ffi::BF16>>()
                                  .Arg<ffi::Buffer<ffi::BF16>>()
                                  .Attr<bool>("gelu")
                                  .Ret<ffi::Buffer<ffi::BF16>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(LinearF32, LinearF32Impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
