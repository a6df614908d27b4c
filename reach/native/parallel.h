// Work sharing for reach's native kernels: `threads` threads (the caller's among them) take
// chunks of [0, n) from a shared counter until none is left, so a thread slowed down (another
// process, or torch's OpenMP workers still spinning on a core after a torch operation) takes
// fewer chunks instead of holding up the rest. `work(next)` runs once per thread; it calls
// `next(begin, end)` for each chunk, which returns false when the range is exhausted.
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <thread>
#include <vector>

namespace reach_native {

class Chunks {
  public:
    Chunks(int64_t n, int64_t chunk) : n_(n), chunk_(std::max<int64_t>(1, chunk)), next_(0) {}
    bool operator()(int64_t& begin, int64_t& end) {
        begin = next_.fetch_add(chunk_);
        if (begin >= n_) return false;
        end = std::min(n_, begin + chunk_);
        return true;
    }

  private:
    int64_t n_, chunk_;
    std::atomic<int64_t> next_;
};

template <typename Work>
void share(int64_t n, int64_t chunk, int threads, Work work) {
    Chunks next(n, chunk);
    if (threads <= 1) {
        work(next);
        return;
    }
    std::vector<std::thread> pool;
    for (int w = 1; w < threads; ++w) pool.emplace_back([&] { work(next); });
    work(next);
    for (auto& th : pool) th.join();
}

}  // namespace reach_native
