// The network's inference forward as one call (model/fast/native.py builds it): bf16 on the extension's bf16
// GEMMs, or fp32 with every GEMM on linear_f32.
//
// Why: on a small set the kernels are a few µs each, and the Python around them (~230 kernel calls a
// forward) costs about as much as they do. This runs the same kernels, in the same order, on the same
// arguments as the Python fast forward (model/fast/forward.py; each step below names its Python
// counterpart), so its outputs are that path's bit for bit; tests/test_native_forward.py checks them equal.
#include <torch/extension.h>

#include <cstring>
#include <map>
#include <set>
#include <string>
#include <vector>

#include "amx.h"
#include "bindings.h"
#include "isa_guard.h"
#include "knn.h"
#include "ops.h"
#include "scan.h"

namespace corrmamba {
namespace {

using Tensors = std::map<std::string, at::Tensor>;
using Ints = std::map<std::string, int64_t>;
const OptTensor none;

// One layer's operands as model/fast/native.py hands them over, by name. Every name this file reads goes
// through here, and ``check_all_read`` refuses any name left unread, so a name spelled differently on the two
// sides fails at construction, whichever side has it.
class Operands {
 public:
  Operands(const Tensors& t, const Ints& i) : t_(t), i_(i) {}
  const at::Tensor& need(const std::string& k) {
    read_.insert(k);
    const auto it = t_.find(k);
    TORCH_CHECK(it != t_.end(), "native forward: no weight ", k);
    return it->second;
  }
  OptTensor maybe(const std::string& k) {
    read_.insert(k);
    const auto it = t_.find(k);
    return it == t_.end() ? none : OptTensor(it->second);
  }
  int64_t need_int(const std::string& k) {
    read_.insert(k);
    const auto it = i_.find(k);
    TORCH_CHECK(it != i_.end(), "native forward: no setting ", k);
    return it->second;
  }
  void check_all_read() const {
    for (const auto& kv : t_) TORCH_CHECK(read_.count(kv.first), "native forward: unknown weight ", kv.first);
    for (const auto& kv : i_) TORCH_CHECK(read_.count(kv.first), "native forward: unknown setting ", kv.first);
  }

 private:
  const Tensors& t_;
  const Ints& i_;
  std::set<std::string> read_;
};

int64_t need_int(const Ints& i, const std::string& k) {
  const auto it = i.find(k);
  TORCH_CHECK(it != i.end(), "native forward: no setting ", k);
  return it->second;
}

// An eval-mode norm unit (batch norm's per-channel affine after the context norm).
struct Norm {
  at::Tensor scale, shift;
  Norm() = default;
  Norm(Operands& r, const std::string& k) : scale(r.need(k + ".scale")), shift(r.need(k + ".shift")) {}
};

// A GEMM weight: AMX tiles (bf16), or linear_f32's padded Wᵀ (fp32), its bias if any, its output width; called
// as model.fast.forward.norm_linear calls the GEMMs: ``add`` is the residual the epilogue adds. out_bf16 is the
// AMX GEMMs' output dtype; linear_f32's is fp32.
struct Lin {
  at::Tensor w;
  OptTensor b;
  int64_t n = 0;
  Lin() = default;
  Lin(Operands& r, const std::string& k) : w(r.need(k)), b(r.maybe(k + ".b")), n(r.need_int(k + ".n")) {}
  bool f32() const { return w.scalar_type() == at::kFloat; }
  at::Tensor operator()(const at::Tensor& x, bool out_bf16 = true, const OptTensor& add = none) const {
    if (f32()) return linear_f32_fused(x, w, n, b, add, none, none, false, none)[0];
    return amx_linear(x, w, n, b, add, out_bf16, none, none, none, none);
  }
  // [y, mean, var]: the output's per-set moments over ``lengths`` from the epilogue.
  std::vector<at::Tensor> with_moments(const at::Tensor& x, const OptTensor& lengths, bool out_bf16 = true,
                                       const OptTensor& add = none) const {
    if (f32()) return linear_f32_fused(x, w, n, b, add, none, none, true, lengths);
    return amx_linear_moments(x, w, n, b, add, out_bf16, none, none, lengths);
  }
  // The norm unit ``u`` as the GEMM's prologue (x's moments given, or read); [y], or [y, mean, var].
  std::vector<at::Tensor> normed(const at::Tensor& x, const Norm& u, double eps, const OptTensor& lengths,
                                 const std::vector<at::Tensor>& x_moments, bool moments, bool out_bf16 = true,
                                 const OptTensor& add = none) const {
    if (f32()) {
      const auto aff = norm_coeffs(x, lengths, {u.scale}, {u.shift}, eps, x_moments);
      return linear_f32_fused(x, w, n, b, add, aff[0], aff[1], moments, lengths);
    }
    return amx_norm_linear(x, w, n, b, add, out_bf16, lengths, u.scale, u.shift, eps, x_moments, moments);
  }
};

struct PointCNW {
  Norm n1, n2;
  Lin l1, l2;
};

struct LayerW {
  Lin embed, cslb_l1, cslb_l2, anchor, diff, conv2, in_proj, x_proj, out_proj, att1, att2, predictor;
  Norm cslb_norm, lgpl_norm, camf_norm;
  int64_t groups = 0;
  at::Tensor conv_w, conv_b, A, D, dt_bias, dt_proj;  // dt_proj (dt_rank, d_inner), A (d_inner, d_state)
  std::vector<PointCNW> pre, post;
  // Order-aware block: pool_w (clusters, C), w2 (clusters, clusters; padded to the tiles on AMX), b2 (clusters,
  // 1 on AMX; clusters in fp32); fp32: fuse_b, the fuse GEMM's bias, and the channel gate's plain weights
  // (gate1, gate2: channel_gate runs torch's GEMM for them in fp32).
  Norm pool_norm, unpool_norm, f_n1, f_n3;
  at::Tensor pool_w, bn2_scale, bn2_shift, w2, b2;
  OptTensor fuse_b, gate1_w, gate1_b, gate2_w, gate2_b;
  Lin f_l1, f_l3, unpool, fuse_up, fuse_f;

  LayerW(const Tensors& t, const Ints& i) {
    Operands r(t, i);
    embed = Lin(r, "embed");
    cslb_l1 = Lin(r, "cslb.l1");
    cslb_l2 = Lin(r, "cslb.l2");
    cslb_norm = Norm(r, "cslb.norm");
    anchor = Lin(r, "lgpl.anchor");
    diff = Lin(r, "lgpl.diff");
    conv2 = Lin(r, "lgpl.conv2");
    lgpl_norm = Norm(r, "lgpl.norm");
    groups = r.need_int("lgpl.groups");
    in_proj = Lin(r, "mamba.in_proj");
    x_proj = Lin(r, "mamba.x_proj");
    out_proj = Lin(r, "mamba.out_proj");
    conv_w = r.need("mamba.conv_w");
    conv_b = r.need("mamba.conv_b");
    A = r.need("mamba.A");
    D = r.need("mamba.D");
    dt_bias = r.need("mamba.dt_bias");
    dt_proj = r.need("mamba.dt_proj");
    camf_norm = Norm(r, "camf.norm");
    att1 = Lin(r, "camf.att1");
    att2 = Lin(r, "camf.att2");
    for (const char* part : {"pre", "post"}) {
      auto& blocks = std::string(part) == "pre" ? pre : post;
      for (int64_t b = 0; b < r.need_int(std::string(part) + ".blocks"); ++b) {
        const std::string k = std::string(part) + "." + std::to_string(b);
        blocks.push_back({Norm(r, k + ".n1"), Norm(r, k + ".n2"), Lin(r, k + ".l1"), Lin(r, k + ".l2")});
      }
    }
    pool_norm = Norm(r, "oa.pool_norm");
    unpool_norm = Norm(r, "oa.unpool_norm");
    pool_w = r.need("oa.pool");
    f_n1 = Norm(r, "oa.filter.n1");
    f_l1 = Lin(r, "oa.filter.l1");
    bn2_scale = r.need("oa.filter.bn2.scale");
    bn2_shift = r.need("oa.filter.bn2.shift");
    w2 = r.need("oa.filter.w2");
    b2 = r.need("oa.filter.b2");
    f_n3 = Norm(r, "oa.filter.n3");
    f_l3 = Lin(r, "oa.filter.l3");
    unpool = Lin(r, "oa.unpool");
    fuse_up = Lin(r, "oa.fuse_up");
    fuse_f = Lin(r, "oa.fuse_f");
    predictor = Lin(r, "predictor");
    fuse_b = r.maybe("oa.fuse.b");
    gate1_w = r.maybe("camf.att1.torch");
    gate1_b = r.maybe("camf.att1.torch.b");
    gate2_w = r.maybe("camf.att2.torch");
    gate2_b = r.maybe("camf.att2.torch.b");
    r.check_all_read();
  }
};

class NativeForward {
 public:
  NativeForward(const std::vector<Tensors>& layers, const std::vector<Ints>& ints, const Ints& settings,
                double eps)
      : knn_k_(need_int(settings, "knn")), chunk_(need_int(settings, "scan_chunk")),
        side_(need_int(settings, "side_channels")), eps_(eps) {
    TORCH_CHECK(layers.size() == ints.size() && !layers.empty(), "native forward: one settings map per layer");
    for (size_t l = 0; l < layers.size(); ++l) layers_.emplace_back(layers[l], ints[l]);
    f32_ = layers_[0].cslb_l1.f32();
  }

  // x (B, N, 4) fp32 contiguous; side (B, N, side channels) fp32 contiguous, or None (not available: zeros);
  // mask (B, N) bool, or None (nothing padded). What CorrMamba.inputs does before the layers is done here
  // (an all-true mask counts as none; padded points' inputs are zeroed; lengths are the mask's counts), and
  // the next layer's inputs are written into one buffer instead of a concatenation per layer. Returns
  // [logits of each layer (B, N), E of each layer (B, 3, 3), the first layer's order, its scores]:
  // FastCorrMamba's dict, in that order.
  // isa: the kNN's and the scan's vector ISA (2 = AVX-512, 1 = AVX2), as model.scan.kernel_isa picks it.
  std::vector<at::Tensor> run(const at::Tensor& x, const OptTensor& side, const OptTensor& mask_in,
                              int64_t isa) const {
    TORCH_CHECK(x.scalar_type() == at::kFloat && x.is_contiguous() && x.dim() == 3 && x.size(2) == 4,
                "native forward: x must be contiguous fp32 (B, N, 4)");
    const int64_t B = x.size(0), N = x.size(1), S = side_, C0 = 4 + S;
    const bool has_side = side.has_value() && side->defined() && S > 0;
    if (has_side)
      TORCH_CHECK(side->scalar_type() == at::kFloat && side->is_contiguous() && side->dim() == 3 &&
                      side->size(0) == B && side->size(1) == N && side->size(2) == S,
                  "native forward: side must be contiguous fp32 (B, N, ", S, ")");
    OptTensor mask, lengths;
    const bool* mp = nullptr;
    if (mask_in.has_value() && mask_in->defined()) {
      TORCH_CHECK(mask_in->scalar_type() == at::kBool && mask_in->is_contiguous() && mask_in->dim() == 2 &&
                      mask_in->size(0) == B && mask_in->size(1) == N,
                  "native forward: mask must be contiguous bool (B, N)");
      const bool* m = mask_in->data_ptr<bool>();
      at::Tensor len = at::empty({B}, x.options().dtype(at::kLong));
      int64_t* lp = len.data_ptr<int64_t>();
      bool padded = false;
      for (int64_t b = 0; b < B; ++b) {
        int64_t c = 0;
        for (int64_t i = 0; i < N; ++i) c += m[b * N + i];
        lp[b] = c;
        padded |= c < N;
      }
      if (padded) {  // else a set alone: the unmasked path skips every masking op
        mask = *mask_in;
        lengths = len;
        mp = m;
      }
    }
    // inputs0 = [x, side] (zero at padded points), and the later layers' [inputs0, extra] beside it.
    const at::Tensor inputs0 = at::empty({B, N, C0}, x.options());
    const at::Tensor inputs = at::empty({B, N, C0 + 2}, x.options());
    {
      const float* xp = x.data_ptr<float>();
      const float* sp = has_side ? side->data_ptr<float>() : nullptr;
      float* i0 = inputs0.data_ptr<float>();
      float* i1 = inputs.data_ptr<float>();
      for (int64_t r = 0; r < B * N; ++r) {
        float* a = i0 + r * C0;
        for (int64_t c = 0; c < 4; ++c) a[c] = xp[r * 4 + c];
        for (int64_t c = 0; c < S; ++c) a[4 + c] = sp ? sp[r * S + c] : 0.f;
        if (mp) {
          const float keep = mp[r] ? 1.f : 0.f;  // inputs0 * mask, as the Python path multiplies
          for (int64_t c = 0; c < C0; ++c) a[c] *= keep;
        }
        std::memcpy(i1 + r * (C0 + 2), a, C0 * sizeof(float));
      }
    }
    const at::Tensor nbr = knn(x, lengths, knn_k_, isa);  // spatial_knn: one graph for all layers
    // m (B, N, 1) fp32: fp32's masked_mean of the CAMF map runs torch's sums over it (bf16's: the moments).
    const at::Tensor m = mask.has_value() && f32_ ? mask->unsqueeze(-1).to(at::kFloat) : at::Tensor();
    const at::Tensor valid = lengths.has_value() ? *lengths : at::full({B}, N, x.options().dtype(at::kLong));
    const at::Tensor invalid = mask.has_value() ? mask->logical_not() : at::Tensor();
    std::vector<at::Tensor> logits_all, essentials;
    at::Tensor f, order0, scores0;
    for (size_t l = 0; l < layers_.size(); ++l) {
      at::Tensor logits;
      f = layer(layers_[l], f, l == 0 ? inputs0 : inputs, nbr, m, lengths, valid, isa, order0, scores0, logits);
      // layer_geometry, then the padded logits set to -1e4 (CorrMamba.collect).
      const bool more = l + 1 < layers_.size();
      const auto geo = layer_geometry(x, logits.contiguous(), lengths, more);  // [E, w(, extra)]
      logits_all.push_back(mask.has_value() ? logits.masked_fill(invalid, -1e4) : logits);
      essentials.push_back(geo[0]);
      if (more) {  // the next layer's inputs: [inputs0, extra]
        const float* ep = geo[2].data_ptr<float>();
        float* i1 = inputs.data_ptr<float>();
        for (int64_t r = 0; r < B * N; ++r) {
          i1[r * (C0 + 2) + C0] = ep[r * 2];
          i1[r * (C0 + 2) + C0 + 1] = ep[r * 2 + 1];
        }
      }
    }
    std::vector<at::Tensor> out = logits_all;
    out.insert(out.end(), essentials.begin(), essentials.end());
    out.push_back(order0);
    out.push_back(scores0);
    return out;
  }

 private:
  // corrmamba_layer: returns f; the layer's logits in ``logits``; the first layer's order and scores.
  // m: the padding mask (B, N, 1) fp32 where fp32 runs with one (else undefined).
  at::Tensor layer(const LayerW& L, const at::Tensor& f_prev, const at::Tensor& inputs, const at::Tensor& nbr_orig,
                   const at::Tensor& m, const OptTensor& lengths, const at::Tensor& valid, int64_t scan_isa,
                   at::Tensor& order0, at::Tensor& scores0, at::Tensor& logits) const {
    // embed (Linear, fp32 skinny) with the residual stream added in its epilogue.
    at::Tensor f = L.embed(inputs, false, f_prev.defined() ? OptTensor(f_prev) : none);
    // cslb: the scores and the order.
    const auto hm = L.cslb_l1.with_moments(f, lengths);
    const at::Tensor s_raw = L.cslb_l2.normed(hm[0], L.cslb_norm, eps_, lengths, {hm[1], hm[2]}, false)[0];
    const auto os = cslb_order(s_raw, lengths);  // [order, scores]
    const at::Tensor &order = os[0], &s = os[1];
    const at::Tensor f_sorted = take_rows(f, order);
    if (!order0.defined()) {
      order0 = order;
      scores0 = s;
    }
    const auto graph = sequence_graph(order, nbr_orig);  // [inv, nbr in sequence positions]
    // lgpl_group and lgpl.
    const at::Tensor grouped = lgpl_group(f_sorted, graph[1], L.groups);
    const at::Tensor fw = f32_ ? f_sorted : cast(f_sorted, true);
    const at::Tensor edges = lgpl_edges(L.anchor(fw), L.diff(fw), grouped);
    const auto ym = L.conv2.with_moments(edges, lengths);
    const at::Tensor h = norm_act(ym[0], lengths, L.lgpl_norm.scale, L.lgpl_norm.shift, eps_, !f32_, {ym[1], ym[2]});
    const at::Tensor m_sorted = m.defined() ? take_rows(m, order) : at::Tensor();
    f = camf(L, h, f, graph[0], m_sorted, lengths, scan_isa);
    std::vector<at::Tensor> moments;  // of f, from the GEMM that made it (norm_linear's x_moments)
    for (const PointCNW& P : L.pre) f = pointcn(P, f, lengths, moments);
    f = f32_ ? order_aware_f32(L, f, lengths, moments) : order_aware(L, f, lengths, valid, moments);
    for (const PointCNW& P : L.post) f = pointcn(P, f, lengths, moments);
    logits = cast(L.predictor(f), false).select(-1, 0);
    return f;
  }

  // camf with mamba: residual + F_CA taken back to input order by ``inv``.
  at::Tensor camf(const LayerW& L, const at::Tensor& h, const at::Tensor& residual, const at::Tensor& inv,
                  const at::Tensor& m_sorted, const OptTensor& lengths, int64_t scan_isa) const {
    const int64_t di = L.conv_w.size(1), r = L.dt_proj.size(0), n = L.A.size(1);
    const at::Tensor xz = L.in_proj(h);
    const at::Tensor u = conv_silu(xz.narrow(-1, 0, di), L.conv_w, L.conv_b);
    const at::Tensor dbc = L.x_proj(u, false);
    const at::Tensor y = scan_fwd(u.contiguous(), dbc.narrow(-1, 0, r), L.A, dbc.narrow(-1, r, n), dbc.narrow(-1, r + n, n),
                                  L.D, xz.narrow(-1, di, di), L.dt_bias, true, lengths, false, scan_isa, chunk_,
                                  L.dt_proj)[0];
    const auto fm = L.out_proj.with_moments(y, lengths, true, h);
    const at::Tensor fcn = norm_act(fm[0], lengths, L.camf_norm.scale, L.camf_norm.shift, eps_, !f32_, {fm[1], fm[2]});
    if (!f32_) {
      const at::Tensor pooled = masked_moments(fcn, lengths)[0];
      const at::Tensor w = channel_gate(pooled, L.att1.w, L.att1.n, L.att1.b, L.att2.w, L.att2.n, L.att2.b);
      return add_residual(residual, fcn, none, w, inv);
    }
    // masked_mean (torch's summation order in fp32) and channel_gate: one-row GEMMs, torch's own.
    const at::Tensor pooled = m_sorted.defined()
                                  ? (fcn * m_sorted).sum({1}, true) / m_sorted.sum({1}, true).clamp_min(1.0)
                                  : fcn.mean({1}, true);
    const at::Tensor a = at::relu(at::linear(pooled, *L.gate1_w, L.gate1_b));
    const at::Tensor w = at::sigmoid(at::linear(a, *L.gate2_w, L.gate2_b));
    return add_residual(residual, fcn, none, w.contiguous(), inv);
  }

  // pointcn: the block, and the moments of its output into ``moments``.
  at::Tensor pointcn(const PointCNW& P, const at::Tensor& x, const OptTensor& lengths,
                     std::vector<at::Tensor>& moments) const {
    const auto h = P.l1.normed(x, P.n1, eps_, lengths, moments, true);
    const auto y = P.l2.normed(h[0], P.n2, eps_, lengths, {h[1], h[2]}, true, false, x);
    moments = {y[1], y[2]};
    return y[0];
  }

  // order_aware_amx with oa_filter.
  at::Tensor order_aware(const LayerW& L, const at::Tensor& f, const OptTensor& lengths, const at::Tensor& valid,
                         std::vector<at::Tensor>& moments) const {
    const int64_t B = f.size(0), N = f.size(1), C = f.size(2), n_pad = round32(N);
    const at::Tensor fw = cast(f, true);
    const auto aff = norm_coeffs(f, lengths, {L.pool_norm.scale, L.unpool_norm.scale},
                                 {L.pool_norm.shift, L.unpool_norm.shift}, eps_, moments);
    const auto st = amx_linear_softmax(L.pool_w, amx_pack(f, aff[0], aff[1]), n_pad, none, valid, none, none);
    const at::Tensor pooled = amx_linear(st[0], amx_pack_t(fw, n_pad), C, none, none, false, st[1], none, none, none);
    // OAFilter: point-wise, cluster-wise (mix_clusters), point-wise.
    const at::Tensor h1 = L.f_l1.normed(pooled, L.f_n1, eps_, none, {}, false)[0];
    const at::Tensor g = row_affine_relu(h1, L.bn2_scale, L.bn2_shift, true);
    const at::Tensor h2 = amx_linear(L.w2, amx_pack_t(g, L.w2.size(1)), C, none, h1, false, none, none, none, L.b2);
    const at::Tensor filtered = L.f_l3.normed(h2, L.f_n3, eps_, none, {}, false, false, pooled)[0];
    // DiffUnpool over the clusters (the unpool weight's outputs past them are zero rows the softmax masks).
    const at::Tensor k = at::full({B}, L.pool_w.size(0), f.options().dtype(at::kLong));
    const auto s2 = amx_linear_softmax(f, L.unpool.w, L.unpool.n, L.unpool.b, k, aff[2], aff[3]);
    const at::Tensor up = amx_linear(s2[0], amx_pack_t(cast(filtered, true), L.unpool.n), C, none, none, true, s2[1],
                                     none, none, none);
    const at::Tensor t = L.fuse_up(up, false, f);
    const auto y = L.fuse_f.with_moments(fw, lengths, false, t);
    moments = {y[1], y[2]};
    return y[0];
  }

  // order_aware_f32 with oa_filter: every product on linear_f32.
  at::Tensor order_aware_f32(const LayerW& L, const at::Tensor& f, const OptTensor& lengths,
                             std::vector<at::Tensor>& moments) const {
    const int64_t N = f.size(1), C = f.size(2);
    // x Wᵀ (+ bias) (+ add) (+ row_bias) with a per-call wt (the per-set operands).
    const auto product = [](const at::Tensor& x, const at::Tensor& wt, int64_t n, const OptTensor& bias = none,
                            const OptTensor& add = none, const OptTensor& row_bias = none) {
      return linear_f32_fused(x, wt, n, bias, add, none, none, false, none, row_bias)[0];
    };
    // Both norm units' affines at once; hᵀ (the pool unit's output transposed, zero-padded) in one pass.
    const auto aff = norm_coeffs(f, lengths, {L.pool_norm.scale, L.unpool_norm.scale},
                                 {L.pool_norm.shift, L.unpool_norm.shift}, eps_, moments);
    const at::Tensor ht = affine_relu_t(f, aff[0], aff[1], (N + 15) / 16 * 16);
    // DiffPool's map W_pool·hᵀ with its softmax over each set's points as the GEMM's epilogue.
    const at::Tensor st = linear_f32_fused(L.pool_w, ht, N, none, none, none, none, false, none, none, true, lengths)[0];
    const at::Tensor pooled = product(st, f, C);
    const at::Tensor h1 = L.f_l1.normed(pooled, L.f_n1, eps_, none, {}, false)[0];
    const at::Tensor g = row_affine_relu(h1, L.bn2_scale, L.bn2_shift, false);
    const at::Tensor h2 = product(L.w2, g, C, none, h1, L.b2);
    const at::Tensor filtered = L.f_l3.normed(h2, L.f_n3, eps_, none, {}, false, false, pooled)[0];
    // DiffUnpool: the unit as the GEMM's prologue, the softmax over clusters its epilogue.
    const at::Tensor s2 = linear_f32_fused(f, L.unpool.w, L.unpool.n, L.unpool.b, none, aff[2], aff[3], false, none,
                                           none, true)[0];
    const at::Tensor pw = L.fuse_up(filtered);
    const at::Tensor t = product(s2, pw, C, L.fuse_b, f);
    const auto y = L.fuse_f.with_moments(f, lengths, false, t);
    moments = {y[1], y[2]};
    return y[0];
  }

  std::vector<LayerW> layers_;
  int64_t knn_k_, chunk_, side_;
  double eps_;
  bool f32_ = false;
};

}  // namespace

void register_forward(pybind11::module& m) {
  pybind11::class_<NativeForward>(m, "NativeForward",
                                  "the frozen network's inference forward (bf16 on AMX tiles, or fp32 on "
                                  "linear_f32), built by model.fast.native.native_forward")
      .def(pybind11::init([](const std::vector<Tensors>& layers, const std::vector<Ints>& ints, const Ints& settings,
                             double eps) {
             TORCH_CHECK(!layers.empty() && layers[0].count("cslb.l1"), "native forward: no layers");
             require_isa(layers[0].at("cslb.l1").scalar_type() == at::kFloat ? Isa::avx2 : Isa::amx);
             return std::make_unique<NativeForward>(layers, ints, settings, eps);
           }),
           pybind11::arg("layers"), pybind11::arg("ints"), pybind11::arg("settings"), pybind11::arg("eps"))
      // Without the GIL: the service's event loop keeps answering while a forward runs in its executor
      // (the Python path let it in between kernel calls); nothing here touches a Python object.
      .def("__call__", &NativeForward::run, pybind11::arg("x"), pybind11::arg("side"), pybind11::arg("mask"),
           pybind11::arg("isa"),
           pybind11::call_guard<pybind11::gil_scoped_release>());
}

}  // namespace corrmamba
