// Fused inference ops of the network (ops.cpp), registered into the one extension module (scan.cpp).
#pragma once
#include <torch/extension.h>

namespace corrmamba {
void register_ops(pybind11::module& m);
}
