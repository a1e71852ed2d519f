// The fused ops' kernels, written once in the vector vocabulary of simd.h (AVX-512) and simd_avx2.h (AVX2).
// ops.cpp includes this file twice, each time inside its own namespace under that ISA's target pragma, with
// the vocabulary's namespace in scope; the ops pick the copy for the CPU they run on. No include guard and no
// includes of its own, on purpose: it is text for ops.cpp only.

// Lanes c0.. of two fp32 partial sums into double arrays (the chunk partials summed in a fixed order later).
inline void store_pair(vf a, vf q, int64_t c0, int64_t C, double* s1, double* s2) {
  alignas(64) float fa[16], fq[16];
  st(fa, a, kFull);
  st(fq, q, kFull);
  for (int64_t i = 0; i < 16 && c0 + i < C; ++i) {
    s1[c0 + i] = fa[i];
    s2[c0 + i] = fq[i];
  }
}

// Per-set totals of the chunk partials part (B * nchunk, 2, C), chunks summed in order: (B, C) each.
inline void sum_chunks(const double* part, int64_t B, int64_t nchunk, int64_t C, double* t1, double* t2) {
  for (int64_t b = 0; b < B; ++b)
    for (int64_t c = 0; c < C; ++c) {
      double a = 0.0, q = 0.0;
      for (int64_t ch = 0; ch < nchunk; ++ch) {
        a += part[(b * nchunk + ch) * 2 * C + c];
        q += part[(b * nchunk + ch) * 2 * C + C + c];
      }
      t1[b * C + c] = a;
      t2[b * C + c] = q;
    }
}

// Per-set, per-channel sums of x and x^2 over rows [r0, r1) of one set, in fp32 lanes, into double.
template <typename T>
void chunk_sums(const T* x, int64_t r0, int64_t r1, int64_t C, double* s1, double* s2) {
  // Rows outer, kV vectors of channels (a quarter of the register file: 128 channels on AVX-512, 32 on AVX2)
  // of accumulators inner: independent add chains and sequential reads. Each lane still sums its rows in row
  // order, so the partials do not depend on kV or on the ISA.
  constexpr int64_t kV = kVfRegs / 4;
  for (int64_t cb = 0; cb < C; cb += 16 * kV) {
    const int64_t nv = std::min<int64_t>(kV, (C - cb + 15) / 16);
    vf a[kV], q[kV];
    vm m[kV];
    for (int64_t v = 0; v < kV; ++v) {
      a[v] = q[v] = vzero();
      m[v] = v < nv ? tail(C - cb - 16 * v) : (vm)0;
    }
    for (int64_t r = r0; r < r1; ++r) {
      const T* row = x + r * C + cb;
      for (int64_t v = 0; v < nv; ++v) {
        const vf e = ld(row + 16 * v, m[v]);
        a[v] = vadd(a[v], e);
        q[v] = vfma(e, e, q[v]);
      }
    }
    for (int64_t v = 0; v < nv; ++v) store_pair(a[v], q[v], cb + 16 * v, C, s1, s2);
  }
}

// Per-set mean and variance (B, C) from chunk partials part (B * nchunk, 2, C) of sums and sums of squares
// over each set's len[b] valid rows. The totals go after the partials (callers allocate 2 * B * C doubles more).
inline void finish_moments(double* part, const int64_t* len, int64_t B, int64_t nchunk, int64_t C, float* mean,
                           float* var) {
  double* tot = part + B * nchunk * 2 * C;
  sum_chunks(part, B, nchunk, C, tot, tot + B * C);
  for (int64_t b = 0; b < B; ++b) {
    const double cnt = len[b] > 1 ? static_cast<double>(len[b]) : 1.0;
    for (int64_t c = 0; c < C; ++c) {
      const double mu = tot[b * C + c] / cnt;
      const double v = tot[B * C + b * C + c] / cnt - mu * mu;
      mean[b * C + c] = static_cast<float>(mu);
      var[b * C + c] = static_cast<float>(v > 0.0 ? v : 0.0);
    }
  }
}

template <typename T>
void moments_impl(const T* x, const int64_t* len, int64_t B, int64_t N, int64_t C, double* part, float* mean,
                  float* var) {
  const int64_t nchunk = (N + kChunk - 1) / kChunk;
  corrmamba::parallel_for(0, B * nchunk, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t w = lo; w < hi; ++w) {
      const int64_t b = w / nchunk, r0 = (w % nchunk) * kChunk;
      const int64_t r1 = r0 + kChunk < len[b] ? r0 + kChunk : len[b];
      chunk_sums(x + b * N * C, r0, r1 > r0 ? r1 : r0, C, part + w * 2 * C, part + w * 2 * C + C);
    }
  });
  finish_moments(part, len, B, nchunk, C, mean, var);
}

// y = relu(x * a[b] + s[b]) for every row (padded rows too: finite, masked downstream).
template <typename T, typename U>
void affine_relu_impl(const T* x, const float* a, const float* s, int64_t B, int64_t N, int64_t C, U* y) {
  corrmamba::parallel_for(0, B * N, 64, [&](int64_t lo, int64_t hi) {
    for (int64_t r = lo; r < hi; ++r) {
      const float* ab = a + (r / N) * C;
      const float* sb = s + (r / N) * C;
      for (int64_t c0 = 0; c0 < C; c0 += 16) {
        const vm m = tail(C - c0);
        st(y + r * C + c0, affine_relu(ld(x + r * C + c0, m), ld(ab + c0, m), ld(sb + c0, m)), m);
      }
    }
  });
}

// yᵀ = relu(x a[b] + s[b])ᵀ per set into y (B, C, np), columns N..np zero: the fp32 DiffPool GEMM's per-set
// operand hᵀ in one pass (before, norm_act wrote h, then a zero fill and torch's transposed copy made hᵀ). Blocks
// of 16 points x 16 channels go through a small tile: rows in as norm_act applies them, columns out.
inline void affine_relu_t_impl(const float* x, const float* a, const float* s, int64_t B, int64_t N, int64_t C,
                               int64_t np, float* y) {
  const int64_t pb = np / 16, cb = (C + 15) / 16;
  corrmamba::parallel_for(0, B * pb, 4, [&](int64_t lo, int64_t hi) {
    alignas(64) float tile[16][16];
    for (int64_t w = lo; w < hi; ++w) {
      const int64_t b = w / pb, n0 = (w % pb) * 16;
      for (int64_t j = 0; j < cb; ++j) {
        const int64_t c0 = j * 16;
        const vm m = tail(C - c0);
        const vf av = ld(a + b * C + c0, m), sv = ld(s + b * C + c0, m);
        for (int64_t i = 0; i < 16; ++i)
          st(tile[i], n0 + i < N ? affine_relu(ld(x + (b * N + n0 + i) * C + c0, m), av, sv) : vzero(), kFull);
        for (int64_t c = 0; c < 16 && c0 + c < C; ++c) {
          alignas(64) float col[16];
          for (int64_t i = 0; i < 16; ++i) col[i] = tile[i][c];
          st(y + (b * C + c0 + c) * np + n0, ld(col, kFull), kFull);
        }
      }
    }
  });
}

template <typename T, typename U>
void row_affine_relu_impl(const T* x, const float* sc, const float* sh, int64_t B, int64_t R, int64_t C, U* y) {
  corrmamba::parallel_for(0, B * R, 64, [&](int64_t lo, int64_t hi) {
    const vf zero = vzero();
    for (int64_t r = lo; r < hi; ++r) {
      const vf a = vset(sc[r % R]), b = vset(sh[r % R]);
      for (int64_t c0 = 0; c0 < C; c0 += 16) {
        const vm m = tail(C - c0);
        st(y + r * C + c0, vmax(vfma(ld(x + r * C + c0, m), a, b), zero), m);
      }
    }
  });
}

// Where y = relu(x af + sf) > 0, recomputed from x by the forward's own affine_relu (the same predicate as
// reading y back, without its pass over memory).
inline vm relu_on(vf xv, vf af, vf sf, vm m) {
  return vgt(m, affine_relu(xv, af, sf), vzero());
}

// Backward of y = relu(a x + s), per-set sums over ALL rows of one chunk: G1 = sum g, G2 = sum g x, where
// g = gy * [y > 0] (padded rows count: their y depends on a and s like any other row); af, sf: the set's a, s.
template <typename T>
void grad_chunk_sums(const float* gy, const T* x, const float* af, const float* sf, int64_t r0, int64_t r1,
                     int64_t C, double* s1, double* s2) {
  const vf zero = vzero();
  for (int64_t c0 = 0; c0 < C; c0 += 16) {
    const vm m = tail(C - c0);
    const vf av = ld(af + c0, m), sv = ld(sf + c0, m);
    vf a = zero, q = zero;
    for (int64_t r = r0; r < r1; ++r) {
      const vf xv = ld(x + r * C + c0, m);
      const vf g = vmaskz(relu_on(xv, av, sv, m), ld(gy + r * C + c0, m));
      a = vadd(a, g);
      q = vfma(g, xv, q);
    }
    store_pair(a, q, c0, C, s1, s2);
  }
}

template <typename T>
void grad_sums_impl(const float* gy, const T* x, const float* af, const float* sf, int64_t B, int64_t N, int64_t C,
                    double* part, float* G1, float* G2) {
  const int64_t nchunk = (N + kChunk - 1) / kChunk;
  corrmamba::parallel_for(0, B * nchunk, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t w = lo; w < hi; ++w) {
      const int64_t b = w / nchunk, r0 = (w % nchunk) * kChunk;
      const int64_t r1 = r0 + kChunk < N ? r0 + kChunk : N;
      const int64_t off = b * N * C;
      grad_chunk_sums(gy + off, x + off, af + b * C, sf + b * C, r0, r1, C, part + w * 2 * C,
                      part + w * 2 * C + C);
    }
  });
  double* tot = part + B * nchunk * 2 * C;
  sum_chunks(part, B, nchunk, C, tot, tot + B * C);
  for (int64_t i = 0; i < B * C; ++i) {
    G1[i] = static_cast<float>(tot[i]);
    G2[i] = static_cast<float>(tot[B * C + i]);
  }
}

// dx = g a[b] + [row valid] (alpha[b] + beta[b] x): the direct path plus the paths through the set's moments.
template <typename T>
void grad_x_impl(const float* gy, const T* x, const float* a, const float* s, const float* al, const float* be,
                 const int64_t* len, int64_t B, int64_t N, int64_t C, float* dx) {
  corrmamba::parallel_for(0, B * N, 64, [&](int64_t lo, int64_t hi) {
    for (int64_t r = lo; r < hi; ++r) {
      const int64_t b = r / N;
      const bool valid = r % N < len[b];
      for (int64_t c0 = 0; c0 < C; c0 += 16) {
        const vm m = tail(C - c0);
        const vf xv = ld(x + r * C + c0, m), av = ld(a + b * C + c0, m);
        const vm on = relu_on(xv, av, ld(s + b * C + c0, m), m);
        vf v = vmul(vmaskz(on, ld(gy + r * C + c0, m)), av);
        if (valid) v = vadd(v, vfma(ld(be + b * C + c0, m), xv, ld(al + b * C + c0, m)));
        st(dx + r * C + c0, v, m);
      }
    }
  });
}

template <typename T>
void group_impl(const T* f, const int64_t* nb, int64_t B, int64_t N, int64_t C, int64_t k, int64_t* out) {
  corrmamba::parallel_for(0, B * N, 64, [&](int64_t lo, int64_t hi) {
    float dist[kMaxK];
    int64_t idx[kMaxK];
    for (int64_t r = lo; r < hi; ++r) {
      const T* anchor = f + r * C;
      const T* set = f + (r / N) * N * C;
      // All distances first (independent, so the CPU overlaps them), then the sort.
      float dall[kMaxK];
      for (int64_t j = 0; j < k; ++j) {
        const T* other = set + nb[r * k + j] * C;
        vf acc0 = vzero(), acc1 = vzero();
        int64_t c0 = 0;
        for (; c0 + 32 <= C; c0 += 32) {
          const vf d0 = vsub(ld(other + c0, kFull), ld(anchor + c0, kFull));
          const vf d1 = vsub(ld(other + c0 + 16, kFull), ld(anchor + c0 + 16, kFull));
          acc0 = vfma(d0, d0, acc0);
          acc1 = vfma(d1, d1, acc1);
        }
        for (; c0 < C; c0 += 16) {
          const vm m = tail(C - c0);
          const vf d = vsub(ld(other + c0, m), ld(anchor + c0, m));
          acc0 = vfma(d, d, acc0);
        }
        dall[j] = vsum(vadd(acc0, acc1));
      }
      for (int64_t j = 0; j < k; ++j) {
        const int64_t n = nb[r * k + j];
        // Stable insertion by distance: ties keep the kNN order.
        const float dj = dall[j];
        int64_t p = j;
        while (p > 0 && dist[p - 1] > dj) {
          dist[p] = dist[p - 1];
          idx[p] = idx[p - 1];
          --p;
        }
        dist[p] = dj;
        idx[p] = n;
      }
      for (int64_t j = 0; j < k; ++j) out[r * k + j] = idx[j];
    }
  });
}

template <typename T>
void edges_impl(const T* A, const T* Q, const int64_t* gi, int64_t B, int64_t N, int64_t C, int64_t G, int64_t P,
                T* out) {
  corrmamba::parallel_for(0, B * N, 64, [&](int64_t lo, int64_t hi) {
    const vf zero = vzero();
    for (int64_t r = lo; r < hi; ++r) {
      const T* qset = Q + (r / N) * N * P * C;
      for (int64_t g = 0; g < G; ++g) {
        const int64_t* js = gi + (r * G + g) * P;
        for (int64_t c0 = 0; c0 < C; c0 += 16) {
          const vm m = tail(C - c0);
          vf acc = ld(A + r * C + c0, m);
          for (int64_t p = 0; p < P; ++p) acc = vsub(acc, ld(qset + (js[p] * P + p) * C + c0, m));
          st(out + (r * G + g) * C + c0, vmax(acc, zero), m);
        }
      }
    }
  });
}

// Causal depthwise conv at step t of one set (rows sl apart), channels c0..c0+15: bias + sum_j w_j x_{t-K+1+j}.
template <typename T>
inline vf conv_pre(const T* xs, int64_t sl, const float* w, const float* bias, int64_t t, int64_t K,
                       int64_t D, int64_t c0, vm m) {
  vf acc = ld(bias + c0, m);
  for (int64_t j = 0; j < K; ++j) {
    const int64_t src = t - (K - 1) + j;
    if (src >= 0) acc = vfma(ld(xs + src * sl + c0, m), ld(w + j * D + c0, m), acc);
  }
  return acc;
}

template <typename T>
void conv_silu_impl(const T* x, int64_t sb, int64_t sl, const float* w, const float* bias, int64_t B, int64_t L,
                    int64_t D, int64_t K, float* y) {
  corrmamba::parallel_for(0, B * L, 64, [&](int64_t lo, int64_t hi) {
    for (int64_t r = lo; r < hi; ++r) {
      const int64_t b = r / L, t = r % L;
      for (int64_t c0 = 0; c0 < D; c0 += 16) {
        const vm m = tail(D - c0);
        const vf acc = conv_pre(x + b * sb, sl, w, bias, t, K, D, c0, m);
        st(y + r * D + c0, vmul(acc, sigmoid_ps(acc)), m);
      }
    }
  });
}

// Backward of conv_silu. Pass 1 (per row): dpre = gy * silu'(pre), pre recomputed. Pass 2 (fixed chunks of
// rows, so the weight gradients do not depend on the thread count): dx_s = sum_j w_j dpre_{s+K-1-j} within the
// set, and per-chunk partials of dw_j = sum_t x_{t-K+1+j} dpre_t and db = sum_t dpre_t.
template <typename T>
void conv_silu_grad_impl(const float* gy, const T* x, int64_t sb, int64_t sl, const float* w, const float* bias,
                         int64_t B, int64_t L, int64_t D, int64_t K, float* dpre, float* dx, float* part) {
  corrmamba::parallel_for(0, B * L, 64, [&](int64_t lo, int64_t hi) {
    const vf one = vset(1.f);
    for (int64_t r = lo; r < hi; ++r) {
      const int64_t b = r / L, t = r % L;
      for (int64_t c0 = 0; c0 < D; c0 += 16) {
        const vm m = tail(D - c0);
        const vf acc = conv_pre(x + b * sb, sl, w, bias, t, K, D, c0, m);
        const vf sig = sigmoid_ps(acc);
        // silu'(p) = s (1 + p (1 - s))
        const vf d = vmul(sig, vfma(acc, vsub(one, sig), one));
        st(dpre + r * D + c0, vmul(ld(gy + r * D + c0, m), d), m);
      }
    }
  });
  const int64_t nchunk = (B * L + kChunk - 1) / kChunk;
  corrmamba::parallel_for(0, nchunk, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t ch = lo; ch < hi; ++ch) {
      float* pw = part + ch * (K + 1) * D;  // (K + 1, D): dw rows, then db
      for (int64_t i = 0; i < (K + 1) * D; ++i) pw[i] = 0.f;
      const int64_t r1 = (ch + 1) * kChunk < B * L ? (ch + 1) * kChunk : B * L;
      for (int64_t r = ch * kChunk; r < r1; ++r) {
        const int64_t b = r / L, t = r % L;
        for (int64_t c0 = 0; c0 < D; c0 += 16) {
          const vm m = tail(D - c0);
          const vf g = ld(dpre + r * D + c0, m);
          vf acc = vzero();
          for (int64_t j = 0; j < K; ++j) {
            const int64_t src = t - (K - 1) + j;  // input feeding output t through tap j
            if (src >= 0)
              st(pw + j * D + c0, vfma(ld(x + b * sb + src * sl + c0, m), g, ld(pw + j * D + c0, m)), m);
            const int64_t dst = t + (K - 1) - j;  // output that input t feeds through tap j
            if (dst < L) acc = vfma(ld(w + j * D + c0, m), ld(dpre + (b * L + dst) * D + c0, m), acc);
          }
          st(pw + K * D + c0, vadd(ld(pw + K * D + c0, m), g), m);
          st(dx + r * D + c0, acc, m);
        }
      }
    }
  });
}

// a + b (+ bias over the last axis) into fp32, b in fp32 or bf16: the residual stream stays fp32 while
// the GEMMs that feed it run in bf16 (PyTorch's mixed-dtype add is a slow generic loop).
template <typename T>
void add_impl(const float* a, const T* b, const float* bias, const float* scale, int64_t N, int64_t rows,
              int64_t C, float* y, const int64_t* b_rows = nullptr) {
  corrmamba::parallel_for(0, rows, 64, [&](int64_t lo, int64_t hi) {
    for (int64_t r = lo; r < hi; ++r)
      for (int64_t c0 = 0; c0 < C; c0 += 16) {
        const vm m = tail(C - c0);
        const int64_t rb = b_rows ? (r / N) * N + b_rows[r] : r;  // the branch's row (same set)
        vf bv = ld(b + rb * C + c0, m);
        if (scale) bv = vmul(bv, ld(scale + (r / N) * C + c0, m));
        vf v = vadd(ld(a + r * C + c0, m), bv);
        if (bias) v = vadd(v, ld(bias + c0, m));
        st(y + r * C + c0, v, m);
      }
  });
}

// fp32 <-> bf16 of a (B, L, D) tensor whose rows may be strided (a column slice), into contiguous rows.
template <typename T, typename U>
void cast_impl(const T* x, int64_t sb, int64_t sl, int64_t B, int64_t L, int64_t D, U* y) {
  corrmamba::parallel_for(0, B * L, 256, [&](int64_t lo, int64_t hi) {
    for (int64_t r = lo; r < hi; ++r) {
      const T* xr = x + (r / L) * sb + (r % L) * sl;
      for (int64_t c0 = 0; c0 < D; c0 += 16) {
        const vm m = tail(D - c0);
        st(y + r * D + c0, ld(xr + c0, m), m);
      }
    }
  });
}

// layer_geometry's w = relu(tanh(logit)) over n values: tanh x = (1 - e^-2x) / (1 + e^-2x) for x > 0, 0 below,
// NaN kept.
void inlier_weights_impl(const float* lp, float* wp, int64_t n) {
  for (int64_t i = 0; i < n; i += 16) {
    const vm m = tail(n - i);
    const vf v = ld(lp + i, m);
    const vf e = exp_ps(vmul(v, vset(-2.f)));
    const vf t = vdiv(vsub(vset(1.f), e), vadd(vset(1.f), e));
    const vm pos = vgt(m, v, vzero());
    const vm nan = visnan(v);
    st(wp + i, vblend(vblend(vzero(), pos, t), nan, v), m);
  }
}

// CSLB's scores sigmoid(s) of the score head's output (bf16 or fp32, n values), by sigmoid_ps.
template <class T>
void sigmoid_impl(const T* sp, float* out, int64_t n) {
  for (int64_t i = 0; i < n; i += 16) {
    const vm m = tail(n - i);
    st(out + i, sigmoid_ps(ld(sp + i, m)), m);
  }
}

// ---------------------------------------------------------------------------------------------- fp32 GEMM
// y = pre(x) Wᵀ + bias (+ add) in fp32 (linear_f32), with wt = Wᵀ (K, np) zero-padded to np, a multiple of 16.
// Where a BLAS call would be followed by passes over its output (the bias broadcast that addmm copies in
// first, a residual add, the next norm unit's moments) and preceded by one (the norm unit's affine + ReLU),
// all of them happen here while a block is in registers or L1, on the kernels' team.
// Micro-blocks of kGemmRows rows x kGemmVecs 16-lane vectors of accumulators: 4 x 4 on AVX-512 (21 of its
// 32 registers), the classic 6 x 16 on AVX2 (12 ymm accumulators, 2 for W, 1 for the broadcast).
constexpr int kGemmRows = kVfRegs >= 32 ? 4 : 6;
constexpr int kGemmVecs = kVfRegs >= 32 ? 4 : 1;

// acc = rows a[0..R) (row stride sa; rows past `rows` repeat row 0 and are not stored) times NV vectors of
// the strip at w (row stride np), K steps, added to acc's sums so far with `resume` (else from zero). Each
// output sums its products in k order, one fma each, however K is split into calls. Its loop needs every
// vector register and most general ones: it is not inlined (inlined into the epilogue's code, GCC spilled an
// accumulator and the row pointers inside it, at half the speed) and it sums into locals, copied to acc at the
// end (stores through acc could alias a and w, and were made every step).
template <int R, int NV>
__attribute__((noinline)) void gemm_block(const float* a, int64_t sa, int rows, const float* w, int64_t np,
                                          int64_t K, bool resume, vf (&acc)[R][NV]) {
  const float* p[R];
  vf c[R][NV];
#pragma GCC unroll 8
  for (int i = 0; i < R; ++i) {
    p[i] = a + (i < rows ? i : 0) * sa;
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) c[i][v] = resume ? acc[i][v] : vzero();
  }
  for (int64_t k = 0; k < K; ++k, w += np) {
    vf wv[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) wv[v] = ld(w + 16 * v, kFull);
#pragma GCC unroll 8
    for (int i = 0; i < R; ++i) {
      const vf b = vset(p[i][k]);
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) c[i][v] = vfma(b, wv[v], c[i][v]);
    }
  }
#pragma GCC unroll 8
  for (int i = 0; i < R; ++i)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) acc[i][v] = c[i][v];
}

// K steps per pass over a strip: a micro-block's rows of them (6 x 256 floats on AVX2) stay in L1 with the
// strip's rows, which the tile's micro-blocks read in turn. Without the split, St·f at N = 2000 (K = 2000)
// ran at 59 GFLOP/s on one thread against 76 with it; the other shapes of a forward are unchanged.
template <int NV>
constexpr int64_t kGemmKc = 256 / NV;

// Columns [c0, c0 + 16 NV) of a tile's rows, y and add at its first row (row stride n), rb at its first row's
// value, from its A operand a (row stride sa) and its set's W strip columns, with the epilogue; with mom, the
// per-lane sums of the stored values and their squares over the tile's first mom_rows rows (in row order, as
// chunk_sums adds them) into the tile's partials mom (2, n), as moments_impl's chunks store theirs.
template <int R, int NV>
void gemm_strip(const GemmF32Args& g, const float* a, int64_t sa, const float* wt, float* y, const float* add,
                const float* rb, int64_t rows, int64_t c0, double* mom, int64_t mom_rows) {
  const int64_t blocks = (rows + R - 1) / R;
  vf acc[(kGemmTile + R - 1) / R][R][NV];
  for (int64_t k0 = 0; k0 < g.K; k0 += kGemmKc<NV>) {
    const int64_t kc = std::min<int64_t>(kGemmKc<NV>, g.K - k0);
    for (int64_t j = 0; j < blocks; ++j) {
      const int rr = static_cast<int>(std::min<int64_t>(R, rows - j * R));
      gemm_block<R, NV>(a + j * R * sa + k0, sa, rr, wt + k0 * g.np + c0, g.np, kc, k0 > 0, acc[j]);
    }
  }
  vf s1[NV], s2[NV];
  for (int v = 0; v < NV; ++v) s1[v] = s2[v] = vzero();
  for (int64_t j = 0; j < blocks; ++j) {
    const int64_t i0 = j * R;
    const int rr = static_cast<int>(std::min<int64_t>(R, rows - i0));
#pragma GCC unroll 8
    for (int i = 0; i < R; ++i) {
      if (i >= rr) break;
      const int64_t o = (i0 + i) * g.n;
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) {
        const int64_t c = c0 + 16 * v;
        if (c >= g.n) break;
        const vm m = tail(g.n - c);
        vf val = acc[j][i][v];
        if (g.bias != nullptr) val = vadd(val, ld(g.bias + c, m));
        if (rb != nullptr) val = vadd(val, vset(rb[i0 + i]));
        if (add != nullptr) val = vadd(val, ld(add + o + c, m));
        st(y + o + c, val, m);
        if (mom != nullptr && i0 + i < mom_rows) {  // lanes past n add nothing that is kept
          s1[v] = vadd(s1[v], val);
          s2[v] = vfma(val, val, s2[v]);
        }
      }
    }
  }
  if (mom != nullptr)
    for (int v = 0; v < NV && c0 + 16 * v < g.n; ++v) store_pair(s1[v], s2[v], c0 + 16 * v, g.n, mom, mom + g.n);
}

// The widest strip that fits the columns left, NV vectors or fewer; returns the columns done.
template <int NV>
int64_t gemm_strip_fit(const GemmF32Args& g, const float* a, int64_t sa, const float* wt, float* y,
                       const float* add, const float* rb, int64_t rows, int64_t c0, double* mom, int64_t mom_rows) {
  if constexpr (NV > 1) {
    if ((g.np - c0) / 16 < NV) return gemm_strip_fit<NV - 1>(g, a, sa, wt, y, add, rb, rows, c0, mom, mom_rows);
  }
  gemm_strip<kGemmRows, NV>(g, a, sa, wt, y, add, rb, rows, c0, mom, mom_rows);
  return 16 * NV;
}

// Rows [t0, t0 + rows) of set b: their A operand (x's rows, or relu(x a + s) staged into stage, rows x K
// floats, when the prologue is on), then every strip of the set's W over them (a strip stays in L1 for the
// tile).
inline void gemm_tile(const GemmF32Args& g, int64_t b, int64_t t0, int64_t rows, float* stage, double* mom,
                      int64_t mom_rows) {
  const float* x = g.x + b * g.x_set + t0 * g.sx;
  const float* a = x;
  int64_t sa = g.sx;
  if (g.pre_a != nullptr) {
    const float* pa = g.pre_a + b * g.K;
    const float* ps = g.pre_s + b * g.K;
    for (int64_t i = 0; i < rows; ++i)
      for (int64_t c0 = 0; c0 < g.K; c0 += 16) {
        const vm m = tail(g.K - c0);
        st(stage + i * g.K + c0, affine_relu(ld(x + i * g.sx + c0, m), ld(pa + c0, m), ld(ps + c0, m)), m);
      }
    a = stage;
    sa = g.K;
  }
  const int64_t o = (b * g.rows_per_set + t0) * g.n;
  const float* wt = g.wt + b * g.w_set;
  const float* add = g.add != nullptr ? g.add + o : nullptr;
  const float* rb = g.row_bias != nullptr ? g.row_bias + t0 : nullptr;
  for (int64_t c0 = 0; c0 < g.np;)
    c0 += gemm_strip_fit<kGemmVecs>(g, a, sa, wt, g.y + o, add, rb, rows, c0, mom, mom_rows);
}

// Rows per task without moments (whose partials are laid out by kGemmTile): tiles of at most kGemmTile rows cut
// evenly, and few tasks made a multiple of the threads. The order-aware block's 500-row products in 11 tiles
// of 48 gave one of two threads 288 rows and the other 212; N = 64 a tile of 48 rows and one of 16. Each
// output's sum is the same however the rows are cut.
inline int64_t gemm_tile_rows(int64_t sets, int64_t per) {
  int64_t t = (per + kGemmTile - 1) / kGemmTile;
  const int64_t threads = corrmamba::pool_threads();
  if (sets * t < 8 * threads)
    while ((sets * t) % threads != 0) ++t;
  const int64_t blocks = (per + kGemmRows - 1) / kGemmRows;
  return kGemmRows * ((blocks + t - 1) / t);
}

// The whole product: tiles of T rows within each set (tile t of set b covers its rows [t T, (t + 1) T)), run
// on the team; with mom_part ((sets * tiles, 2, n) doubles, plus 2 * sets * n), the per-set moments of
// the output over the first len[b] rows of each set into mean, var (sets, n), tiles summed in order, so they do
// not depend on the thread count or on how the rows are split. With cols, each output row becomes its softmax
// over its set's first cols[b] columns (softmax_row, the others 0) while the tile is still in L2: the separate
// pass read the whole map back (the order-aware block's two (N, 500) maps at N = 2000: ~1.5 ms each).
inline void linear_f32_impl(const GemmF32Args& g, int64_t sets, const int64_t* len, double* mom_part, float* mean,
                            float* var, const int64_t* cols) {
  const int64_t per = g.rows_per_set;
  const int64_t T = mom_part != nullptr ? kGemmTile : gemm_tile_rows(sets, per), tiles = (per + T - 1) / T;
  // ~64k multiply-adds per grain: small products stay on one thread.
  const int64_t work = T * g.K * g.np;
  const int64_t grain = std::max<int64_t>(1, 65536 / std::max<int64_t>(1, work));
  corrmamba::parallel_for(0, sets * tiles, grain, [&](int64_t lo, int64_t hi) {
    float* stage = g.pre_a != nullptr ? static_cast<float*>(std::aligned_alloc(64, kGemmTile * g.K * 4 + 64)) : nullptr;
    for (int64_t w = lo; w < hi; ++w) {
      const int64_t b = w / tiles, t0 = (w % tiles) * T;
      const int64_t rows = std::min<int64_t>(T, per - t0);
      const int64_t counted = std::max<int64_t>(0, std::min<int64_t>(rows, len != nullptr ? len[b] - t0 : rows));
      gemm_tile(g, b, t0, rows, stage, mom_part != nullptr ? mom_part + w * 2 * g.n : nullptr, counted);
      if (cols != nullptr)
        for (int64_t i = 0; i < rows; ++i) {
          float* row = g.y + (b * per + t0 + i) * g.n;
          softmax_row(row, cols[b], g.n, row);
        }
    }
    std::free(stage);
  });
  if (mom_part != nullptr) finish_moments(mom_part, len, sets, tiles, g.n, mean, var);
}
