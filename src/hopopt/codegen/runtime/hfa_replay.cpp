// hfa_replay.cpp -- test driver for the onboard HFA runtime (not needed onboard).
//
// Replays recorded controller inputs through hfa_step, counts heap
// allocations made inside hfa_reset/hfa_step, and times each step.
//
//   hfa_replay INPUTS OUTPUTS [--no-propellers] [--eps-abs X] [--max-iter N]
//              [--reset-every K] [--repeat R]
//
// INPUTS: raw hfa_inputs_t records (native layout); OUTPUTS: raw
// hfa_outputs_t records of the last repetition ("-" for none). Prints one line
// of `key=value` pairs: steps, init_allocations, step_allocations, median_us,
// p99_us, max_us (wall time of hfa_step calls, steady_clock).
//
// Allocation counting: link with
//   -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,--wrap=aligned_alloc,
//       --wrap=posix_memalign,--wrap=memalign
// so every call to those functions from the runtime's object files (including
// the Eigen and ProxSuite header code inlined into them) lands in the
// __wrap_* counters below; operator new is replaced for the same purpose.
// init_allocations > 0 proves the counters see hfa_init's allocations (the
// workspace, the CasADi work arrays, the arena; and ProxSuite's in an
// HFA_SOLVER=proxsuite build).

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <new>
#include <vector>

#include "hfa_runtime.hpp"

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

static int usage() {
  std::fprintf(stderr,
               "usage: hfa_replay INPUTS OUTPUTS [--no-propellers] [--eps-abs X] [--max-iter N] "
               "[--reset-every K] [--repeat R]\n");
  return 2;
}

int main(int argc, char** argv) {
  if (argc < 3) return usage();
  hfa_options_t options;
  hfa_default_options(&options);
  long reset_every = 0, repeat = 1;
  for (int i = 3; i < argc; ++i) {
    if (std::strcmp(argv[i], "--no-propellers") == 0) {
      options.propellers_enabled = 0;
    } else if (std::strcmp(argv[i], "--eps-abs") == 0 && i + 1 < argc) {
      options.eps_abs = std::atof(argv[++i]);
    } else if (std::strcmp(argv[i], "--max-iter") == 0 && i + 1 < argc) {
      options.max_iter = std::atoi(argv[++i]);
    } else if (std::strcmp(argv[i], "--reset-every") == 0 && i + 1 < argc) {
      reset_every = std::atol(argv[++i]);
    } else if (std::strcmp(argv[i], "--repeat") == 0 && i + 1 < argc) {
      repeat = std::atol(argv[++i]);
    } else {
      return usage();
    }
  }
  if (repeat < 1 || reset_every < 0) return usage();

  std::FILE* f = std::fopen(argv[1], "rb");
  if (f == nullptr) {
    std::fprintf(stderr, "hfa_replay: cannot open %s\n", argv[1]);
    return 1;
  }
  std::vector<hfa_inputs_t> inputs;
  hfa_inputs_t record;
  while (std::fread(&record, sizeof record, 1, f) == 1) inputs.push_back(record);
  std::fclose(f);
  if (inputs.empty()) {
    std::fprintf(stderr, "hfa_replay: no inputs in %s\n", argv[1]);
    return 1;
  }
  std::vector<hfa_outputs_t> outputs(inputs.size());
  std::vector<double> times_us;
  times_us.reserve(inputs.size() * static_cast<std::size_t>(repeat));

  const long before_init = g_allocations;
  hfa_workspace_t* ws = nullptr;
  int rc = hfa_init(&ws, &options);
  const long init_allocations = g_allocations - before_init;
  if (rc != HFA_OK) {
    std::fprintf(stderr, "hfa_replay: hfa_init failed (%d)\n", rc);
    return 1;
  }

  long step_allocations = 0, errors = 0;
  for (long r = 0; r < repeat; ++r) {
    const long before = g_allocations;
    rc = hfa_reset(ws, &inputs[0]);
    step_allocations += g_allocations - before;
    for (std::size_t k = 0; k < inputs.size(); ++k) {
      // Times restart at each repetition: reset so the phase clock restarts too.
      if (reset_every > 0 && k > 0 && static_cast<long>(k) % reset_every == 0) {
        const long b = g_allocations;
        hfa_reset(ws, &inputs[k]);
        step_allocations += g_allocations - b;
      }
      const long b = g_allocations;
      const auto start = std::chrono::steady_clock::now();
      rc = hfa_step(&inputs[k], &outputs[k], ws);
      const auto stop = std::chrono::steady_clock::now();
      step_allocations += g_allocations - b;
      if (rc < 0) ++errors;
      times_us.push_back(std::chrono::duration<double, std::micro>(stop - start).count());
    }
  }
  hfa_free(ws);

  if (std::strcmp(argv[2], "-") != 0) {
    std::FILE* g = std::fopen(argv[2], "wb");
    if (g == nullptr || std::fwrite(outputs.data(), sizeof(hfa_outputs_t), outputs.size(), g) != outputs.size()) {
      std::fprintf(stderr, "hfa_replay: cannot write %s\n", argv[2]);
      return 1;
    }
    std::fclose(g);
  }
  std::sort(times_us.begin(), times_us.end());
  const std::size_t n = times_us.size();
  const double median = n % 2 ? times_us[n / 2] : 0.5 * (times_us[n / 2 - 1] + times_us[n / 2]);
  const double p99 = times_us[std::min(n - 1, static_cast<std::size_t>(0.99 * static_cast<double>(n - 1) + 0.5))];
  std::printf("steps=%zu init_allocations=%ld step_allocations=%ld errors=%ld median_us=%.3f p99_us=%.3f max_us=%.3f\n",
              n, init_allocations, step_allocations, errors, median, p99, times_us[n - 1]);
  return 0;
}
