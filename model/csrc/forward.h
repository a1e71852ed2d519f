// The network's bf16 inference forward as one call (forward.cpp), registered into the one extension module.
#pragma once
#include <torch/extension.h>

namespace corrmamba {
void register_forward(pybind11::module& m);
}
