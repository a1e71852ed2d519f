// The extension's ISA level (isa.h): detected once, capped at run time.
#include "isa.h"

#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>

#include "bindings.h"

namespace corrmamba {

namespace {

constexpr long kArchReqXcompPerm = 0x1023;  // arch_prctl: ask the kernel for an extended state component
constexpr long kXfeatureXtiledata = 18;      // the AMX tile data

// __builtin_cpu_init first: this may run in a static initializer, before libgcc's own has run.
int detect() {
  __builtin_cpu_init();
  if (!(__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"))) return kIsaNone;
  if (!(__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
        __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vl")))
    return kIsaAvx2;
  if (!__builtin_cpu_supports("avx512bf16")) return kIsaAvx512;
  // AMX needs the kernel's permission for the tile state, once per process.
  if (__builtin_cpu_supports("amx-bf16") && syscall(SYS_arch_prctl, kArchReqXcompPerm, kXfeatureXtiledata) == 0)
    return kIsaAmx;
  return kIsaAvx512Bf16;
}

std::atomic<int> cap{kIsaAmx};

}  // namespace

int cpu_isa_level() {
  static const int level = detect();
  return level;
}

namespace detail {
std::atomic<int> level{-1};
int init_level() {
  const int v = std::min(cpu_isa_level(), cap.load());
  level.store(v);
  return v;
}
}  // namespace detail

void set_isa_cap(int level) {
  cap.store(std::clamp(level, static_cast<int>(kIsaNone), static_cast<int>(kIsaAmx)));
  detail::init_level();
}

void register_isa(pybind11::module& m) {
  m.def("best_isa", [] { return use_avx512() ? 2 : (use_avx2() ? 1 : 0); },
        "the vector width the kernels run at the ISA level: 2 = AVX-512, 1 = AVX2, 0 = none (the plain twins)");
  m.def("isa_level", &isa_level, "0 none, 1 AVX2, 2 AVX-512, 3 AVX512_BF16, 4 AMX: the level in use");
  m.def("cpu_isa_level", &cpu_isa_level, "the highest ISA level this CPU and process run");
  m.def("set_isa_cap", &set_isa_cap, "cap the ISA level (4: no cap)", pybind11::arg("level"));
}

}  // namespace corrmamba
