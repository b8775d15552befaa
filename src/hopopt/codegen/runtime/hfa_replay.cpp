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
// Allocation counting: replay_support.hpp (link with the --wrap flags it
// names). init_allocations > 0 proves the counters see hfa_init's allocations
// (the workspace, the CasADi work arrays, the arena; and ProxSuite's in an
// HFA_SOLVER=proxsuite build).

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <new>
#include <vector>

#include "hfa_runtime.hpp"
#include "replay_support.hpp"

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

  std::vector<hfa_inputs_t> inputs;
  if (!read_records("hfa_replay", argv[1], inputs)) return 1;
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

  if (!write_records("hfa_replay", argv[2], outputs)) return 1;
  const std::size_t n = times_us.size();
  std::printf("steps=%zu init_allocations=%ld step_allocations=%ld errors=%ld median_us=%.3f p99_us=%.3f max_us=%.3f\n",
              n, init_allocations, step_allocations, errors, median(times_us), percentile(times_us, 0.99),
              *std::max_element(times_us.begin(), times_us.end()));
  return 0;
}
