// The vector ISA level the kernels run at: what this CPU has, capped by CORRMAMBA_ISA or set_isa_cap (so one
// host also runs and tests the copies written for lesser CPUs). Every dispatch in the extension reads
// isa_level(); no kernel asks cpuid itself.
#pragma once
#include <atomic>

namespace corrmamba {

// Ordered: each level implies those below it.
enum IsaLevel : int {
  kIsaNone = 0,        // no vector kernels: the caller runs the plain PyTorch twins
  kIsaAvx2 = 1,        // AVX2 + FMA
  kIsaAvx512 = 2,      // AVX-512 F/BW/DQ/VL
  kIsaAvx512Bf16 = 3,  // + AVX512_BF16: bf16 GEMMs on VDPBF16PS
  kIsaAmx = 4,         // + AMX-BF16 tiles (granted to this process by the kernel)
};

int cpu_isa_level();           // the highest level this CPU and process run
void set_isa_cap(int level);   // cap the level (kIsaAmx: no cap); clamped to [kIsaNone, kIsaAmx]

namespace detail {
extern std::atomic<int> level;  // min(cpu_isa_level(), the cap); -1 until first read
int init_level();
}  // namespace detail

// min(cpu_isa_level(), the cap): one relaxed load, cheap enough for the kernels' inner dispatch.
inline int isa_level() {
  const int v = detail::level.load(std::memory_order_relaxed);
  return v >= 0 ? v : detail::init_level();
}

inline bool use_avx512() { return isa_level() >= kIsaAvx512; }
inline bool use_avx2() { return isa_level() >= kIsaAvx2; }
inline bool use_bf16_dot() { return isa_level() >= kIsaAvx512Bf16; }
inline bool use_amx() { return isa_level() >= kIsaAmx; }

}  // namespace corrmamba
