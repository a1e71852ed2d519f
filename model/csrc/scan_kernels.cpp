// The selective-scan kernels (scan_kernel.h), compiled twice: for AVX-512 (16 channels per vector) and for
// AVX2 + FMA (8: at 16, simd2's register pairs, the states would spill), each copy in its own namespace under
// its own target pragma. The binding (scan.cpp) calls the copy its ISA level allows.
#include <cstring>

#include "scan_params.h"
#include "simd.h"
#include "simd_avx2.h"

#pragma GCC push_options
#pragma GCC target("avx512f,avx512bw,avx512dq,avx512vl,avx512bf16,fma,avx2")

namespace corrmamba_avx512 {
using namespace corrmamba::simd;
#include "scan_kernel.h"
}  // namespace corrmamba_avx512

#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx2,fma")

namespace corrmamba_avx2 {
using namespace corrmamba::simd8;
#include "scan_kernel.h"
}  // namespace corrmamba_avx2

#pragma GCC pop_options
