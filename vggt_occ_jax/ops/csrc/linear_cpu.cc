// A bf16 linear layer for x86 CPUs with AMX-BF16, an XLA FFI custom call: torch autocast's nn.Linear.
//
// x [M, K], w [K, N], bias [N] bf16, K and N multiples of 32 -> y [M, N] bf16 = bf16(x w + bias), the product
// accumulated in float32, the bias added in float32, one rounding at the end.
//
// Work: w is repacked into AMX's pair-interleaved B-operand tiles ([N / 16][K / 32] tiles of 16 k-pairs x 16
// columns), then each item, 32 rows x up to 256 columns of y, runs 2 x 2 C tiles per 32 columns over K in
// steps of 32 (two A tiles straight from x's rows, two B tiles). Items run on XLA's intra-op thread pool.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#include "amx.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using vggt_occ::kTile;
using vggt_occ::ParallelFor;
using vggt_occ::RequestAmx;

constexpr int kRows = 32;     // rows of y per item: two tile rows
constexpr int kCols = 256;    // columns of y per item (at most)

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
           int64_t rows, int64_t n0, int64_t cols, uint16_t* y) {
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
      const __m512 lo = _mm512_add_ps(_mm512_load_ps(c + m * 32), bias0);
      const __m512 hi = _mm512_add_ps(_mm512_load_ps(c + m * 32 + kTile), bias1);
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(out), (__m256i)_mm512_cvtneps_pbh(lo));
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(out + kTile), (__m256i)_mm512_cvtneps_pbh(hi));
    }
  }
}

ffi::Error LinearBf16Impl(ffi::ThreadPool pool, ffi::Buffer<ffi::BF16> x, ffi::Buffer<ffi::BF16> w,
                          ffi::Buffer<ffi::BF16> bias, ffi::ResultBuffer<ffi::BF16> y) {
  const auto xd = x.dimensions(), wd = w.dimensions(), bd = bias.dimensions();
  if (xd.size() != 2 || wd.size() != 2 || bd.size() != 1 || xd[1] != wd[0] || bd[0] != wd[1]) {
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
      Block(xp + m0 * k, k, wpack.data(), bp, k, n, rows, n0, cols, yp + m0 * n);
      return;
    }
    thread_local std::vector<uint16_t> tail;  // the last rows, zero-padded to 32 (tile loads read 16-row tiles)
    tail.assign(kRows * k, 0);
    std::memcpy(tail.data(), xp + m0 * k, 2 * rows * k);
    Block(tail.data(), k, wpack.data(), bp, k, n, rows, n0, cols, yp + m0 * n);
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
                                  .Ret<ffi::Buffer<ffi::BF16>>());
