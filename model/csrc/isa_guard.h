// The CPU's vector ISA, checked in one place: the kernels' dispatch (scan.cpp, knn.cpp) and the Python entry
// points of the AVX-512 and AMX code, which refuse to run where the CPU lacks it (called there, they would kill
// the whole process with SIGILL). model.network calls them only where the CPU has the ISA; the guard is for every
// other caller. The wrappers are compiled here, outside the files' target pragmas, so the check itself runs on
// any x86-64 CPU.
#pragma once
#include <torch/extension.h>

#include <utility>

#include "amx.h"

namespace corrmamba {

inline bool cpu_has_avx512() { return __builtin_cpu_supports("avx512f"); }
inline bool cpu_has_avx2() { return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"); }

enum class Isa { avx512, amx };

inline void require_isa(Isa isa) {
  if (isa == Isa::amx) {
    TORCH_CHECK(amx_available(), "this op runs on AMX-BF16 tiles, which this CPU (or process) lacks");
    return;
  }
  TORCH_CHECK(cpu_has_avx512(), "this op is AVX-512 code, which this CPU lacks");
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

// F, for registration with pybind11, behind the check of its ISA.
template <auto F>
constexpr auto avx512_only = &IsaGuarded<F, Isa::avx512>::call;
template <auto F>
constexpr auto amx_only = &IsaGuarded<F, Isa::amx>::call;

}  // namespace corrmamba
