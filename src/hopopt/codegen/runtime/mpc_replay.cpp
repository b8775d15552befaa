// mpc_replay.cpp -- test driver for the onboard convex MPC runtime (not needed onboard).
//
// Replays recorded controller inputs through mpc_step (after mpc_reset with
// the first record; a record whose t is below the previous one starts a new
// run, as a simulator's restart: mpc_reset with it first), counts heap
// allocations made inside mpc_reset/mpc_step, and times each step.
//
//   mpc_replay INPUTS OUTPUTS [--repeat R]
//
// INPUTS: raw mpc_inputs_t records (native layout); OUTPUTS: raw
// mpc_outputs_t records of the last repetition ("-" for none). Prints one line
// of `key=value` pairs: steps, solves, init_allocations, step_allocations,
// errors, median_us, p99_us, max_us (wall time of the mpc_step calls,
// steady_clock), solve_median_us, solve_p99_us (the ticks that solved), and
// the arena's high-water mark.
//
// Allocation counting: replay_support.hpp (link with the --wrap flags it
// names). init_allocations > 0 proves the counters see ProxSuite's allocations.

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <new>
#include <vector>

#include "mpc_runtime.hpp"
#include "replay_support.hpp"

static int usage() {
  std::fprintf(stderr, "usage: mpc_replay INPUTS OUTPUTS [--repeat R]\n");
  return 2;
}

int main(int argc, char** argv) {
  if (argc < 3) return usage();
  long repeat = 1;
  for (int i = 3; i < argc; ++i) {
    if (std::strcmp(argv[i], "--repeat") == 0 && i + 1 < argc) {
      repeat = std::atol(argv[++i]);
    } else {
      return usage();
    }
  }
  if (repeat < 1) return usage();
  std::vector<mpc_inputs_t> inputs;
  if (!read_records("mpc_replay", argv[1], inputs)) return 1;
  std::vector<mpc_outputs_t> outputs(inputs.size());
  std::vector<double> times_us, solve_us;
  times_us.reserve(inputs.size() * static_cast<std::size_t>(repeat));

  const long before_init = g_allocations;
  mpc_workspace_t* ws = nullptr;
  int rc = mpc_init(&ws);
  const long init_allocations = g_allocations - before_init;
  if (rc != MPC_OK) {
    std::fprintf(stderr, "mpc_replay: mpc_init failed (%d)\n", rc);
    return 1;
  }
  long step_allocations = 0, errors = 0, solves = 0;
  for (long r = 0; r < repeat; ++r) {
    const long before = g_allocations;
    mpc_reset(ws, &inputs[0]);
    step_allocations += g_allocations - before;
    for (std::size_t k = 0; k < inputs.size(); ++k) {
      if (k > 0 && inputs[k].t < inputs[k - 1].t) {
        const long b0 = g_allocations;
        mpc_reset(ws, &inputs[k]);
        step_allocations += g_allocations - b0;
      }
      const long b = g_allocations;
      const auto start = std::chrono::steady_clock::now();
      rc = mpc_step(&inputs[k], &outputs[k], ws);
      const auto stop = std::chrono::steady_clock::now();
      step_allocations += g_allocations - b;
      if (rc < 0) ++errors;
      const double us = std::chrono::duration<double, std::micro>(stop - start).count();
      times_us.push_back(us);
      if (outputs[k].solved_this_tick) {
        solve_us.push_back(outputs[k].wall_solve_time_us);
        ++solves;
      }
    }
  }
  mpc_memory_stats_t stats;
  mpc_memory_stats(ws, &stats);
  mpc_free(ws);
  if (!write_records("mpc_replay", argv[2], outputs)) return 1;
  std::printf(
      "steps=%zu solves=%ld init_allocations=%ld step_allocations=%ld errors=%ld median_us=%.3f p99_us=%.3f max_us=%.3f "
      "solve_median_us=%.3f solve_p99_us=%.3f arena_high_water_bytes=%lld heap_fallbacks=%lld\n",
      times_us.size(), solves, init_allocations, step_allocations, errors, median(times_us), percentile(times_us, 0.99),
      *std::max_element(times_us.begin(), times_us.end()), median(solve_us), percentile(solve_us, 0.99),
      stats.arena_high_water_bytes, stats.heap_fallbacks);
  return 0;
}
