// Dropout masks for training on the CPU (cddm.model.dropout).
//
// Why: torch's CPU dropout draws its mask from one sequential Mersenne Twister
// (bernoulli_), about 13 ns an element on this machine's cores: 20 ms for one
// [256, 12, 512] activation of the H = 256 teacher, nine of them a step, about a
// fifth of the whole training step, against 0.7 ms for the multiply it feeds.
// Here the mask comes from Philox4x32-10 (Salmon et al., SC'11; the counter-based
// generator of cuRAND and JAX): element block i's 128 random bits are a keyed
// function of i alone, so blocks are independent, any order (or SIMD lane) gives
// the same mask, and a 64-bit key drawn from torch's generator makes the masks
// follow torch.manual_seed.
//
// Each element takes 16 of the bits: it is kept, as `scale` (1 / (1 - p)), when
// those 16 bits as an integer are >= `threshold` (round(p * 65536)), else 0. So p
// is quantised to 1/65536 (p = 0.1 drops with probability 0.1000061).
//
// Plain scalar code: 10 rounds of 32-bit products for 8 elements, ~1.2 ns an element
// here (AVX2 builds and a lane-parallel layout measured no faster). The Python wrapper checks shape, dtype and
// contiguity before it hands the pointer here.

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <cstdint>

namespace {

constexpr uint32_t kM0 = 0xD2511F53u, kM1 = 0xCD9E8D57u;  // Philox4x32 multipliers
constexpr uint32_t kW0 = 0x9E3779B9u, kW1 = 0xBB67AE85u;  // Weyl key increments
constexpr int kPerBlock = 8;                               // 128 bits, 16 per element

// Philox4x32-10 of counter (lo, hi, 0, 0) under key (k0, k1): four 32-bit words.
static inline void philox(uint32_t lo, uint32_t hi, uint32_t k0, uint32_t k1, uint32_t out[4]) {
  uint32_t c0 = lo, c1 = hi, c2 = 0, c3 = 0;
  for (int r = 0; r < 10; ++r) {
    const uint64_t p0 = static_cast<uint64_t>(kM0) * c0;
    const uint64_t p1 = static_cast<uint64_t>(kM1) * c2;
    const uint32_t n0 = static_cast<uint32_t>(p1 >> 32) ^ c1 ^ k0;
    const uint32_t n2 = static_cast<uint32_t>(p0 >> 32) ^ c3 ^ k1;
    c1 = static_cast<uint32_t>(p1);
    c3 = static_cast<uint32_t>(p0);
    c0 = n0;
    c2 = n2;
    k0 += kW0;
    k1 += kW1;
  }
  out[0] = c0;
  out[1] = c1;
  out[2] = c2;
  out[3] = c3;
}

// One block's 8 values: `kept` where the element's 16 bits are >= threshold, else 0. T is
// the mask's word: float (its value the scale) or uint16_t (the scale's bfloat16 bits).
template <typename T>
static inline void block(int64_t b, uint32_t k0, uint32_t k1, uint32_t threshold, T kept, T* o) {
  uint32_t w[4];
  philox(static_cast<uint32_t>(b), static_cast<uint32_t>(b >> 32), k0, k1, w);
  for (int j = 0; j < 4; ++j) {
    o[2 * j] = (w[j] & 0xFFFFu) >= threshold ? kept : T{0};
    o[2 * j + 1] = (w[j] >> 16) >= threshold ? kept : T{0};
  }
}

// out[i] = kept where element i's 16 bits are >= threshold, else 0, for i in [0, n):
// element i is half (i % 2) of word (i % 8) / 2 of block i / 8, whatever T, so one key
// drops the same elements in a float32 mask and in a bfloat16 one.
template <typename T>
void fill(T* out, int64_t n, uint64_t key, uint32_t threshold, T kept) {
  const uint32_t k0 = static_cast<uint32_t>(key), k1 = static_cast<uint32_t>(key >> 32);
  const int64_t full = n / kPerBlock;
  for (int64_t b = 0; b < full; ++b) block(b, k0, k1, threshold, kept, out + b * kPerBlock);
  const int64_t rest = n - full * kPerBlock;
  if (rest > 0) {  // the last, partial block: its first `rest` values
    T tail[kPerBlock];
    block(full, k0, k1, threshold, kept, tail);
    for (int64_t j = 0; j < rest; ++j) out[full * kPerBlock + j] = tail[j];
  }
}

PyObject* py_fill_mask16(PyObject*, PyObject* args) {
  unsigned long long ptr = 0, key = 0;
  long long n = 0;
  unsigned int threshold = 0, bits = 0;
  if (!PyArg_ParseTuple(args, "KLKII", &ptr, &n, &key, &threshold, &bits)) return nullptr;
  if (n < 0 || threshold > 65536u || bits > 0xFFFFu) {
    PyErr_SetString(PyExc_ValueError, "n must be >= 0, threshold <= 65536 and bits < 65536");
    return nullptr;
  }
  Py_BEGIN_ALLOW_THREADS
  fill(reinterpret_cast<uint16_t*>(ptr), n, key, threshold, static_cast<uint16_t>(bits));
  Py_END_ALLOW_THREADS
  Py_RETURN_NONE;
}

PyObject* py_fill_mask(PyObject*, PyObject* args) {
  unsigned long long ptr = 0, key = 0;
  long long n = 0;
  unsigned int threshold = 0;
  float scale = 0.0f;
  if (!PyArg_ParseTuple(args, "KLKIf", &ptr, &n, &key, &threshold, &scale)) return nullptr;
  if (n < 0 || threshold > 65536u) {
    PyErr_SetString(PyExc_ValueError, "n must be >= 0 and threshold <= 65536");
    return nullptr;
  }
  Py_BEGIN_ALLOW_THREADS
  fill(reinterpret_cast<float*>(ptr), n, key, threshold, scale);
  Py_END_ALLOW_THREADS
  Py_RETURN_NONE;
}

PyMethodDef kMethods[] = {
    {"fill_mask", py_fill_mask, METH_VARARGS,
     "fill_mask(ptr, n, key, threshold, scale): a float32 dropout multiplier in place."},
    {"fill_mask16", py_fill_mask16, METH_VARARGS,
     "fill_mask16(ptr, n, key, threshold, bits): the same mask as 16-bit words (bfloat16)."},
    {nullptr, nullptr, 0, nullptr},
};

PyModuleDef kModule = {PyModuleDef_HEAD_INIT, "_dropout", "Counter-based dropout masks.", -1,
                       kMethods};

}  // namespace

PyMODINIT_FUNC PyInit__dropout() { return PyModule_Create(&kModule); }
