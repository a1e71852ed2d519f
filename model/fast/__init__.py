"""The fast paths: the plain network of ``model.network`` run on the extension's kernels (model/csrc).

The dependency runs one way: this package reads the plain model (its modules and weights) and runs it
fast; ``model.network`` imports nothing from here. Who runs what:

- ``FastCorrMamba`` (forward.py): the inference forward in Python on the fused kernels and the extension's
  GEMMs; the predictor wraps its network in it.
- ``native_forward`` (native.py): the same forward as one C++ call (forward.cpp), attached to a
  ``FastCorrMamba`` of a frozen model (``freeze``).
- ``prepare_training`` (training.py): swaps the training kernels (autograd Functions) into a model's
  modules; ``corrmamba train`` asks for it.

gemm.py holds the packed GEMM weights and calls, ops.py the fused ops, cache.py what is derived from the
parameters and kept, ext.py the switch (``CORRMAMBA_FUSED=0``: the plain network everywhere) and the
extension's lookups by ISA level.
"""

from model.fast.cache import freeze
from model.fast.ext import bf16_gemm_ext, bf16_gemms_native, int8_gemm_ext
from model.fast.forward import FastCorrMamba, fast_kind
from model.fast.gemm import use_int8_gemms
from model.fast.native import native_forward
from model.fast.training import prepare_training

__all__ = ["FastCorrMamba", "bf16_gemm_ext", "bf16_gemms_native", "fast_kind", "freeze", "int8_gemm_ext",
           "native_forward", "prepare_training", "use_int8_gemms"]
