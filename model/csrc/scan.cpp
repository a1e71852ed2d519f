// Torch entry points of the CPU selective scan (registered by bindings.cpp as fwd, bwd): checks, allocation,
// ISA dispatch, corrmamba::parallel_for over (batch, channel-block groups), and the final reductions of
// per-item gradient partials.
#include <torch/extension.h>

#include <atomic>
#include <cstring>
#include <vector>

#include "bindings.h"
#include "isa_guard.h"
#include "pool.h"
#include "scan.h"
#include "scan_params.h"

namespace corrmamba_avx512 {
void run_item(const corrmamba::ScanParams& p, int64_t item, float* ws, bool bwd);
}
namespace corrmamba_avx2 {
void run_item(const corrmamba::ScanParams& p, int64_t item, float* ws, bool bwd);
}

namespace {

using corrmamba::ScanParams;
using OptT = c10::optional<at::Tensor>;

using corrmamba::use_avx2;
using corrmamba::use_avx512;

// isa: 2 = AVX-512, 1 = AVX2 (validated here so a bad request cannot run illegal instructions).
int64_t vector_width(int64_t isa) {
  TORCH_CHECK(isa == 1 || isa == 2, "scan kernel: unknown isa ", isa);
  TORCH_CHECK(isa != 2 || use_avx512(), "scan kernel: AVX-512 is above the ISA level");
  TORCH_CHECK(use_avx2(), "scan kernel: AVX2/FMA is above the ISA level");
  return isa == 2 ? 16 : 8;
}

void check(const at::Tensor& t, const char* name, std::vector<int64_t> shape) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == at::kFloat, name, " must be float32");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
  TORCH_CHECK(t.sizes().vec() == shape, name, " has shape ", t.sizes(), ", expected ",
              at::IntArrayRef(shape));
}

const float* opt_ptr(const OptT& t, const char* name, std::vector<int64_t> shape) {
  if (!t.has_value() || !t->defined()) return nullptr;
  check(*t, name, shape);
  return t->data_ptr<float>();
}

// Rows of a (b, l, w) tensor that may be a column slice (unit column stride, rows ld apart, sets l * ld
// apart), fp32 (or bf16 where allowed): returns ld.
int64_t check_rows(const at::Tensor& t, const char* name, std::vector<int64_t> shape, bool bf16_ok) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == at::kFloat || (bf16_ok && t.scalar_type() == at::kBFloat16), name,
              " must be float32", bf16_ok ? " or bfloat16" : "");
  TORCH_CHECK(t.sizes().vec() == shape, name, " has shape ", t.sizes(), ", expected ", at::IntArrayRef(shape));
  const int64_t ld = t.stride(1);
  TORCH_CHECK(t.stride(2) == 1 && ld >= shape[2] && t.stride(0) == shape[1] * ld, name,
              " must have unit column stride and rows of one stride");
  return ld;
}

// Fills the shared part of the params; returns the tensors that must stay alive during the call. The forward
// without checkpoints (inference) also takes B and C as column slices of one tensor and z as a column slice
// in fp32 or bf16; everything else is contiguous fp32.
std::vector<at::Tensor> setup(ScanParams& p, const at::Tensor& u, const at::Tensor& delta,
                              const at::Tensor& A, const at::Tensor& B, const at::Tensor& C, const OptT& D,
                              const OptT& z, const OptT& bias, bool softplus, const OptT& lengths, int64_t isa, int64_t K,
                              bool strided = false, const OptT& delta_proj = c10::nullopt) {
  TORCH_CHECK(u.dim() == 3 && A.dim() == 2 && B.dim() == 3, "scan kernel: bad ranks");
  p.b = u.size(0);
  p.l = u.size(1);
  p.d = u.size(2);
  p.n = A.size(1);
  p.ld_bc = p.n;  // contiguous rows unless a strided forward's slices say otherwise (below)
  p.ld_z = p.d;
  TORCH_CHECK(p.n >= 1 && p.n <= corrmamba::kMaxState, "scan kernel: d_state must be in [1, ",
              corrmamba::kMaxState, "]");
  TORCH_CHECK(K >= 1, "scan kernel: chunk must be >= 1");
  check(u, "u", {p.b, p.l, p.d});
  if (delta_proj.has_value() && delta_proj->defined()) {  // delta (b, l, r) rows, delta_proj (r, d): Δ = delta · W
    TORCH_CHECK(strided, "scan kernel: delta_proj is for the forward without checkpoints");
    TORCH_CHECK(delta.dim() == 3 && delta.size(0) == p.b && delta.size(1) == p.l, "delta must be (b, l, r)");
    p.dt_rank = delta.size(2);
    check(*delta_proj, "delta_proj", {p.dt_rank, p.d});
    p.ld_dt = check_rows(delta, "delta", {p.b, p.l, p.dt_rank}, false);
    p.dt_in = delta.data_ptr<float>();
    p.dt_w = delta_proj->data_ptr<float>();
  } else {
    check(delta, "delta", {p.b, p.l, p.d});
  }
  check(A, "A", {p.d, p.n});
  if (strided) {
    p.ld_bc = check_rows(B, "B", {p.b, p.l, p.n}, false);
    TORCH_CHECK(check_rows(C, "C", {p.b, p.l, p.n}, false) == p.ld_bc, "B and C must have the same row stride");
  } else {
    check(B, "B", {p.b, p.l, p.n});
    check(C, "C", {p.b, p.l, p.n});
  }
  p.u = u.data_ptr<float>();
  p.delta = p.dt_w ? nullptr : delta.data_ptr<float>();
  p.B = B.data_ptr<float>();
  p.C = C.data_ptr<float>();
  p.D = opt_ptr(D, "D", {p.d});
  if (strided && z.has_value() && z->defined()) {
    p.ld_z = check_rows(*z, "z", {p.b, p.l, p.d}, true);
    if (z->scalar_type() == at::kBFloat16)
      p.z16 = reinterpret_cast<const uint16_t*>(z->data_ptr());
    else
      p.z = z->data_ptr<float>();
  } else {
    p.z = opt_ptr(z, "z", {p.b, p.l, p.d});
  }
  p.bias = opt_ptr(bias, "delta_bias", {p.d});
  p.softplus = softplus;
  if (lengths.has_value() && lengths->defined()) {
    TORCH_CHECK(lengths->scalar_type() == at::kLong && lengths->is_contiguous() && lengths->dim() == 1 &&
                    lengths->size(0) == p.b,
                "lengths must be a contiguous int64 tensor of shape (b,)");
    p.lengths = lengths->data_ptr<int64_t>();
  }
  const int64_t w = vector_width(isa);
  p.K = K;
  p.nchunks = (p.l + K - 1) / K;
  p.nblocks = (p.d + w - 1) / w;
  // Two items per thread (handed out dynamically, this evens out uneven lengths and preempted threads), but
  // no more: each group adds a dB/dC partial and narrows the time tile. The forward too: with one channel
  // block per item (eight items a thread) every item walks all L rows for 64 bytes of each, and L = 8192 took
  // 8.3 ms instead of 4.1 on two threads (L = 2000: 1.11 against 1.02).
  const int64_t threads = corrmamba::pool_threads();
  int64_t want = (2 * threads + p.b - 1) / std::max<int64_t>(p.b, 1);
  want = std::max<int64_t>(1, std::min<int64_t>(want, p.nblocks));
  p.blocks_per_group = std::max<int64_t>(1, (p.nblocks + want - 1) / want);  // >= 1 even when d == 0
  p.ngroups = std::max<int64_t>(1, (p.nblocks + p.blocks_per_group - 1) / p.blocks_per_group);
  // Aᵀ (n, d) and Aᵀ·log2(e), written by one loop: as torch ops (a transposed copy and a multiply) they cost
  // ~20 µs a call, most of it dispatch, which is most of the scan's time at L = 64. The same fp32 products.
  at::Tensor At = at::empty({p.n, p.d}, A.options());
  at::Tensor A2 = at::empty({p.n, p.d}, A.options());
  p.At = At.data_ptr<float>();
  p.A2 = A2.data_ptr<float>();
  {
    const float* a = A.data_ptr<float>();
    float* at_ = At.data_ptr<float>();
    float* a2 = A2.data_ptr<float>();
    const float log2e = static_cast<float>(1.4426950408889634);
    for (int64_t i = 0; i < p.d; ++i)
      for (int64_t j = 0; j < p.n; ++j) {
        at_[j * p.d + i] = a[i * p.n + j];
        a2[j * p.d + i] = a[i * p.n + j] * log2e;
      }
  }
  return {At, A2};
}

void run(const ScanParams& p, int64_t isa, bool bwd) {
  const int64_t w = isa == 2 ? 16 : 8;
  const int64_t ws_floats = bwd ? corrmamba::bwd_scratch_floats(p, w) : corrmamba::fwd_scratch_floats(p, w);
  const int64_t items = p.b * p.ngroups;
  const int64_t threads = std::max<int64_t>(1, std::min<int64_t>(corrmamba::pool_threads(), items));
  // Items are handed out dynamically: on a shared CPU one thread may be descheduled for a whole time
  // slice, and a static split would leave its items waiting. (The counter only schedules work; every item
  // writes its own outputs and gradient partials.)
  std::atomic<int64_t> next{0};
  corrmamba::parallel_for(0, threads, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> ws(static_cast<size_t>(ws_floats));  // per thread, reused across its items
    for (int64_t it = next.fetch_add(1); it < items; it = next.fetch_add(1)) {
      if (isa == 2)
        corrmamba_avx512::run_item(p, it, ws.data(), bwd);
      else
        corrmamba_avx2::run_item(p, it, ws.data(), bwd);
    }
  });
}

at::Tensor new_out(const at::Tensor& like, const ScanParams& p, at::IntArrayRef shape) {
  // Skipped (padded) steps are never written, so they must start at zero.
  return p.lengths ? at::zeros(shape, like.options()) : at::empty(shape, like.options());
}

}  // namespace

namespace corrmamba {

// Returns (out, checkpoints); checkpoints is empty unless save_checkpoints.
std::vector<at::Tensor> scan_fwd(const at::Tensor& u, const at::Tensor& delta, const at::Tensor& A,
                                 const at::Tensor& B, const at::Tensor& C, const OptT& D, const OptT& z,
                                 const OptT& bias, bool softplus, const OptT& lengths, bool save_checkpoints,
                                 int64_t isa, int64_t K, const OptT& delta_proj) {
  ScanParams p;
  auto keep = setup(p, u, delta, A, B, C, D, z, bias, softplus, lengths, isa, K, !save_checkpoints, delta_proj);
  at::Tensor out = new_out(u, p, {p.b, p.l, p.d});
  at::Tensor ck;
  p.out = out.data_ptr<float>();
  if (save_checkpoints) {
    ck = at::empty({p.b, p.nchunks, p.n, p.d}, u.options());
    p.ck = ck.data_ptr<float>();
  } else {
    ck = at::empty({0}, u.options());
  }
  run(p, isa, false);
  return {out, ck};
}

}  // namespace corrmamba

namespace {

// (outer, parts, len) fp32 -> (outer, len): the parts summed in order.
at::Tensor sum_parts(const at::Tensor& part, int64_t outer, int64_t parts, int64_t len) {
  if (parts == 1) return part.view({outer, len});
  at::Tensor out = at::empty({outer, len}, part.options());
  const float* src = part.data_ptr<float>();
  float* dst = out.data_ptr<float>();
  for (int64_t o = 0; o < outer; ++o) {
    float* row = dst + o * len;
    std::memcpy(row, src + o * parts * len, sizeof(float) * len);
    for (int64_t q = 1; q < parts; ++q) {
      const float* r = src + (o * parts + q) * len;
      for (int64_t i = 0; i < len; ++i) row[i] += r[i];
    }
  }
  return out;
}

// Returns (du, ddelta, dA, dB, dC, dD, dz, dbias); dz/dD/dbias are empty when their input was absent.
std::vector<at::Tensor> scan_bwd(const at::Tensor& u, const at::Tensor& delta, const at::Tensor& A,
                                 const at::Tensor& B, const at::Tensor& C, const OptT& D, const OptT& z,
                                 const OptT& bias, bool softplus, const OptT& lengths, const at::Tensor& ck,
                                 const at::Tensor& dout, int64_t isa, int64_t K) {
  ScanParams p;
  auto keep = setup(p, u, delta, A, B, C, D, z, bias, softplus, lengths, isa, K);
  check(ck, "checkpoints", {p.b, p.nchunks, p.n, p.d});
  check(dout, "dout", {p.b, p.l, p.d});
  p.ck = const_cast<float*>(ck.data_ptr<float>());
  p.dout = dout.data_ptr<float>();
  auto opts = u.options();
  at::Tensor du = new_out(u, p, {p.b, p.l, p.d});
  at::Tensor ddelta = new_out(u, p, {p.b, p.l, p.d});
  at::Tensor dz = p.z ? new_out(u, p, {p.b, p.l, p.d}) : at::empty({0}, opts);
  at::Tensor dA_part = at::empty({p.b, p.n, p.d}, opts);
  at::Tensor dD_part = at::empty({p.b, p.d}, opts);
  at::Tensor dbias_part = at::empty({p.b, p.d}, opts);
  // One (l, n) partial per item, zeroed by the item itself (scan_kernel.h).
  at::Tensor dB_part = at::empty({p.b, p.ngroups, p.l, p.n}, opts);
  at::Tensor dC_part = at::empty({p.b, p.ngroups, p.l, p.n}, opts);
  p.du = du.data_ptr<float>();
  p.ddelta = ddelta.data_ptr<float>();
  p.dz = p.z ? dz.data_ptr<float>() : nullptr;
  p.dA_part = dA_part.data_ptr<float>();
  p.dD_part = dD_part.data_ptr<float>();
  p.dbias_part = dbias_part.data_ptr<float>();
  p.dB_part = dB_part.data_ptr<float>();
  p.dC_part = dC_part.data_ptr<float>();
  run(p, isa, true);
  // The partials summed in item order by plain loops: a few torch reductions here cost more in dispatch and
  // (under a passive OpenMP policy) thread wake-ups than the sums themselves.
  at::Tensor dA = at::empty({p.d, p.n}, opts);
  {
    const float* src = p.dA_part;  // (b, n, d) -> (d, n)
    float* dst = dA.data_ptr<float>();
    for (int64_t i = 0; i < p.d; ++i)
      for (int64_t j = 0; j < p.n; ++j) {
        float acc = 0.f;
        for (int64_t b = 0; b < p.b; ++b) acc += src[(b * p.n + j) * p.d + i];
        dst[i * p.n + j] = acc;
      }
  }
  at::Tensor dB = sum_parts(dB_part, p.b, p.ngroups, p.l * p.n).view({p.b, p.l, p.n});
  at::Tensor dC = sum_parts(dC_part, p.b, p.ngroups, p.l * p.n).view({p.b, p.l, p.n});
  at::Tensor dD = p.D ? sum_parts(dD_part, 1, p.b, p.d).view({p.d}) : at::empty({0}, opts);
  at::Tensor dbias = p.bias ? sum_parts(dbias_part, 1, p.b, p.d).view({p.d}) : at::empty({0}, opts);
  return {du, ddelta, dA, dB, dC, dD, dz, dbias};
}

}  // namespace

namespace corrmamba {

void register_scan(pybind11::module& m) {
  m.def("fwd", &corrmamba::scan_fwd, "selective scan forward (channel-last, fp32); with delta_proj (r, d), delta is (b, l, r) "
        "and the kernel computes delta · delta_proj (inference)",
        pybind11::arg("u"), pybind11::arg("delta"), pybind11::arg("A"), pybind11::arg("B"), pybind11::arg("C"),
        pybind11::arg("D"), pybind11::arg("z"), pybind11::arg("delta_bias"), pybind11::arg("delta_softplus"),
        pybind11::arg("lengths"), pybind11::arg("save"), pybind11::arg("isa"), pybind11::arg("chunk"),
        pybind11::arg("delta_proj") = pybind11::none());
  m.def("bwd", &scan_bwd, "selective scan backward (channel-last, fp32)");
}

}  // namespace corrmamba
