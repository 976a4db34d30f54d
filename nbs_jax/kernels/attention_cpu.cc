// Fused exact attention for XLA:CPU, called through the XLA FFI.
//
// out = softmax(scale * q k^T) v for q (..., Nq, H, D) and k, v (..., Nk, H, D),
// fp32, the layout of nbs_jax.attention (every leading axis is a batch axis).
// Nothing of size Nq x Nk exists: the work is split into tiles of one
// (batch, head) and `block_q` query rows, and each tile
//
//   1. copies its query rows, times `scale`, into a (block_q, D) buffer;
//   2. S = Q K^T into a (block_q, Nk) buffer that stays in L2, tracking each
//      row's max on the way (keys padded to a multiple of 16 are left out of
//      the max);
//   3. P = exp(S - rowmax) in place, and each row's sum;
//   4. O = P V, key chunk by key chunk (a chunk of V stays in L1);
//   5. writes O / rowsum.
//
// That is the arithmetic of xla_attention with the softmax over the whole row
// of keys at once, so nothing is rescaled (no online softmax).
//
// Each worker packs the (batch, head) it works on once: K transposed into
// strips of 64 keys, (D, 64) each and contiguous, so that the QK^T
// micro-kernel vectorises along keys (6 query rows x 4 zmm of keys in
// registers, one broadcast-FMA per query row and zmm per dimension), and V as
// contiguous (Nk, D16) rows (D16: D rounded up to 16, zero-padded), so that the
// PV micro-kernel vectorises along D (6 rows x up to 4 zmm of D in registers,
// one broadcast-FMA per row and zmm per key).
//
// Threads: XLA's intra-op thread pool (ffi::ThreadPool). The calling thread
// works too, and waits only for tiles that a running worker has claimed, so it
// never waits on a task the pool has not started (the pool may run tasks
// late, or never in parallel). Workers claim tiles of their own head from a
// per-head counter; a worker whose head is done takes the next untouched head,
// and once none is left it helps the head with the most tiles left (packing
// it again), so a head is packed about once and the tail is balanced.
//
// Without AVX-512 (__AVX512F__ undefined, or NBS_ATTENTION_GENERIC defined) the
// same tiling runs plain loops that the compiler auto-vectorises and std::exp.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <thread>
#include <vector>

#if defined(__AVX512F__) && !defined(NBS_ATTENTION_GENERIC)
#define NBS_AVX512 1
#include <immintrin.h>
#else
#define NBS_AVX512 0
#endif

#include "xla/ffi/api/ffi.h"

#ifndef NBS_KERNEL_CPU
#define NBS_KERNEL_CPU "any"
#endif
#ifndef NBS_KERNEL_SOURCE_HASH
#define NBS_KERNEL_SOURCE_HASH "unknown"
#endif

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kLanes = 16;      // floats per zmm; keys and D are padded to it
constexpr int kRows = 6;            // query rows per register block
constexpr int64_t kStrip = 64;      // keys per QK^T micro-kernel call (4 zmm)
constexpr int64_t kKeyChunk = 128;  // keys per PV pass: 128 x 64 floats of V, 32 KB, in L1
// The default query block: as many rows of kRows as keep the score tile within
// kScoreBudget bytes (in L2 beside the packed strips), from kMinBlockQ (fewer
// rows would stream K and V from L3 once per few rows) to kMaxDefaultBlockQ.
// NBS-L at 966x546 gets 96 rows for its 2696 keys, 72 for 5392.
constexpr int64_t kScoreBudget = 1536 * 1024;
constexpr int64_t kMinBlockQ = 48;
constexpr int64_t kMaxDefaultBlockQ = 96;
constexpr int64_t kMaxBlockQ = 1024;

int64_t RoundUp(int64_t x, int64_t m) { return (x + m - 1) / m * m; }

struct Buffer {
  float* data = nullptr;
  size_t size = 0;
  void Ensure(size_t count) {
    if (count <= size) return;
    std::free(data);
    size_t bytes = static_cast<size_t>(RoundUp(static_cast<int64_t>(count * sizeof(float)), 64));
    data = static_cast<float*>(std::aligned_alloc(64, bytes));
    size = data ? count : 0;
  }
  ~Buffer() { std::free(data); }
};

struct Problem {
  const float* q;
  const float* k;
  const float* v;
  float* out;
  int64_t batch, nq, nk, heads, dim;
  float scale;
  int64_t block_q;  // query rows per tile
  int64_t num_qb;   // tiles per (batch, head)
  int64_t nkp;      // Nk rounded up to 16
  int64_t dp;       // D rounded up to 16
  int64_t lds;      // row stride of the score buffer
};

struct Workspace {
  Buffer kt;   // K^T in strips: strip at key j0 starts at j0 * D, (D, width) row-major
  Buffer vp;   // V: (Nk, dp)
  Buffer qt;   // scaled query rows: (block_q, D)
  Buffer s;    // scores, then probabilities: (block_q, lds)
  Buffer acc;  // P V: (block_q, dp)
  Buffer rmax; // per-row running max: (block_q, 16)
  std::vector<float> rsum;
  int64_t packed = -1;  // the (batch * head) whose K and V are packed

  bool Allocate(const Problem& p) {
    kt.Ensure(p.nkp * p.dim);
    vp.Ensure(p.nk * p.dp);
    qt.Ensure(p.block_q * p.dim);
    s.Ensure(p.block_q * p.lds);
    acc.Ensure(p.block_q * p.dp);
    rmax.Ensure(p.block_q * kLanes);
    rsum.resize(p.block_q);
    return kt.data && vp.data && qt.data && s.data && acc.data && rmax.data;
  }
};

// ----------------------------------------------------------------- packing

void PackHead(const Problem& p, int64_t bh, Workspace& w) {
  const int64_t b = bh / p.heads, h = bh % p.heads;
  const int64_t row = p.heads * p.dim;  // stride between tokens
  const float* k0 = p.k + (b * p.nk * p.heads + h) * p.dim;
  const float* v0 = p.v + (b * p.nk * p.heads + h) * p.dim;
  const int64_t d_count = p.dim;
  for (int64_t j0 = 0; j0 < p.nkp; j0 += kStrip) {
    const int64_t width = std::min(kStrip, p.nkp - j0);
    float* strip = w.kt.data + j0 * d_count;  // (D, width)
    const int64_t valid = std::min(width, p.nk - j0);
    for (int64_t jj = 0; jj < valid; ++jj) {
      const float* src = k0 + (j0 + jj) * row;
      for (int64_t d = 0; d < d_count; ++d) strip[d * width + jj] = src[d];
    }
    for (int64_t d = 0; d < d_count; ++d)
      for (int64_t jj = valid; jj < width; ++jj) strip[d * width + jj] = 0.0f;
  }
  for (int64_t j = 0; j < p.nk; ++j) {
    float* dst = w.vp.data + j * p.dp;
    std::memcpy(dst, v0 + j * row, p.dim * sizeof(float));
    for (int64_t d = p.dim; d < p.dp; ++d) dst[d] = 0.0f;
  }
  w.packed = bh;
}

// ----------------------------------------------------------------- AVX-512 kernels

#if NBS_AVX512

// exp(x) for x <= 0 (Cephes expf: x = n ln2 + r, |r| <= ln2 / 2, a degree-6
// polynomial in r, then 2^n by scalef, which flushes to 0 below 2^-149).
// Within 2 ulp of expf on the inputs softmax gives it.
inline __m512 Exp(__m512 x) {
  x = _mm512_max_ps(x, _mm512_set1_ps(-104.0f));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 y = _mm512_set1_ps(1.9875691500e-4f);
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(1.3981999507e-3f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(8.3334519073e-3f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(4.1665795894e-2f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(1.6666665459e-1f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(5.0000001201e-1f));
  const __m512 r2 = _mm512_mul_ps(r, r);
  y = _mm512_fmadd_ps(y, r2, _mm512_add_ps(r, _mm512_set1_ps(1.0f)));
  return _mm512_scalef_ps(y, n);
}

// acc[0:R, 0:16 NZ] += A[0:R, 0:n] B[0:n, 0:16 NZ]: per step one row of B
// in NZ zmm, broadcast-FMA'd with each of the R rows' element. The shared
// inner loop of QkBlock (A = Q, B = K^T) and PvBlock (A = P, B = V).
template <int R, int NZ>
inline void FmaPanel(const float* a, int64_t lda, const float* b, int64_t ldb, int64_t n,
                     __m512 (&acc)[R][NZ]) {
  for (int64_t i = 0; i < n; ++i) {
    __m512 row[NZ];
#pragma GCC unroll 4
    for (int z = 0; z < NZ; ++z) row[z] = _mm512_load_ps(b + i * ldb + z * kLanes);
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) {
      const __m512 x = _mm512_set1_ps(a[r * lda + i]);
#pragma GCC unroll 4
      for (int z = 0; z < NZ; ++z) acc[r][z] = _mm512_fmadd_ps(x, row[z], acc[r][z]);
    }
  }
}

// S[0:R, 0:16 NZ] = Q[0:R] K^T[:, strip]; rmax[r] = max(rmax[r], row r), the
// last zmm's lanes masked by `last` (padded keys).
template <int R, int NZ>
inline void QkBlock(const float* q, int64_t ldq, const float* kt, int64_t ldk, int64_t dim,
                    float* s, int64_t lds, float* rmax, __mmask16 last) {
  __m512 acc[R][NZ];
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int z = 0; z < NZ; ++z) acc[r][z] = _mm512_setzero_ps();
  FmaPanel<R, NZ>(q, ldq, kt, ldk, dim, acc);
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r) {
    __m512 m = _mm512_load_ps(rmax + r * kLanes);
#pragma GCC unroll 4
    for (int z = 0; z < NZ; ++z) {
      _mm512_store_ps(s + r * lds + z * kLanes, acc[r][z]);
      m = (z == NZ - 1) ? _mm512_mask_max_ps(m, last, m, acc[r][z]) : _mm512_max_ps(m, acc[r][z]);
    }
    _mm512_store_ps(rmax + r * kLanes, m);
  }
}

// acc[0:R, 0:16 NZ] (+)= P[0:R, keys] V[keys, 0:16 NZ].
template <int R, int NZ>
inline void PvBlock(const float* p, int64_t ldp, const float* v, int64_t ldv, int64_t keys,
                    float* acc_out, int64_t ldo, bool first) {
  __m512 acc[R][NZ];
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int z = 0; z < NZ; ++z)
      acc[r][z] = first ? _mm512_setzero_ps() : _mm512_load_ps(acc_out + r * ldo + z * kLanes);
  FmaPanel<R, NZ>(p, ldp, v, ldv, keys, acc);
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int z = 0; z < NZ; ++z) _mm512_store_ps(acc_out + r * ldo + z * kLanes, acc[r][z]);
}

template <int NZ>
inline void QkDispatchRows(int rows, const float* q, int64_t ldq, const float* kt, int64_t ldk,
                           int64_t dim, float* s, int64_t lds, float* rmax, __mmask16 last) {
  switch (rows) {
    case 6: return QkBlock<6, NZ>(q, ldq, kt, ldk, dim, s, lds, rmax, last);
    case 5: return QkBlock<5, NZ>(q, ldq, kt, ldk, dim, s, lds, rmax, last);
    case 4: return QkBlock<4, NZ>(q, ldq, kt, ldk, dim, s, lds, rmax, last);
    case 3: return QkBlock<3, NZ>(q, ldq, kt, ldk, dim, s, lds, rmax, last);
    case 2: return QkBlock<2, NZ>(q, ldq, kt, ldk, dim, s, lds, rmax, last);
    default: return QkBlock<1, NZ>(q, ldq, kt, ldk, dim, s, lds, rmax, last);
  }
}

template <int NZ>
inline void PvDispatchRows(int rows, const float* p, int64_t ldp, const float* v, int64_t ldv,
                           int64_t keys, float* acc, int64_t ldo, bool first) {
  switch (rows) {
    case 6: return PvBlock<6, NZ>(p, ldp, v, ldv, keys, acc, ldo, first);
    case 5: return PvBlock<5, NZ>(p, ldp, v, ldv, keys, acc, ldo, first);
    case 4: return PvBlock<4, NZ>(p, ldp, v, ldv, keys, acc, ldo, first);
    case 3: return PvBlock<3, NZ>(p, ldp, v, ldv, keys, acc, ldo, first);
    case 2: return PvBlock<2, NZ>(p, ldp, v, ldv, keys, acc, ldo, first);
    default: return PvBlock<1, NZ>(p, ldp, v, ldv, keys, acc, ldo, first);
  }
}

void Scores(const Problem& p, Workspace& w, int64_t rows) {
  for (int64_t r = 0; r < rows; ++r)
    _mm512_store_ps(w.rmax.data + r * kLanes,
                    _mm512_set1_ps(-std::numeric_limits<float>::infinity()));
  for (int64_t j0 = 0; j0 < p.nkp; j0 += kStrip) {
    const int64_t width = std::min(kStrip, p.nkp - j0);
    const float* strip = w.kt.data + j0 * p.dim;
    const int64_t pad = j0 + width - p.nk;  // padded keys in this strip's last zmm
    const __mmask16 last = pad > 0 ? static_cast<__mmask16>((1u << (kLanes - pad)) - 1) : 0xFFFF;
    for (int64_t r0 = 0; r0 < rows; r0 += kRows) {
      const int r = static_cast<int>(std::min<int64_t>(kRows, rows - r0));
      const float* q = w.qt.data + r0 * p.dim;
      float* s = w.s.data + r0 * p.lds + j0;
      float* m = w.rmax.data + r0 * kLanes;
      switch (width / kLanes) {
        case 4: QkDispatchRows<4>(r, q, p.dim, strip, width, p.dim, s, p.lds, m, last); break;
        case 3: QkDispatchRows<3>(r, q, p.dim, strip, width, p.dim, s, p.lds, m, last); break;
        case 2: QkDispatchRows<2>(r, q, p.dim, strip, width, p.dim, s, p.lds, m, last); break;
        default: QkDispatchRows<1>(r, q, p.dim, strip, width, p.dim, s, p.lds, m, last); break;
      }
    }
  }
}

void Softmax(const Problem& p, Workspace& w, int64_t rows) {
  const int64_t full = p.nk / kLanes * kLanes;
  const __mmask16 tail = static_cast<__mmask16>((1u << (p.nk - full)) - 1);
  for (int64_t r = 0; r < rows; ++r) {
    const __m512 m = _mm512_set1_ps(_mm512_reduce_max_ps(_mm512_load_ps(w.rmax.data + r * kLanes)));
    float* s = w.s.data + r * p.lds;
    __m512 sum0 = _mm512_setzero_ps(), sum1 = _mm512_setzero_ps();
    int64_t j = 0;
    for (; j + 2 * kLanes <= full; j += 2 * kLanes) {
      const __m512 e0 = Exp(_mm512_sub_ps(_mm512_load_ps(s + j), m));
      const __m512 e1 = Exp(_mm512_sub_ps(_mm512_load_ps(s + j + kLanes), m));
      _mm512_store_ps(s + j, e0);
      _mm512_store_ps(s + j + kLanes, e1);
      sum0 = _mm512_add_ps(sum0, e0);
      sum1 = _mm512_add_ps(sum1, e1);
    }
    for (; j < full; j += kLanes) {
      const __m512 e = Exp(_mm512_sub_ps(_mm512_load_ps(s + j), m));
      _mm512_store_ps(s + j, e);
      sum0 = _mm512_add_ps(sum0, e);
    }
    if (tail) {
      const __m512 e = _mm512_maskz_mov_ps(tail, Exp(_mm512_sub_ps(_mm512_load_ps(s + j), m)));
      _mm512_store_ps(s + j, e);  // padded keys get 0
      sum0 = _mm512_add_ps(sum0, e);
    }
    w.rsum[r] = _mm512_reduce_add_ps(_mm512_add_ps(sum0, sum1));
  }
}

void Values(const Problem& p, Workspace& w, int64_t rows) {
  for (int64_t c0 = 0; c0 < p.nk; c0 += kKeyChunk) {
    const int64_t keys = std::min(kKeyChunk, p.nk - c0);
    for (int64_t r0 = 0; r0 < rows; r0 += kRows) {
      const int r = static_cast<int>(std::min<int64_t>(kRows, rows - r0));
      const float* prob = w.s.data + r0 * p.lds + c0;
      for (int64_t d0 = 0; d0 < p.dp; d0 += 4 * kLanes) {
        const float* v = w.vp.data + c0 * p.dp + d0;
        float* acc = w.acc.data + r0 * p.dp + d0;
        const bool first = c0 == 0;
        switch (std::min<int64_t>(4, (p.dp - d0) / kLanes)) {
          case 4: PvDispatchRows<4>(r, prob, p.lds, v, p.dp, keys, acc, p.dp, first); break;
          case 3: PvDispatchRows<3>(r, prob, p.lds, v, p.dp, keys, acc, p.dp, first); break;
          case 2: PvDispatchRows<2>(r, prob, p.lds, v, p.dp, keys, acc, p.dp, first); break;
          default: PvDispatchRows<1>(r, prob, p.lds, v, p.dp, keys, acc, p.dp, first); break;
        }
      }
    }
  }
}

#else  // ----------------------------------------------------------------- generic kernels

void Scores(const Problem& p, Workspace& w, int64_t rows) {
  for (int64_t r = 0; r < rows; ++r) w.rmax.data[r] = -std::numeric_limits<float>::infinity();
  for (int64_t j0 = 0; j0 < p.nkp; j0 += kStrip) {
    const int64_t width = std::min(kStrip, p.nkp - j0);
    const int64_t valid = std::min(width, p.nk - j0);
    const float* strip = w.kt.data + j0 * p.dim;
    for (int64_t r = 0; r < rows; ++r) {
      const float* q = w.qt.data + r * p.dim;
      float* s = w.s.data + r * p.lds + j0;
      for (int64_t jj = 0; jj < width; ++jj) s[jj] = 0.0f;
      for (int64_t d = 0; d < p.dim; ++d) {
        const float a = q[d];
        const float* kt = strip + d * width;
        for (int64_t jj = 0; jj < width; ++jj) s[jj] += a * kt[jj];
      }
      float m = w.rmax.data[r];
      for (int64_t jj = 0; jj < valid; ++jj) m = std::max(m, s[jj]);
      w.rmax.data[r] = m;
    }
  }
}

void Softmax(const Problem& p, Workspace& w, int64_t rows) {
  for (int64_t r = 0; r < rows; ++r) {
    const float m = w.rmax.data[r];
    float* s = w.s.data + r * p.lds;
    float sum = 0.0f;
    for (int64_t j = 0; j < p.nk; ++j) {
      s[j] = std::exp(s[j] - m);
      sum += s[j];
    }
    w.rsum[r] = sum;
  }
}

void Values(const Problem& p, Workspace& w, int64_t rows) {
  for (int64_t r = 0; r < rows; ++r) {
    float* acc = w.acc.data + r * p.dp;
    for (int64_t d = 0; d < p.dp; ++d) acc[d] = 0.0f;
    const float* prob = w.s.data + r * p.lds;
    for (int64_t j = 0; j < p.nk; ++j) {
      const float a = prob[j];
      const float* v = w.vp.data + j * p.dp;
      for (int64_t d = 0; d < p.dp; ++d) acc[d] += a * v[d];
    }
  }
}

#endif

// ----------------------------------------------------------------- one tile

void Tile(const Problem& p, Workspace& w, int64_t bh, int64_t qblock) {
  if (w.packed != bh) PackHead(p, bh, w);
  const int64_t b = bh / p.heads, h = bh % p.heads;
  const int64_t q0 = qblock * p.block_q;
  const int64_t rows = std::min(p.block_q, p.nq - q0);
  const int64_t row = p.heads * p.dim;
  const float* q = p.q + ((b * p.nq + q0) * p.heads + h) * p.dim;
  for (int64_t r = 0; r < rows; ++r) {
    float* dst = w.qt.data + r * p.dim;
    const float* src = q + r * row;
    for (int64_t d = 0; d < p.dim; ++d) dst[d] = src[d] * p.scale;
  }
  Scores(p, w, rows);
  Softmax(p, w, rows);
  Values(p, w, rows);
  float* out = p.out + ((b * p.nq + q0) * p.heads + h) * p.dim;
  for (int64_t r = 0; r < rows; ++r) {
    const float sum = w.rsum[r];
    const float* acc = w.acc.data + r * p.dp;
    float* dst = out + r * row;
    for (int64_t d = 0; d < p.dim; ++d) dst[d] = acc[d] / sum;
  }
}

// ----------------------------------------------------------------- scheduling

struct Job {
  Problem p;
  int64_t num_heads;  // batch * heads
  int64_t total;      // tiles
  std::atomic<int64_t> next_head{0};
  std::unique_ptr<std::atomic<int64_t>[]> head_next;  // next query block of each head
  std::atomic<int64_t> done{0};
  std::atomic<bool> failed{false};

  explicit Job(const Problem& problem)
      : p(problem),
        num_heads(problem.batch * problem.heads),
        total(problem.batch * problem.heads * problem.num_qb),
        head_next(new std::atomic<int64_t>[problem.batch * problem.heads]) {
    for (int64_t i = 0; i < num_heads; ++i) head_next[i].store(0, std::memory_order_relaxed);
  }

  // A head to work on: the next untouched one, else the one with the most
  // tiles left (at least 2: a single tile is not worth packing a head for);
  // -1 when there is nothing worth taking.
  int64_t PickHead() {
    const int64_t fresh = next_head.fetch_add(1, std::memory_order_relaxed);
    if (fresh < num_heads) return fresh;
    int64_t best = -1, most = 1;
    for (int64_t i = 0; i < num_heads; ++i) {
      const int64_t left = p.num_qb - head_next[i].load(std::memory_order_relaxed);
      if (left > most) best = i, most = left;
    }
    return best;
  }

  // Runs tiles until none is left to claim. Tiles claimed elsewhere but not
  // finished are the claimer's to finish.
  void Work() {
    int64_t current = -1;
    Workspace w;
    bool allocated = false;
    while (true) {
      if (current < 0) {
        // Every head with tiles left has an owner that claims them to the
        // last (owners leave a head only once it is exhausted).
        current = PickHead();
        if (current < 0) return;
      }
      const int64_t qblock = head_next[current].fetch_add(1, std::memory_order_relaxed);
      if (qblock >= p.num_qb) {
        current = -1;
        continue;
      }
      if (!allocated) {
        if (!w.Allocate(p)) {
          failed.store(true);
          // Count this tile and every tile of no use any more as done, so that
          // the caller stops waiting; the call reports an error.
          done.fetch_add(1, std::memory_order_acq_rel);
          continue;
        }
        allocated = true;
      }
      Tile(p, w, current, qblock);
      done.fetch_add(1, std::memory_order_acq_rel);
    }
  }
};

ffi::Error Attention(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                     ffi::Buffer<ffi::F32> v, ffi::ResultBuffer<ffi::F32> out, float scale,
                     int64_t block_q, int64_t max_threads) {
  const auto qd = q.dimensions(), kd = k.dimensions(), vd = v.dimensions();
  const size_t rank = qd.size();
  if (rank < 3 || kd.size() != rank || vd.size() != rank)
    return ffi::Error::InvalidArgument("nbs_attention: q, k, v must be (..., N, H, D) alike");
  int64_t batch = 1;
  for (size_t i = 0; i + 3 < rank; ++i) {
    if (kd[i] != qd[i] || vd[i] != qd[i])
      return ffi::Error::InvalidArgument("nbs_attention: q, k, v batch axes differ");
    batch *= qd[i];
  }
  for (size_t i = rank - 3; i < rank; ++i)
    if (kd[i] != vd[i]) return ffi::Error::InvalidArgument("nbs_attention: k and v differ");
  if (kd[rank - 2] != qd[rank - 2] || kd[rank - 1] != qd[rank - 1])
    return ffi::Error::InvalidArgument("nbs_attention: q and k heads or head_dim differ");
  Problem p;
  p.q = q.typed_data();
  p.k = k.typed_data();
  p.v = v.typed_data();
  p.out = out->typed_data();
  p.batch = batch;
  p.nq = qd[rank - 3];
  p.nk = kd[rank - 3];
  p.heads = qd[rank - 2];
  p.dim = qd[rank - 1];
  p.scale = scale;
  if (p.batch * p.nq * p.heads * p.dim == 0) return ffi::Error::Success();
  if (p.nk == 0) {
    // Softmax over no keys: 0 / 0, as the einsum reference gives.
    std::fill(p.out, p.out + p.batch * p.nq * p.heads * p.dim,
              std::numeric_limits<float>::quiet_NaN());
    return ffi::Error::Success();
  }
  p.nkp = RoundUp(p.nk, kLanes);
  p.dp = RoundUp(p.dim, kLanes);
  // Rows of the score buffer 4 KB apart would share L1 sets in the PV pass.
  p.lds = p.nkp % 1024 == 0 ? p.nkp + kLanes : p.nkp;
  if (block_q > 0) {
    p.block_q = std::min(block_q, kMaxBlockQ);
  } else {
    const int64_t fit = kScoreBudget / (p.lds * static_cast<int64_t>(sizeof(float)));
    p.block_q = std::clamp(fit / kRows * kRows, kMinBlockQ, kMaxDefaultBlockQ);
  }
  p.block_q = std::min(p.block_q, p.nq);
  p.num_qb = (p.nq + p.block_q - 1) / p.block_q;

  auto job = std::make_shared<Job>(p);
  int64_t threads = std::max<int64_t>(1, pool.num_threads());
  if (max_threads > 0) threads = std::min(threads, max_threads);
  threads = std::min(threads, job->total);
  // The helpers and the caller each take the next untouched head.
  for (int64_t t = 1; t < threads; ++t) pool.Schedule([job] { job->Work(); });
  job->Work();
  while (job->done.load(std::memory_order_acquire) < job->total) std::this_thread::yield();
  if (job->failed.load()) return ffi::Error::Internal("nbs_attention: out of memory");
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(NbsAttentionF32, Attention,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("scale")
                                  .Attr<int64_t>("block_q")
                                  .Attr<int64_t>("max_threads"));

// Which kernels were compiled in, and from which source (nbs_jax.kernels
// refuses a library built from another version of this file).
extern "C" const char* NbsAttentionVariant() { return NBS_AVX512 ? "avx512" : "generic"; }
extern "C" const char* NbsAttentionSourceHash() { return NBS_KERNEL_SOURCE_HASH; }
// The instruction sets it was compiled for: a fingerprint of the build CPU's
// flags under -march=native, "any" for the generic build.
extern "C" const char* NbsAttentionCpu() { return NBS_KERNEL_CPU; }
