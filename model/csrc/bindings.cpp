// The native library's module entry (model.native builds and imports it as corrmamba_native_<hash>).
#include "bindings.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  corrmamba::register_isa(m);
  corrmamba::register_scan(m);
  corrmamba::register_knn(m);
  corrmamba::register_ops(m);
  corrmamba::register_amx(m);
  corrmamba::register_pool(m);
  corrmamba::register_forward(m);
}
