// hfa_arena.cpp -- the allocation arena of the onboard HFA runtime (see hfa_arena.h for the why).
//
// This object is compiled as is (not redirected): its own calls to malloc,
// free, ... are the system allocator's.

#include "hfa_arena.h"

#include <malloc.h>

#include <atomic>
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <new>

namespace {

constexpr std::size_t kAlign = 64;
constexpr std::size_t kNone = static_cast<std::size_t>(-1);
constexpr std::size_t kMagic = 0x48464121u;  // "HFA!"
constexpr int kMaxArenas = 64;

struct Header {
  std::size_t prev_top;
  std::size_t prev_last;
  std::size_t size;
  std::size_t state;  // kMagic live, kMagic + 1 released
};

// initial-exec: the TLS slot of a dlopen'ed library comes from the static TLS
// surplus, so reading it never calls __tls_get_addr (which may allocate).
__attribute__((tls_model("initial-exec"))) thread_local hfa_arena_t* t_active = nullptr;

// Every live arena, so that a block released outside a step still finds its arena.
std::atomic<hfa_arena_t*> g_arenas[kMaxArenas];

std::size_t align_up(std::size_t x, std::size_t a) { return (x + a - 1) / a * a; }

bool contains(const hfa_arena_t* a, const void* p) {
  const auto q = reinterpret_cast<std::uintptr_t>(p);
  const auto b = reinterpret_cast<std::uintptr_t>(a->base);
  return a->base != nullptr && q >= b && q < b + a->size;
}

hfa_arena_t* owner(const void* p) {
  if (p == nullptr) return nullptr;
  hfa_arena_t* a = t_active;
  if (a != nullptr && contains(a, p)) return a;
  for (auto& slot : g_arenas) {
    hfa_arena_t* candidate = slot.load(std::memory_order_acquire);
    if (candidate != nullptr && contains(candidate, p)) return candidate;
  }
  return nullptr;
}

Header* header_of(hfa_arena_t* a, std::size_t payload) {
  return reinterpret_cast<Header*>(a->base + payload - sizeof(Header));
}

void* arena_alloc(hfa_arena_t* a, std::size_t size, std::size_t alignment) {
  if (alignment < kAlign) alignment = kAlign;
  const std::size_t payload = align_up(a->top + sizeof(Header), alignment);
  if (payload > a->size || size > a->size - payload) return nullptr;
  Header* h = header_of(a, payload);
  h->prev_top = a->top;
  h->prev_last = a->last;
  h->size = size;
  h->state = kMagic;
  a->top = payload + size;
  a->last = payload;
  if (a->top > a->high_water) a->high_water = a->top;
  return a->base + payload;
}

void arena_release(hfa_arena_t* a, void* p) {
  const std::size_t payload = static_cast<std::size_t>(static_cast<unsigned char*>(p) - a->base);
  header_of(a, payload)->state = kMagic + 1;
  // Reclaim from the top while the top block is released (blocks are
  // released in any order; Eigen's temporaries are in fact nested).
  while (a->last != kNone) {
    Header* h = header_of(a, a->last);
    if (h->state != kMagic + 1) break;
    a->top = h->prev_top;
    a->last = h->prev_last;
  }
}

std::size_t arena_size_of(hfa_arena_t* a, void* p) {
  return header_of(a, static_cast<std::size_t>(static_cast<unsigned char*>(p) - a->base))->size;
}

void* allocate(std::size_t size, std::size_t alignment) {
  hfa_arena_t* a = t_active;
  if (a != nullptr) {
    void* p = arena_alloc(a, size, alignment);
    if (p != nullptr) return p;
    ++a->fallbacks;
  }
  if (alignment <= alignof(std::max_align_t)) return std::malloc(size);
  void* p = nullptr;
  return posix_memalign(&p, alignment, size) == 0 ? p : nullptr;
}

}  // namespace

extern "C" {

int hfa_arena_create(hfa_arena_t* arena, std::size_t bytes) {
  arena->size = align_up(bytes, kAlign);
  arena->base = static_cast<unsigned char*>(std::aligned_alloc(kAlign, arena->size));
  arena->top = 0;
  arena->last = kNone;
  arena->high_water = 0;
  arena->fallbacks = 0;
  if (arena->base == nullptr) return -1;
  for (auto& slot : g_arenas) {
    hfa_arena_t* expected = nullptr;
    if (slot.compare_exchange_strong(expected, arena, std::memory_order_acq_rel)) return 0;
  }
  // More than kMaxArenas live workspaces: this one works from the heap.
  std::free(arena->base);
  arena->base = nullptr;
  arena->size = 0;
  return 0;
}

void hfa_arena_destroy(hfa_arena_t* arena) {
  for (auto& slot : g_arenas) {
    hfa_arena_t* expected = arena;
    slot.compare_exchange_strong(expected, nullptr, std::memory_order_acq_rel);
  }
  std::free(arena->base);
  arena->base = nullptr;
  arena->size = 0;
}

hfa_arena_t* hfa_arena_activate(hfa_arena_t* arena) {
  hfa_arena_t* previous = t_active;
  t_active = (arena != nullptr && arena->base != nullptr) ? arena : nullptr;
  return previous;
}

void* hfa_rt_malloc(std::size_t size) { return allocate(size, kAlign); }

void* hfa_rt_calloc(std::size_t n, std::size_t size) {
  if (size != 0 && n > static_cast<std::size_t>(-1) / size) return nullptr;
  void* p = allocate(n * size, kAlign);
  if (p != nullptr) std::memset(p, 0, n * size);
  return p;
}

void hfa_rt_free(void* p) {
  if (p == nullptr) return;
  hfa_arena_t* a = owner(p);
  if (a != nullptr) {
    arena_release(a, p);
  } else {
    std::free(p);
  }
}

void* hfa_rt_realloc(void* p, std::size_t size) {
  if (p == nullptr) return hfa_rt_malloc(size);
  hfa_arena_t* a = owner(p);
  if (a == nullptr) {
    if (t_active != nullptr) ++t_active->fallbacks;  // a heap block grown inside a step
    return std::realloc(p, size);
  }
  const std::size_t old = arena_size_of(a, p);
  void* q = hfa_rt_malloc(size);
  if (q == nullptr) return nullptr;
  std::memcpy(q, p, old < size ? old : size);
  arena_release(a, p);
  return q;
}

std::size_t hfa_rt_malloc_usable_size(void* p) {
  hfa_arena_t* a = owner(p);
  return a != nullptr ? arena_size_of(a, p) : malloc_usable_size(p);
}

void* hfa_rt_aligned_alloc(std::size_t alignment, std::size_t size) { return allocate(size, alignment); }

int hfa_rt_posix_memalign(void** p, std::size_t alignment, std::size_t size) {
  *p = allocate(size, alignment);
  return *p != nullptr ? 0 : 12;  // ENOMEM
}

void* hfa_rt_new(std::size_t size) {
  void* p = allocate(size == 0 ? 1 : size, kAlign);
  if (p == nullptr) throw std::bad_alloc();
  return p;
}

void* hfa_rt_new_array(std::size_t size) { return hfa_rt_new(size); }

void* hfa_rt_new_nothrow(std::size_t size, const void*) { return allocate(size == 0 ? 1 : size, kAlign); }

void* hfa_rt_new_array_nothrow(std::size_t size, const void* tag) { return hfa_rt_new_nothrow(size, tag); }

void hfa_rt_delete(void* p) { hfa_rt_free(p); }

void hfa_rt_delete_array(void* p) { hfa_rt_free(p); }

void hfa_rt_delete_sized(void* p, std::size_t) { hfa_rt_free(p); }

void hfa_rt_delete_array_sized(void* p, std::size_t) { hfa_rt_free(p); }

}  // extern "C"
