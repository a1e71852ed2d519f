// The native library's Python bindings: each source registers its own functions into the one extension module
// (bindings.cpp), documented where they are defined.
#pragma once
#include <torch/extension.h>

namespace corrmamba {
void register_isa(pybind11::module& m);      // isa.cpp: the ISA level
void register_scan(pybind11::module& m);     // scan.cpp: the selective scan
void register_knn(pybind11::module& m);      // knn.cpp: the LGPL graph
void register_ops(pybind11::module& m);      // ops.cpp: the fused inference and training ops, linear_f32
void register_amx(pybind11::module& m);      // amx.cpp: the bf16 GEMMs
void register_pool(pybind11::module& m);     // pool.cpp: the kernels' thread team
void register_forward(pybind11::module& m);  // forward.cpp: the native forward
}  // namespace corrmamba
