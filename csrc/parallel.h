// parallel_for: the work is split into blocks that threads claim one at a
// time, so uneven blocks balance out.
// Callers release the GIL before calling and must not touch Python objects inside;
// the calling thread briefly re-takes the GIL between blocks to check for signals,
// so Ctrl-C (and the CLI's SIGTERM handler) stop a long loop within ~0.1 s.
#pragma once
#include <pybind11/pybind11.h>
#include <sched.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstddef>
#include <exception>
#include <mutex>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

namespace sne {

// workers: -1 = the CPUs this process may use (its affinity mask; Python passes a
// count that also honours the cgroup quota and torch's thread setting, see
// sne/_validate.py), >= 1 = that many threads. Anything else is an error.
inline int resolve_workers(int workers) {
  if (workers == -1) {
    cpu_set_t set;
    if (sched_getaffinity(0, sizeof(set), &set) == 0) return std::max(1, CPU_COUNT(&set));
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
// Checks for pending signals from the thread that started a loop, at most every
// 100 ms. A raised Python exception (KeyboardInterrupt, or whatever the signal
// handler raised) is captured as error_already_set and rethrown after the loop.
class SignalCheck {
 public:
  SignalCheck() : owner_(std::this_thread::get_id()), last_(std::chrono::steady_clock::now()) {}
  // Returns true when the loop must stop; only the owner thread ever checks.
  bool poll(std::exception_ptr& error, std::mutex& error_mutex) {
    if (std::this_thread::get_id() != owner_ || !Py_IsInitialized()) return false;
    const auto now = std::chrono::steady_clock::now();
    if (now - last_ < std::chrono::milliseconds(100)) return false;
    last_ = now;
    pybind11::gil_scoped_acquire gil;
    if (PyErr_CheckSignals() == 0) return false;
    std::lock_guard<std::mutex> lock(error_mutex);
    if (!error) error = std::make_exception_ptr(pybind11::error_already_set());
    return true;
  }

 private:
  std::thread::id owner_;
  std::chrono::steady_clock::time_point last_;
};

template <class Body>
void parallel_for(size_t n, int workers, size_t grain, Body&& body) {
  if (n == 0) return;
  grain = std::max<size_t>(grain, 1);
  const size_t nblocks = (n + grain - 1) / grain;
  const int nthreads = static_cast<int>(std::min<size_t>(static_cast<size_t>(std::max(workers, 1)), nblocks));
  std::exception_ptr error;
  std::mutex error_mutex;
  std::atomic<bool> failed{false};
  SignalCheck signals;
  auto run_block = [&](size_t b) {
    if (failed.load(std::memory_order_relaxed)) return;
    if (signals.poll(error, error_mutex)) {
      failed.store(true);
      return;
    }
    try {
      size_t lo = b * grain, hi = std::min(n, lo + grain);
      body(lo, hi);
    } catch (...) {
      std::lock_guard<std::mutex> lock(error_mutex);
      if (!error) error = std::current_exception();
      failed.store(true);
    }
  };
  if (nthreads <= 1) {
    for (size_t b = 0; b < nblocks && !failed.load(std::memory_order_relaxed); ++b) run_block(b);
    if (error) std::rethrow_exception(error);
    return;
  }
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
