// Fused ops of the network, channel-last (B, N, C): one memory pass where PyTorch needs several.
// Each computes what a step of the plain network (model/network.py) computes; model/fast calls them and
// tests/test_fused_ops.py compares each with its plain twin.
//
// Each kernel has an AVX-512 and an AVX2 copy (ops_kernels.h, below). The Python side calls these where
// best_isa() >= 1 and uses the twins otherwise.
// Reductions over the N points run in fixed chunks summed in a fixed order (double accumulators), so a set's
// statistics do not depend on the thread count or on the batch it is padded into. Valid points of a set are
// its first lengths[b] rows (the callers' padding is always a suffix).
#include <torch/extension.h>
#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#include "ops.h"
#include "bindings.h"
#include "isa_guard.h"
#include "pool.h"
#include "radix.h"
#include "simd.h"
#include "simd_avx2.h"

namespace {

using OptT = c10::optional<at::Tensor>;
constexpr int64_t kChunk = 256;   // points per partial sum: fixed, so results are thread-count independent
constexpr int64_t kMaxK = 64;     // neighbours per anchor

bool is_bf16(const at::Tensor& t) { return t.scalar_type() == at::kBFloat16; }

void check_bnc(const at::Tensor& x, const char* name) {
  TORCH_CHECK(x.device().is_cpu() && x.dim() == 3 && x.is_contiguous(), name,
              " must be a contiguous CPU tensor (B, N, C)");
  TORCH_CHECK(x.scalar_type() == at::kFloat || is_bf16(x), name, " must be float32 or bfloat16");
}

std::vector<int64_t> valid_lengths(const OptT& lengths, int64_t B, int64_t N) {
  std::vector<int64_t> len(B, N);
  if (lengths.has_value() && lengths->defined()) {
    TORCH_CHECK(lengths->scalar_type() == at::kLong && lengths->dim() == 1 && lengths->size(0) == B &&
                    lengths->is_contiguous(),
                "lengths must be a contiguous int64 tensor of shape (B,)");
    const int64_t* p = lengths->data_ptr<int64_t>();
    for (int64_t b = 0; b < B; ++b) len[b] = std::min<int64_t>(std::max<int64_t>(p[b], 0), N);
  }
  return len;
}

// linear_f32's operands (linear_f32_impl in ops_kernels.h): for each of the sets, y (rows_per_set, n) =
// pre(x) Wᵀ + bias (+ add), x's rows of stride sx (x_set apart from set to set; 0: one x for all), wt = Wᵀ
// (K, np) (w_set apart; 0: one W for all); pre: relu(x a + s) with the set's (K,) affine, or none (pre_a
// null). bias (n), row_bias (rows_per_set: one value per output row, the same in every set), add and y
// (sets, rows_per_set, n) contiguous; bias, row_bias and add may be null.
struct GemmF32Args {
  const float* x;
  int64_t sx, x_set;
  const float* wt;
  int64_t w_set, K, n, np;
  const float* bias;
  const float* row_bias;
  const float* add;
  const float* pre_a;
  const float* pre_s;
  int64_t rows_per_set;
  float* y;
};
constexpr int64_t kGemmTile = 48;  // rows per task: 8 AVX2 micro-blocks; the staged rows stay in L1/L2

}  // namespace

// The kernels (ops_kernels.h), compiled twice: for AVX-512 and for AVX2 + FMA, each copy in its own namespace
// under its own target pragma. They use no std containers, so no instantiation of a shared template for one
// ISA can leak into code run on a CPU without it; the ops pick the copy for this CPU (SIMD below).
#pragma GCC push_options
#pragma GCC target("avx512f,avx512bw,avx512dq,avx512vl,avx512bf16,fma,avx2")

namespace {
namespace k512 {
using namespace corrmamba::simd;
#include "ops_kernels.h"

}  // namespace k512
}  // namespace

#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx2,fma")

namespace {
namespace k2 {
using namespace corrmamba::simd2;
#include "ops_kernels.h"
}  // namespace k2
}  // namespace

#pragma GCC pop_options

namespace {

// A kernel call on the copy for the ISA level: AVX-512 at or above it, else AVX2 (the entry points check for
// AVX2).
#define SIMD(fn, ...) (corrmamba::use_avx512() ? k512::fn(__VA_ARGS__) : k2::fn(__VA_ARGS__))

template <typename T>
const T* cptr(const at::Tensor& t) {
  return reinterpret_cast<const T*>(t.data_ptr());
}
template <typename T>
T* mptr(at::Tensor& t) {
  return reinterpret_cast<T*>(t.data_ptr());
}

// The data of an optional contiguous fp32 vector of n elements, or nullptr when it is absent.
const float* opt_f32(const OptT& t, int64_t n, const char* what) {
  if (!t.has_value() || !t->defined()) return nullptr;
  TORCH_CHECK(t->scalar_type() == at::kFloat && t->numel() == n && t->is_contiguous(), what);
  return t->data_ptr<float>();
}

}  // namespace

namespace corrmamba {

std::vector<at::Tensor> masked_moments(const at::Tensor& x, const OptT& lengths) {
  check_bnc(x, "x");
  const int64_t B = x.size(0), N = x.size(1), C = x.size(2);
  auto len = valid_lengths(lengths, B, N);
  auto mean = at::empty({B, 1, C}, x.options().dtype(at::kFloat));
  auto var = at::empty({B, 1, C}, x.options().dtype(at::kFloat));
  std::vector<double> part(static_cast<size_t>(B * ((N + kChunk - 1) / kChunk) * 2 * C + 2 * B * C + 1), 0.0);
  if (is_bf16(x))
    SIMD(moments_impl, cptr<uint16_t>(x), len.data(), B, N, C, part.data(), mptr<float>(mean), mptr<float>(var));
  else
    SIMD(moments_impl, cptr<float>(x), len.data(), B, N, C, part.data(), mptr<float>(mean), mptr<float>(var));
  return {mean, var};
}

// Row indices into a set of N rows: each in [0, N), or a clear error naming ``what``.
// A branch-free pass first (it vectorizes: ~2 µs for 18k indices, where a check per index took ~15 on the
// caller alone), the offending index looked up only when there is one.
static void check_row_indices(const int64_t* idx, int64_t count, int64_t N, const char* what) {
  uint64_t bad = 0;
  for (int64_t i = 0; i < count; ++i) bad |= static_cast<uint64_t>(idx[i]) >= static_cast<uint64_t>(N);
  if (!bad) return;
  for (int64_t i = 0; i < count; ++i) TORCH_CHECK(idx[i] >= 0 && idx[i] < N, what, ": index ", idx[i], " out of range");
}

// y[b, i] = x[b, idx[b, i]] for x (B, N, ...) of any dtype: row copies on the kernels' team (index_select
// copies them on one thread, ~110 µs for 2000 rows of 128 fp32 against ~30 here).
at::Tensor take_rows(const at::Tensor& x, const at::Tensor& idx) {
  TORCH_CHECK(x.device().is_cpu() && x.is_contiguous() && x.dim() >= 2, "x must be a contiguous CPU tensor (B, N, ...)");
  TORCH_CHECK(idx.scalar_type() == at::kLong && idx.dim() == 2 && idx.is_contiguous() && idx.size(0) == x.size(0),
              "idx must be contiguous int64 (B, M)");
  const int64_t B = x.size(0), N = x.size(1), M = idx.size(1);
  const int64_t row = N > 0 ? x.numel() / std::max<int64_t>(B * N, 1) * x.element_size() : 0;
  std::vector<int64_t> shape(x.sizes().begin(), x.sizes().end());
  shape[1] = M;
  auto y = at::empty(shape, x.options());
  const int64_t* ip = idx.data_ptr<int64_t>();
  check_row_indices(ip, B * M, N, "take_rows");
  const char* src = static_cast<const char*>(x.data_ptr());
  char* dst = static_cast<char*>(y.data_ptr());
  corrmamba::parallel_for(0, B * M, 256, [&](int64_t lo, int64_t hi) {
    for (int64_t r = lo; r < hi; ++r) std::memcpy(dst + r * row, src + ((r / M) * N + ip[r]) * row, row);
  });
  return y;
}

// geometry.solve_eight_point for a batch of normal matrices XwX (B, 9, 9) float64: the eigenvector of the
// smallest eigenvalue of XwX + 1e-12 I, as E (B, 3, 3) fp32 of unit Frobenius norm (its sign is arbitrary,
// as eigh's), by cyclic Jacobi rotations in double. LAPACK's eigh costs ~45 µs a call for this 9 x 9 problem,
// most of it set-up; the rotations take a few µs and agree to ~1e-12.
at::Tensor eight_point_solve(const at::Tensor& XwX) {
  TORCH_CHECK(XwX.device().is_cpu() && XwX.scalar_type() == at::kDouble && XwX.dim() == 3 && XwX.size(1) == 9 &&
                  XwX.size(2) == 9 && XwX.is_contiguous(), "XwX must be a contiguous float64 CPU tensor (B, 9, 9)");
  const int64_t B = XwX.size(0);
  auto E = at::empty({B, 3, 3}, XwX.options().dtype(at::kFloat));
  const double* src = XwX.data_ptr<double>();
  float* out = E.data_ptr<float>();
  for (int64_t b = 0; b < B; ++b) {
    double a[9][9], v[9][9];
    for (int i = 0; i < 9; ++i)
      for (int j = 0; j < 9; ++j) {
        a[i][j] = 0.5 * (src[b * 81 + i * 9 + j] + src[b * 81 + j * 9 + i]) + (i == j ? 1e-12 : 0.0);
        v[i][j] = i == j ? 1.0 : 0.0;
      }
    for (int sweep = 0; sweep < 50; ++sweep) {
      double off = 0.0, diag = 0.0;
      for (int i = 0; i < 9; ++i) {
        diag += a[i][i] * a[i][i];
        for (int j = i + 1; j < 9; ++j) off += a[i][j] * a[i][j];
      }
      if (!(off > 1e-32 * diag)) break;  // converged (or not finite)
      for (int p = 0; p < 8; ++p)
        for (int q = p + 1; q < 9; ++q) {
          if (a[p][q] == 0.0) continue;
          const double theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
          const double t = (theta >= 0 ? 1.0 : -1.0) / (std::fabs(theta) + std::sqrt(theta * theta + 1.0));
          const double c = 1.0 / std::sqrt(t * t + 1.0), s = t * c;
          for (int k = 0; k < 9; ++k) {  // a <- a J (columns p, q)
            const double akp = a[k][p], akq = a[k][q];
            a[k][p] = c * akp - s * akq;
            a[k][q] = s * akp + c * akq;
          }
          for (int k = 0; k < 9; ++k) {  // a <- J^T a (rows p, q)
            const double apk = a[p][k], aqk = a[q][k];
            a[p][k] = c * apk - s * aqk;
            a[q][k] = s * apk + c * aqk;
          }
          for (int k = 0; k < 9; ++k) {  // eigenvectors as columns of v
            const double vkp = v[k][p], vkq = v[k][q];
            v[k][p] = c * vkp - s * vkq;
            v[k][q] = s * vkp + c * vkq;
          }
        }
    }
    int m = 0;
    for (int i = 1; i < 9; ++i)
      if (a[i][i] < a[m][m]) m = i;
    double norm = 0.0;
    for (int k = 0; k < 9; ++k) norm += v[k][m] * v[k][m];
    norm = std::max(std::sqrt(norm), 1e-12);
    for (int k = 0; k < 9; ++k) out[b * 9 + k] = static_cast<float>(v[k][m] / norm);
  }
  return E;
}

// The kNN graph in sequence positions after CSLB's order: inv with inv[b, order[b, p]] = p, and
// nbr_seq[b, p, j] = inv[b, nbr[b, order[b, p], j]]. One pass each, where the torch twin (a scatter for inv,
// then a row gather and an index gather) makes five ops, ~30 µs a layer of dispatch at small N.
std::vector<at::Tensor> sequence_graph(const at::Tensor& order, const at::Tensor& nbr) {
  TORCH_CHECK(order.device().is_cpu() && order.scalar_type() == at::kLong && order.dim() == 2 && order.is_contiguous(),
              "order must be contiguous int64 (B, N)");
  TORCH_CHECK(nbr.scalar_type() == at::kLong && nbr.dim() == 3 && nbr.is_contiguous() && nbr.size(0) == order.size(0) &&
                  nbr.size(1) == order.size(1), "nbr must be contiguous int64 (B, N, k) with order's B and N");
  const int64_t B = order.size(0), N = order.size(1), k = nbr.size(2);
  const int64_t* op = order.data_ptr<int64_t>();
  const int64_t* np = nbr.data_ptr<int64_t>();
  check_row_indices(op, B * N, N, "sequence_graph: order");
  check_row_indices(np, B * N * k, N, "sequence_graph: nbr");
  auto inv = at::empty({B, N}, order.options());
  auto out = at::empty({B, N, k}, order.options());
  int64_t* ip = inv.data_ptr<int64_t>();
  int64_t* qp = out.data_ptr<int64_t>();
  for (int64_t b = 0; b < B; ++b)
    for (int64_t p = 0; p < N; ++p) ip[b * N + op[b * N + p]] = p;
  corrmamba::parallel_for(0, B * N, 512, [&](int64_t lo, int64_t hi) {
    for (int64_t r = lo; r < hi; ++r) {
      const int64_t b = r / N;
      const int64_t* src = np + (b * N + op[r]) * k;
      int64_t* dst = qp + r * k;
      for (int64_t j = 0; j < k; ++j) dst[j] = ip[b * N + src[j]];
    }
  });
  return {inv, out};
}

// Indices that sort each row of keys (B, N) fp32 in descending order, equal keys in index order: what
// torch.sort(descending=True, stable=True) returns (NaN first, -0 equal to 0), by an LSD radix sort of the
// keys' bits (three stable counting passes of 11 bits): O(N), where torch's comparison sort took ~150 µs
// for N = 2000.
at::Tensor sort_desc(const at::Tensor& keys) {
  TORCH_CHECK(keys.device().is_cpu() && keys.scalar_type() == at::kFloat && keys.dim() == 2 && keys.is_contiguous(),
              "keys must be a contiguous float32 CPU tensor (B, N)");
  const int64_t B = keys.size(0), N = keys.size(1);
  auto out = at::empty({B, N}, keys.options().dtype(at::kLong));
  const float* kp = keys.data_ptr<float>();
  int64_t* op = out.data_ptr<int64_t>();
  corrmamba::parallel_for(0, B, 1, [&](int64_t lo, int64_t hi) {
    std::vector<uint32_t> key(N), key2(N);
    std::vector<int64_t> idx(N), idx2(N);
    for (int64_t b = lo; b < hi; ++b) {
      for (int64_t i = 0; i < N; ++i) {
        key[i] = ~float_order_key(kp[b * N + i]);  // descending
        idx[i] = i;
      }
      radix_sort_stable(key, idx, key2, idx2, N);
      std::memcpy(op + b * N, idx.data(), N * sizeof(int64_t));
    }
  });
  return out;
}

// Eval-mode context norm + batch norm as one per-set affine of each unit (NormAct in model/network.py): for
// every (bn_scale, bn_shift) pair, a = rsqrt(var + eps) * bn_scale, s = bn_shift - mean * a, (B, C) each,
// from one pass of moments over x, which all the units normalize. Returns [a0, s0, a1, s1, ...].
// With ``moments`` [mean, var] (B, 1, C) given (an AMX GEMM's epilogue took them), x is not read.
std::vector<at::Tensor> norm_coeffs(const at::Tensor& x, const OptT& lengths, const std::vector<at::Tensor>& bn_scales,
                                    const std::vector<at::Tensor>& bn_shifts, double eps,
                                    const std::vector<at::Tensor>& moments) {
  check_bnc(x, "x");
  const int64_t B = x.size(0), C = x.size(2);
  TORCH_CHECK(bn_scales.size() == bn_shifts.size() && !bn_scales.empty(), "one bn_shift per bn_scale");
  TORCH_CHECK(moments.empty() || (moments.size() == 2 && moments[0].scalar_type() == at::kFloat &&
                                  moments[1].scalar_type() == at::kFloat && moments[0].numel() == B * C &&
                                  moments[1].numel() == B * C && moments[0].is_contiguous() &&
                                  moments[1].is_contiguous()),
              "moments must be [mean, var], contiguous float32 with B*C elements each");
  auto ms = moments.empty() ? masked_moments(x, lengths) : moments;
  const float* mean = ms[0].data_ptr<float>();
  const float* var = ms[1].data_ptr<float>();
  std::vector<at::Tensor> out;
  for (size_t u = 0; u < bn_scales.size(); ++u) {
    const at::Tensor &sc = bn_scales[u], &sh = bn_shifts[u];
    TORCH_CHECK(sc.scalar_type() == at::kFloat && sc.numel() == C && sc.is_contiguous() &&
                    sh.scalar_type() == at::kFloat && sh.numel() == C && sh.is_contiguous(),
                "bn_scale/bn_shift must be contiguous float32 of C elements");
    const float* g = sc.data_ptr<float>();
    const float* h = sh.data_ptr<float>();
    auto a = at::empty({B, C}, x.options().dtype(at::kFloat));
    auto s = at::empty({B, C}, x.options().dtype(at::kFloat));
    float* ap = a.data_ptr<float>();
    float* sp = s.data_ptr<float>();
    for (int64_t i = 0; i < B * C; ++i) {
      const float inv = 1.0f / std::sqrt(var[i] + static_cast<float>(eps));
      ap[i] = inv * g[i % C];
      sp[i] = h[i % C] - mean[i] * ap[i];
    }
    out.push_back(a);
    out.push_back(s);
  }
  return out;
}

// y = relu(a x + s) with norm_coeffs' affine: the whole unit, where no GEMM takes it as its prologue.
at::Tensor norm_act(const at::Tensor& x, const OptT& lengths, const at::Tensor& bn_scale,
                    const at::Tensor& bn_shift, double eps, bool out_bf16, const std::vector<at::Tensor>& moments) {
  const int64_t B = x.size(0), N = x.size(1), C = x.size(2);
  auto as = norm_coeffs(x, lengths, {bn_scale}, {bn_shift}, eps, moments);
  const float* a = as[0].data_ptr<float>();
  const float* s = as[1].data_ptr<float>();
  auto y = at::empty({B, N, C}, x.options().dtype(out_bf16 ? at::kBFloat16 : at::kFloat));
  if (is_bf16(x)) {
    if (out_bf16)
      SIMD(affine_relu_impl, cptr<uint16_t>(x), a, s, B, N, C, mptr<uint16_t>(y));
    else
      SIMD(affine_relu_impl, cptr<uint16_t>(x), a, s, B, N, C, mptr<float>(y));
  } else {
    if (out_bf16)
      SIMD(affine_relu_impl, cptr<float>(x), a, s, B, N, C, mptr<uint16_t>(y));
    else
      SIMD(affine_relu_impl, cptr<float>(x), a, s, B, N, C, mptr<float>(y));
  }
  return y;
}

// x (B, N, C) and a per-set affine a, s beside it: contiguous fp32 with B*C elements each.
void check_affine(const at::Tensor& x, const at::Tensor& a, const at::Tensor& s) {
  check_bnc(x, "x");
  for (const at::Tensor* t : {&a, &s})
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->is_contiguous() && t->numel() == x.size(0) * x.size(2),
                "a and s must be contiguous float32 with B*C elements");
}

// relu(x a[b] + s[b]) transposed, (B, C, np) fp32 with np >= N a multiple of 16 and zeros past N (x fp32
// (B, N, C)): the fp32 DiffPool GEMM's per-set operand hᵀ, the values norm_act stores.
at::Tensor affine_relu_t(const at::Tensor& x, const at::Tensor& a, const at::Tensor& s, int64_t np) {
  check_affine(x, a, s);
  const int64_t B = x.size(0), N = x.size(1), C = x.size(2);
  TORCH_CHECK(x.scalar_type() == at::kFloat, "x must be float32");
  TORCH_CHECK(np >= N && np % 16 == 0, "np must be a multiple of 16 and at least N");
  auto y = at::empty({B, C, np}, x.options());
  SIMD(affine_relu_t_impl, cptr<float>(x), a.data_ptr<float>(), s.data_ptr<float>(), B, N, C, np, mptr<float>(y));
  return y;
}

// y = relu(x a[b] + s[b]) with per-set, per-channel a and s (B, C) fp32: the training forward of NormAct,
// whose statistics (batch norm from the context-norm moments) are computed by the caller.
at::Tensor affine_relu(const at::Tensor& x, const at::Tensor& a, const at::Tensor& s) {
  check_affine(x, a, s);
  const int64_t B = x.size(0), N = x.size(1), C = x.size(2);
  auto y = at::empty({B, N, C}, x.options().dtype(at::kFloat));
  if (is_bf16(x))
    SIMD(affine_relu_impl, cptr<uint16_t>(x), a.data_ptr<float>(), s.data_ptr<float>(), B, N, C, mptr<float>(y));
  else
    SIMD(affine_relu_impl, cptr<float>(x), a.data_ptr<float>(), s.data_ptr<float>(), B, N, C, mptr<float>(y));
  return y;
}

// y = relu(x * scale[r] + shift[r]) with one (scale, shift) per row r of each set, x (B, R, C): the
// order-aware filter's BatchNorm over its clusters (eval mode) and ReLU, emitting the next GEMM's dtype.
at::Tensor row_affine_relu(const at::Tensor& x, const at::Tensor& scale, const at::Tensor& shift, bool out_bf16) {
  check_bnc(x, "x");
  const int64_t B = x.size(0), R = x.size(1), C = x.size(2);
  TORCH_CHECK(scale.scalar_type() == at::kFloat && shift.scalar_type() == at::kFloat && scale.is_contiguous() &&
                  shift.is_contiguous() && scale.numel() == R && shift.numel() == R,
              "scale and shift must be contiguous float32 with R elements");
  auto y = at::empty({B, R, C}, x.options().dtype(out_bf16 ? at::kBFloat16 : at::kFloat));
  const float* sc = scale.data_ptr<float>();
  const float* sh = shift.data_ptr<float>();
  if (is_bf16(x)) {
    if (out_bf16) SIMD(row_affine_relu_impl, cptr<uint16_t>(x), sc, sh, B, R, C, mptr<uint16_t>(y));
    else SIMD(row_affine_relu_impl, cptr<uint16_t>(x), sc, sh, B, R, C, mptr<float>(y));
  } else {
    if (out_bf16) SIMD(row_affine_relu_impl, cptr<float>(x), sc, sh, B, R, C, mptr<uint16_t>(y));
    else SIMD(row_affine_relu_impl, cptr<float>(x), sc, sh, B, R, C, mptr<float>(y));
  }
  return y;
}

// gy (B, N, C) fp32 and the forward's per-set affine a, s (B*C fp32 each) beside x.
void check_grad_args(const at::Tensor& gy, const at::Tensor& x, const at::Tensor& a, const at::Tensor& s) {
  check_affine(x, a, s);
  TORCH_CHECK(gy.scalar_type() == at::kFloat && gy.is_contiguous() && gy.sizes() == x.sizes(),
              "gy must be contiguous float32 of x's shape");
}

// Backward of affine_relu, first pass: per-set sums G1 = sum g and G2 = sum g x over all rows (B, C).
std::vector<at::Tensor> affine_relu_grad_sums(const at::Tensor& gy, const at::Tensor& x, const at::Tensor& a,
                                              const at::Tensor& s) {
  check_grad_args(gy, x, a, s);
  const int64_t B = x.size(0), N = x.size(1), C = x.size(2);
  auto G1 = at::empty({B, C}, x.options().dtype(at::kFloat));
  auto G2 = at::empty({B, C}, x.options().dtype(at::kFloat));
  std::vector<double> part(static_cast<size_t>(B * ((N + kChunk - 1) / kChunk) * 2 * C + 2 * B * C + 1), 0.0);
  if (is_bf16(x))
    SIMD(grad_sums_impl, gy.data_ptr<float>(), cptr<uint16_t>(x), a.data_ptr<float>(), s.data_ptr<float>(), B, N, C,
                   part.data(), mptr<float>(G1), mptr<float>(G2));
  else
    SIMD(grad_sums_impl, gy.data_ptr<float>(), cptr<float>(x), a.data_ptr<float>(), s.data_ptr<float>(), B, N, C,
                   part.data(), mptr<float>(G1), mptr<float>(G2));
  return {G1, G2};
}

// Backward of affine_relu, second pass: dx = g a[b] + [valid] (alpha[b] + beta[b] x), fp32.
at::Tensor affine_relu_grad_x(const at::Tensor& gy, const at::Tensor& x, const at::Tensor& a, const at::Tensor& s,
                              const at::Tensor& alpha, const at::Tensor& beta, const OptT& lengths) {
  check_grad_args(gy, x, a, s);
  const int64_t B = x.size(0), N = x.size(1), C = x.size(2);
  for (const at::Tensor* t : {&alpha, &beta})
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->is_contiguous() && t->numel() == B * C,
                "alpha and beta must be contiguous float32 with B*C elements");
  auto len = valid_lengths(lengths, B, N);
  auto dx = at::empty({B, N, C}, x.options().dtype(at::kFloat));
  if (is_bf16(x))
    SIMD(grad_x_impl, gy.data_ptr<float>(), cptr<uint16_t>(x), a.data_ptr<float>(), s.data_ptr<float>(),
                alpha.data_ptr<float>(), beta.data_ptr<float>(), len.data(), B, N, C, mptr<float>(dx));
  else
    SIMD(grad_x_impl, gy.data_ptr<float>(), cptr<float>(x), a.data_ptr<float>(), s.data_ptr<float>(),
                alpha.data_ptr<float>(), beta.data_ptr<float>(), len.data(), B, N, C, mptr<float>(dx));
  return dx;
}

// LGPL grouping: the k neighbours of each anchor sorted by squared feature distance (stable: ties keep
// the kNN order), returned as (B, N, groups, k / groups).
at::Tensor lgpl_group(const at::Tensor& f, const at::Tensor& nbr, int64_t groups) {
  check_bnc(f, "f");
  TORCH_CHECK(nbr.scalar_type() == at::kLong && nbr.dim() == 3 && nbr.is_contiguous() &&
                  nbr.size(0) == f.size(0) && nbr.size(1) == f.size(1),
              "nbr must be contiguous int64 (B, N, k)");
  const int64_t B = f.size(0), N = f.size(1), C = f.size(2), k = nbr.size(2);
  TORCH_CHECK(groups >= 1 && k % groups == 0 && k <= kMaxK, "k must be a multiple of groups and <= ", kMaxK);
  check_row_indices(nbr.data_ptr<int64_t>(), nbr.numel(), N, "lgpl_group: neighbour");
  auto out = at::empty({B, N, groups, k / groups}, nbr.options());
  if (is_bf16(f))
    SIMD(group_impl, cptr<uint16_t>(f), nbr.data_ptr<int64_t>(), B, N, C, k, out.data_ptr<int64_t>());
  else
    SIMD(group_impl, cptr<float>(f), nbr.data_ptr<int64_t>(), B, N, C, k, out.data_ptr<int64_t>());
  return out;
}

// LGPL group-wise edge convolution in factored form: h[i, g] = relu(A[i] - sum_p Q[grouped[i, g, p], p]),
// A (B, N, C), Q (B, N, P * C) (the P position weights applied to every point), grouped (B, N, G, P).
at::Tensor lgpl_edges(const at::Tensor& A, const at::Tensor& Q, const at::Tensor& grouped) {
  check_bnc(A, "A");
  TORCH_CHECK(Q.device().is_cpu() && Q.dim() == 3 && Q.is_contiguous() && Q.scalar_type() == A.scalar_type(),
              "Q must be contiguous (B, N, P*C) of A's dtype");
  TORCH_CHECK(grouped.scalar_type() == at::kLong && grouped.dim() == 4 && grouped.is_contiguous(),
              "grouped must be contiguous int64 (B, N, G, P)");
  const int64_t B = A.size(0), N = A.size(1), C = A.size(2);
  const int64_t G = grouped.size(2), P = grouped.size(3);
  TORCH_CHECK(Q.size(0) == B && Q.size(1) == N && Q.size(2) == P * C && grouped.size(0) == B &&
                  grouped.size(1) == N,
              "Q must be (B, N, P*C) and grouped (B, N, G, P)");
  check_row_indices(grouped.data_ptr<int64_t>(), grouped.numel(), N, "lgpl_edges: group");
  auto out = at::empty({B, N, G * C}, A.options());
  if (is_bf16(A))
    SIMD(edges_impl, cptr<uint16_t>(A), cptr<uint16_t>(Q), grouped.data_ptr<int64_t>(), B, N, C, G, P,
               mptr<uint16_t>(out));
  else
    SIMD(edges_impl, cptr<float>(A), cptr<float>(Q), grouped.data_ptr<int64_t>(), B, N, C, G, P, mptr<float>(out));
  return out;
}

// Backward of lgpl_edges with respect to Q: dq[b, j, p] = -sum of gm[b, i, g] over the (i, g) whose position p
// holds j (grouped[b, i, g, p] = j); gm is dh masked by h > 0, fp32 (B, N, G, C). Returns fp32 (B, N, P*C).
// One task per (set, position) writes rows no other task writes, and adds its rows in order: the sums are those
// of a sequential index_add_ per position, whatever the thread count.
at::Tensor lgpl_edges_grad_q(const at::Tensor& gm, const at::Tensor& grouped) {
  TORCH_CHECK(gm.device().is_cpu() && gm.scalar_type() == at::kFloat && gm.dim() == 4 && gm.is_contiguous(),
              "gm must be contiguous float32 (B, N, G, C)");
  TORCH_CHECK(grouped.scalar_type() == at::kLong && grouped.dim() == 4 && grouped.is_contiguous(),
              "grouped must be contiguous int64 (B, N, G, P)");
  const int64_t B = gm.size(0), N = gm.size(1), G = gm.size(2), C = gm.size(3), P = grouped.size(3);
  TORCH_CHECK(grouped.size(0) == B && grouped.size(1) == N && grouped.size(2) == G, "grouped must be (B, N, G, P)");
  check_row_indices(grouped.data_ptr<int64_t>(), grouped.numel(), N, "lgpl_edges_grad_q: group");
  auto dq = at::zeros({B, N, P * C}, gm.options());
  const float* g = gm.data_ptr<float>();
  const int64_t* idx = grouped.data_ptr<int64_t>();
  float* out = dq.data_ptr<float>();
  corrmamba::parallel_for(0, B * P, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t t = lo; t < hi; ++t) {
      const int64_t b = t / P, p = t % P;
      for (int64_t r = b * N * G; r < (b + 1) * N * G; ++r) {
        float* d = out + ((b * N + idx[r * P + p]) * P + p) * C;
        const float* src = g + r * C;
        for (int64_t c = 0; c < C; ++c) d[c] -= src[c];
      }
    }
  });
  return dq;
}

void check_conv_args(const at::Tensor& x, const at::Tensor& w, const at::Tensor& bias) {
  TORCH_CHECK(x.device().is_cpu() && x.dim() == 3 && x.stride(2) == 1, "x must be (B, L, D) with unit stride");
  TORCH_CHECK(x.scalar_type() == at::kFloat || is_bf16(x), "x must be float32 or bfloat16");
  TORCH_CHECK(w.scalar_type() == at::kFloat && w.dim() == 2 && w.is_contiguous(), "w must be float32 (K, D)");
  TORCH_CHECK(bias.scalar_type() == at::kFloat && bias.is_contiguous(), "bias must be float32 (D,)");
  TORCH_CHECK(w.size(1) == x.size(2) && bias.numel() == x.size(2), "conv weight/bias shapes must match D");
}

// Depthwise causal conv along the sequence + SiLU, channel-last; x may be a column slice of a wider
// row (stride(1) >= D), as the Mamba block's in_proj output is. Returns a contiguous float32 (B, L, D).
at::Tensor conv_silu(const at::Tensor& x, const at::Tensor& w, const at::Tensor& bias) {
  check_conv_args(x, w, bias);
  const int64_t B = x.size(0), L = x.size(1), D = x.size(2), K = w.size(0);
  auto y = at::empty({B, L, D}, x.options().dtype(at::kFloat));
  if (is_bf16(x))
    SIMD(conv_silu_impl, cptr<uint16_t>(x), x.stride(0), x.stride(1), w.data_ptr<float>(), bias.data_ptr<float>(), B, L,
                   D, K, y.data_ptr<float>());
  else
    SIMD(conv_silu_impl, cptr<float>(x), x.stride(0), x.stride(1), w.data_ptr<float>(), bias.data_ptr<float>(), B, L, D,
                   K, y.data_ptr<float>());
  return y;
}

// Backward of conv_silu: (dx (B, L, D) fp32, dw (K, D), dbias (D,)).
std::vector<at::Tensor> conv_silu_grad(const at::Tensor& gy, const at::Tensor& x, const at::Tensor& w,
                                       const at::Tensor& bias) {
  check_conv_args(x, w, bias);
  const int64_t B = x.size(0), L = x.size(1), D = x.size(2), K = w.size(0);
  TORCH_CHECK(gy.scalar_type() == at::kFloat && gy.is_contiguous() && gy.sizes() == x.sizes(),
              "gy must be contiguous float32 of x's shape");
  auto dpre = at::empty({B, L, D}, x.options().dtype(at::kFloat));
  auto dx = at::empty({B, L, D}, x.options().dtype(at::kFloat));
  const int64_t nchunk = (B * L + kChunk - 1) / kChunk;
  auto part = at::empty({std::max<int64_t>(nchunk, 1), K + 1, D}, x.options().dtype(at::kFloat));
  if (is_bf16(x))
    SIMD(conv_silu_grad_impl, gy.data_ptr<float>(), cptr<uint16_t>(x), x.stride(0), x.stride(1), w.data_ptr<float>(),
                        bias.data_ptr<float>(), B, L, D, K, dpre.data_ptr<float>(), dx.data_ptr<float>(),
                        part.data_ptr<float>());
  else
    SIMD(conv_silu_grad_impl, gy.data_ptr<float>(), cptr<float>(x), x.stride(0), x.stride(1), w.data_ptr<float>(),
                        bias.data_ptr<float>(), B, L, D, K, dpre.data_ptr<float>(), dx.data_ptr<float>(),
                        part.data_ptr<float>());
  auto sums = nchunk > 0 ? part.narrow(0, 0, nchunk).to(at::kDouble).sum(0).to(at::kFloat) : part[0].zero_();
  return {dx, sums.narrow(0, 0, K).contiguous(), sums[K].contiguous()};
}

// a (fp32) + b (fp32 or bf16, same shape) [* scale (B, 1, C) per set] [+ bias (C,)], as a new fp32 tensor.
// y = a + b·scale (+ bias); with b_rows (B, N) int64, row r of set s takes b's row b_rows[s, r] of that set
// (a permutation taken back while adding: no gathered copy of b).
at::Tensor add_residual(const at::Tensor& a, const at::Tensor& b, const OptT& bias, const OptT& scale,
                        const OptT& b_rows) {
  check_bnc(a, "a");
  check_bnc(b, "b");
  TORCH_CHECK(a.scalar_type() == at::kFloat && a.sizes() == b.sizes(), "a must be fp32 and b of a's shape");
  const int64_t C = a.size(2), N = a.size(1), rows = a.size(0) * N;
  const float* bp = opt_f32(bias, C, "bias must be contiguous fp32 (C,)");
  const float* sp = opt_f32(scale, a.size(0) * C, "scale must be contiguous fp32 (B, 1, C)");
  const int64_t* rp = nullptr;
  if (b_rows.has_value() && b_rows->defined()) {
    TORCH_CHECK(b_rows->scalar_type() == at::kLong && b_rows->is_contiguous() && b_rows->numel() == rows,
                "b_rows must be contiguous int64 (B, N)");
    rp = b_rows->data_ptr<int64_t>();
    check_row_indices(rp, rows, N, "b_rows");
  }
  auto y = at::empty_like(a);
  if (is_bf16(b)) SIMD(add_impl, a.data_ptr<float>(), cptr<uint16_t>(b), bp, sp, N, rows, C, y.data_ptr<float>(), rp);
  else SIMD(add_impl, a.data_ptr<float>(), cptr<float>(b), bp, sp, N, rows, C, y.data_ptr<float>(), rp);
  return y;
}

// y = pre(x) Wᵀ (+ bias) (+ add) in fp32, with wt = Wᵀ (K, np), np a multiple of 16 and zero columns past n.
// x is (R, K) with unit column stride (rows may be strided: a column slice) or a contiguous (B, M, K); y has
// x's leading shape and n columns. A 3-d wt (B, K, np) is one W per set: x (B, M, K), or one (M, K) for all
// sets, y (B, M, n) (the order-aware block's products with per-set operands). pre_a, pre_s (B, K): a norm
// unit's per-set affine, relu(x a + s) read in place of x (norm_coeffs). add: y's shape, contiguous fp32.
// moments: also [mean, var] (B, 1, n) of y over each set's first lengths[b] rows (all when absent), in
// masked_moments' layout: [y, mean, var]. row_bias (M,): a value added to each output row, the same in every
// set (the order-aware filter's cluster mix: W₂ shared, per-set operands). softmax (not with moments): each
// output row becomes its softmax over the set's first softmax_lengths[b] columns (all n when absent), the
// others 0 (softmax_row, ops_kernels.h: the order-aware block's maps). BLAS would take a pass for each of the
// bias, the add, the affine, the moments and the softmax, and an OpenMP wake-up for each.
std::vector<at::Tensor> linear_f32_fused(const at::Tensor& x, const at::Tensor& wt, int64_t n, const OptT& bias,
                                         const OptT& add, const OptT& pre_a, const OptT& pre_s, bool moments,
                                         const OptT& lengths, const OptT& row_bias, bool softmax,
                                         const OptT& softmax_lengths) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == at::kFloat && (x.dim() == 2 || x.dim() == 3) &&
                  x.stride(-1) == 1 && (x.dim() == 2 ? x.stride(0) >= x.size(1) : x.is_contiguous()),
              "x must be float32 (R, K) with unit column stride or contiguous (B, M, K)");
  const bool per_set_w = wt.dim() == 3;
  const int64_t K = x.size(-1);
  const int64_t sets = per_set_w ? wt.size(0) : x.dim() == 3 ? x.size(0) : 1;
  const int64_t per = x.dim() == 3 ? x.size(1) : x.size(0);
  TORCH_CHECK(wt.scalar_type() == at::kFloat && (wt.dim() == 2 || per_set_w) && wt.is_contiguous() &&
                  wt.size(-2) == K && wt.size(-1) % 16 == 0 && n >= 1 && n <= wt.size(-1),
              "wt must be contiguous float32 (K, np) or (B, K, np) with np a multiple of 16 and n <= np");
  TORCH_CHECK(!per_set_w || x.dim() == 2 || x.size(0) == sets, "x must be (B, M, K) or (M, K) for wt (B, K, np)");
  std::vector<int64_t> shape(x.sizes().begin(), x.sizes().end());
  if (per_set_w && x.dim() == 2) shape.insert(shape.begin(), sets);
  shape.back() = n;
  auto y = at::empty(shape, x.options().memory_format(at::MemoryFormat::Contiguous));
  GemmF32Args g{x.data_ptr<float>(), x.stride(-2), x.dim() == 3 ? per * K : 0, wt.data_ptr<float>(),
                per_set_w ? K * wt.size(-1) : 0, K, n, wt.size(-1),
                opt_f32(bias, n, "bias must be contiguous float32 (n,)"),
                opt_f32(row_bias, per, "row_bias must be contiguous float32 with one value per output row"), nullptr,
                nullptr, nullptr, std::max<int64_t>(per, 1), y.data_ptr<float>()};
  if (add.has_value() && add->defined()) {
    TORCH_CHECK(add->scalar_type() == at::kFloat && add->is_contiguous() && add->sizes() == y.sizes(),
                "add must be contiguous float32 of the output's shape");
    g.add = add->data_ptr<float>();
  }
  const bool pre = pre_a.has_value() && pre_a->defined();
  TORCH_CHECK(pre == (pre_s.has_value() && pre_s->defined()), "linear_f32: pre_a and pre_s go together");
  if (pre) {
    TORCH_CHECK(x.dim() == 3, "linear_f32: pre_a, pre_s need x (B, M, K)");
    g.pre_a = opt_f32(pre_a, sets * K, "pre_a must be contiguous float32 (B, K)");
    g.pre_s = opt_f32(pre_s, sets * K, "pre_s must be contiguous float32 (B, K)");
  }
  // Every argument is checked before the empty case returns, so a bad call fails however many rows it has.
  TORCH_CHECK(!(softmax && moments), "linear_f32: softmax and moments do not go together");
  TORCH_CHECK(softmax || !(softmax_lengths.has_value() && softmax_lengths->defined()),
              "linear_f32: softmax_lengths needs softmax");
  const auto cols = softmax ? valid_lengths(softmax_lengths, sets, n) : std::vector<int64_t>{};
  const auto len = moments ? valid_lengths(lengths, sets, per) : std::vector<int64_t>{};
  if (per == 0 || sets == 0) {
    auto none = at::zeros({sets, 1, n}, y.options());
    return moments ? std::vector<at::Tensor>{y, none, none.clone()} : std::vector<at::Tensor>{y};
  }
  if (!moments) {
    SIMD(linear_f32_impl, g, sets, nullptr, nullptr, nullptr, nullptr, softmax ? cols.data() : nullptr);
    return {y};
  }
  auto mean = at::empty({sets, 1, n}, y.options());
  auto var = at::empty({sets, 1, n}, y.options());
  const int64_t tiles = (per + kGemmTile - 1) / kGemmTile;
  std::vector<double> part(static_cast<size_t>(sets * tiles * 2 * n + 2 * sets * n), 0.0);
  SIMD(linear_f32_impl, g, sets, len.data(), part.data(), mptr<float>(mean), mptr<float>(var), nullptr);
  return {y, mean, var};
}


// x (B, L, D), unit stride along D, as a contiguous tensor in bf16 (to_bf16) or fp32.
at::Tensor cast(const at::Tensor& x, bool to_bf16) {
  TORCH_CHECK(x.device().is_cpu() && x.dim() == 3 && x.stride(2) == 1, "x must be (B, L, D) with unit stride");
  TORCH_CHECK(x.scalar_type() == at::kFloat || is_bf16(x), "x must be float32 or bfloat16");
  const int64_t B = x.size(0), L = x.size(1), D = x.size(2);
  auto y = at::empty({B, L, D}, x.options().dtype(to_bf16 ? at::kBFloat16 : at::kFloat));
  if (is_bf16(x)) {
    if (to_bf16) SIMD(cast_impl, cptr<uint16_t>(x), x.stride(0), x.stride(1), B, L, D, mptr<uint16_t>(y));
    else SIMD(cast_impl, cptr<uint16_t>(x), x.stride(0), x.stride(1), B, L, D, mptr<float>(y));
  } else {
    if (to_bf16) SIMD(cast_impl, cptr<float>(x), x.stride(0), x.stride(1), B, L, D, mptr<uint16_t>(y));
    else SIMD(cast_impl, cptr<float>(x), x.stride(0), x.stride(1), B, L, D, mptr<float>(y));
  }
  return y;
}

// The layer geometry's inputs: correspondences x (B, N, 4) and their weights w (B, N), contiguous fp32.
void check_points_and_weights(const at::Tensor& x, const at::Tensor& w) {
  TORCH_CHECK(x.device().is_cpu() && x.dim() == 3 && x.size(2) == 4 && x.is_contiguous() &&
                  x.scalar_type() == at::kFloat, "x must be contiguous float32 (B, N, 4)");
  TORCH_CHECK(w.scalar_type() == at::kFloat && w.is_contiguous() && w.dim() == 2 && w.size(0) == x.size(0) &&
                  w.size(1) == x.size(1), "w must be contiguous float32 (B, N)");
}

// The weighted eight-point normal matrix (model/geometry.py, eight_point_normal_matrix): per set,
// M = sum_i w_i r_i r_i^T / max(sum_i w_i, 1e-12) over its first lengths[b] points, with r_i the rows
// [x2x1, x2y1, x2, y2x1, y2y1, y2, x1, y1, 1], in double. One pass where the twin builds the (N, 9) float64
// rows and their weighted copy. Each set's points are summed in blocks of kNormalBlock on the team, the
// blocks' partials then in block order: the same sums whatever the thread count and alone or padded
// (batch-invariant); one set of 2000 points took ~30 µs a layer on one thread.
constexpr int64_t kNormalBlock = 512;

at::Tensor eight_point_normal(const at::Tensor& x, const at::Tensor& w, const OptT& lengths) {
  check_points_and_weights(x, w);
  const int64_t B = x.size(0), N = x.size(1);
  auto len = valid_lengths(lengths, B, N);
  auto out = at::empty({B, 9, 9}, x.options().dtype(at::kDouble));
  const float* xp = x.data_ptr<float>();
  const float* wp = w.data_ptr<float>();
  double* op = out.data_ptr<double>();
  const int64_t per_set = std::max<int64_t>(1, (N + kNormalBlock - 1) / kNormalBlock);
  std::vector<double> part(static_cast<size_t>(B * per_set * 46), 0.0);  // 45 sums and sum w per block
  corrmamba::parallel_for(0, B * per_set, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t t = lo; t < hi; ++t) {
      const int64_t b = t / per_set, i0 = (t % per_set) * kNormalBlock;
      const int64_t i1 = std::min(len[b], i0 + kNormalBlock);
      double* acc = part.data() + t * 46;
      for (int64_t i = i0; i < i1; ++i) {
        const double wi = wp[b * N + i];
        if (wi == 0.0) continue;  // the twin's term is 0 too (finite rows)
        const float* q = xp + (b * N + i) * 4;
        const double x1 = q[0], y1 = q[1], x2 = q[2], y2 = q[3];
        const double r[9] = {x2 * x1, x2 * y1, x2, y2 * x1, y2 * y1, y2, x1, y1, 1.0};
        acc[45] += wi;
        for (int a = 0, k = 0; a < 9; ++a) {
          const double wa = wi * r[a];
          for (int c = 0; c <= a; ++c, ++k) acc[k] += wa * r[c];
        }
      }
    }
  });
  for (int64_t b = 0; b < B; ++b) {
    double acc[46] = {0.0};
    for (int64_t blk = 0; blk < per_set; ++blk)
      for (int k = 0; k < 46; ++k) acc[k] += part[(b * per_set + blk) * 46 + k];
    const double inv = 1.0 / std::max(acc[45], 1e-12);
    double* M = op + b * 81;
    for (int a = 0, k = 0; a < 9; ++a)
      for (int c = 0; c <= a; ++c, ++k) M[a * 9 + c] = M[c * 9 + a] = acc[k] * inv;
  }
  return out;
}

// What each layer feeds the next (CorrMamba in model/network.py): per point [log1p(1e4 d) clamped at 20, / 5,
// w], d the squared symmetric epipolar distance under E (geometry.symmetric_epipolar_distance); zeros past
// lengths[b]. One pass where the twin makes about fifteen. In double: at an inlier x2^T E x1 is a difference
// of nearly equal terms: on the reference fixture, the largest bf16 probability change was 0.096 with fp32
// here and 0.039 with double (fp32 mode: 8.7e-5 and 5.8e-5).
at::Tensor epipolar_features(const at::Tensor& x, const at::Tensor& E, const at::Tensor& w, const OptT& lengths) {
  check_points_and_weights(x, w);
  const int64_t B = x.size(0), N = x.size(1);
  TORCH_CHECK(E.scalar_type() == at::kFloat && E.is_contiguous() && E.dim() == 3 && E.size(0) == B &&
                  E.size(1) == 3 && E.size(2) == 3, "E must be contiguous float32 (B, 3, 3)");
  auto len = valid_lengths(lengths, B, N);
  auto out = at::zeros({B, N, 2}, x.options());
  const float* xp = x.data_ptr<float>();
  const float* wp = w.data_ptr<float>();
  const float* ep = E.data_ptr<float>();
  float* op = out.data_ptr<float>();
  corrmamba::parallel_for(0, B * N, 1024, [&](int64_t lo, int64_t hi) {
    for (int64_t r = lo; r < hi; ++r) {
      const int64_t b = r / N;
      if (r % N >= len[b]) continue;
      const float* e = ep + b * 9;
      const float* q = xp + r * 4;
      const double x1 = q[0], y1 = q[1], x2 = q[2], y2 = q[3];
      double ex[3], etx[3];
      for (int k = 0; k < 3; ++k) {
        ex[k] = e[k * 3] * x1 + e[k * 3 + 1] * y1 + e[k * 3 + 2];
        etx[k] = e[k] * x2 + e[3 + k] * y2 + e[6 + k];
      }
      const double x2ex1 = x2 * ex[0] + y2 * ex[1] + ex[2];
      const double d1 = ex[0] * ex[0] + ex[1] * ex[1], d2 = etx[0] * etx[0] + etx[1] * etx[1];
      const double d = x2ex1 * x2ex1 * (1.0 / (d1 + 1e-15) + 1.0 / (d2 + 1e-15));
      const float lg = static_cast<float>(std::log1p(d * 1e4));
      op[r * 2] = (lg > 20.f ? 20.f : lg) / 5.f;  // NaN stays NaN, as the twin's clamp
      op[r * 2 + 1] = wp[r];
    }
  });
  return out;
}

// CSLB's inference step (model/network.py, CSLB.forward) in one call: the scores sigmoid(s) of the score head's
// output s (B, N, 1) bf16 or fp32 (~2e-7 from torch.sigmoid, the same order of magnitude as its fp32 rounding),
// and the sequence order: the valid points by descending score (ties in index order), then the padded ones
// (key -1): [order (B, N) int64, scores (B, N) fp32]. As torch ops (a cast, the sigmoid, the key) ~28 µs a layer.
std::vector<at::Tensor> cslb_order(const at::Tensor& s, const OptT& lengths) {
  check_bnc(s, "s");
  TORCH_CHECK(s.size(2) == 1, "s must be (B, N, 1)");
  const int64_t B = s.size(0), N = s.size(1);
  auto len = valid_lengths(lengths, B, N);
  auto scores = at::empty({B, N}, s.options().dtype(at::kFloat));
  float* sp = scores.data_ptr<float>();
  if (is_bf16(s))
    SIMD(sigmoid_impl, cptr<uint16_t>(s), sp, B * N);
  else
    SIMD(sigmoid_impl, cptr<float>(s), sp, B * N);
  if (!lengths.has_value() || !lengths->defined()) return {sort_desc(scores), scores};
  auto key = scores.clone();
  float* kp = key.data_ptr<float>();
  for (int64_t b = 0; b < B; ++b)
    for (int64_t i = len[b]; i < N; ++i) kp[b * N + i] = -1.f;
  return {sort_desc(key), scores};
}

// layer_geometry (model/network.py), the fast forward's: the inlier weights w = relu(tanh(logits)), the weighted
// eight-point E from them and, with ``features``, what the next layer reads (epipolar_features):
// [E (B, 3, 3), w (B, N)] or [E, w, extra (B, N, 2)]. w in one vector pass, tanh x = (1 - e^-2x) / (1 + e^-2x)
// for x > 0 (~1e-7 from torch.tanh; NaN stays NaN): as torch ops (tanh, relu, a copy) they cost ~30 µs a layer,
// nearly all of it dispatch on the caller while the team waits.
std::vector<at::Tensor> layer_geometry(const at::Tensor& x, const at::Tensor& logits, const OptT& lengths,
                                       bool features) {
  TORCH_CHECK(logits.scalar_type() == at::kFloat && logits.is_contiguous() && logits.dim() == 2 &&
                  x.dim() == 3 && logits.size(0) == x.size(0) && logits.size(1) == x.size(1),
              "logits must be contiguous float32 (B, N) with x's B and N");
  auto w = at::empty_like(logits);
  SIMD(inlier_weights_impl, logits.data_ptr<float>(), w.data_ptr<float>(), logits.numel());
  const at::Tensor E = eight_point_solve(eight_point_normal(x, w, lengths));
  if (!features) return {E, w};
  return {E, w, epipolar_features(x, E, w, lengths)};
}

void register_ops(pybind11::module& m) {
  m.def("linear_f32", simd_only<&linear_f32_fused>, "pre(x) Wt (+ bias) (+ add) in fp32, Wt (K, np) zero-padded; "
        "pre: a norm unit's per-set affine + ReLU; moments: also [mean, var] of the output: [y(, mean, var)]; "
        "softmax: each output row's softmax over its set's first softmax_lengths[b] columns (all when absent)",
        pybind11::arg("x"), pybind11::arg("wt"), pybind11::arg("n"), pybind11::arg("bias") = pybind11::none(),
        pybind11::arg("add") = pybind11::none(), pybind11::arg("pre_a") = pybind11::none(),
        pybind11::arg("pre_s") = pybind11::none(), pybind11::arg("moments") = false,
        pybind11::arg("lengths") = pybind11::none(), pybind11::arg("row_bias") = pybind11::none(),
        pybind11::arg("softmax") = false, pybind11::arg("softmax_lengths") = pybind11::none());
  m.def("cast", simd_only<&cast>, "fp32 <-> bf16 of (B, L, D) with strided rows, contiguous out");
  m.def("add_residual", simd_only<&add_residual>, "fp32 residual + (fp32|bf16) branch (+ bias), branch rows optionally permuted",
        pybind11::arg("a"), pybind11::arg("b"), pybind11::arg("bias") = pybind11::none(),
        pybind11::arg("scale") = pybind11::none(), pybind11::arg("b_rows") = pybind11::none());
  m.def("masked_moments", simd_only<&masked_moments>, "per-set mean/var over the first lengths[b] rows");
  m.def("eight_point_solve", &eight_point_solve, "unit E from the smallest eigenvector of each 9x9 normal matrix");
  m.def("sequence_graph", &sequence_graph, "[inv, nbr in sequence positions] for CSLB's order and the kNN graph");
  m.def("sort_desc", &sort_desc, "indices of each row's descending stable sort (torch.sort's), by radix");
  m.def("take_rows", &take_rows, "y[b, i] = x[b, idx[b, i]], rows of any dtype");
  m.def("norm_coeffs", simd_only<&norm_coeffs>, "eval-mode context norm + batch norm as per-set affines [a, s] of each unit "
        "(from moments [mean, var] when given)", pybind11::arg("x"), pybind11::arg("lengths"),
        pybind11::arg("bn_scales"), pybind11::arg("bn_shifts"), pybind11::arg("eps"),
        pybind11::arg("moments") = std::vector<at::Tensor>{});
  m.def("norm_act", simd_only<&norm_act>, "eval-mode context norm + batch norm + ReLU, one pass after the moments (given, "
        "or read from x)", pybind11::arg("x"), pybind11::arg("lengths"), pybind11::arg("bn_scale"),
        pybind11::arg("bn_shift"), pybind11::arg("eps"), pybind11::arg("out_bf16"),
        pybind11::arg("moments") = std::vector<at::Tensor>{});
  m.def("row_affine_relu", simd_only<&row_affine_relu>, "relu(x scale[r] + shift[r]) per row r, fp32|bf16 out");
  m.def("affine_relu", simd_only<&affine_relu>, "relu(x a[b] + s[b]), per-set affine (NormAct training forward)");
  m.def("affine_relu_grad_sums", simd_only<&affine_relu_grad_sums>,
        "backward of affine_relu(x, a, s): per-set sum g, sum g x (the ReLU's mask recomputed from x, a, s)");
  m.def("affine_relu_t", simd_only<&affine_relu_t>,
        "relu(x a + s) transposed to (B, C, np), zeros past N: the fp32 DiffPool GEMM's operand");
  m.def("affine_relu_grad_x", simd_only<&affine_relu_grad_x>,
        "backward of affine_relu(x, a, s): dx with the moment paths (the ReLU's mask recomputed from x, a, s)");
  m.def("lgpl_group", simd_only<&lgpl_group>, "LGPL: neighbours sorted by feature distance, grouped");
  m.def("lgpl_edges", simd_only<&lgpl_edges>, "LGPL: relu(A_i - sum_p Q_p[j]) over grouped neighbours");
  m.def("lgpl_edges_grad_q", &lgpl_edges_grad_q, "backward of lgpl_edges for Q from the masked output gradient");
  m.def("conv_silu", simd_only<&conv_silu>, "depthwise causal conv + SiLU, channel-last");
  m.def("conv_silu_grad", simd_only<&conv_silu_grad>, "backward of conv_silu: dx, dw, dbias");
  m.def("eight_point_normal", &eight_point_normal, "weighted eight-point normal matrix per set, float64");
  m.def("cslb_order", simd_only<&cslb_order>, "CSLB's scores sigmoid(s) (B, N) and the sequence order by them (padded "
        "points last): [order, scores]", pybind11::arg("s"), pybind11::arg("lengths"));
  m.def("layer_geometry", simd_only<&layer_geometry>, "a layer's inlier weights, its weighted eight-point E and, with "
        "features, the next layer's [epipolar residual, w]: [E, w(, extra)]", pybind11::arg("x"),
        pybind11::arg("logits"), pybind11::arg("lengths"), pybind11::arg("features") = true);
}

}  // namespace corrmamba
