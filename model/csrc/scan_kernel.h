// Selective-scan kernels, generic over a vector ISA `V` (see scan_avx512.cpp / scan_avx2.cpp).
// Included by those files AFTER their `#pragma GCC target`, so this header includes nothing itself.
//
// Layout: channel-last. A work item is (batch b, group of channel blocks); a block is V::W channels whose
// N states live in N vector registers; B_t[n], C_t[n] are broadcast, so y_t needs no horizontal sum.
// Time is tiled in chunks of K steps run across all blocks of the item (rows stream through cache); the
// chunk boundaries are also the state checkpoints the backward recomputes from.
//
// Recurrence: abar = exp(dt*A), h_t = abar*h_{t-1} + dt*B_t*u_t, y_t = C_t.h_t + D*u_t, out = y*silu(z),
// dt = softplus(delta + bias) when requested.

constexpr float kLog2e = 1.4426950408889634f;

template <class V>
struct ScanKernel {
  using R = typename V::R;
  using M = typename V::M;
  static constexpr int64_t W = V::W;

  // Incremental form of V::reduce16 for values produced one state at a time (n = 0..15, compile-time after
  // unrolling): pairs are folded as soon as both exist, so at most four partial vectors are live instead of
  // sixteen. out lane r = sum of the lanes of the r-th pushed vector.
  struct Tree16 {
    R prev, l1, l2, l3, out;
    __attribute__((always_inline)) inline void push(int64_t n, R v) {
      if (!(n & 1)) {
        prev = v;
        return;
      }
      const R a = V::pair(prev, v);
      if (!((n >> 1) & 1)) {
        l1 = a;
        return;
      }
      const R b = V::pair(l1, a);
      if (!((n >> 2) & 1)) {
        l2 = b;
        return;
      }
      const R c = V::pair(l2, b);
      if (!((n >> 3) & 1)) {
        l3 = c;
        return;
      }
      out = V::pair(l3, c);
    }
  };

  // softplus(x) = max(x, 0) + log1p(e), e = exp(-|x|) in (0, 1]. log1p(e) = 2*atanh(s), s = e/(2+e) <= 1/3:
  // accurate for tiny e (no 1+e cancellation), odd series to s^13 gives ~1e-8 relative error.
  // Also returns sigmoid(x) = d softplus / dx.
  static inline R softplus(R x, R& sig) {
    const R e = V::exp2(V::mul(V::abs(x), V::set1(-kLog2e)));
    const R s = V::mul(e, V::rcp(V::add(V::set1(2.f), e)));
    const R s2 = V::mul(s, s);
    R p = V::set1(1.f / 13.f);
    p = V::fmadd(p, s2, V::set1(1.f / 11.f));
    p = V::fmadd(p, s2, V::set1(1.f / 9.f));
    p = V::fmadd(p, s2, V::set1(1.f / 7.f));
    p = V::fmadd(p, s2, V::set1(1.f / 5.f));
    p = V::fmadd(p, s2, V::set1(1.f / 3.f));
    p = V::fmadd(p, s2, V::set1(1.f));
    const R inv = V::rcp(V::add(V::set1(1.f), e));
    sig = V::select_ge0(x, inv, V::mul(e, inv));
    return V::add(V::max(x, V::zero()), V::mul(V::add(s, s), p));
  }

  static inline R sigmoid(R x) {
    const R e = V::exp2(V::mul(V::abs(x), V::set1(-kLog2e)));
    const R inv = V::rcp(V::add(V::set1(1.f), e));
    return V::select_ge0(x, inv, V::mul(e, inv));
  }

  static inline void item_range(const corrmamba::ScanParams& p, int64_t item, int64_t& bi, int64_t& blk0,
                                int64_t& blk1) {
    bi = item / p.ngroups;
    const int64_t g = item % p.ngroups;
    blk0 = g * p.blocks_per_group;
    blk1 = blk0 + p.blocks_per_group;
    if (blk1 > p.nblocks) blk1 = p.nblocks;
  }

  // Brings the rows [t0, t0+len) of one block of a (b, l, d) tensor towards L2 ahead of use. A block's
  // consecutive rows are single cache lines d floats apart: hardware prefetchers follow that poorly, and not
  // at all when the backward walks the chunks in reverse.
  static inline void prefetch_rows(const float* base, int64_t t0, int64_t len, int64_t d, int64_t d0,
                                   bool write) {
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
  static inline void prep_delta(const corrmamba::ScanParams& p, const float* db, const float* ub, int64_t t0,
                                int64_t len, int64_t d0, M m, R biasv, float* dts, float* dus, float* sgs) {
    for (int64_t i = 0; i < len; ++i) {
      const int64_t off = (t0 + i) * p.d + d0;
      R dt;
      if (p.dt_w) {  // Δ's projection here, summed in the order of the separate GEMM (fma from 0)
        const float* xr = db + (t0 + i) * p.ld_dt;
        R acc = V::zero();
        for (int64_t j = 0; j < p.dt_rank; ++j) acc = V::fmadd(V::set1(xr[j]), V::loadm(p.dt_w + j * p.d + d0, m), acc);
        dt = V::add(acc, biasv);
      } else {
        dt = V::add(V::loadm(db + off, m), biasv);
      }
      R sig = V::set1(1.f);
      if (p.softplus) dt = softplus(dt, sig);
      V::store(dts + i * W, dt);
      V::store(dus + i * W, V::mul(dt, V::loadm(ub + off, m)));
      if (sgs) V::store(sgs + i * W, sig);
    }
  }

  // NT > 0: d_state known at compile time (states stay in registers); NT == 0: runtime p.n <= kMaxState.
  template <int NT>
  static void forward(const corrmamba::ScanParams& p, int64_t item, float* ws) {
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
        const M m = V::mask(d - d0 < W ? d - d0 : W);
        float* hb = hbuf + (blk - blk0) * N * W;
        // Only the N states stay in registers; A is a memory operand (keeping both would spill).
        R h[NA];
        for (int64_t n = 0; n < N; ++n) {
          h[n] = V::load(hb + n * W);
          V::store(a2s + n * W, V::loadm(p.A2 + n * d + d0, m));
        }
        if (p.ck) {
          float* ckb = p.ck + (bi * p.nchunks + c) * N * d + d0;
          for (int64_t n = 0; n < N; ++n) V::storem(ckb + n * d, h[n], m);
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
        const R Dv = p.D ? V::loadm(p.D + d0, m) : V::zero();
        const R biasv = p.bias ? V::loadm(p.bias + d0, m) : V::zero();
        prep_delta(p, db, ub, t0, len, d0, m, biasv, dts, dus, nullptr);
        if (zb || zb16) {
          const int64_t cnt = d - d0 < W ? d - d0 : W;
          for (int64_t i = 0; i < len; ++i) {
            const R zv = zb ? V::loadm(zb + (t0 + i) * ldz + d0, m) : V::load_bf16(zb16 + (t0 + i) * ldz + d0, cnt);
            V::store(gts + i * W, V::mul(zv, sigmoid(zv)));
          }
        }
        for (int64_t i = 0; i < len; ++i) {
          const int64_t t = t0 + i, off = t * d + d0;
          const R dt = V::load(dts + i * W);
          const R du = V::load(dus + i * W);
          const float* Bt = Bb + t * ldbc;
          const float* Ct = Cb + t * ldbc;
          // Two partial sums halve the dependent FMA chain of y.
          R y = V::mul(Dv, V::loadm(ub + off, m)), y1 = V::zero();
#pragma GCC unroll 16
          for (int64_t n = 0; n < N; ++n) {
            const R a = V::exp2(V::mul(dt, V::load(a2s + n * W)));
            h[n] = V::fmadd(a, h[n], V::mul(du, V::set1(Bt[n])));
            if (n & 1)
              y1 = V::fmadd(h[n], V::set1(Ct[n]), y1);
            else
              y = V::fmadd(h[n], V::set1(Ct[n]), y);
          }
          y = V::add(y, y1);
          if (zb || zb16) y = V::mul(y, V::load(gts + i * W));
          V::storem(ob + off, y, m);
        }
        for (int64_t n = 0; n < N; ++n) V::store(hb + n * W, h[n]);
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
  static void backward(const corrmamba::ScanParams& p, int64_t item, float* ws) {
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
        const M m = V::mask(d - d0 < W ? d - d0 : W);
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
        const R Dv = p.D ? V::loadm(p.D + d0, m) : V::zero();
        const R biasv = p.bias ? V::loadm(p.bias + d0, m) : V::zero();
        prep_delta(p, db, ub, t0, len, d0, m, biasv, dts, dus, sgs);
        // Gate: g = dout * silu(z); dz = dout * silu'(z) * y, y = C.h + D*u taken in the recompute below.
        for (int64_t i = 0; i < len; ++i) {
          const int64_t off = (t0 + i) * d + d0;
          R g = V::loadm(gb + off, m);
          if (zb) {
            const R zv = V::loadm(zb + off, m);
            const R sz = sigmoid(zv);
            // silu'(z) = s(z) * (1 + z*(1 - s(z)))
            V::store(qs + i * W, V::mul(g, V::mul(sz, V::fmadd(zv, V::sub(V::set1(1.f), sz), V::set1(1.f)))));
            g = V::mul(g, V::mul(zv, sz));
          }
          V::store(gs + i * W, g);
        }
        {  // Recompute the chunk forward from its checkpoint; dC_t = sum_d g_t h_t needs only this pass.
          R h[NA];
          const float* ckb = p.ck + (bi * p.nchunks + c) * N * d + d0;
          for (int64_t n = 0; n < N; ++n) {
            h[n] = V::loadm(ckb + n * d, m);
            V::store(a2s + n * W, V::loadm(p.A2 + n * d + d0, m));
            V::store(ats + n * W, V::loadm(p.At + n * d + d0, m));
          }
          for (int64_t i = 0; i < len; ++i) {
            const int64_t t = t0 + i;
            const R dt = V::load(dts + i * W);
            const R du = V::load(dus + i * W);
            const R g = V::load(gs + i * W);
            const float* Bt = Bb + t * N;
            const float* Ct = Cb + t * N;
            float* abi = ab + i * N * W;
            float* hsi = hs + i * N * W;
            R y = V::zero(), y1 = V::zero();
            Tree16 gh;
#pragma GCC unroll 16
            for (int64_t n = 0; n < N; ++n) {
              const R a = V::exp2(V::mul(dt, V::load(a2s + n * W)));
              V::store(abi + n * W, a);
              // abar * h_{t-1} is kept for the adjoint's lambda * abar * h_{t-1}: one product, not two there.
              const R ah = V::mul(a, h[n]);
              V::store(hsi + n * W, ah);
              h[n] = V::fmadd(du, V::set1(Bt[n]), ah);
              if constexpr (kTree) {
                gh.push(n, V::mul(g, h[n]));
              } else {
                float* dCi = dCv + (i * N + n) * W;
                V::store(dCi, V::fmadd(g, h[n], V::load(dCi)));
              }
              if (zb) {
                if (n & 1)
                  y1 = V::fmadd(h[n], V::set1(Ct[n]), y1);
                else
                  y = V::fmadd(h[n], V::set1(Ct[n]), y);
              }
            }
            if constexpr (kTree) {
              float* row = dCp + t * 16;
              V::store(row, V::add(V::load(row), gh.out));
            }
            if (zb) {
              const int64_t off = t * d + d0;
              y = V::fmadd(Dv, V::loadm(ub + off, m), V::add(y, y1));
              V::storem(dzb + off, V::mul(V::load(qs + i * W), y), m);
            }
          }
        }
        // Reverse adjoint sweep: lambda_t = g_t*C_t + abar_{t+1}*lambda_{t+1}.
        // The adjoint carry stays in registers; dA accumulates in L1 scratch (both would spill).
        R car[NA];
        for (int64_t n = 0; n < N; ++n) car[n] = V::load(carry + (j * N + n) * W);
        float* dAj = dAacc + j * N * W;
        R dD = V::load(dDacc + j * W);
        R dbias = V::load(dbacc + j * W);
        for (int64_t i = len - 1; i >= 0; --i) {
          const int64_t t = t0 + i, off = t * d + d0;
          const R uv = V::loadm(ub + off, m);
          const R dt = V::load(dts + i * W);
          const R du = V::load(dus + i * W);
          const R g = V::load(gs + i * W);
          dD = V::fmadd(g, uv, dD);
          const float* Bt = Bb + t * N;
          const float* Ct = Cb + t * N;
          const float* abi = ab + i * N * W;
          const float* ahprev = hs + i * N * W;
          R sB = V::zero(), sA = V::zero(), sB1 = V::zero(), sA1 = V::zero();
          Tree16 lb;
#pragma GCC unroll 16
          for (int64_t n = 0; n < N; ++n) {
            const R lam = V::fmadd(g, V::set1(Ct[n]), car[n]);
            const R a = V::load(abi + n * W);
            const R r = V::mul(lam, V::load(ahprev + n * W));  // lambda * abar * h_{t-1}
            V::store(dAj + n * W, V::fmadd(r, dt, V::load(dAj + n * W)));
            // Two partial sums each halve the dependent FMA chains of sA, sB.
            if (n & 1) {
              sA1 = V::fmadd(r, V::load(ats + n * W), sA1);
              sB1 = V::fmadd(lam, V::set1(Bt[n]), sB1);
            } else {
              sA = V::fmadd(r, V::load(ats + n * W), sA);
              sB = V::fmadd(lam, V::set1(Bt[n]), sB);
            }
            if constexpr (kTree) {
              lb.push(n, V::mul(lam, du));
            } else {
              float* dBi = dBv + (i * N + n) * W;
              V::store(dBi, V::fmadd(lam, du, V::load(dBi)));
            }
            car[n] = V::mul(a, lam);
          }
          if constexpr (kTree) {
            float* row = dBp + t * 16;
            V::store(row, V::add(V::load(row), lb.out));
          }
          sA = V::add(sA, sA1);
          sB = V::add(sB, sB1);
          V::storem(dub + off, V::fmadd(Dv, g, V::mul(dt, sB)), m);
          const R ddt = V::mul(V::fmadd(uv, sB, sA), V::load(sgs + i * W));
          dbias = V::add(dbias, ddt);
          V::storem(ddb + off, ddt, m);
        }
        for (int64_t n = 0; n < N; ++n) V::store(carry + (j * N + n) * W, car[n]);
        V::store(dDacc + j * W, dD);
        V::store(dbacc + j * W, dbias);
      }
      if (!kTree) {
        // dBv/dCv rows are (t, n)-ordered, the layout of dB/dC: reduce each W-lane row to a scalar.
        V::reduce_rows(dBv, len * N, dBp + t0 * N);
        V::reduce_rows(dCv, len * N, dCp + t0 * N);
      }
    }
    for (int64_t blk = blk0; blk < blk1; ++blk) {
      const int64_t d0 = blk * W, j = blk - blk0;
      const M m = V::mask(d - d0 < W ? d - d0 : W);
      for (int64_t n = 0; n < N; ++n)
        V::storem(p.dA_part + (bi * N + n) * d + d0, V::load(dAacc + (j * N + n) * W), m);
      V::storem(p.dD_part + bi * d + d0, V::load(dDacc + j * W), m);
      V::storem(p.dbias_part + bi * d + d0, V::load(dbacc + j * W), m);
    }
  }

  template <int NT>
  static void run(const corrmamba::ScanParams& p, int64_t item, float* ws, bool bwd) {
    if (bwd)
      backward<NT>(p, item, ws);
    else
      forward<NT>(p, item, ws);
  }

  static void dispatch(const corrmamba::ScanParams& p, int64_t item, float* ws, bool bwd) {
    switch (p.n) {
      case 16: run<16>(p, item, ws, bwd); break;
      case 8: run<8>(p, item, ws, bwd); break;
      case 4: run<4>(p, item, ws, bwd); break;
      default: run<0>(p, item, ws, bwd); break;
    }
  }
};
