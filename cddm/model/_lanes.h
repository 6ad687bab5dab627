// SIMD helpers shared by the native kernels (_fused.cpp, _trunk.cpp): 8 fp32 lanes of
// GCC vector extensions, one sequence a lane, activations laid out [token][feature][lane];
// a linear layer over such activations with torch's weight layout; 2^x for softmax.
// Included inside each file's anonymous namespace (after <new> and <vector>).
#pragma once

constexpr int kLanes = 8;
typedef float v8 __attribute__((vector_size(32)));
typedef int32_t vi8 __attribute__((vector_size(32)));

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define CDDM_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define CDDM_CLONES
#endif
#define CDDM_INLINE static inline __attribute__((always_inline))

typedef float v8u __attribute__((vector_size(32), aligned(4), may_alias));  // unaligned access
CDDM_INLINE v8 loadu(const float* p) { return *reinterpret_cast<const v8u*>(p); }
CDDM_INLINE void storeu(float* p, v8 v) { *reinterpret_cast<v8u*>(p) = v; }

CDDM_INLINE v8 splat(float a) { return v8{} + a; }  // a broadcast (vbroadcastss)

// 2^x for x <= 0 (softmax weights in base 2), lane-parallel: round to the nearest
// integer n with the 1.5 * 2^23 trick, 2^(x - n) by its degree-6 Taylor polynomial
// (|x - n| <= 1/2: relative error < 2e-7), 2^n in the exponent bits. Below -126
// the result is clamped to 2^-126 (a weight of ~1e-38: zero for a softmax).
CDDM_INLINE v8 vexp2(v8 x) {
  x = x < splat(-126.0f) ? splat(-126.0f) : x;
  const v8 magic = splat(12582912.0f);  // 1.5 * 2^23
  const v8 t = x + magic;
  const v8 r = x - (t - magic);
  v8 p = splat(1.5403530393381606e-4f);  // ln2^6 / 720
  p = p * r + splat(1.3333558146428443e-3f);  // ln2^5 / 120
  p = p * r + splat(9.6181291076284772e-3f);  // ln2^4 / 24
  p = p * r + splat(5.5504108664821580e-2f);  // ln2^3 / 6
  p = p * r + splat(2.4022650695910071e-1f);  // ln2^2 / 2
  p = p * r + splat(6.9314718055994531e-1f);  // ln2
  p = p * r + splat(1.0f);
  const vi8 n = __builtin_bit_cast(vi8, t) - __builtin_bit_cast(vi8, magic);
  const vi8 bits = (n + 127) << 23;
  return p * __builtin_bit_cast(v8, bits);
}

// Epilogues of a linear, applied while the results are in registers.
enum Epilogue { kStore = 0, kRelu = 1, kResidual = 2 };

// y[t, o] = b[o] + sum_k W[o, k] x[t, k] on tokens [t0, t0 + TB), outputs [o0, o0 + OB);
// kRelu stores max(y, 0), kResidual adds the result to what y holds (y += W x + b).
template <int TB, int OB, int EPI>
CDDM_INLINE void lin_block(const v8* x, int din, const float* w, const float* b, v8* y,
                           int dout, int t0, int o0) {
  v8 acc[TB][OB];
  for (int j = 0; j < OB; j++) {
    v8 bj = splat(b[o0 + j]);
    for (int i = 0; i < TB; i++)
      acc[i][j] = EPI == kResidual ? y[(t0 + i) * dout + o0 + j] + bj : bj;
  }
  for (int k = 0; k < din; k++) {
    v8 xv[TB];
    for (int i = 0; i < TB; i++) xv[i] = x[(t0 + i) * din + k];
    for (int j = 0; j < OB; j++) {
      const float wj = w[(o0 + j) * din + k];
      for (int i = 0; i < TB; i++) acc[i][j] += xv[i] * wj;
    }
  }
  for (int i = 0; i < TB; i++)
    for (int j = 0; j < OB; j++) {
      v8 r = acc[i][j];
      if (EPI == kRelu) r = r > splat(0.0f) ? r : splat(0.0f);
      y[(t0 + i) * dout + o0 + j] = r;
    }
}

template <int TB, int EPI>
CDDM_INLINE void lin_rows(const v8* x, int din, const float* w, const float* b, v8* y, int dout,
                          int t0) {
  int o = 0;
  for (; o + 4 <= dout; o += 4) lin_block<TB, 4, EPI>(x, din, w, b, y, dout, t0, o);
  for (; o + 2 <= dout; o += 2) lin_block<TB, 2, EPI>(x, din, w, b, y, dout, t0, o);
  for (; o < dout; o++) lin_block<TB, 1, EPI>(x, din, w, b, y, dout, t0, o);
}

// y [tokens, dout] = x [tokens, din] W^T + b, W row-major [dout, din] (torch's layout).
template <int EPI = kStore>
CDDM_INLINE void linear(const v8* x, int tokens, int din, const float* w, const float* b, v8* y,
                        int dout) {
  // 3 tokens x 4 outputs per block: 12 accumulators + 3 inputs + 1 weight in 16
  // registers, 12 independent FMA chains (a 5-cycle FMA at 2 per cycle needs 10)
  int t = 0;
  for (; t + 3 <= tokens; t += 3) lin_rows<3, EPI>(x, din, w, b, y, dout, t);
  for (; t + 2 <= tokens; t += 2) lin_rows<2, EPI>(x, din, w, b, y, dout, t);
  for (; t < tokens; t++) lin_rows<1, EPI>(x, din, w, b, y, dout, t);
}

// fn(w) for every worker w in [0, workers), side by side on OpenMP threads; false if one
// threw (out of memory; nothing may leave an OpenMP region). The extensions are built
// with -fopenmp and loaded after torch, whose libgomp (same soname) they then share: the
// workers are torch's own intra-op threads. Threads of their own (std::thread) would compete for the cores with those,
// which spin for milliseconds after each of torch's parallel ops: measured here, that
// spin took all of a second thread's gain. What a worker computes depends on w only,
// never on which thread runs it, so results depend on `workers`, not on timing (built
// without OpenMP the workers run one after another: the same results, no gain).
#ifdef _OPENMP
constexpr long kOpenMP = _OPENMP;  // the OpenMP version built against (yyyymm)
#else
constexpr long kOpenMP = 0;  // built without -fopenmp: workers run one after another
#endif

template <typename Fn>
bool on_workers(int workers, Fn fn) {
  if (workers < 1) workers = 1;
  std::vector<char> ok(workers, 1);
#pragma omp parallel for schedule(static, 1) num_threads(workers) if (workers > 1)
  for (int w = 0; w < workers; w++) {
    try {
      fn(w);
    } catch (...) {
      ok[w] = 0;
    }
  }
  for (char c : ok)
    if (!c) return false;
  return true;
}
