// The extension's own thread team: parallel_for for every kernel in this folder.
//
// Why not at::parallel_for (OpenMP): the service runs OpenMP with sleeping waiters, and an OpenMP region then
// ends at a barrier that waits for every thread to wake up and arrive, even when the calling thread has
// already done all the work. On this VM that wake costs ~80 µs, and a forward has ~350 regions: two passive
// threads ran no faster than one. Here the caller starts on the chunks at once and never waits for a worker
// that has not joined; a worker that wakes late joins for what is left, or not at all. So a region costs at
// most the one-thread time plus the chunks a worker actually took, also when a neighbour holds the other core.
// Workers spin briefly between regions (a forward's regions come tens of µs apart), then sleep.
#pragma once
#include <ATen/Parallel.h>
#include <torch/extension.h>

#include <cstdint>
#include <functional>

namespace corrmamba {

// Threads (the caller included) a parallel_for may use: the team's n after set_pool_threads(n > 0); else
// (the default, n = 0) parallel_for is at::parallel_for with at::get_num_threads(). The team is for inference
// with sleeping OpenMP waiters and one torch thread: next to spinning OpenMP workers it would fight them for
// the cores (N = 2000: 69 ms against 39 with OpenMP alone).
int64_t pool_threads();
int64_t set_pool_threads(int64_t n);  // returns the previous setting
bool pool_enabled();
// Nested hold(true) ... hold(false): the workers wake now and spin between regions (yielding every ~50 µs)
// until the last hold ends, so the regions of one forward never wait for a wake-up.
void pool_hold(bool on);

bool pool_inline(int64_t begin, int64_t end, int64_t grain);
void pool_run(int64_t begin, int64_t end, int64_t grain, const std::function<void(int64_t, int64_t)>& f);

// Same contract as at::parallel_for: f(lo, hi) over disjoint ranges covering [begin, end), each of at
// least grain items (but the last); runs f(begin, end) inline when the range is small, one thread is set,
// or when called from inside a region (nested, or another thread's region is running).
template <typename F>
void parallel_for(int64_t begin, int64_t end, int64_t grain, const F& f) {
  if (!pool_enabled()) {
    at::parallel_for(begin, end, grain, f);
    return;
  }
  if (end <= begin) return;
  if (pool_inline(begin, end, grain)) {
    f(begin, end);
    return;
  }
  pool_run(begin, end, grain, std::function<void(int64_t, int64_t)>(std::cref(f)));
}


}  // namespace corrmamba
