// bf16 GEMMs on AMX tiles with a fused epilogue (amx.cpp), registered into the one extension module.
#pragma once
#include <torch/extension.h>

namespace corrmamba {
void register_amx(pybind11::module& m);
}
