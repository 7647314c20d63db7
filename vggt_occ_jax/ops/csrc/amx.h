// Shared by the AMX kernels: tile configuration, the AMX permission request, a parallel loop on XLA's
// intra-op thread pool.
#ifndef VGGT_OCC_AMX_H_
#define VGGT_OCC_AMX_H_

#include <immintrin.h>
#include <sched.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>

#include "xla/ffi/api/ffi.h"

namespace vggt_occ {

constexpr int kTile = 16;  // AMX tile rows; a float32 C tile is 16 x 16, a bf16 A / B tile 16 x 32

// The 64-byte AMX tile configuration (palette 1): eight tiles of 16 rows x 64 bytes.
struct alignas(64) TileConfig {
  uint8_t palette = 1;
  uint8_t start_row = 0;
  uint8_t reserved[14] = {};
  uint16_t colsb[16] = {};
  uint8_t rows[16] = {};
};

inline void ConfigureTiles() {
  TileConfig config;
  for (int i = 0; i < 8; ++i) {
    config.colsb[i] = 64;
    config.rows[i] = kTile;
  }
  _tile_loadconfig(&config);
}

// Linux hands AMX tile state to a process only on request (arch_prctl ARCH_REQ_XCOMP_PERM, XTILEDATA).
inline bool RequestAmx() {
  constexpr long kReqXcompPerm = 0x1023;
  constexpr long kXfeatureXtiledata = 18;
  static const bool granted = syscall(SYS_arch_prctl, kReqXcompPerm, kXfeatureXtiledata) == 0;
  return granted;
}

// Runs body(i) for i in [0, total) on the caller and the pool's threads; returns when every item is done.
// Tasks that start after the items ran out return at once, so the caller never waits for a task to start.
// With `tiles`, each worker configures the AMX tiles first (after RequestAmx) and releases them at the end.
template <typename Body>
void ParallelFor(xla::ffi::ThreadPool& pool, int64_t total, const Body& body, bool tiles = true) {
  struct Shared {
    std::atomic<int64_t> next{0}, done{0};
    int64_t total = 0;
    const Body* body = nullptr;
    bool tiles = true;
    std::mutex mu;
    std::condition_variable cv;
    void Work() {
      if (tiles) ConfigureTiles();
      int64_t i;
      while ((i = next.fetch_add(1)) < total) {
        (*body)(i);
        if (done.fetch_add(1) + 1 == total) {
          std::lock_guard<std::mutex> lock(mu);
          cv.notify_all();
        }
      }
      if (tiles) _tile_release();
    }
  };
  auto shared = std::make_shared<Shared>();
  shared->total = total;
  shared->body = &body;
  shared->tiles = tiles;
  // no more workers than the CPUs this process may run on: threads sharing a core swap AMX tile state
  cpu_set_t cpus;
  const int64_t allowed = sched_getaffinity(0, sizeof(cpus), &cpus) == 0 ? CPU_COUNT(&cpus) : pool.num_threads();
  const int64_t helpers = std::min({pool.num_threads(), allowed, total}) - 1;
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule([shared] { shared->Work(); });
  shared->Work();
  std::unique_lock<std::mutex> lock(shared->mu);
  shared->cv.wait(lock, [&] { return shared->done.load() == total; });
}

}  // namespace vggt_occ

#endif  // VGGT_OCC_AMX_H_
