// Selective-scan kernels, written once in the vocabulary of simd.h / simd_avx2.h (vf of kLanes channels:
// 16 on AVX-512, 8 on AVX2) and included by scan_kernels.cpp inside each ISA's namespace, under its target
// pragma: no include guard and no includes of its own.
//
// Layout: channel-last. A work item is (batch b, group of channel blocks); a block is W channels whose
// N states live in N vector registers; B_t[n], C_t[n] are broadcast, so y_t needs no horizontal sum.
// Time is tiled in chunks of K steps run across all blocks of the item (rows stream through cache); the
// chunk boundaries are also the state checkpoints the backward recomputes from.
//
// Recurrence: abar = exp(dt*A), h_t = abar*h_{t-1} + dt*B_t*u_t, y_t = C_t.h_t + D*u_t, out = y*silu(z),
// dt = softplus(delta + bias) when requested.

constexpr int64_t W = kLanes;  // channels per block

// Incremental form of the vpair tree (vsum_rows) for values produced one state at a time (n = 0..15, compile-time after
// unrolling): pairs are folded as soon as both exist, so at most four partial vectors are live instead of
// sixteen. out lane r = sum of the lanes of the r-th pushed vector.
struct Tree16 {
  vf prev, l1, l2, l3, out;
  __attribute__((always_inline)) inline void push(int64_t n, vf v) {
    if (!(n & 1)) {
      prev = v;
      return;
    }
    const vf a = vpair(prev, v);
    if (!((n >> 1) & 1)) {
      l1 = a;
      return;
    }
    const vf b = vpair(l1, a);
    if (!((n >> 2) & 1)) {
      l2 = b;
      return;
    }
    const vf c = vpair(l2, b);
    if (!((n >> 3) & 1)) {
      l3 = c;
      return;
    }
    out = vpair(l3, c);
  }
};

// softplus(x) = max(x, 0) + log1p(e), e = exp(-|x|) in (0, 1]. log1p(e) = 2*atanh(s), s = e/(2+e) <= 1/3:
// accurate for tiny e (no 1+e cancellation), odd series to s^13 gives ~1e-8 relative error.
// Also returns sigmoid(x) = d softplus / dx.
inline vf softplus(vf x, vf& sig) {
  const vf e = exp_ps(vsub(vzero(), vabs(x)));
  const vf s = vmul(e, vrcp(vadd(vset(2.f), e)));
  const vf s2 = vmul(s, s);
  vf p = vset(1.f / 13.f);
  p = vfma(p, s2, vset(1.f / 11.f));
  p = vfma(p, s2, vset(1.f / 9.f));
  p = vfma(p, s2, vset(1.f / 7.f));
  p = vfma(p, s2, vset(1.f / 5.f));
  p = vfma(p, s2, vset(1.f / 3.f));
  p = vfma(p, s2, vset(1.f));
  const vf inv = vrcp(vadd(vset(1.f), e));
  sig = vselect_ge0(x, inv, vmul(e, inv));
  return vadd(vmax(x, vzero()), vmul(vadd(s, s), p));
}

inline vf sigmoid(vf x) {
  const vf e = exp_ps(vsub(vzero(), vabs(x)));
  const vf inv = vrcp(vadd(vset(1.f), e));
  return vselect_ge0(x, inv, vmul(e, inv));
}

inline void item_range(const corrmamba::ScanParams& p, int64_t item, int64_t& bi, int64_t& blk0, int64_t& blk1) {
  bi = item / p.ngroups;
  const int64_t g = item % p.ngroups;
  blk0 = g * p.blocks_per_group;
  blk1 = blk0 + p.blocks_per_group;
  if (blk1 > p.nblocks) blk1 = p.nblocks;
}

// Brings the rows [t0, t0+len) of one block of a (b, l, d) tensor towards L2 ahead of use. A block's
// consecutive rows are single cache lines d floats apart: hardware prefetchers follow that poorly, and not
// at all when the backward walks the chunks in reverse.
inline void prefetch_rows(const float* base, int64_t t0, int64_t len, int64_t d, int64_t d0, bool write) {
  if (!base) return;
  for (int64_t i = 0; i < len; ++i) {
    if (write)
      __builtin_prefetch(base + (t0 + i) * d + d0, 1, 2);
    else
      __builtin_prefetch(base + (t0 + i) * d + d0, 0, 2);
  }
}

// Per-step quantities that do not depend on the state, for steps [t0, t0+len) of one block, computed in
// a separate pass: their long latency (exp, reciprocal, series) would otherwise sit at the head of every
// step's dependency chain and stall the state update.
inline void prep_delta(const corrmamba::ScanParams& p, const float* db, const float* ub, int64_t t0, int64_t len,
                       int64_t d0, vm m, vf biasv, float* dts, float* dus, float* sgs) {
  for (int64_t i = 0; i < len; ++i) {
    const int64_t off = (t0 + i) * p.d + d0;
    vf dt;
    if (p.dt_w) {  // Δ's projection here, summed in the order of the separate GEMM (fma from 0)
      const float* xr = db + (t0 + i) * p.ld_dt;
      vf acc = vzero();
      for (int64_t j = 0; j < p.dt_rank; ++j) acc = vfma(vset(xr[j]), ld(p.dt_w + j * p.d + d0, m), acc);
      dt = vadd(acc, biasv);
    } else {
      dt = vadd(ld(db + off, m), biasv);
    }
    vf sig = vset(1.f);
    if (p.softplus) dt = softplus(dt, sig);
    st(dts + i * W, dt);
    st(dus + i * W, vmul(dt, ld(ub + off, m)));
    if (sgs) st(sgs + i * W, sig);
  }
}

// NT > 0: d_state known at compile time (states stay in registers); NT == 0: runtime p.n <= kMaxState.
template <int NT>
void forward(const corrmamba::ScanParams& p, int64_t item, float* ws) {
  constexpr int64_t NA = NT > 0 ? NT : corrmamba::kMaxState;
  const int64_t N = NT > 0 ? NT : p.n;
  const int64_t d = p.d, l = p.l, K = p.K;
  int64_t bi, blk0, blk1;
  item_range(p, item, bi, blk0, blk1);
  const int64_t Lb = corrmamba::scan_len(p, bi);
  const float* ub = p.u + bi * l * d;
  const float* db = p.dt_w ? p.dt_in + bi * l * p.ld_dt : p.delta + bi * l * d;  // Δ, or Δ's projection input
  const int64_t ldz = p.ld_z, ldbc = p.ld_bc;
  const float* zb = p.z ? p.z + bi * l * ldz : nullptr;
  const uint16_t* zb16 = p.z16 ? p.z16 + bi * l * ldz : nullptr;
  const float* Bb = p.B + bi * l * ldbc;
  const float* Cb = p.C + bi * l * ldbc;
  float* ob = p.out + bi * l * d;
  float* dts = ws;         // (K, W) delta after bias/softplus
  float* dus = dts + K * W;  // (K, W) delta * u
  float* gts = dus + K * W;  // (K, W) silu(z)
  float* a2s = gts + K * W;   // (N, W) this block's A*log2(e), read from L1 in the step loop
  float* hbuf = a2s + N * W;  // (blocks of this item, N, W) running state between time tiles
  for (int64_t i = 0; i < (blk1 - blk0) * N * W; ++i) hbuf[i] = 0.f;

  for (int64_t c = 0; c * K < Lb; ++c) {
    const int64_t t0 = c * K;
    const int64_t len = (t0 + K < Lb ? t0 + K : Lb) - t0;
    for (int64_t blk = blk0; blk < blk1; ++blk) {
      const int64_t d0 = blk * W;
      const vm m = tail(d - d0);
      float* hb = hbuf + (blk - blk0) * N * W;
      // Only the N states stay in registers; A is a memory operand (keeping both would spill).
      vf h[NA];
      for (int64_t n = 0; n < N; ++n) {
        h[n] = ld(hb + n * W);
        st(a2s + n * W, ld(p.A2 + n * d + d0, m));
      }
      if (p.ck) {
        float* ckb = p.ck + (bi * p.nchunks + c) * N * d + d0;
        for (int64_t n = 0; n < N; ++n) st(ckb + n * d, h[n], m);
      }
      if (p.prefetch) {  // the (block, chunk) processed next
        const bool same = blk + 1 < blk1;
        const int64_t pt0 = same ? t0 : t0 + K;
        const int64_t plen = same ? len : (pt0 + K < Lb ? K : Lb - pt0);
        const int64_t pd0 = same ? d0 + W : blk0 * W;
        if (plen > 0) {
          if (!p.dt_w) prefetch_rows(db, pt0, plen, d, pd0, false);
          prefetch_rows(ub, pt0, plen, d, pd0, false);
          prefetch_rows(zb, pt0, plen, ldz, pd0, false);
          prefetch_rows(ob, pt0, plen, d, pd0, true);
        }
      }
      const vf Dv = p.D ? ld(p.D + d0, m) : vzero();
      const vf biasv = p.bias ? ld(p.bias + d0, m) : vzero();
      prep_delta(p, db, ub, t0, len, d0, m, biasv, dts, dus, nullptr);
      if (zb || zb16) {
        for (int64_t i = 0; i < len; ++i) {
          const vf zv = zb ? ld(zb + (t0 + i) * ldz + d0, m) : ld(zb16 + (t0 + i) * ldz + d0, m);
          st(gts + i * W, vmul(zv, sigmoid(zv)));
        }
      }
      for (int64_t i = 0; i < len; ++i) {
        const int64_t t = t0 + i, off = t * d + d0;
        const vf dt = ld(dts + i * W);
        const vf du = ld(dus + i * W);
        const float* Bt = Bb + t * ldbc;
        const float* Ct = Cb + t * ldbc;
        // Two partial sums halve the dependent FMA chain of y.
        vf y = vmul(Dv, ld(ub + off, m)), y1 = vzero();
#pragma GCC unroll 16
        for (int64_t n = 0; n < N; ++n) {
          const vf a = exp2_ps(vmul(dt, ld(a2s + n * W)));
          h[n] = vfma(a, h[n], vmul(du, vset(Bt[n])));
          if (n & 1)
            y1 = vfma(h[n], vset(Ct[n]), y1);
          else
            y = vfma(h[n], vset(Ct[n]), y);
        }
        y = vadd(y, y1);
        if (zb || zb16) y = vmul(y, ld(gts + i * W));
        st(ob + off, y, m);
      }
      for (int64_t n = 0; n < N; ++n) st(hb + n * W, h[n]);
    }
  }
}

// Backward of one work item: chunks in reverse; each chunk's states and abar are recomputed from its
// checkpoint into an L1/L2-resident scratch, then a reverse adjoint sweep accumulates every gradient.
// dB/dC are sums over channels: with 16 states and 16 lanes (AVX-512) each step's 16 partial vectors are
// folded in registers by a transpose tree into one (t, 0..15) row, added to the item's partial; otherwise
// they are accumulated as vectors in scratch and reduced once per chunk. dA, dD, dbias, dB, dC are
// per-item partials (summed by the binding), so no two threads ever write the same address.
template <int NT>
void backward(const corrmamba::ScanParams& p, int64_t item, float* ws) {
  constexpr int64_t NA = NT > 0 ? NT : corrmamba::kMaxState;
  constexpr bool kTree = NT == 16 && W == 16;
  const int64_t N = NT > 0 ? NT : p.n;
  const int64_t d = p.d, l = p.l, K = p.K;
  int64_t bi, blk0, blk1;
  item_range(p, item, bi, blk0, blk1);
  const int64_t g_idx = item % p.ngroups;
  const int64_t Lb = corrmamba::scan_len(p, bi);
  const int64_t nblk = blk1 - blk0;
  const float* ub = p.u + bi * l * d;
  const float* db = p.delta + bi * l * d;
  const float* zb = p.z ? p.z + bi * l * d : nullptr;
  const float* gb = p.dout + bi * l * d;
  const float* Bb = p.B + bi * l * N;
  const float* Cb = p.C + bi * l * N;
  float* dub = p.du + bi * l * d;
  float* ddb = p.ddelta + bi * l * d;
  float* dzb = p.dz ? p.dz + bi * l * d : nullptr;
  float* dBp = p.dB_part + (bi * p.ngroups + g_idx) * l * N;
  float* dCp = p.dC_part + (bi * p.ngroups + g_idx) * l * N;
  // This item's partials start at zero (the tree path accumulates, and steps past lengths stay zero):
  // zeroed here, by the thread that then writes them, rather than by a separate fill over all items.
  std::memset(dBp, 0, sizeof(float) * l * N);
  std::memset(dCp, 0, sizeof(float) * l * N);

  float* hs = ws;                        // (K+1, N, W): hs[i] = abar_{t0+i} * h_{t0+i-1} (slot K spare)
  float* ab = hs + (K + 1) * N * W;      // (K, N, W)
  float* dBv = ab + K * N * W;           // (K, N, W) vector partials (no-tree path)
  float* dCv = dBv + K * N * W;          // (K, N, W)
  float* dts = dCv + K * N * W;          // (K, W) delta after bias/softplus
  float* dus = dts + K * W;              // (K, W) delta * u
  float* sgs = dus + K * W;              // (K, W) softplus'
  float* qs = sgs + K * W;               // (K, W) dout * silu'(z)
  float* gs = qs + K * W;                // (K, W) dL/dy = dout * silu(z)
  float* a2s = gs + K * W;               // (N, W) this block's A*log2(e)
  float* ats = a2s + N * W;              // (N, W) this block's A
  float* carry = ats + N * W;            // (nblk, N, W): abar_{t+1} * lambda_{t+1}
  float* dAacc = carry + nblk * N * W;   // (nblk, N, W)
  float* dDacc = dAacc + nblk * N * W;   // (nblk, W)
  float* dbacc = dDacc + nblk * W;       // (nblk, W)
  for (int64_t i = 0; i < nblk * (2 * N + 2) * W; ++i) carry[i] = 0.f;

  const int64_t nch = (Lb + K - 1) / K;
  for (int64_t c = nch - 1; c >= 0; --c) {
    const int64_t t0 = c * K;
    const int64_t len = (t0 + K < Lb ? t0 + K : Lb) - t0;
    if (!kTree)
      for (int64_t i = 0; i < 2 * K * N * W; ++i) dBv[i] = 0.f;  // dBv, dCv are adjacent
    for (int64_t blk = blk0; blk < blk1; ++blk) {
      const int64_t d0 = blk * W;
      const int64_t j = blk - blk0;
      const vm m = tail(d - d0);
      if (p.prefetch) {  // the (block, chunk) processed next: chunks run in reverse
        const bool same = blk + 1 < blk1;
        const int64_t pt0 = same ? t0 : t0 - K;
        const int64_t pd0 = same ? d0 + W : blk0 * W;
        if (pt0 >= 0) {
          const int64_t plen = same ? len : K;
          prefetch_rows(db, pt0, plen, d, pd0, false);
          prefetch_rows(ub, pt0, plen, d, pd0, false);
          prefetch_rows(zb, pt0, plen, d, pd0, false);
          prefetch_rows(gb, pt0, plen, d, pd0, false);
          prefetch_rows(dub, pt0, plen, d, pd0, true);
          prefetch_rows(ddb, pt0, plen, d, pd0, true);
          prefetch_rows(dzb, pt0, plen, d, pd0, true);
        }
      }
      const vf Dv = p.D ? ld(p.D + d0, m) : vzero();
      const vf biasv = p.bias ? ld(p.bias + d0, m) : vzero();
      prep_delta(p, db, ub, t0, len, d0, m, biasv, dts, dus, sgs);
      // Gate: g = dout * silu(z); dz = dout * silu'(z) * y, y = C.h + D*u taken in the recompute below.
      for (int64_t i = 0; i < len; ++i) {
        const int64_t off = (t0 + i) * d + d0;
        vf g = ld(gb + off, m);
        if (zb) {
          const vf zv = ld(zb + off, m);
          const vf sz = sigmoid(zv);
          // silu'(z) = s(z) * (1 + z*(1 - s(z)))
          st(qs + i * W, vmul(g, vmul(sz, vfma(zv, vsub(vset(1.f), sz), vset(1.f)))));
          g = vmul(g, vmul(zv, sz));
        }
        st(gs + i * W, g);
      }
      {  // Recompute the chunk forward from its checkpoint; dC_t = sum_d g_t h_t needs only this pass.
        vf h[NA];
        const float* ckb = p.ck + (bi * p.nchunks + c) * N * d + d0;
        for (int64_t n = 0; n < N; ++n) {
          h[n] = ld(ckb + n * d, m);
          st(a2s + n * W, ld(p.A2 + n * d + d0, m));
          st(ats + n * W, ld(p.At + n * d + d0, m));
        }
        for (int64_t i = 0; i < len; ++i) {
          const int64_t t = t0 + i;
          const vf dt = ld(dts + i * W);
          const vf du = ld(dus + i * W);
          const vf g = ld(gs + i * W);
          const float* Bt = Bb + t * N;
          const float* Ct = Cb + t * N;
          float* abi = ab + i * N * W;
          float* hsi = hs + i * N * W;
          vf y = vzero(), y1 = vzero();
          Tree16 gh;
#pragma GCC unroll 16
          for (int64_t n = 0; n < N; ++n) {
            const vf a = exp2_ps(vmul(dt, ld(a2s + n * W)));
            st(abi + n * W, a);
            // abar * h_{t-1} is kept for the adjoint's lambda * abar * h_{t-1}: one product, not two there.
            const vf ah = vmul(a, h[n]);
            st(hsi + n * W, ah);
            h[n] = vfma(du, vset(Bt[n]), ah);
            if constexpr (kTree) {
              gh.push(n, vmul(g, h[n]));
            } else {
              float* dCi = dCv + (i * N + n) * W;
              st(dCi, vfma(g, h[n], ld(dCi)));
            }
            if (zb) {
              if (n & 1)
                y1 = vfma(h[n], vset(Ct[n]), y1);
              else
                y = vfma(h[n], vset(Ct[n]), y);
            }
          }
          if constexpr (kTree) {
            float* row = dCp + t * 16;
            st(row, vadd(ld(row), gh.out));
          }
          if (zb) {
            const int64_t off = t * d + d0;
            y = vfma(Dv, ld(ub + off, m), vadd(y, y1));
            st(dzb + off, vmul(ld(qs + i * W), y), m);
          }
        }
      }
      // Reverse adjoint sweep: lambda_t = g_t*C_t + abar_{t+1}*lambda_{t+1}.
      // The adjoint carry stays in registers; dA accumulates in L1 scratch (both would spill).
      vf car[NA];
      for (int64_t n = 0; n < N; ++n) car[n] = ld(carry + (j * N + n) * W);
      float* dAj = dAacc + j * N * W;
      vf dD = ld(dDacc + j * W);
      vf dbias = ld(dbacc + j * W);
      for (int64_t i = len - 1; i >= 0; --i) {
        const int64_t t = t0 + i, off = t * d + d0;
        const vf uv = ld(ub + off, m);
        const vf dt = ld(dts + i * W);
        const vf du = ld(dus + i * W);
        const vf g = ld(gs + i * W);
        dD = vfma(g, uv, dD);
        const float* Bt = Bb + t * N;
        const float* Ct = Cb + t * N;
        const float* abi = ab + i * N * W;
        const float* ahprev = hs + i * N * W;
        vf sB = vzero(), sA = vzero(), sB1 = vzero(), sA1 = vzero();
        Tree16 lb;
#pragma GCC unroll 16
        for (int64_t n = 0; n < N; ++n) {
          const vf lam = vfma(g, vset(Ct[n]), car[n]);
          const vf a = ld(abi + n * W);
          const vf r = vmul(lam, ld(ahprev + n * W));  // lambda * abar * h_{t-1}
          st(dAj + n * W, vfma(r, dt, ld(dAj + n * W)));
          // Two partial sums each halve the dependent FMA chains of sA, sB.
          if (n & 1) {
            sA1 = vfma(r, ld(ats + n * W), sA1);
            sB1 = vfma(lam, vset(Bt[n]), sB1);
          } else {
            sA = vfma(r, ld(ats + n * W), sA);
            sB = vfma(lam, vset(Bt[n]), sB);
          }
          if constexpr (kTree) {
            lb.push(n, vmul(lam, du));
          } else {
            float* dBi = dBv + (i * N + n) * W;
            st(dBi, vfma(lam, du, ld(dBi)));
          }
          car[n] = vmul(a, lam);
        }
        if constexpr (kTree) {
          float* row = dBp + t * 16;
          st(row, vadd(ld(row), lb.out));
        }
        sA = vadd(sA, sA1);
        sB = vadd(sB, sB1);
        st(dub + off, vfma(Dv, g, vmul(dt, sB)), m);
        const vf ddt = vmul(vfma(uv, sB, sA), ld(sgs + i * W));
        dbias = vadd(dbias, ddt);
        st(ddb + off, ddt, m);
      }
      for (int64_t n = 0; n < N; ++n) st(carry + (j * N + n) * W, car[n]);
      st(dDacc + j * W, dD);
      st(dbacc + j * W, dbias);
    }
    if (!kTree) {
      // dBv/dCv rows are (t, n)-ordered, the layout of dB/dC: reduce each W-lane row to a scalar.
      vsum_rows(dBv, len * N, dBp + t0 * N);
      vsum_rows(dCv, len * N, dCp + t0 * N);
    }
  }
  for (int64_t blk = blk0; blk < blk1; ++blk) {
    const int64_t d0 = blk * W, j = blk - blk0;
    const vm m = tail(d - d0);
    for (int64_t n = 0; n < N; ++n)
      st(p.dA_part + (bi * N + n) * d + d0, ld(dAacc + (j * N + n) * W), m);
    st(p.dD_part + bi * d + d0, ld(dDacc + j * W), m);
    st(p.dbias_part + bi * d + d0, ld(dbacc + j * W), m);
  }
}

template <int NT>
void run(const corrmamba::ScanParams& p, int64_t item, float* ws, bool bwd) {
  if (bwd)
    backward<NT>(p, item, ws);
  else
    forward<NT>(p, item, ws);
}

void run_item(const corrmamba::ScanParams& p, int64_t item, float* ws, bool bwd) {
  switch (p.n) {
    case 16: run<16>(p, item, ws, bwd); break;
    case 8: run<8>(p, item, ws, bwd); break;
    case 4: run<4>(p, item, ws, bwd); break;
    default: run<0>(p, item, ws, bwd); break;
  }
}
