// The Python entry points of the SIMD and bf16 GEMM code refuse to run above the ISA level (isa.h): called
// there, they would kill the whole process with SIGILL, or run a copy the cap was set to exclude. model.fast calls them only where the CPU
// has the ISA; the guard is for every other caller. The wrappers are compiled here, outside the files' target
// pragmas, so the check itself runs on any x86-64 CPU. Scalar entry points (no vector code) have no guard.
#pragma once
#include <torch/extension.h>

#include <utility>

#include "isa.h"

namespace corrmamba {

enum class Isa { avx2, amx };

inline void require_isa(Isa isa) {
  if (isa == Isa::amx) {
    TORCH_CHECK(isa_level() >= kIsaAvx512Bf16,
                "this op runs bf16 GEMMs on AMX tiles or AVX512_BF16, which this CPU (or the ISA cap) lacks");
    return;
  }
  TORCH_CHECK(use_avx2(), "this op needs AVX2 and FMA (or AVX-512), which this CPU (or the ISA cap) lacks");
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
