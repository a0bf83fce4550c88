// parallel_for: the work is split into blocks that threads claim one at a
// time, so uneven blocks balance out.
// Callers release the GIL before calling and must not touch Python objects inside.
#pragma once
#include <algorithm>
#include <atomic>
#include <cstddef>
#include <exception>
#include <mutex>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

namespace sne {

// workers: -1 = all cores, >= 1 = that many threads. Anything else is an error.
inline int resolve_workers(int workers) {
  if (workers == -1) {
    unsigned hc = std::thread::hardware_concurrency();
    return hc == 0 ? 1 : static_cast<int>(hc);
  }
  if (workers < 1)
    throw std::invalid_argument("workers must be -1 (all cores) or a positive integer, got " +
                                std::to_string(workers));
  return workers;
}

// Calls body(begin, end) over [0, n) in blocks of `grain` items.
//
// With OpenMP (SNE_USE_OPENMP) the blocks run on the OpenMP team. sne imports
// torch before this module, so libgomp.so.1 resolves to the runtime torch
// already loaded: one thread pool. Separate std::threads would have to compete
// with torch's OpenMP workers, which keep spinning for a while after every torch
// op; on a 2-core machine that cost ~15 % of the model's time.
template <class Body>
void parallel_for(size_t n, int workers, size_t grain, Body&& body) {
  if (n == 0) return;
  grain = std::max<size_t>(grain, 1);
  const size_t nblocks = (n + grain - 1) / grain;
  const int nthreads = static_cast<int>(std::min<size_t>(static_cast<size_t>(std::max(workers, 1)), nblocks));
  if (nthreads <= 1) {
    body(size_t(0), n);
    return;
  }
  std::exception_ptr error;
  std::mutex error_mutex;
  std::atomic<bool> failed{false};
  auto run_block = [&](size_t b) {
    if (failed.load(std::memory_order_relaxed)) return;
    try {
      size_t lo = b * grain, hi = std::min(n, lo + grain);
      body(lo, hi);
    } catch (...) {
      std::lock_guard<std::mutex> lock(error_mutex);
      if (!error) error = std::current_exception();
      failed.store(true);
    }
  };
#ifdef SNE_USE_OPENMP
  const long long nb = static_cast<long long>(nblocks);
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 1)
  for (long long b = 0; b < nb; ++b) run_block(static_cast<size_t>(b));
#else
  std::atomic<size_t> next{0};
  auto run = [&]() {
    for (;;) {
      size_t b = next.fetch_add(1);
      if (b >= nblocks) break;
      run_block(b);
    }
  };
  std::vector<std::thread> threads;
  threads.reserve(nthreads - 1);
  for (int t = 1; t < nthreads; ++t) threads.emplace_back(run);
  run();
  for (auto& t : threads) t.join();
#endif
  if (error) std::rethrow_exception(error);
}

}  // namespace sne
