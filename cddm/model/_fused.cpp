// The served students' DDIM sampler as one native call (cddm.model.fused).
//
// Why: at serving sizes the H = 16 denoiser is ~1,150 tiny torch ops per call,
// so its time is dispatch, not arithmetic. Here every sequence (agent x sample)
// is one SIMD lane: 8 sequences go through all K steps and all layers together,
// laid out [token][feature][lane], so every operation - the linears, the 12 x 12
// attention per head, softmax, layer norm, the gates, the DDIM update - is plain
// lane-parallel arithmetic with no horizontal reductions and no padding of keys.
// A group's working set (~60 KB) stays in L1/L2 for the whole sampling loop.
//
// The math is InferencePlan's (cddm/model/inference.py), in fp32:
//   x = (W0 z + b0) * g0 + s0 + pos
//   3 x post-norm encoder layer: x = LN(x + Wo attn(Wqkv x)); x = LN(x + W2 relu(W1 x))
//   head: ConcatSquash D -> H1 -> H2 -> 2 with leaky ReLU (slope 0.01) between
//   z = c_z z + c_v v per step
// with g = sigmoid(cond_f[row] + cond_t[step]) (gates) and s = cond_f + cond_t
// (shifts) for every ConcatSquash layer, computed once per (row, step).
//
// The embedding is affine in z with a per-(row, step) diagonal gate, and the first
// layer reads it before any nonlinearity, so its QKV product folds through it:
//   Wqkv x[t] + bqkv = M z[t] + c + Wqkv pos[t],
//   M = Wqkv diag(g0) W0 [3D, 2], c = bqkv + Wqkv (b0 * g0 + s0) [3D] per (row, step),
// which replaces the first layer's 3D x D product per token (a fifth of the
// denoiser's arithmetic) by 2 FMAs per output; M and c cost one small product per
// (row, step), shared by the row's N samples.
//
// Built at install (setup.py, optional: without a compiler the service falls
// back to the PyTorch path). target_clones compiles the hot function for
// x86-64-v4 (AVX-512), x86-64-v3 (AVX2 + FMA) and a baseline, picked at load.
// The Python wrapper (cddm/model/fused.py) checks every shape, dtype and
// contiguity before it hands pointers here; this file trusts them.

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <new>
#include <vector>

namespace {

#include "_lanes.h"

constexpr int kMaxLayers = 8;
constexpr int kMaxTokens = 64;

struct Layer {
  const float *qkv_w, *qkv_b, *out_w, *out_b, *ff1_w, *ff1_b, *ff2_w, *ff2_b;
  const float *n1_w, *n1_b, *n2_w, *n2_b;
  float eps1, eps2;
};

struct Net {
  int rows, samples, tokens, steps, d, heads, n_layers, h1, h2, d_ff;
  const float *noise, *cond_f, *cond_t, *c_z, *c_v;
  float *out;
  const float *w0, *b0, *pos;
  const float *pos_qkv, *qkv0_t;  // the fold: Wqkv pos [P, 3D], Wqkv^T [D, 3D] (layer 0)
  Layer layer[kMaxLayers];
  const float *wh[3], *bh[3];
  // optional: write world positions, origin [rows, 2] + dt * cumsum(z) over the horizon
  const float* origin;
  float dt;
};

// x = LN(x) over the d features of TB tokens from t0 (biased variance, as torch). The
// TB tokens' sums run side by side: each is a chain of d dependent adds (3-5 cycles
// each), and one token at a time left the FP units waiting on them; every token's sum
// still runs over its features in order.
template <int TB>
CDDM_INLINE void layer_norm_block(v8* x, int t0, int d, const float* w, const float* b,
                                  float eps) {
  const v8 inv_d = splat(1.0f / static_cast<float>(d));
  v8* xt[TB];
  v8 mean[TB], var[TB], rstd[TB];
  for (int i = 0; i < TB; i++) xt[i] = x + (t0 + i) * d, mean[i] = splat(0.0f);
  for (int o = 0; o < d; o++)
    for (int i = 0; i < TB; i++) mean[i] += xt[i][o];
  for (int i = 0; i < TB; i++) mean[i] *= inv_d, var[i] = splat(0.0f);
  for (int o = 0; o < d; o++)
    for (int i = 0; i < TB; i++) {
      const v8 c = xt[i][o] - mean[i];
      var[i] += c * c;
    }
  for (int i = 0; i < TB; i++) {
    const v8 v = var[i] * inv_d + splat(eps);
    for (int l = 0; l < kLanes; l++) rstd[i][l] = 1.0f / std::sqrt(v[l]);
  }
  for (int o = 0; o < d; o++) {
    const v8 wo = splat(w[o]), bo = splat(b[o]);
    for (int i = 0; i < TB; i++) xt[i][o] = (xt[i][o] - mean[i]) * rstd[i] * wo + bo;
  }
}

CDDM_INLINE void layer_norm(v8* x, int tokens, int d, const float* w, const float* b, float eps) {
  int t = 0;
  for (; t + 4 <= tokens; t += 4) layer_norm_block<4>(x, t, d, w, b, eps);
  for (; t < tokens; t++) layer_norm_block<1>(x, t, d, w, b, eps);
}

// att [tokens, d] = softmax(q k^T / sqrt(dh)) v per head, from qkv [tokens, 3d].
// The queries come pre-scaled by log2(e) / sqrt(dh) (folded into W_q and b_q when the
// plan is built), so q.k is the score in base 2 and the weights are 2^(s - max).
// DH > 0: the head width at compile time (query and output rows in registers);
// DH == 0: any width. Scores of 4 keys at a time keep 4 FMA chains in flight.
template <int DH>
CDDM_INLINE void attention(const v8* qkv, int tokens, int d, int heads, v8* att) {
  const int dh = DH > 0 ? DH : d / heads, stride = 3 * d;
  constexpr int R = DH > 0 ? DH : 1;
  v8 score[kMaxTokens];
  for (int h = 0; h < heads; h++) {
    const int qo = h * dh, ko = d + h * dh, vo = 2 * d + h * dh;
    for (int q = 0; q < tokens; q++) {
      const v8* qr = qkv + q * stride + qo;
      int k = 0;
      for (; k + 4 <= tokens; k += 4) {
        v8 s0 = {}, s1 = {}, s2 = {}, s3 = {};
        const v8* k0 = qkv + k * stride + ko;
        for (int c = 0; c < dh; c++) {
          const v8 qc = qr[c];
          s0 += qc * k0[c];
          s1 += qc * k0[stride + c];
          s2 += qc * k0[2 * stride + c];
          s3 += qc * k0[3 * stride + c];
        }
        score[k] = s0, score[k + 1] = s1, score[k + 2] = s2, score[k + 3] = s3;
      }
      for (; k < tokens; k++) {
        const v8* kr = qkv + k * stride + ko;
        v8 s = {};
        for (int c = 0; c < dh; c++) s += qr[c] * kr[c];
        score[k] = s;
      }
      v8 mx = score[0];
      for (k = 1; k < tokens; k++) mx = score[k] > mx ? score[k] : mx;
      v8 sum = {};
      for (k = 0; k < tokens; k++) {
        score[k] = vexp2(score[k] - mx);
        sum += score[k];
      }
      const v8 inv = splat(1.0f) / sum;
      v8* ar = att + q * d + h * dh;
      if constexpr (DH > 0) {
        v8 acc[R] = {};
        for (k = 0; k < tokens; k++) {
          const v8* vr = qkv + k * stride + vo;
          const v8 p = score[k];
          for (int c = 0; c < R; c++) acc[c] += p * vr[c];
        }
        for (int c = 0; c < R; c++) ar[c] = acc[c] * inv;
      } else {
        for (int c = 0; c < dh; c++) ar[c] = v8{};
        for (k = 0; k < tokens; k++) {
          const v8* vr = qkv + k * stride + vo;
          const v8 p = score[k];
          for (int c = 0; c < dh; c++) ar[c] += p * vr[c];
        }
        for (int c = 0; c < dh; c++) ar[c] *= inv;
      }
    }
  }
}

// x = x * g[off + o] + g[n_gate + off + o] (ConcatSquash gate and shift), leaky ReLU if asked.
CDDM_INLINE void gate_shift(v8* x, int tokens, int width, const v8* g, int off, int n_gate,
                            bool leaky) {
  for (int t = 0; t < tokens; t++)
    for (int o = 0; o < width; o++) {
      v8 y = x[t * width + o] * g[off + o] + g[n_gate + off + o];
      if (leaky) y = y > splat(0.0f) ? y : y * splat(0.01f);
      x[t * width + o] = y;
    }
}

CDDM_CLONES bool sample_all(const Net* net, const float* table, int n_cond, int n_tab) {
  const int P = net->tokens, D = net->d, F = net->d_ff, H1 = net->h1, H2 = net->h2;
  const int n_gate = D + H1 + H2 + 2;
  const long total = static_cast<long>(net->rows) * net->samples;
  const long groups = (total + kLanes - 1) / kLanes;
  const size_t n_buf = static_cast<size_t>(P) * (2 + D + 3 * D + D + F + H1 + H2 + 2) + n_tab;
  // 64-byte aligned scratch (operator new does not promise 32 for vector types everywhere)
  std::unique_ptr<void, decltype(&std::free)> mem(std::aligned_alloc(64, (n_buf * sizeof(v8) + 63) / 64 * 64),
                                                  &std::free);
  if (!mem) return false;
  v8* z = static_cast<v8*>(mem.get());
  v8* x = z + P * 2;
  v8* qkv = x + P * D;
  v8* tmp = qkv + P * 3 * D;
  v8* hid = tmp + P * D;
  v8* y1 = hid + P * F;
  v8* y2 = y1 + P * H1;
  v8* v = y2 + P * H2;
  v8* g = v + P * 2;
  for (long grp = 0; grp < groups; grp++) {
    long seq[kLanes], row[kLanes];
    for (int l = 0; l < kLanes; l++) {
      long n = grp * kLanes + l;
      seq[l] = n < total ? n : -1;
      row[l] = n < total ? n / net->samples : 0;
    }
    for (int e = 0; e < P * 2; e++)
      for (int l = 0; l < kLanes; l++)
        z[e][l] = seq[l] >= 0 ? net->noise[seq[l] * P * 2 + e] : 0.0f;
    for (int step = 0; step < net->steps; step++) {
      const float* tab = table + static_cast<long>(step) * net->rows * n_tab;
      for (int c = 0; c < n_tab; c++)
        for (int l = 0; l < kLanes; l++) g[c][l] = tab[row[l] * n_tab + c];
      // embed: ConcatSquash 2 -> D, + positions
      linear(z, P, 2, net->w0, net->b0, x, D);
      for (int t = 0; t < P; t++)
        for (int o = 0; o < D; o++)
          x[t * D + o] = x[t * D + o] * g[o] + g[n_gate + o] + splat(net->pos[t * D + o]);
      {  // the first layer's QKV through the fold: M z[t] + c + Wqkv pos[t]
        const v8 *m0 = g + n_cond, *m1 = m0 + 3 * D, *cc = m1 + 3 * D;
        for (int t = 0; t < P; t++) {
          const v8 z0 = z[2 * t], z1 = z[2 * t + 1];
          const float* pq = net->pos_qkv + static_cast<size_t>(t) * 3 * D;
          for (int o = 0; o < 3 * D; o++)
            qkv[t * 3 * D + o] = m0[o] * z0 + m1[o] * z1 + (cc[o] + splat(pq[o]));
        }
      }
      for (int i = 0; i < net->n_layers; i++) {
        const Layer& a = net->layer[i];
        if (i > 0) linear(x, P, D, a.qkv_w, a.qkv_b, qkv, 3 * D);
        switch (D / net->heads) {  // hid as scratch [P, D] (F >= D checked)
          case 4: attention<4>(qkv, P, D, net->heads, hid); break;
          case 8: attention<8>(qkv, P, D, net->heads, hid); break;  // the H = 16 students
          case 16: attention<16>(qkv, P, D, net->heads, hid); break;
          default: attention<0>(qkv, P, D, net->heads, hid);
        }
        linear<kResidual>(hid, P, D, a.out_w, a.out_b, x, D);  // x += attention output
        layer_norm(x, P, D, a.n1_w, a.n1_b, a.eps1);
        linear<kRelu>(x, P, D, a.ff1_w, a.ff1_b, hid, F);
        linear<kResidual>(hid, P, F, a.ff2_w, a.ff2_b, x, D);  // x += feed-forward
        layer_norm(x, P, D, a.n2_w, a.n2_b, a.eps2);
      }
      linear(x, P, D, net->wh[0], net->bh[0], y1, H1);
      gate_shift(y1, P, H1, g, D, n_gate, true);
      linear(y1, P, H1, net->wh[1], net->bh[1], y2, H2);
      gate_shift(y2, P, H2, g, D + H1, n_gate, true);
      linear(y2, P, H2, net->wh[2], net->bh[2], v, 2);
      gate_shift(v, P, 2, g, D + H1 + H2, n_gate, false);
      const v8 cz = splat(net->c_z[step]), cv = splat(net->c_v[step]);
      for (int e = 0; e < P * 2; e++) z[e] = cz * z[e] + cv * v[e];
    }
    if (net->origin != nullptr) {  // positions (cddm.data.features.integrate_velocity)
      const v8 dt = splat(net->dt);
      v8 sum[2] = {};
      for (int t = 0; t < P; t++)
        for (int c = 0; c < 2; c++) {
          sum[c] += z[2 * t + c];
          z[2 * t + c] = dt * sum[c];
        }
    }
    for (int e = 0; e < P * 2; e++)
      for (int l = 0; l < kLanes; l++)
        if (seq[l] >= 0)
          net->out[seq[l] * P * 2 + e] =
              z[e][l] + (net->origin != nullptr ? net->origin[row[l] * 2 + (e & 1)] : 0.0f);
  }
  return true;
}

// The gates (sigmoid) and shifts of every ConcatSquash layer for every (step, row),
// then the first layer's folded QKV (M as two columns, then c: 9D entries), n_tab per
// (step, row).
CDDM_CLONES void cond_table(const Net* net, int n_cond, int n_tab, std::vector<float>& table) {
  const int n_gate = n_cond / 2, D = net->d, O = 3 * D;
  const Layer& l0 = net->layer[0];
  std::vector<float> gw(3 * static_cast<size_t>(D));
  table.resize(static_cast<size_t>(net->steps) * net->rows * n_tab);
  for (int s = 0; s < net->steps; s++)
    for (int r = 0; r < net->rows; r++) {
      float* t = table.data() + (static_cast<long>(s) * net->rows + r) * n_tab;
      const float* f = net->cond_f + static_cast<long>(r) * n_cond;
      const float* c = net->cond_t + static_cast<long>(s) * n_cond;
      for (int j = 0; j < n_cond; j++) {
        const float pre = f[j] + c[j];
        t[j] = j < n_gate ? 1.0f / (1.0f + std::exp(-pre)) : pre;
      }
      for (int k = 0; k < D; k++) {
        gw[k] = t[k] * net->w0[2 * k];
        gw[D + k] = t[k] * net->w0[2 * k + 1];
        gw[2 * D + k] = net->b0[k] * t[k] + t[n_gate + k];
      }
      float* m0 = t + n_cond;
      float* m1 = m0 + O;
      float* cc = m1 + O;
      for (int o = 0; o < O; o++) m0[o] = m1[o] = 0.0f, cc[o] = l0.qkv_b[o];
      for (int k = 0; k < D; k++) {
        const float* w = net->qkv0_t + static_cast<size_t>(k) * O;
        const float a = gw[k], b = gw[D + k], e = gw[2 * D + k];
        for (int o = 0; o < O; o++) {
          m0[o] += w[o] * a;
          m1[o] += w[o] * b;
          cc[o] += w[o] * e;
        }
      }
    }
}

// ---------------------------------------------------------------------------
// The context encoder (cddm/model/encoder.py) and the per-request projection of
// f onto every ConcatSquash gate and shift, for the rows of one request. Here the
// SIMD lanes run along the output features (weights transposed at plan build),
// and up to 4 sequences share each weight load, so one target with five
// neighbours (6 short LSTMs) costs a few tens of microseconds instead of ~40
// torch ops.

// y[n, o] = b[o] + sum_k x[n, k] wt[k, o] for n in [n0, n0 + NB), o in [o0, o0 + 8 NV);
// wt is [din, dout]. Accumulators stay in registers (NB x NV of them).
template <int NB, int NV>
CDDM_INLINE void gemm_block(const float* x, int ldx, int din, const float* wt, const float* b,
                            float* y, int ldy, int dout, int n0, int o0) {
  v8 acc[NB][NV];
  for (int j = 0; j < NV; j++) {
    const v8 bj = loadu(b + o0 + 8 * j);
    for (int i = 0; i < NB; i++) acc[i][j] = bj;
  }
  for (int k = 0; k < din; k++) {
    const float* wk = wt + static_cast<long>(k) * dout + o0;
    v8 w[NV];
    for (int j = 0; j < NV; j++) w[j] = loadu(wk + 8 * j);
    for (int i = 0; i < NB; i++) {
      const float xi = x[static_cast<long>(n0 + i) * ldx + k];
      for (int j = 0; j < NV; j++) acc[i][j] += w[j] * xi;
    }
  }
  for (int i = 0; i < NB; i++)
    for (int j = 0; j < NV; j++)
      storeu(y + static_cast<long>(n0 + i) * ldy + o0 + 8 * j, acc[i][j]);
}

// NV output vectors per block: enough independent accumulators (NB x NV >= 8) to keep
// both FMA pipes busy through their latency. A lone row (one target's ego LSTM, 69,632
// weights per step) with 3 accumulators ran one FMA chain-latency per weight triple:
// the encoder was 0.10 of the 0.61 ms of one target; with 8 it is load-bound instead.
template <int NB, int NV>
CDDM_INLINE void gemm_rows(const float* x, int ldx, int din, const float* wt, const float* b,
                           float* y, int ldy, int dout, int n0) {
  const int d8 = dout / 8 * 8;
  int o = 0;
  for (; o + 8 * NV <= d8; o += 8 * NV)
    gemm_block<NB, NV>(x, ldx, din, wt, b, y, ldy, dout, n0, o);
  for (; o < d8; o += 8) gemm_block<NB, 1>(x, ldx, din, wt, b, y, ldy, dout, n0, o);
  for (o = d8; o < dout; o++)  // the last dout % 8 outputs, one by one
    for (int i = 0; i < NB; i++) {
      float acc = b[o];
      for (int k = 0; k < din; k++)
        acc += x[static_cast<long>(n0 + i) * ldx + k] * wt[static_cast<long>(k) * dout + o];
      y[static_cast<long>(n0 + i) * ldy + o] = acc;
    }
}

CDDM_INLINE void gemm(const float* x, int ldx, int rows, int din, const float* wt,
                      const float* b, float* y, int ldy, int dout) {
  int n = 0;
  for (; n + 4 <= rows; n += 4) gemm_rows<4, 3>(x, ldx, din, wt, b, y, ldy, dout, n);
  switch (rows - n) {  // every output's sum runs over k in order, whatever the blocking
    case 3: gemm_rows<3, 3>(x, ldx, din, wt, b, y, ldy, dout, n); break;
    case 2: gemm_rows<2, 4>(x, ldx, din, wt, b, y, ldy, dout, n); break;
    case 1: gemm_rows<1, 8>(x, ldx, din, wt, b, y, ldy, dout, n); break;
    default: break;
  }
}

// sigmoid(x) from z = e^-|x| in base 2 (vexp2: no clamps, no float <-> int round trip):
// 1 / (1 + z) for x >= 0, z / (1 + z) below. The LSTM gates were a third of the encoder.
CDDM_INLINE v8 vsigmoid(v8 x) {
  const v8 ax = x < splat(0.0f) ? -x : x;
  const v8 z = vexp2(ax * splat(-1.44269504088896341f));
  const v8 s = splat(1.0f) / (splat(1.0f) + z);
  return x < splat(0.0f) ? z * s : s;
}
CDDM_INLINE v8 vtanh(v8 x) { return splat(2.0f) * vsigmoid(splat(2.0f) * x) - splat(1.0f); }

// Masked LSTM over T steps for n sequences: x [n, T, din] (row stride ldx per sequence,
// step stride din), mask [n, T] (bytes), state kept where a step is masked. wt is the
// transposed [W_ih | W_hh] ([din + H, 4H], gates i, f, g, o), b = b_ih + b_hh. Writes
// the final h [n, H]. Scratch: xh [n, din + H], gates [n, 4H], c [n, H].
CDDM_INLINE void lstm(const float* x, long ldx, const uint8_t* mask, long ldm, int n, int steps,
                      int din, int hidden, const float* wt, const float* b, float* h, float* xh,
                      float* gates, float* c) {
  const int dxh = din + hidden, g4 = 4 * hidden;
  std::memset(h, 0, sizeof(float) * n * hidden);
  std::memset(c, 0, sizeof(float) * n * hidden);
  for (int t = 0; t < steps; t++) {
    for (int i = 0; i < n; i++) {
      std::memcpy(xh + static_cast<long>(i) * dxh, x + i * ldx + static_cast<long>(t) * din,
                  sizeof(float) * din);
      std::memcpy(xh + static_cast<long>(i) * dxh + din, h + static_cast<long>(i) * hidden,
                  sizeof(float) * hidden);
    }
    gemm(xh, dxh, n, dxh, wt, b, gates, g4, g4);
    for (int i = 0; i < n; i++) {
      if (!mask[i * ldm + t]) continue;
      const float* gi = gates + static_cast<long>(i) * g4;
      float* hi = h + static_cast<long>(i) * hidden;
      float* ci = c + static_cast<long>(i) * hidden;
      for (int o = 0; o < hidden; o += 8) {
        const v8 ig = loadu(gi + o), fg = loadu(gi + hidden + o);
        const v8 gg = loadu(gi + 2 * hidden + o), og = loadu(gi + 3 * hidden + o);
        const v8 cc = vsigmoid(fg) * loadu(ci + o) + vsigmoid(ig) * vtanh(gg);
        storeu(ci + o, cc);
        storeu(hi + o, vsigmoid(og) * vtanh(cc));
      }
    }
  }
}

// ---------------------------------------------------------------------------
// Per-step state features of raw positions (cddm.data.features.state_features):
// [rel. position, velocity, acceleration, heading], standardised, 0 where masked,
// velocities and accelerations backward differences over observed pairs (the first
// observed step of a run borrows the next step's value). One sequence [T, 2].

struct FeatureScales {
  float dt, pos, vel, acc, heading_eps2;
};

// out[t] = both ? (x[t] - x[t-1]) / dt : 0, then borrowed at run starts; x, out [T, 2].
void backward_diff(const float* x, const uint8_t* m, int steps, float dt, float* out) {
  float raw[2 * kMaxTokens];
  for (int t = 0; t < steps; t++) {
    const bool both = t > 0 && m[t] && m[t - 1];
    for (int c = 0; c < 2; c++) raw[2 * t + c] = both ? (x[2 * t + c] - x[2 * t - 2 + c]) / dt : 0.0f;
  }
  for (int t = 0; t < steps; t++) {
    const bool start = m[t] && (t == 0 || !m[t - 1]);
    const bool borrow = t + 1 < steps && start && m[t + 1] && m[t];
    for (int c = 0; c < 2; c++) out[2 * t + c] = borrow ? raw[2 * t + 2 + c] : raw[2 * t + c];
  }
}

void state_features(const float* pos, const uint8_t* m, int steps, const float* origin,
                    const FeatureScales& k, float* out) {
  float safe[2 * kMaxTokens], vel[2 * kMaxTokens], acc[2 * kMaxTokens];
  for (int t = 0; t < steps; t++)
    for (int c = 0; c < 2; c++) safe[2 * t + c] = m[t] ? pos[2 * t + c] : 0.0f;
  backward_diff(safe, m, steps, k.dt, vel);
  backward_diff(vel, m, steps, k.dt, acc);
  for (int t = 0; t < steps; t++) {
    float* o = out + 8 * t;
    if (!m[t]) {
      for (int c = 0; c < 8; c++) o[c] = 0.0f;
      continue;
    }
    const float vx = vel[2 * t], vy = vel[2 * t + 1];
    const float norm = std::sqrt(vx * vx + vy * vy + k.heading_eps2);
    o[0] = (safe[2 * t] - origin[0]) / k.pos;
    o[1] = (safe[2 * t + 1] - origin[1]) / k.pos;
    o[2] = vx / k.vel;
    o[3] = vy / k.vel;
    o[4] = acc[2 * t] / k.acc;
    o[5] = acc[2 * t + 1] / k.acc;
    o[6] = vx / norm;
    o[7] = vy / norm;
  }
}

struct Enc {
  int rows, slots, steps, state, hh, he, n_cond;
  bool raw;  // hist / nbr hold world positions [.., T, 2]: features are computed here
  FeatureScales scales;
  const float *hist, *nbr;
  const uint8_t *hist_mask, *nbr_mask;
  const float *hist_wt, *hist_b, *edge_wt, *edge_b;  // transposed [W_ih | W_hh], b_ih + b_hh
  const float *query_wt, *query_b, *key_wt, *key_b;  // transposed
  const float *cond_wt, *cond_b;  // (cond_w_f @ out_w)^T [hh + he, C], cond_b + cond_w_f out_b
  float* cond_f;                  // out: [rows, C]
};

CDDM_CLONES bool encode_all(const Enc* in) {
  Enc local = *in;
  const Enc* e = &local;
  std::vector<float> hist_f, nbr_f;
  if (in->raw) {  // positions -> features, the ego's current position as the origin
    const int B = in->rows, M = in->slots, T = in->steps;
    hist_f.resize(static_cast<size_t>(B) * T * 8);
    nbr_f.resize(static_cast<size_t>(B) * M * T * 8 + 1);
    for (int r = 0; r < B; r++) {
      const float* ego = in->hist + static_cast<long>(r) * T * 2;
      const float* origin = ego + 2 * (T - 1);
      state_features(ego, in->hist_mask + static_cast<long>(r) * T, T, origin, in->scales,
                     hist_f.data() + static_cast<long>(r) * T * 8);
      for (int m = 0; m < M; m++) {
        const long row = static_cast<long>(r) * M + m;
        state_features(in->nbr + row * T * 2, in->nbr_mask + row * T, T, origin, in->scales,
                       nbr_f.data() + row * T * 8);
      }
    }
    local.hist = hist_f.data();
    local.nbr = nbr_f.data();
  }
  const int B = e->rows, M = e->slots, T = e->steps, S = e->state, HH = e->hh, HE = e->he;
  // per request: the present (ego, neighbour) pairs
  std::vector<int> pair_row, pair_slot;
  for (int r = 0; r < B; r++)
    for (int m = 0; m < M; m++) {
      const uint8_t* mk = e->nbr_mask + (static_cast<long>(r) * M + m) * T;
      bool any = false;
      for (int t = 0; t < T; t++) any = any || mk[t];
      if (any) pair_row.push_back(r), pair_slot.push_back(m);
    }
  const int E = static_cast<int>(pair_row.size());
  const int n_max = B > E ? B : E, w_max = (HH > HE ? HH : HE);
  std::vector<float> ego(static_cast<size_t>(B) * HH), edges(static_cast<size_t>(E) * HE + 1);
  std::vector<float> xh(static_cast<size_t>(n_max) * (2 * S + w_max));
  std::vector<float> gates(static_cast<size_t>(n_max) * 4 * w_max), cstate(ego.size() + edges.size());
  lstm(e->hist, static_cast<long>(T) * S, e->hist_mask, T, B, T, S, HH, e->hist_wt, e->hist_b,
       ego.data(), xh.data(), gates.data(), cstate.data());
  std::vector<float> pair_in(static_cast<size_t>(E) * T * 2 * S + 1);
  std::vector<uint8_t> pair_mask(static_cast<size_t>(E) * T + 1);
  for (int p = 0; p < E; p++) {  // [neighbour state, ego state] per step
    const long r = pair_row[p], m = pair_slot[p];
    for (int t = 0; t < T; t++) {
      float* dst = pair_in.data() + (static_cast<long>(p) * T + t) * 2 * S;
      std::memcpy(dst, e->nbr + ((r * M + m) * T + t) * S, sizeof(float) * S);
      std::memcpy(dst + S, e->hist + (r * T + t) * S, sizeof(float) * S);
      pair_mask[static_cast<long>(p) * T + t] = e->nbr_mask[(r * M + m) * T + t];
    }
  }
  if (E > 0)
    lstm(pair_in.data(), static_cast<long>(T) * 2 * S, pair_mask.data(), T, E, T, 2 * S, HE,
         e->edge_wt, e->edge_b, edges.data(), xh.data(), gates.data(), cstate.data());
  // attention of each ego over its present neighbours' edge encodings
  std::vector<float> query(static_cast<size_t>(B) * HE), key(static_cast<size_t>(E) * HE + 1);
  std::vector<float> joint(static_cast<size_t>(B) * (HH + HE), 0.0f);
  gemm(ego.data(), HH, B, HH, e->query_wt, e->query_b, query.data(), HE, HE);
  if (E > 0) gemm(edges.data(), HE, E, HE, e->key_wt, e->key_b, key.data(), HE, HE);
  std::vector<float> score(static_cast<size_t>(E) + 1);
  const float scale = 1.0f / std::sqrt(static_cast<float>(HE));
  for (int p = 0; p < E; p++) {
    float s = 0.0f;
    for (int o = 0; o < HE; o++) s += query[pair_row[p] * HE + o] * key[static_cast<long>(p) * HE + o];
    score[p] = s * scale;
  }
  for (int r = 0, p = 0; r < B; r++) {
    float* row = joint.data() + static_cast<long>(r) * (HH + HE);
    std::memcpy(row, ego.data() + static_cast<long>(r) * HH, sizeof(float) * HH);
    const int p0 = p;
    while (p < E && pair_row[p] == r) p++;
    if (p == p0) continue;  // no neighbour: zero influence
    float mx = score[p0];
    for (int q = p0 + 1; q < p; q++) mx = score[q] > mx ? score[q] : mx;
    float sum = 0.0f;
    for (int q = p0; q < p; q++) sum += (score[q] = std::exp(score[q] - mx));
    for (int q = p0; q < p; q++) {
      const float w = score[q] / sum;
      for (int o = 0; o < HE; o++) row[HH + o] += w * edges[static_cast<long>(q) * HE + o];
    }
  }
  gemm(joint.data(), HH + HE, B, HH + HE, e->cond_wt, e->cond_b, e->cond_f, e->n_cond,
       e->n_cond);
  return true;
}

const float* ptr_at(PyObject* seq, Py_ssize_t i) {
  return static_cast<const float*>(PyLong_AsVoidPtr(PyTuple_GET_ITEM(seq, i)));
}

// sample(ptrs: tuple[int, ...], dims: tuple[int, ...], eps: tuple[float, ...][,
//        integrate: (origin pointer, dt)]) -> None: with integrate, out holds world
//        positions origin + dt * cumsum(z), else the standardised velocities z
//   dims = (rows, samples, tokens, steps, d, heads, n_layers, h1, h2, d_ff)
//   ptrs = (noise, out, cond_f, cond_t, c_z, c_v, w0, b0, pos, pos_qkv, qkv0_t,
//           12 per layer: qkv_w, qkv_b, out_w, out_b, ff1_w, ff1_b, ff2_w, ff2_b,
//                         n1_w, n1_b, n2_w, n2_b,
//           wh1, bh1, wh2, bh2, wh3, bh3)
//   eps  = (eps1, eps2) per layer
PyObject* py_sample(PyObject*, PyObject* args) {
  PyObject *ptrs, *dims, *eps, *integrate = nullptr;
  if (!PyArg_ParseTuple(args, "O!O!O!|O!", &PyTuple_Type, &ptrs, &PyTuple_Type, &dims,
                        &PyTuple_Type, &eps, &PyTuple_Type, &integrate))
    return nullptr;
  if (PyTuple_GET_SIZE(dims) != 10) {
    PyErr_SetString(PyExc_ValueError, "dims must have 10 entries");
    return nullptr;
  }
  long dv[10];
  for (int i = 0; i < 10; i++) {
    dv[i] = PyLong_AsLong(PyTuple_GET_ITEM(dims, i));
    if (dv[i] < 1) {
      if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "dims must be positive");
      return nullptr;
    }
  }
  Net net{};
  net.rows = dv[0], net.samples = dv[1], net.tokens = dv[2], net.steps = dv[3], net.d = dv[4];
  net.heads = dv[5], net.n_layers = dv[6], net.h1 = dv[7], net.h2 = dv[8], net.d_ff = dv[9];
  if (net.n_layers > kMaxLayers || net.tokens > kMaxTokens || net.d % net.heads ||
      net.d_ff < net.d) {
    PyErr_SetString(PyExc_ValueError, "unsupported shape for the fused sampler");
    return nullptr;
  }
  const Py_ssize_t want = 11 + 12 * net.n_layers + 6;
  if (PyTuple_GET_SIZE(ptrs) != want || PyTuple_GET_SIZE(eps) != 2 * net.n_layers) {
    PyErr_SetString(PyExc_ValueError, "wrong number of pointers or eps values");
    return nullptr;
  }
  Py_ssize_t i = 0;
  net.noise = ptr_at(ptrs, i++);
  net.out = const_cast<float*>(ptr_at(ptrs, i++));
  net.cond_f = ptr_at(ptrs, i++);
  net.cond_t = ptr_at(ptrs, i++);
  net.c_z = ptr_at(ptrs, i++);
  net.c_v = ptr_at(ptrs, i++);
  net.w0 = ptr_at(ptrs, i++);
  net.b0 = ptr_at(ptrs, i++);
  net.pos = ptr_at(ptrs, i++);
  net.pos_qkv = ptr_at(ptrs, i++);
  net.qkv0_t = ptr_at(ptrs, i++);
  for (int l = 0; l < net.n_layers; l++) {
    Layer& a = net.layer[l];
    const float** fields[] = {&a.qkv_w, &a.qkv_b, &a.out_w, &a.out_b, &a.ff1_w, &a.ff1_b,
                              &a.ff2_w, &a.ff2_b, &a.n1_w,  &a.n1_b,  &a.n2_w,  &a.n2_b};
    for (const float** f : fields) *f = ptr_at(ptrs, i++);
    a.eps1 = static_cast<float>(PyFloat_AsDouble(PyTuple_GET_ITEM(eps, 2 * l)));
    a.eps2 = static_cast<float>(PyFloat_AsDouble(PyTuple_GET_ITEM(eps, 2 * l + 1)));
  }
  for (int h = 0; h < 3; h++) {
    net.wh[h] = ptr_at(ptrs, i++);
    net.bh[h] = ptr_at(ptrs, i++);
  }
  if (integrate != nullptr) {
    if (PyTuple_GET_SIZE(integrate) != 2) {
      PyErr_SetString(PyExc_ValueError, "integrate is (origin pointer, dt)");
      return nullptr;
    }
    net.origin = static_cast<const float*>(PyLong_AsVoidPtr(PyTuple_GET_ITEM(integrate, 0)));
    net.dt = static_cast<float>(PyFloat_AsDouble(PyTuple_GET_ITEM(integrate, 1)));
  }
  if (PyErr_Occurred()) return nullptr;
  const int n_cond = 2 * (net.d + net.h1 + net.h2 + 2);
  bool ok = false;
  Py_BEGIN_ALLOW_THREADS;
  try {
    const int n_tab = n_cond + 9 * net.d;
    std::vector<float> table;
    cond_table(&net, n_cond, n_tab, table);
    ok = sample_all(&net, table.data(), n_cond, n_tab);
  } catch (const std::bad_alloc&) {
    ok = false;
  }
  Py_END_ALLOW_THREADS;
  if (!ok) return PyErr_NoMemory();
  Py_RETURN_NONE;
}

// Rows [r0, r1) of an encoder call: every input and the output offset by r0 rows.
Enc rows_of(const Enc& e, long r0, long r1) {
  Enc part = e;
  const long per_step = e.raw ? 2 : e.state;  // floats per step of hist and nbr
  part.rows = static_cast<int>(r1 - r0);
  part.hist += r0 * e.steps * per_step;
  part.hist_mask += r0 * e.steps;
  part.nbr += r0 * e.slots * e.steps * per_step;
  part.nbr_mask += r0 * e.slots * e.steps;
  part.cond_f += r0 * e.n_cond;
  return part;
}

// The rows in `threads` contiguous ranges side by side (on_workers): every row's
// result is the same at any thread count.
bool encode_rows(const Enc* e, long threads) {
  const int n = static_cast<int>(threads > e->rows ? e->rows : threads);  // threads >= 1
  if (n == 1) return encode_all(e);
  return on_workers(n, [&](int w) {
    const Enc part = rows_of(*e, static_cast<long>(e->rows) * w / n,
                             static_cast<long>(e->rows) * (w + 1) / n);
    if (!encode_all(&part)) throw std::bad_alloc();  // recorded by on_workers
  });
}

// encode(ptrs, dims[, scales]) -> None
//   dims = (rows, slots, steps, state, hist_hidden, edge_hidden, n_cond[, threads])
//   scales = (dt, pos, vel, acc, heading_eps^2): hist and nbr are world positions
//   ([rows, steps, 2] and [rows, slots, steps, 2]) whose features are computed here;
//   without it they are the features ([.., steps, state]).
//   ptrs = (hist, hist_mask, nbr, nbr_mask, hist_wt, hist_b, edge_wt, edge_b,
//           query_wt, query_b, key_wt, key_b, cond_wt, cond_b, cond_f_out)
PyObject* py_encode(PyObject*, PyObject* args) {
  PyObject *ptrs, *dims, *scales = nullptr;
  if (!PyArg_ParseTuple(args, "O!O!|O!", &PyTuple_Type, &ptrs, &PyTuple_Type, &dims,
                        &PyTuple_Type, &scales))
    return nullptr;
  const Py_ssize_t n_dims = PyTuple_GET_SIZE(dims);
  if ((n_dims != 7 && n_dims != 8) || PyTuple_GET_SIZE(ptrs) != 15) {
    PyErr_SetString(PyExc_ValueError, "encode takes 15 pointers and 7 dims (8 with threads)");
    return nullptr;
  }
  long dv[8] = {0, 0, 0, 0, 0, 0, 0, 1};
  for (int i = 0; i < n_dims; i++) {
    dv[i] = PyLong_AsLong(PyTuple_GET_ITEM(dims, i));
    if (dv[i] < 0 || (i != 1 && dv[i] < 1)) {
      if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "dims must be positive");
      return nullptr;
    }
  }
  Enc e{};
  e.rows = dv[0], e.slots = dv[1], e.steps = dv[2], e.state = dv[3], e.hh = dv[4], e.he = dv[5];
  e.n_cond = dv[6];
  if (scales != nullptr) {
    if (PyTuple_GET_SIZE(scales) != 5 || e.state != 8 || e.steps > kMaxTokens) {
      PyErr_SetString(PyExc_ValueError, "raw positions need 5 scales, 8 features, <= 64 steps");
      return nullptr;
    }
    float* f[] = {&e.scales.dt, &e.scales.pos, &e.scales.vel, &e.scales.acc,
                  &e.scales.heading_eps2};
    for (int i = 0; i < 5; i++) *f[i] = static_cast<float>(PyFloat_AsDouble(PyTuple_GET_ITEM(scales, i)));
    e.raw = true;
  }
  if (e.hh % 8 || e.he % 8) {
    PyErr_SetString(PyExc_ValueError, "encoder widths must be multiples of 8");
    return nullptr;
  }
  Py_ssize_t i = 0;
  e.hist = ptr_at(ptrs, i++);
  e.hist_mask = reinterpret_cast<const uint8_t*>(ptr_at(ptrs, i++));
  e.nbr = ptr_at(ptrs, i++);
  e.nbr_mask = reinterpret_cast<const uint8_t*>(ptr_at(ptrs, i++));
  const float** fields[] = {&e.hist_wt, &e.hist_b,  &e.edge_wt, &e.edge_b, &e.query_wt,
                            &e.query_b, &e.key_wt,  &e.key_b,   &e.cond_wt, &e.cond_b};
  for (const float** f : fields) *f = ptr_at(ptrs, i++);
  e.cond_f = const_cast<float*>(ptr_at(ptrs, i++));
  if (PyErr_Occurred()) return nullptr;
  bool ok = false;
  Py_BEGIN_ALLOW_THREADS;
  try {
    ok = encode_rows(&e, dv[7]);
  } catch (const std::bad_alloc&) {
    ok = false;
  }
  Py_END_ALLOW_THREADS;
  if (!ok) return PyErr_NoMemory();
  Py_RETURN_NONE;
}

// openmp() -> the OpenMP version this was built with (0: none; on_workers in _lanes.h)
PyObject* py_openmp(PyObject*, PyObject*) { return PyLong_FromLong(kOpenMP); }

PyMethodDef methods[] = {
    {"openmp", py_openmp, METH_NOARGS, "OpenMP version built with (0: none)."},
    {"sample", py_sample, METH_VARARGS, "K DDIM steps of the denoiser (see cddm.model.fused)."},
    {"encode", py_encode, METH_VARARGS, "Context encoder + gate projection (cddm.model.fused)."},
    {nullptr, nullptr, 0, nullptr},
};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fused", "Native fused sampler.", -1, methods};

}  // namespace

PyMODINIT_FUNC PyInit__fused(void) { return PyModule_Create(&module); }
