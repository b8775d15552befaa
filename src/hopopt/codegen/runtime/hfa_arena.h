/*
 * hfa_arena.h -- the preallocated memory arena that keeps hfa_step off the heap (internal to the runtime).
 *
 * Why: ProxSuite's dense solver (PrimalLDLT backend, the one its automatic
 * choice picks for the stance QP) builds small Eigen temporaries inside
 * refactorize() and the iterative refinement, i.e. it calls malloc/free
 * during solve(). To keep every hfa_step allocation-free, the build renames
 * the allocation symbols referenced by hfa_runtime.o (malloc, calloc,
 * realloc, free, malloc_usable_size, operator new/delete) to the hfa_rt_*
 * functions below (objcopy --redefine-sym, see build.sh), and hfa_step /
 * hfa_reset activate the workspace's arena for their duration:
 *
 *   - inside a step, requests are served LIFO from the arena (a buffer
 *     allocated once by hfa_init, 64-byte aligned, blocks released in any
 *     order and reclaimed from the top);
 *   - outside a step (hfa_init, hfa_free) and when the arena is full they go
 *     to the system allocator; a full arena is counted in
 *     hfa_outputs_t.heap_allocations (0 in every test run).
 *
 * Only hfa_runtime.o is redirected: hfa_arena.o itself calls the system
 * allocator. The active arena is a thread-local pointer (initial-exec TLS,
 * so even a dlopen'ed library never allocates to reach it).
 */
#ifndef HOPOPT_HFA_ARENA_H
#define HOPOPT_HFA_ARENA_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

#ifndef HFA_ARENA_BYTES
#define HFA_ARENA_BYTES (64 * 1024)
#endif

typedef struct hfa_arena {
  unsigned char* base;  /* HFA_ARENA_BYTES, 64-byte aligned, from hfa_arena_create */
  size_t size;
  size_t top;           /* first free byte */
  size_t last;          /* payload offset of the top block, (size_t)-1 when empty */
  size_t high_water;    /* largest `top` seen, bytes */
  long fallbacks;       /* requests served by the system allocator while active (arena full) */
} hfa_arena_t;

/* Allocate the buffer (system allocator) and register the arena; 0 on success. */
int hfa_arena_create(hfa_arena_t* arena, size_t bytes);
/* Unregister and release the buffer. */
void hfa_arena_destroy(hfa_arena_t* arena);
/* Make `arena` the calling thread's active arena; returns the previous one (restore it when done). */
hfa_arena_t* hfa_arena_activate(hfa_arena_t* arena);

/* The redirected allocation functions (see above). */
void* hfa_rt_malloc(size_t size);
void* hfa_rt_calloc(size_t n, size_t size);
void* hfa_rt_realloc(void* p, size_t size);
void hfa_rt_free(void* p);
size_t hfa_rt_malloc_usable_size(void* p);
void* hfa_rt_aligned_alloc(size_t alignment, size_t size);
int hfa_rt_posix_memalign(void** p, size_t alignment, size_t size);
/* operator new, new[], new(nothrow), new[](nothrow), delete, delete[], and the sized deletes
 * (objcopy needs one target name per redirected symbol). */
void* hfa_rt_new(size_t size);
void* hfa_rt_new_array(size_t size);
void* hfa_rt_new_nothrow(size_t size, const void* tag);
void* hfa_rt_new_array_nothrow(size_t size, const void* tag);
void hfa_rt_delete(void* p);
void hfa_rt_delete_array(void* p);
void hfa_rt_delete_sized(void* p, size_t size);
void hfa_rt_delete_array_sized(void* p, size_t size);

#ifdef __cplusplus
}
#endif

#endif /* HOPOPT_HFA_ARENA_H */
