// The small denoiser's Transformer trunk for training, forward and backward in one
// native call each (cddm.model.trunk).
//
// Why: the H = 16 student's trunk (3 post-norm encoder layers of width D = 32 over 12
// tokens) is a few hundred tiny torch ops a training step, forward and backward; its
// time is dispatch and the attention's math path (batched 12 x 16 products, the
// probability dropout drawn by torch's sequential generator), not arithmetic.
//
// As in the fused sampler (_fused.cpp, helpers in _lanes.h), 8 sequences go through the
// layers together, one a SIMD lane, laid out [token][feature][lane]: every operation,
// forward and backward, is lane-parallel arithmetic with no horizontal reductions, and
// each weight gradient is summed lane by lane, the lanes added once at the end.
//
// Per layer, as cddm.model.layers.EncoderLayer in training mode (dropout masks m* given
// as multipliers, 0 or 1 / (1 - p)):
//   qkv = W_qkv x + b;  a_h = softmax(q_h k_h^T / sqrt(dh));  o_h = (a_h * m_a) v_h
//   x1  = LN1(x + m_1 * (W_o o + b_o))
//   x2  = LN2(x1 + m_3 * (W_2 (m_2 * relu(W_1 x1 + b_1)) + b_2))
// The forward pass keeps what the backward pass reads in a workspace (per group of 8
// sequences and layer: x, qkv, the probabilities, o, LN1's normalised input and inverse
// deviation, x1, relu(W_1 x1 + b_1), LN2's); the backward pass returns dL/dx and every
// parameter's gradient. Groups are split over `threads` workers (OpenMP, see
// on_workers in _lanes.h) in fixed contiguous ranges, each summing its own gradients,
// added in worker order: a result depends on the thread count, not on timing.
//
// Built at install (setup.py, optional). The Python wrapper checks shapes, dtypes and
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
constexpr int kParams = 12;  // per layer, in gradient order: qkv_w, qkv_b, out_w, out_b,
                             // ff1_w, ff1_b, ff2_w, ff2_b, n1_w, n1_b, n2_w, n2_b
constexpr float kLog2e = 1.4426950408889634f;

struct Layer {
  // torch's layout [out][in] (forward), and the transposes [in][out] (backward's dx)
  const float *qkv_w, *out_w, *ff1_w, *ff2_w;
  const float *qkv_t, *out_t, *ff1_t, *ff2_t;
  const float *qkv_b, *out_b, *ff1_b, *ff2_b, *n1_w, *n1_b, *n2_w, *n2_b;
  float eps1, eps2;
};

struct Dims {
  int batch, tokens, d, heads, d_ff, layers;
  long groups() const { return (batch + kLanes - 1) / kLanes; }
};

// A group's workspace for one layer, in v8 from its start.
struct Slots {
  long x, qkv, probs, att, xh1, rs1, x1, hr, xh2, rs2, total;
  explicit Slots(const Dims& n) {
    const long P = n.tokens, D = n.d;
    x = 0;
    qkv = x + P * D;
    probs = qkv + 3 * P * D;
    att = probs + static_cast<long>(n.heads) * P * P;
    xh1 = att + P * D;
    rs1 = xh1 + P * D;
    x1 = rs1 + P;
    hr = x1 + P * D;
    xh2 = hr + P * n.d_ff;
    rs2 = xh2 + P * D;
    total = rs2 + P;
  }
};

// A group's masks for one layer, in v8: probabilities [heads][P][P], m_1 [P][D],
// m_2 [P][F], m_3 [P][D].
struct MaskSlots {
  long a, m1, m2, m3, total;
  explicit MaskSlots(const Dims& n) {
    const long P = n.tokens;
    a = 0;
    m1 = a + static_cast<long>(n.heads) * P * P;
    m2 = m1 + P * n.d;
    m3 = m2 + P * n.d_ff;
    total = m3 + P * n.d;
  }
};

// One layer's gradients, in floats, kParams order.
struct GradSlots {
  long off[kParams], total;
  explicit GradSlots(const Dims& n) {
    const long D = n.d, F = n.d_ff;
    const long size[kParams] = {3 * D * D, 3 * D, D * D, D, F * D, F, D * F, D, D, D, D, D};
    long o = 0;
    for (int i = 0; i < kParams; i++) off[i] = o, o += size[i];
    total = o;
  }
};

// 64-byte aligned v8 scratch.
struct Scratch {
  std::unique_ptr<void, decltype(&std::free)> mem{nullptr, &std::free};
  v8* at(long n) {
    mem.reset(std::aligned_alloc(64, (n * sizeof(v8) + 63) / 64 * 64));
    if (!mem) throw std::bad_alloc();
    return static_cast<v8*>(mem.get());
  }
};

// r -> xh = (r - mean) rs, rs = 1 / sqrt(var + eps) (biased variance, as torch), y = xh w + b.
CDDM_INLINE void layer_norm(const v8* r, int P, int D, const float* w, const float* b, float eps,
                            v8* xh, v8* rs, v8* y) {
  const v8 inv_d = splat(1.0f / static_cast<float>(D));
  for (int t = 0; t < P; t++) {
    const v8* rt = r + t * D;
    v8 mean = {}, var = {};
    for (int c = 0; c < D; c++) mean += rt[c];
    mean *= inv_d;
    for (int c = 0; c < D; c++) var += (rt[c] - mean) * (rt[c] - mean);
    const v8 v = var * inv_d + splat(eps);
    v8 inv;
    for (int l = 0; l < kLanes; l++) inv[l] = 1.0f / std::sqrt(v[l]);
    rs[t] = inv;
    for (int c = 0; c < D; c++) {
      const v8 x = (rt[c] - mean) * inv;
      xh[t * D + c] = x;
      y[t * D + c] = x * w[c] + b[c];
    }
  }
}

// Backward of layer_norm: dr from dy; gw += dy xh, gb += dy (lane by lane).
CDDM_INLINE void layer_norm_back(const v8* dy, const v8* xh, const v8* rs, int P, int D,
                                 const float* w, v8* dr, v8* gw, v8* gb) {
  const v8 inv_d = splat(1.0f / static_cast<float>(D));
  for (int t = 0; t < P; t++) {
    const v8 *gt = dy + t * D, *xt = xh + t * D;
    v8 m1 = {}, m2 = {};
    for (int c = 0; c < D; c++) {
      const v8 g = gt[c] * w[c];
      m1 += g;
      m2 += g * xt[c];
      gw[c] += gt[c] * xt[c];
      gb[c] += gt[c];
    }
    m1 *= inv_d;
    m2 *= inv_d;
    for (int c = 0; c < D; c++) dr[t * D + c] = rs[t] * (gt[c] * w[c] - m1 - xt[c] * m2);
  }
}

// gw[o][k] += sum_t dy[t][o] x[t][k], gb[o] += sum_t dy[t][o] (lane by lane); two
// outputs x four inputs per block (8 accumulators, 6 loads a token).
CDDM_INLINE void outer_acc(const v8* dy, const v8* x, int P, int din, int dout, v8* gw, v8* gb) {
  for (int o = 0; o < dout; o++) {
    v8 s = {};
    for (int t = 0; t < P; t++) s += dy[t * dout + o];
    gb[o] += s;
  }
  int o = 0;
  for (; o + 2 <= dout; o += 2) {
    int k = 0;
    for (; k + 4 <= din; k += 4) {
      v8 a[2][4];
      for (int j = 0; j < 2; j++)
        for (int i = 0; i < 4; i++) a[j][i] = gw[(o + j) * din + k + i];
      for (int t = 0; t < P; t++) {
        const v8 g0 = dy[t * dout + o], g1 = dy[t * dout + o + 1];
        for (int i = 0; i < 4; i++) {
          const v8 xv = x[t * din + k + i];
          a[0][i] += g0 * xv;
          a[1][i] += g1 * xv;
        }
      }
      for (int j = 0; j < 2; j++)
        for (int i = 0; i < 4; i++) gw[(o + j) * din + k + i] = a[j][i];
    }
    for (; k < din; k++)
      for (int t = 0; t < P; t++)
        for (int j = 0; j < 2; j++) gw[(o + j) * din + k] += dy[t * dout + o + j] * x[t * din + k];
  }
  for (; o < dout; o++)
    for (int k = 0; k < din; k++)
      for (int t = 0; t < P; t++) gw[o * din + k] += dy[t * dout + o] * x[t * din + k];
}

// a[i] = a[i] * m[i] over n values (m null: unchanged).
CDDM_INLINE void mask_mul(v8* a, const v8* m, long n) {
  if (m)
    for (long i = 0; i < n; i++) a[i] *= m[i];
}

// One group forward through every layer; xg [P][D] in (lanes), out [P][D].
CDDM_INLINE void forward_group(const Dims& n, const Layer* L, const v8* xg, v8* out, v8* ws,
                               const v8* mk, v8* u, v8* r) {
  const int P = n.tokens, D = n.d, H = n.heads, F = n.d_ff, dh = D / H;
  const Slots s(n);
  const MaskSlots ms(n);
  const long PD = static_cast<long>(P) * D;
  const v8 scale2 = splat(kLog2e / std::sqrt(static_cast<float>(dh)));
  std::memcpy(ws + s.x, xg, sizeof(v8) * PD);
  for (int l = 0; l < n.layers; l++) {
    const Layer& a = L[l];
    v8* w = ws + l * s.total;
    const v8* m = mk ? mk + l * ms.total : nullptr;
    const v8* x = w + s.x;
    v8* qkv = w + s.qkv;
    linear(x, P, D, a.qkv_w, a.qkv_b, qkv, 3 * D);
    v8* att = w + s.att;
    v8 score[kMaxTokens];
    for (int h = 0; h < H; h++)
      for (int i = 0; i < P; i++) {
        const v8* q = qkv + i * 3 * D + h * dh;
        v8 mx = splat(-INFINITY);
        for (int j = 0; j < P; j++) {
          const v8* k = qkv + j * 3 * D + D + h * dh;
          v8 dot = {};
          for (int c = 0; c < dh; c++) dot += q[c] * k[c];
          score[j] = dot * scale2;  // base 2
          mx = score[j] > mx ? score[j] : mx;
        }
        v8 sum = {};
        for (int j = 0; j < P; j++) sum += (score[j] = vexp2(score[j] - mx));
        const v8 inv = splat(1.0f) / sum;
        v8* pr = w + s.probs + (h * P + i) * P;
        const v8* ma = m ? m + ms.a + (h * P + i) * P : nullptr;
        v8* o = att + i * D + h * dh;
        for (int c = 0; c < dh; c++) o[c] = v8{};
        for (int j = 0; j < P; j++) {
          pr[j] = score[j] * inv;
          const v8 pj = ma ? pr[j] * ma[j] : pr[j];
          const v8* v = qkv + j * 3 * D + 2 * D + h * dh;
          for (int c = 0; c < dh; c++) o[c] += pj * v[c];
        }
      }
    linear(att, P, D, a.out_w, a.out_b, u, D);
    mask_mul(u, m ? m + ms.m1 : nullptr, PD);
    for (long i = 0; i < PD; i++) r[i] = x[i] + u[i];
    v8* x1 = w + s.x1;
    layer_norm(r, P, D, a.n1_w, a.n1_b, a.eps1, w + s.xh1, w + s.rs1, x1);
    v8* hr = w + s.hr;
    linear<kRelu>(x1, P, D, a.ff1_w, a.ff1_b, hr, F);
    std::memcpy(u, hr, sizeof(v8) * P * F);
    mask_mul(u, m ? m + ms.m2 : nullptr, static_cast<long>(P) * F);
    linear(u, P, F, a.ff2_w, a.ff2_b, r, D);
    mask_mul(r, m ? m + ms.m3 : nullptr, PD);
    for (long i = 0; i < PD; i++) r[i] += x1[i];
    v8* y = l + 1 < n.layers ? ws + (l + 1) * s.total + s.x : out;
    layer_norm(r, P, D, a.n2_w, a.n2_b, a.eps2, w + s.xh2, w + s.rs2, y);
  }
}

// One group backward; cur [P][D] holds dL/d(output) and ends as dL/dx; g: lane-wise
// gradients, layer after layer (GradSlots each, in v8); t: scratch; zero: zeros.
CDDM_INLINE void backward_group(const Dims& n, const Layer* L, v8* cur, const v8* ws,
                                const v8* mk, v8* g, v8* t, const float* zero) {
  const int P = n.tokens, D = n.d, H = n.heads, F = n.d_ff, dh = D / H;
  const Slots s(n);
  const MaskSlots ms(n);
  const GradSlots gs(n);
  const v8 scale = splat(1.0f / std::sqrt(static_cast<float>(dh)));
  const long PD = static_cast<long>(P) * D, PF = static_cast<long>(P) * F;
  v8* dr = t;              // [P][D]
  v8* dx1 = dr + PD;       // [P][D]
  v8* dg = dx1 + PD;       // [P][D]
  v8* fin = dg + PD;       // [P][F]: ff2's input
  v8* dfi = fin + PF;      // [P][F]
  v8* datt = dfi + PF;     // [P][D]
  v8* dqkv = datt + PD;    // [P][3D]
  v8* da = dqkv + 3 * PD;  // [P]
  for (int l = n.layers - 1; l >= 0; l--) {
    const Layer& a = L[l];
    const v8* w = ws + l * s.total;
    const v8* m = mk ? mk + l * ms.total : nullptr;
    v8* gl = g + l * gs.total;
    // LN2, the residual, the feed-forward block
    layer_norm_back(cur, w + s.xh2, w + s.rs2, P, D, a.n2_w, dr, gl + gs.off[10], gl + gs.off[11]);
    std::memcpy(dx1, dr, sizeof(v8) * PD);
    std::memcpy(dg, dr, sizeof(v8) * PD);
    mask_mul(dg, m ? m + ms.m3 : nullptr, PD);
    const v8* hr = w + s.hr;
    std::memcpy(fin, hr, sizeof(v8) * PF);
    mask_mul(fin, m ? m + ms.m2 : nullptr, PF);
    outer_acc(dg, fin, P, F, D, gl + gs.off[6], gl + gs.off[7]);
    linear(dg, P, D, a.ff2_t, zero, dfi, F);
    mask_mul(dfi, m ? m + ms.m2 : nullptr, PF);
    for (long i = 0; i < PF; i++) dfi[i] = hr[i] > splat(0.0f) ? dfi[i] : splat(0.0f);
    outer_acc(dfi, w + s.x1, P, D, F, gl + gs.off[4], gl + gs.off[5]);
    linear<kResidual>(dfi, P, F, a.ff1_t, zero, dx1, D);
    // LN1, the residual, the attention's output projection
    layer_norm_back(dx1, w + s.xh1, w + s.rs1, P, D, a.n1_w, cur, gl + gs.off[8], gl + gs.off[9]);
    std::memcpy(dr, cur, sizeof(v8) * PD);  // cur: dL/dx through the residual
    mask_mul(dr, m ? m + ms.m1 : nullptr, PD);
    outer_acc(dr, w + s.att, P, D, D, gl + gs.off[2], gl + gs.off[3]);
    linear(dr, P, D, a.out_t, zero, datt, D);
    // attention
    const v8* qkv = w + s.qkv;
    for (long i = 0; i < 3 * PD; i++) dqkv[i] = v8{};
    for (int h = 0; h < H; h++)
      for (int i = 0; i < P; i++) {
        const v8* pr = w + s.probs + (h * P + i) * P;
        const v8* ma = m ? m + ms.a + (h * P + i) * P : nullptr;
        const v8* go = datt + i * D + h * dh;
        v8 c = {};
        for (int j = 0; j < P; j++) {
          const v8* v = qkv + j * 3 * D + 2 * D + h * dh;
          v8* dv = dqkv + j * 3 * D + 2 * D + h * dh;
          const v8 mj = ma ? ma[j] : splat(1.0f);
          const v8 pj = pr[j] * mj;
          v8 dot = {};
          for (int e = 0; e < dh; e++) {
            dot += go[e] * v[e];
            dv[e] += pj * go[e];
          }
          da[j] = dot * mj;  // dL/d(probability before the dropout)
          c += da[j] * pr[j];
        }
        const v8* q = qkv + i * 3 * D + h * dh;
        v8* dq = dqkv + i * 3 * D + h * dh;
        for (int j = 0; j < P; j++) {
          const v8 ds = pr[j] * (da[j] - c) * scale;
          const v8* k = qkv + j * 3 * D + D + h * dh;
          v8* dk = dqkv + j * 3 * D + D + h * dh;
          for (int e = 0; e < dh; e++) {
            dq[e] += ds * k[e];
            dk[e] += ds * q[e];
          }
        }
      }
    outer_acc(dqkv, w + s.x, P, D, 3 * D, gl + gs.off[0], gl + gs.off[1]);
    linear<kResidual>(dqkv, P, 3 * D, a.qkv_t, zero, cur, D);
  }
}

// x [B][P][D] of sequences <-> a group's [P][D][lane] (lanes past the batch: zeros).
CDDM_INLINE void gather(const float* x, long b0, int batch, long PD, v8* g) {
  for (long e = 0; e < PD; e++)
    for (int l = 0; l < kLanes; l++)
      g[e][l] = b0 + l < batch ? x[(b0 + l) * PD + e] : 0.0f;
}

CDDM_INLINE void scatter(const v8* g, long b0, int batch, long PD, float* x) {
  for (int l = 0; l < kLanes && b0 + l < batch; l++)
    for (long e = 0; e < PD; e++) x[(b0 + l) * PD + e] = g[e][l];
}

// The groups [g0, g1): the hot loops, compiled per instruction set (target_clones:
// what they call is inlined into each clone).
CDDM_CLONES void forward_range(const Dims& n, const Layer* L, const float* x, float* y, v8* ws,
                               const v8* mk, long g0, long g1) {
  const long PD = static_cast<long>(n.tokens) * n.d, wide = n.d > n.d_ff ? n.d : n.d_ff;
  const long per_ws = Slots(n).total * n.layers, per_mk = MaskSlots(n).total * n.layers;
  Scratch mem;
  v8* buf = mem.at(2 * PD + n.tokens * wide + PD);
  v8 *xg = buf, *out = xg + PD, *u = out + PD, *r = u + n.tokens * wide;
  for (long gi = g0; gi < g1; gi++) {
    gather(x, gi * kLanes, n.batch, PD, xg);
    forward_group(n, L, xg, out, ws + gi * per_ws, mk ? mk + gi * per_mk : nullptr, u, r);
    scatter(out, gi * kLanes, n.batch, PD, y);
  }
}

CDDM_CLONES void backward_range(const Dims& n, const Layer* L, const float* dy, float* dx,
                                const v8* ws, const v8* mk, v8* g, const float* zero, long g0,
                                long g1) {
  const long PD = static_cast<long>(n.tokens) * n.d, PF = static_cast<long>(n.tokens) * n.d_ff;
  const long per_ws = Slots(n).total * n.layers, per_mk = MaskSlots(n).total * n.layers;
  Scratch mem;
  v8* cur = mem.at(PD + 7 * PD + 2 * PF + n.tokens);
  for (long gi = g0; gi < g1; gi++) {
    gather(dy, gi * kLanes, n.batch, PD, cur);
    backward_group(n, L, cur, ws + gi * per_ws, mk ? mk + gi * per_mk : nullptr, g, cur + PD,
                   zero);
    scatter(cur, gi * kLanes, n.batch, PD, dx);
  }
}

// fn(worker, first group, end group) on `threads` workers (fixed contiguous ranges);
// false if one ran out of memory.
template <typename Fn>
bool in_ranges(long groups, int threads, Fn fn) {
  return on_workers(threads, [&](int w) {
    fn(w, groups * w / threads, groups * (w + 1) / threads);
  });
}

int workers(const Dims& n, int threads) {
  const long g = n.groups();
  return threads < 1 ? 1 : (threads > g ? static_cast<int>(g) : threads);
}

bool forward_all(const Dims& n, const Layer* L, const float* x, float* y, v8* ws, const v8* mk,
                 int threads) {
  return in_ranges(n.groups(), workers(n, threads), [&](int, long g0, long g1) {
    forward_range(n, L, x, y, ws, mk, g0, g1);
  });
}

bool backward_all(const Dims& n, const Layer* L, const float* dy, float* dx, const v8* ws,
                  const v8* mk, float* grads, int threads) {
  const long total = GradSlots(n).total * n.layers;
  const int nw = workers(n, threads);
  std::vector<Scratch> part(nw);
  std::vector<v8*> lanes(nw, nullptr);
  const long wide = 3 * n.d > n.d_ff ? 3 * n.d : n.d_ff;
  std::vector<float> zero(wide, 0.0f);
  bool ok = in_ranges(n.groups(), nw, [&](int w, long g0, long g1) {
    lanes[w] = part[w].at(total);
    for (long i = 0; i < total; i++) lanes[w][i] = v8{};
    backward_range(n, L, dy, dx, ws, mk, lanes[w], zero.data(), g0, g1);
  });
  if (!ok) return false;
  for (long i = 0; i < total; i++) {
    float sum = 0.0f;
    for (int w = 0; w < nw; w++)
      for (int l = 0; l < kLanes; l++) sum += lanes[w][i][l];
    grads[i] = sum;
  }
  return true;
}

const float* ptr_at(PyObject* seq, Py_ssize_t i) {
  return static_cast<const float*>(PyLong_AsVoidPtr(PyTuple_GET_ITEM(seq, i)));
}

// dims = (batch, tokens, d, heads, d_ff, layers, threads); false with a Python error set.
bool parse_dims(PyObject* dims, Dims* n, int* threads) {
  if (PyTuple_GET_SIZE(dims) != 7) {
    PyErr_SetString(PyExc_ValueError, "dims must have 7 entries");
    return false;
  }
  long dv[7];
  for (int i = 0; i < 7; i++) {
    dv[i] = PyLong_AsLong(PyTuple_GET_ITEM(dims, i));
    if (dv[i] < 1) {
      if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "dims must be positive");
      return false;
    }
  }
  n->batch = dv[0], n->tokens = dv[1], n->d = dv[2], n->heads = dv[3], n->d_ff = dv[4];
  n->layers = dv[5];
  *threads = static_cast<int>(dv[6]);
  if (n->layers > kMaxLayers || n->tokens > kMaxTokens || n->d % n->heads) {
    PyErr_SetString(PyExc_ValueError, "unsupported shape for the native trunk");
    return false;
  }
  return true;
}

// per layer: qkv_w, out_w, ff1_w, ff2_w, their transposes, then qkv_b, out_b, ff1_b, ff2_b,
// n1_w, n1_b, n2_w, n2_b
bool parse_layers(PyObject* ptrs, PyObject* eps, Py_ssize_t first, const Dims& n, Layer* L) {
  if (PyTuple_GET_SIZE(ptrs) != first + 16 * n.layers || PyTuple_GET_SIZE(eps) != 2 * n.layers) {
    PyErr_SetString(PyExc_ValueError, "wrong number of pointers or eps values");
    return false;
  }
  Py_ssize_t i = first;
  for (int l = 0; l < n.layers; l++) {
    Layer& a = L[l];
    const float** fields[] = {&a.qkv_w, &a.out_w, &a.ff1_w, &a.ff2_w, &a.qkv_t, &a.out_t,
                              &a.ff1_t, &a.ff2_t, &a.qkv_b, &a.out_b, &a.ff1_b, &a.ff2_b,
                              &a.n1_w,  &a.n1_b,  &a.n2_w,  &a.n2_b};
    for (const float** f : fields) *f = ptr_at(ptrs, i++);
    a.eps1 = static_cast<float>(PyFloat_AsDouble(PyTuple_GET_ITEM(eps, 2 * l)));
    a.eps2 = static_cast<float>(PyFloat_AsDouble(PyTuple_GET_ITEM(eps, 2 * l + 1)));
  }
  return !PyErr_Occurred();
}

// Parses (ptrs, dims, eps), `head` pointers before the layers'; false with an error set.
bool parse_call(PyObject* args, Py_ssize_t head, Dims* n, int* threads, Layer* L,
                PyObject** ptrs) {
  PyObject *dims, *eps;
  if (!PyArg_ParseTuple(args, "O!O!O!", &PyTuple_Type, ptrs, &PyTuple_Type, &dims,
                        &PyTuple_Type, &eps))
    return false;
  return parse_dims(dims, n, threads) && parse_layers(*ptrs, eps, head, *n, L);
}

// forward(ptrs, dims, eps) -> None
//   ptrs = (x, y, workspace, masks or 0, 16 per layer: see parse_layers)
PyObject* py_forward(PyObject*, PyObject* args) {
  Dims n{};
  int threads = 1;
  Layer L[kMaxLayers];
  PyObject* ptrs = nullptr;
  if (!parse_call(args, 4, &n, &threads, L, &ptrs)) return nullptr;
  const float* x = ptr_at(ptrs, 0);
  float* y = const_cast<float*>(ptr_at(ptrs, 1));
  v8* ws = reinterpret_cast<v8*>(const_cast<float*>(ptr_at(ptrs, 2)));
  const v8* mk = reinterpret_cast<const v8*>(ptr_at(ptrs, 3));
  if (PyErr_Occurred()) return nullptr;
  bool ok = false;
  Py_BEGIN_ALLOW_THREADS;
  ok = forward_all(n, L, x, y, ws, mk, threads);
  Py_END_ALLOW_THREADS;
  if (!ok) return PyErr_NoMemory();
  Py_RETURN_NONE;
}

// backward(ptrs, dims, eps) -> None
//   ptrs = (dy, dx, workspace, masks or 0, grads, 16 per layer: see parse_layers)
//   grads: every layer's parameter gradients, flat, in GradSlots order
PyObject* py_backward(PyObject*, PyObject* args) {
  Dims n{};
  int threads = 1;
  Layer L[kMaxLayers];
  PyObject* ptrs = nullptr;
  if (!parse_call(args, 5, &n, &threads, L, &ptrs)) return nullptr;
  const float* dy = ptr_at(ptrs, 0);
  float* dx = const_cast<float*>(ptr_at(ptrs, 1));
  const v8* ws = reinterpret_cast<const v8*>(ptr_at(ptrs, 2));
  const v8* mk = reinterpret_cast<const v8*>(ptr_at(ptrs, 3));
  float* grads = const_cast<float*>(ptr_at(ptrs, 4));
  if (PyErr_Occurred()) return nullptr;
  bool ok = false;
  Py_BEGIN_ALLOW_THREADS;
  ok = backward_all(n, L, dy, dx, ws, mk, grads, threads);
  Py_END_ALLOW_THREADS;
  if (!ok) return PyErr_NoMemory();
  Py_RETURN_NONE;
}

// sizes(dims) -> (groups of 8 sequences, workspace floats per group and layer, mask floats
// per group and layer, gradient floats per layer)
PyObject* py_sizes(PyObject*, PyObject* args) {
  PyObject* dims;
  if (!PyArg_ParseTuple(args, "O!", &PyTuple_Type, &dims)) return nullptr;
  Dims n{};
  int threads = 1;
  if (!parse_dims(dims, &n, &threads)) return nullptr;
  return Py_BuildValue("(llll)", n.groups(), Slots(n).total * kLanes,
                       MaskSlots(n).total * kLanes, GradSlots(n).total);
}

// openmp() -> the OpenMP version this was built with (0: none; on_workers in _lanes.h)
PyObject* py_openmp(PyObject*, PyObject*) { return PyLong_FromLong(kOpenMP); }

PyMethodDef methods[] = {
    {"openmp", py_openmp, METH_NOARGS, "OpenMP version built with (0: none)."},
    {"forward", py_forward, METH_VARARGS, "The trunk's training forward (cddm.model.trunk)."},
    {"backward", py_backward, METH_VARARGS, "The trunk's backward (cddm.model.trunk)."},
    {"sizes", py_sizes, METH_VARARGS, "Groups, workspace, mask and gradient sizes."},
    {nullptr, nullptr, 0, nullptr},
};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_trunk", "Native training trunk.", -1, methods};

}  // namespace

PyMODINIT_FUNC PyInit__trunk(void) { return PyModule_Create(&module); }
