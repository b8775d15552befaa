// replay_support.hpp -- what the replay test drivers share (hfa_replay.cpp, mpc_replay.cpp; not needed onboard).
//
// Include it in exactly one translation unit of a test program (it defines
// the allocation counters): heap allocations are counted in g_allocations by
// the __wrap_* functions below when the program is linked with
//   -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,--wrap=aligned_alloc,
//       --wrap=posix_memalign,--wrap=memalign
// so every call to those functions from the runtime's object files (including
// the Eigen and ProxSuite header code inlined into them) lands in a counter;
// operator new is replaced for the same purpose. Also: reading and writing
// raw record files, and the median / percentile of a sample as the drivers
// print them.

#ifndef HOPOPT_REPLAY_SUPPORT_HPP
#define HOPOPT_REPLAY_SUPPORT_HPP

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <new>
#include <vector>

static long g_allocations = 0;

extern "C" {
void* __real_malloc(std::size_t size);
void* __real_calloc(std::size_t n, std::size_t size);
void* __real_realloc(void* p, std::size_t size);
void* __real_aligned_alloc(std::size_t alignment, std::size_t size);
int __real_posix_memalign(void** p, std::size_t alignment, std::size_t size);
void* __real_memalign(std::size_t alignment, std::size_t size);

void* __wrap_malloc(std::size_t size) {
  ++g_allocations;
  return __real_malloc(size);
}
void* __wrap_calloc(std::size_t n, std::size_t size) {
  ++g_allocations;
  return __real_calloc(n, size);
}
void* __wrap_realloc(void* p, std::size_t size) {
  ++g_allocations;
  return __real_realloc(p, size);
}
void* __wrap_aligned_alloc(std::size_t alignment, std::size_t size) {
  ++g_allocations;
  return __real_aligned_alloc(alignment, size);
}
int __wrap_posix_memalign(void** p, std::size_t alignment, std::size_t size) {
  ++g_allocations;
  return __real_posix_memalign(p, alignment, size);
}
void* __wrap_memalign(std::size_t alignment, std::size_t size) {
  ++g_allocations;
  return __real_memalign(alignment, size);
}
}

void* operator new(std::size_t size) {
  ++g_allocations;
  void* p = __real_malloc(size == 0 ? 1 : size);
  if (p == nullptr) throw std::bad_alloc();
  return p;
}
void* operator new[](std::size_t size) { return operator new(size); }
void* operator new(std::size_t size, const std::nothrow_t&) noexcept {
  ++g_allocations;
  return __real_malloc(size == 0 ? 1 : size);
}
void* operator new[](std::size_t size, const std::nothrow_t& tag) noexcept { return operator new(size, tag); }
void operator delete(void* p) noexcept { std::free(p); }
void operator delete[](void* p) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }
void operator delete[](void* p, std::size_t) noexcept { std::free(p); }

// The records of a raw file of T (native layout) into `records`; false, with a message naming `program`
// and the path, when the file cannot be opened or holds no whole record.
template <typename T>
static bool read_records(const char* program, const char* path, std::vector<T>& records) {
  std::FILE* f = std::fopen(path, "rb");
  if (f == nullptr) {
    std::fprintf(stderr, "%s: cannot open %s\n", program, path);
    return false;
  }
  T record;
  while (std::fread(&record, sizeof record, 1, f) == 1) records.push_back(record);
  std::fclose(f);
  if (records.empty()) {
    std::fprintf(stderr, "%s: no inputs in %s\n", program, path);
    return false;
  }
  return true;
}

// `records` as a raw file at `path` ("-": nothing written); false, with a message, when it cannot be written.
template <typename T>
static bool write_records(const char* program, const char* path, const std::vector<T>& records) {
  if (path[0] == '-' && path[1] == '\0') return true;
  std::FILE* g = std::fopen(path, "wb");
  const bool ok = g != nullptr && std::fwrite(records.data(), sizeof(T), records.size(), g) == records.size();
  if (g != nullptr) std::fclose(g);
  if (!ok) std::fprintf(stderr, "%s: cannot write %s\n", program, path);
  return ok;
}

// The q-quantile (0..1) of v by the nearest rank at q (n - 1), as both drivers print it; 0 for an empty sample.
static double percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  return v[std::min(v.size() - 1, static_cast<std::size_t>(q * static_cast<double>(v.size() - 1) + 0.5))];
}

// The median of v (the mean of the two middle values for an even count); 0 for an empty sample.
static double median(std::vector<double> v) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  const std::size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

#endif  // HOPOPT_REPLAY_SUPPORT_HPP
