// The thread team behind corrmamba::parallel_for (pool.h explains why it is not OpenMP).
//
// One region at a time: the caller publishes (range, chunking, f) under a new generation, wakes sleeping
// workers, and claims chunks like any worker. Each thread has a home segment of the chunks (the caller the
// first, worker i the (i+1)-th) and claims from it first, then from the others' (one atomic cursor per
// segment): with every thread active, thread t works on the same rows in every region, so what one kernel
// wrote stays in that core's L2 for the next, and a late worker's segment is simply taken by the others.
// When every cursor is exhausted it closes
// the generation to late joiners and waits only for workers inside it. Joining and closing are a Dekker pair
// (join: active++ then read closed; close: write closed then read active, all sequentially consistent), so a
// worker either is counted before the caller stops waiting or sees the region closed and never touches f;
// while a counted worker runs, the caller cannot close its region's wait and publish the next one.
#include "pool.h"

#include "bindings.h"

#include <ATen/Parallel.h>
#include <immintrin.h>
#include <pthread.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <exception>
#include <mutex>
#include <new>
#include <thread>

namespace corrmamba {
namespace {

constexpr int64_t kChunksPerThread = 4;  // small enough chunks for a late worker to take a share
// An idle worker spins this long for the next region before it sleeps (a forward's regions come tens of µs
// apart; while a forward holds the team it spins throughout, see pool_hold).
constexpr auto kSpin = std::chrono::microseconds(100);

using Clock = std::chrono::steady_clock;

constexpr int64_t kMaxSegments = 64;  // threads beyond this share segments (claims stay exact)

struct alignas(64) Cursor {
  std::atomic<int64_t> next{0};
  int64_t end = 0;
};

struct Pool {
  // The region; written by the caller before it bumps gen, read by workers after they see the new gen.
  const std::function<void(int64_t, int64_t)>* fn = nullptr;
  int64_t begin = 0, end = 0, chunk = 1, nchunks = 0, joiners = 0, segments = 1;
  Cursor seg[kMaxSegments];
  std::atomic<uint64_t> gen{0}, closed{0};
  std::atomic<int64_t> active{0}, sleeping{0};
  std::atomic<bool> busy{false};
  std::exception_ptr error;
  std::mutex error_m, sleep_m;
  std::condition_variable wake;
  int64_t started = 0;  // workers running (detached, never stopped: see the_pool)
  std::mutex start_m;
  std::atomic<int64_t> threads{0};
  std::atomic<int64_t> held{0};  // > 0: idle workers spin without a deadline (a forward is running)
};

// Leaked on purpose: workers sleep in it until the process exits, so it must outlive static destructors.
Pool* the_pool = new Pool();
thread_local bool in_region = false;

// Thread `self`'s home segment first, then the others' in turn.
void run_chunks(Pool& p, int64_t self) {
  for (int64_t k = 0; k < p.segments; ++k) {
    Cursor& cur = p.seg[(self + k) % p.segments];
    for (int64_t c = cur.next.fetch_add(1); c < cur.end; c = cur.next.fetch_add(1)) {
      const int64_t lo = p.begin + c * p.chunk, hi = std::min(p.end, lo + p.chunk);
      try {
        (*p.fn)(lo, hi);
      } catch (...) {
        std::lock_guard<std::mutex> g(p.error_m);
        if (!p.error) p.error = std::current_exception();
      }
    }
  }
}

void worker(Pool* pp, int64_t index) {
  Pool& p = *pp;
  in_region = true;  // nested parallel_for calls from f run inline
  uint64_t seen = p.gen.load();
  for (;;) {
    uint64_t g = p.gen.load(std::memory_order_acquire);
    if (g == seen) {
      auto until = Clock::now() + kSpin;
      for (int64_t round = 1; (g = p.gen.load(std::memory_order_acquire)) == seen; ++round) {
        for (int i = 0; i < 32; ++i) _mm_pause();
        const auto now = Clock::now();
        if (p.held.load(std::memory_order_relaxed) > 0) {
          until = now + kSpin;
          if (round % 32 == 0) std::this_thread::yield();  // ~50 µs: let a thread that wants this core run
        } else if (now >= until) {
          break;
        }
      }
      if (g == seen) {
        std::unique_lock<std::mutex> lk(p.sleep_m);
        p.sleeping.fetch_add(1);
        p.wake.wait(lk, [&] { return p.gen.load() != seen || p.held.load() > 0; });
        p.sleeping.fetch_sub(1);
        continue;
      }
    }
    seen = g;
    if (index >= p.joiners) continue;  // fewer threads set than workers started
    p.active.fetch_add(1);
    // Closed generations only grow. A worker that stalled after reading gen may find g closed and later
    // regions already run: "< g", not "!= g", or it would read the fields of a region being published.
    if (p.closed.load() < g) run_chunks(p, (index + 1) % p.segments);
    p.active.fetch_sub(1);
  }
}

// After a store the sleepers' predicate reads (gen, held): sleeping++ and that store are a Dekker pair, so
// either the worker sees the store before it waits or this sees it asleep; taking the lock once orders the
// notify after its wait began.
void wake_sleepers(Pool& p) {
  if (p.sleeping.load() > 0) {
    { std::lock_guard<std::mutex> lk(p.sleep_m); }
    p.wake.notify_all();
  }
}

void start_workers(Pool& p, int64_t n) {
  std::lock_guard<std::mutex> g(p.start_m);
  for (; p.started < n; ++p.started) std::thread(worker, &p, p.started).detach();
}

// A forked child has none of the parent's threads: start from an empty pool (the parent's is left as is).
void after_fork_child() { the_pool = new Pool(); }
const int atfork_registered = pthread_atfork(nullptr, nullptr, after_fork_child);

}  // namespace

int64_t pool_threads() {
  const int64_t n = the_pool->threads.load(std::memory_order_relaxed);
  return n > 0 ? n : std::max<int64_t>(1, at::get_num_threads());
}

int64_t set_pool_threads(int64_t n) {
  TORCH_CHECK(n >= 0, "pool threads must be >= 0 (0 = OpenMP with torch's thread count)");
  return the_pool->threads.exchange(n);
}

bool pool_enabled() { return the_pool->threads.load(std::memory_order_relaxed) > 0; }

void pool_hold(bool on) {
  Pool& p = *the_pool;
  if (on) {
    p.held.fetch_add(1);
    wake_sleepers(p);  // now: the forward's first region need not wait for them
  } else {
    p.held.fetch_sub(1);
  }
}

bool pool_inline(int64_t begin, int64_t end, int64_t grain) {
  return end - begin <= std::max<int64_t>(grain, 1) || in_region || pool_threads() < 2;
}

void pool_run(int64_t begin, int64_t end, int64_t grain, const std::function<void(int64_t, int64_t)>& f) {
  Pool& p = *the_pool;
  bool idle = false;
  if (!p.busy.compare_exchange_strong(idle, true)) {  // another thread's region runs: do this one alone
    f(begin, end);
    return;
  }
  const int64_t threads = pool_threads();
  start_workers(p, threads - 1);
  const int64_t n = end - begin;
  grain = std::max<int64_t>(grain, 1);
  const int64_t nchunks = std::min((n + grain - 1) / grain, kChunksPerThread * threads);
  p.fn = &f;
  p.begin = begin;
  p.end = end;
  p.chunk = (n + nchunks - 1) / nchunks;
  p.nchunks = (n + p.chunk - 1) / p.chunk;
  p.joiners = threads - 1;
  p.error = nullptr;
  p.segments = std::min<int64_t>(std::min(threads, kMaxSegments), p.nchunks);
  for (int64_t s = 0; s < p.segments; ++s) {
    p.seg[s].next.store(p.nchunks * s / p.segments);
    p.seg[s].end = p.nchunks * (s + 1) / p.segments;
  }
  const uint64_t g = p.gen.fetch_add(1) + 1;
  wake_sleepers(p);
  in_region = true;
  run_chunks(p, 0);
  in_region = false;
  p.closed.store(g);
  for (int spins = 0; p.active.load() != 0; ++spins) {
    if (spins < 4096)
      _mm_pause();
    else
      std::this_thread::yield();  // a worker holding a chunk was descheduled
  }
  std::exception_ptr error = p.error;
  p.busy.store(false);
  if (error) std::rethrow_exception(error);
}

void register_pool(pybind11::module& m) {
  m.def("set_threads", &set_pool_threads,
        "threads (caller included) of the extension's own team for its kernels, 0 = OpenMP with torch's threads; "
        "returns the previous setting");
  m.def("hold", &pool_hold, "hold(True) wakes the team's workers and keeps them spinning between regions "
        "(yielding now and then) until the matching hold(False): for the length of one forward");
}

}  // namespace corrmamba
