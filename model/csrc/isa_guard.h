// The CPU's vector ISA, checked in one place: the kernels' dispatch (scan.cpp, knn.cpp, ops.cpp) and the
// Python entry points of the SIMD and AMX code, which refuse to run where the CPU lacks their ISA
// (called there, they would kill the whole process with SIGILL). model.network calls them only where the CPU
// has the ISA; the guard is for every other caller. The wrappers are compiled here, outside the files' target
// pragmas, so the check itself runs on any x86-64 CPU. Scalar entry points (no vector code) have no guard.
#pragma once
#include <torch/extension.h>

#include <utility>

#include "amx.h"

namespace corrmamba {

// __builtin_cpu_init first: these may run in a static initializer, before libgcc's own has run.
inline bool cpu_has_avx512() {
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx512f");
}
inline bool cpu_has_avx2() {
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
}

enum class Isa { avx2, amx };

inline void require_isa(Isa isa) {
  if (isa == Isa::amx) {
    TORCH_CHECK(amx_available(), "this op runs on AMX-BF16 tiles, which this CPU (or process) lacks");
    return;
  }
  TORCH_CHECK(cpu_has_avx2(), "this op needs AVX2 and FMA (or AVX-512), which this CPU lacks");
}

template <auto F, Isa I>
struct IsaGuarded;
template <typename R, typename... A, R (*F)(A...), Isa I>
struct IsaGuarded<F, I> {
  static R call(A... a) {
    require_isa(I);
    return F(std::forward<A>(a)...);
  }
};

// F, for registration with pybind11, behind the check of its ISA. simd_only: code with an AVX-512 and an
// AVX2 copy (ops.cpp), which needs at least AVX2.
template <auto F>
constexpr auto simd_only = &IsaGuarded<F, Isa::avx2>::call;
template <auto F>
constexpr auto amx_only = &IsaGuarded<F, Isa::amx>::call;

}  // namespace corrmamba
