/* What graspbag's C kernels share: the entry points' attributes. An entry point is EXPORTed (visible
 * to ctypes) and CLONED for x86-64-v4 (AVX-512) and x86-64-v3 (AVX2, FMA) besides the baseline, the
 * loader picking the clone for the CPU when the library loads; a HOT helper is compiled into each
 * clone that calls it (so at that clone's instruction set). */

#ifndef GRASPBAG_NATIVE_H
#define GRASPBAG_NATIVE_H

#include <Python.h>

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && defined(__linux__)
#define CLONED __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define CLONED
#endif
#define EXPORT __attribute__((visibility("default")))
#define HOT static inline __attribute__((always_inline))

#endif
