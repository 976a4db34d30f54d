// The fused attention's kernels, compiled once per instruction set into one
// library, and the scheduling they share (see attention_core.h).
//
// Forward. The work is split into tiles of one (batch, head) and `block_q`
// query rows, and each tile
//
//   1. copies its query rows, times `scale`, into a (block_q, D) buffer;
//   2. S = Q K^T into a (block_q, Nk) buffer that stays in L2, tracking each
//      row's max on the way (keys padded to a whole strip get -inf);
//   3. P = exp(S - rowmax) in place, each row's sum, and lse = max + log(sum);
//   4. O = P V, key chunk by key chunk (a chunk of V stays in L1);
//   5. writes O / rowsum.
//
// That is the arithmetic of xla_attention with the softmax over the whole row
// of keys at once, so nothing is rescaled (no online softmax). A worker packs
// the (batch, head) it works on once: K transposed into strips of kStrip keys,
// (D, kStrip) each and contiguous, so that the QK^T micro-kernel vectorises
// along keys (kRows query rows x kCols vectors of keys in registers, one
// broadcast-FMA per query row and vector per dimension), and V as contiguous
// (Nk, Dp) rows (Dp: D rounded up to a vector, zero-padded), so that the PV
// micro-kernel vectorises along D.
//
// Backward (FlashAttention-2). Tiles of one (batch, head) and kBlockK keys:
// with delta = rowsum(dO * O), for each block of kBlockQ query rows
//
//   P = exp(S - lse), dP = dO V^T, dS = P (dP - delta),
//   dV += P^T dO, dK += dS^T Q scale, dQ += dS K scale,
//
// dV and dK of the tile's keys accumulate in the worker and are written once;
// dQ's block is added to the output under its head's lock (the tiles of one
// head all add to all of its rows). Five matmuls, each the size of one of
// the forward's two, all through one micro-kernel whose A operand may be a
// transposed view.
//
// Threads. The calling thread works too, and waits only for tiles that a
// running worker has claimed, so it never waits on a task the pool has not
// started (the pool may run tasks late, or never in parallel). Workers claim
// tiles of their own head from a per-head counter; a worker whose head is done
// takes the next untouched head, and once none is left it helps the head with
// the most tiles left (packing it again), so a head is packed about once and
// the tail is balanced.
//
// Instruction sets. attention_tiles.inc holds every kernel once, written
// against a small vector type (Vec: load, store, broadcast, FMA, max, exp,
// reductions) and a register tile (kRows x kCols vectors); it is included once
// per instruction set, each time inside its own namespace and under a target
// pragma (NBS_TARGET_BEGIN), so that one build carries AVX2+FMA, AVX-512 and generic kernels
// on x86-64 (NEON and generic on aarch64) and the caller picks at run time by
// what the CPU has (`__builtin_cpu_supports`). That needs nothing but the
// compiler; a portable SIMD library (Google Highway) would give the same
// dispatch, but it is an external dependency that a machine may not have, and
// these kernels use a dozen operations.

#include "attention_core.h"

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <mutex>
#include <thread>
#include <utility>
#include <vector>

#if defined(__x86_64__)
#include <immintrin.h>
#define NBS_X86 1
#else
#define NBS_X86 0
#endif
#if defined(__aarch64__)
#include <arm_neon.h>
#define NBS_NEON 1
#else
#define NBS_NEON 0
#endif
#if defined(__linux__)
#include <unistd.h>
#endif

// Compiles the functions between them for the instruction sets `isa` names:
// GCC's target pragma, or clang's attribute pragma to the same effect.
#define NBS_PRAGMA(x) _Pragma(#x)
#if defined(__clang__)
#define NBS_TARGET_BEGIN(isa) \
  NBS_PRAGMA(clang attribute push(__attribute__((target(isa))), apply_to = function))
#define NBS_TARGET_END NBS_PRAGMA(clang attribute pop)
#else
#define NBS_TARGET_BEGIN(isa) NBS_PRAGMA(GCC push_options) NBS_PRAGMA(GCC target(isa))
#define NBS_TARGET_END NBS_PRAGMA(GCC pop_options)
#endif

namespace nbs {
namespace {

int64_t RoundUp(int64_t x, int64_t m) { return (x + m - 1) / m * m; }

struct Buffer {
  float* data = nullptr;
  size_t size = 0;
  bool Ensure(size_t count) {
    if (count <= size) return true;
    std::free(data);
    const size_t bytes = static_cast<size_t>(RoundUp(static_cast<int64_t>(count * sizeof(float)), 64));
    data = static_cast<float*>(std::aligned_alloc(64, bytes));
    size = data ? count : 0;
    return data != nullptr;
  }
  Buffer() = default;
  Buffer(const Buffer&) = delete;
  Buffer& operator=(const Buffer&) = delete;
  ~Buffer() { std::free(data); }
};

// This core's L2 in bytes, for the forward's default query block (a row of
// scores per query row has to stay in it). 1 MiB where the OS does not say.
int64_t L2Bytes() {
  static const int64_t bytes = [] {
#if defined(_SC_LEVEL2_CACHE_SIZE)
    const long got = sysconf(_SC_LEVEL2_CACHE_SIZE);
    if (got > 0) return static_cast<int64_t>(got);
#endif
    return int64_t{1} << 20;
  }();
  return bytes;
}

struct ForwardArgs {
  Shape s;
  const float *q, *k, *v;
  float *out, *lse;
  float scale;
  int64_t block_q;  // 0: the default
};

struct BackwardArgs {
  Shape s;
  const float *q, *k, *v, *out, *lse, *dout;
  float *dq, *dk, *dv;
  float scale;
  std::mutex* head_locks;  // one per (batch, head): the adds to its dq
};

// Runs `tiles_per_head` tiles of each of `num_heads` heads on `threads`, each
// worker a `Worker(plan)` with `bool Allocate()` and `void Tile(head, index)`.
template <class Worker, class Plan>
class Job : public std::enable_shared_from_this<Job<Worker, Plan>> {
 public:
  Job(const Plan& plan, int64_t num_heads, int64_t tiles_per_head)
      : plan_(plan),
        num_heads_(num_heads),
        tiles_per_head_(tiles_per_head),
        total_(num_heads * tiles_per_head),
        head_next_(new std::atomic<int64_t>[num_heads]) {
    for (int64_t i = 0; i < num_heads; ++i) head_next_[i].store(0, std::memory_order_relaxed);
  }

  const char* Run(const Threads& threads) {
    const int64_t count = std::min(std::max<int64_t>(1, threads.count), total_);
    // The helpers and the caller each take the next untouched head.
    for (int64_t t = 1; t < count && threads.schedule; ++t) {
      threads.schedule([job = this->shared_from_this()] { job->Work(); });
    }
    Work();
    while (done_.load(std::memory_order_acquire) < total_) std::this_thread::yield();
    return failed_.load() ? "nbs_attention: out of memory" : nullptr;
  }

 private:
  // A head to work on: the next untouched one, else the one with the most
  // tiles left (at least 2: a single tile is not worth packing a head for);
  // -1 when there is nothing worth taking.
  int64_t PickHead() {
    const int64_t fresh = next_head_.fetch_add(1, std::memory_order_relaxed);
    if (fresh < num_heads_) return fresh;
    int64_t best = -1, most = 1;
    for (int64_t i = 0; i < num_heads_; ++i) {
      const int64_t left = tiles_per_head_ - head_next_[i].load(std::memory_order_relaxed);
      if (left > most) best = i, most = left;
    }
    return best;
  }

  // Runs tiles until none is left to claim. Tiles claimed elsewhere but not
  // finished are the claimer's to finish.
  void Work() {
    std::unique_ptr<Worker> worker;
    int64_t current = -1;
    while (true) {
      if (current < 0) {
        // Every head with tiles left has an owner that claims them to the
        // last (owners leave a head only once it is exhausted).
        current = PickHead();
        if (current < 0) return;
      }
      const int64_t index = head_next_[current].fetch_add(1, std::memory_order_relaxed);
      if (index >= tiles_per_head_) {
        current = -1;
        continue;
      }
      if (!worker) {
        worker = std::make_unique<Worker>(plan_);
        if (!worker->Allocate()) failed_.store(true);
      }
      // After a failed allocation every tile still counts as done, so that
      // the caller stops waiting; the call reports the error.
      if (!failed_.load(std::memory_order_relaxed)) worker->Tile(current, index);
      done_.fetch_add(1, std::memory_order_acq_rel);
    }
  }

  const Plan plan_;
  const int64_t num_heads_, tiles_per_head_, total_;
  std::atomic<int64_t> next_head_{0};
  std::unique_ptr<std::atomic<int64_t>[]> head_next_;  // next tile of each head
  std::atomic<int64_t> done_{0};
  std::atomic<bool> failed_{false};
};

template <class Worker, class Plan>
const char* RunTiles(const Plan& plan, int64_t num_heads, int64_t tiles_per_head,
                     const Threads& threads) {
  if (num_heads * tiles_per_head == 0) return nullptr;
  return std::make_shared<Job<Worker, Plan>>(plan, num_heads, tiles_per_head)->Run(threads);
}

// ----------------------------------------------------------------- the kernels, per ISA
//
// Each namespace defines Vec (the vector type T, kLanes floats, and its
// operations) and the register tile kRows x kCols vectors, then includes the
// kernels. Exp(x) is for the x <= 0 that softmax gives it (and the rounding
// above 0 of the backward's S - lse): x = n ln2 + r with |r| <= ln2/2 (n
// rounded by adding 1.5 * 2^23, which leaves n + 127 in the low bits of the
// sum, so shifting them into the exponent field gives 2^n), a degree-5
// minimax polynomial for e^r (1.3e-7 relative error in fp32 arithmetic, about
// an ulp; fitted on Chebyshev nodes), times 2^n. Inputs are clamped below
// where e^x leaves the normal floats (the softmax weights there are below
// 1e-38 of the largest), and NaN stays NaN: the clamp's max takes x as its
// second operand, which x86 returns when either is NaN, and the result is a
// product with the polynomial.

constexpr float kExpLowest = -87.33f;                 // e^x >= 2^-126 above it
constexpr float kLog2e = 1.44269504088896341f;
constexpr float kRoundBias = 12582912.0f + 127.0f;  // 1.5 * 2^23, plus the exponent bias
constexpr float kLn2Hi = 0.693359375f;               // ln 2 = kLn2Hi + kLn2Lo, kLn2Hi exact
constexpr float kLn2Lo = -2.12194440e-4f;
constexpr float kExpPoly[] = {1.00000012f, 0.99999970f,  0.49998894f,
                              0.16667575f, 0.041915383f, 0.0082976464f};

namespace generic {

// Plain loops over 4 floats: the compiler vectorises them for the baseline
// of the target (SSE2 on x86-64).
struct Vec {
  struct T {
    float v[4];
  };
  static constexpr int kLanes = 4;
  static T Zero() { return T{}; }
  static T Set1(float x) { return T{{x, x, x, x}}; }
  static T Load(const float* p) {
    T r;
    std::memcpy(r.v, p, sizeof(r.v));
    return r;
  }
  static void Store(float* p, T x) { std::memcpy(p, x.v, sizeof(x.v)); }
#define NBS_LANEWISE(name, expr)                 \
  static T name(T a, T b) {                      \
    T r;                                         \
    for (int i = 0; i < 4; ++i) r.v[i] = (expr); \
    return r;                                    \
  }
  NBS_LANEWISE(Add, a.v[i] + b.v[i])
  NBS_LANEWISE(Sub, a.v[i] - b.v[i])
  NBS_LANEWISE(Mul, a.v[i] * b.v[i])
  NBS_LANEWISE(Max, a.v[i] > b.v[i] ? a.v[i] : b.v[i])  // b where either is NaN, as on x86
#undef NBS_LANEWISE
  static T Fma(T a, T b, T c) {
    T r;
    for (int i = 0; i < 4; ++i) r.v[i] = a.v[i] * b.v[i] + c.v[i];
    return r;
  }
  static T Exp(T x) {
    for (float& e : x.v) e = std::exp(e);
    return x;
  }
  static float ReduceMax(T x) { return std::max(std::max(x.v[0], x.v[1]), std::max(x.v[2], x.v[3])); }
  static float ReduceAdd(T x) { return (x.v[0] + x.v[1]) + (x.v[2] + x.v[3]); }
};
constexpr int kRows = 4;
constexpr int kCols = 2;

#include "attention_tiles.inc"

}  // namespace generic

#if NBS_X86

NBS_TARGET_BEGIN("avx2,fma")
namespace avx2 {

struct Vec {
  using T = __m256;
  static constexpr int kLanes = 8;
  static T Zero() { return _mm256_setzero_ps(); }
  static T Set1(float x) { return _mm256_set1_ps(x); }
  static T Load(const float* p) { return _mm256_loadu_ps(p); }
  static void Store(float* p, T x) { _mm256_storeu_ps(p, x); }
  static T Add(T a, T b) { return _mm256_add_ps(a, b); }
  static T Sub(T a, T b) { return _mm256_sub_ps(a, b); }
  static T Mul(T a, T b) { return _mm256_mul_ps(a, b); }
  static T Max(T a, T b) { return _mm256_max_ps(a, b); }
  static T Fma(T a, T b, T c) { return _mm256_fmadd_ps(a, b, c); }
  static T Exp(T x) {
    x = _mm256_max_ps(_mm256_set1_ps(kExpLowest), x);
    const T t = _mm256_fmadd_ps(x, _mm256_set1_ps(kLog2e), _mm256_set1_ps(kRoundBias));
    const T n = _mm256_sub_ps(t, _mm256_set1_ps(kRoundBias));
    T r = _mm256_fnmadd_ps(n, _mm256_set1_ps(kLn2Hi), x);
    r = _mm256_fnmadd_ps(n, _mm256_set1_ps(kLn2Lo), r);
    T y = _mm256_set1_ps(kExpPoly[5]);
    for (int i = 4; i >= 0; --i) y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(kExpPoly[i]));
    return _mm256_mul_ps(y, _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_castps_si256(t), 23)));
  }
  static float ReduceMax(T x) {
    __m128 m = _mm_max_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
    m = _mm_max_ps(m, _mm_movehl_ps(m, m));
    return _mm_cvtss_f32(_mm_max_ss(m, _mm_shuffle_ps(m, m, 1)));
  }
  static float ReduceAdd(T x) {
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    return _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps(s, s, 1)));
  }
};
// 16 ymm registers: 6 x 2 accumulators, 2 of B and the broadcast (the
// classic 6x16 sgemm tile).
constexpr int kRows = 6;
constexpr int kCols = 2;

#include "attention_tiles.inc"

}  // namespace avx2
NBS_TARGET_END

NBS_TARGET_BEGIN("avx512f,avx2,fma")
// GCC's AVX-512 intrinsics start from _mm512_undefined_ps(), a self-initialised
// variable that its uninitialised-use warnings take at its word.
#if !defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
namespace avx512 {

struct Vec {
  using T = __m512;
  static constexpr int kLanes = 16;
  static T Zero() { return _mm512_setzero_ps(); }
  static T Set1(float x) { return _mm512_set1_ps(x); }
  static T Load(const float* p) { return _mm512_loadu_ps(p); }
  static void Store(float* p, T x) { _mm512_storeu_ps(p, x); }
  static T Add(T a, T b) { return _mm512_add_ps(a, b); }
  static T Sub(T a, T b) { return _mm512_sub_ps(a, b); }
  static T Mul(T a, T b) { return _mm512_mul_ps(a, b); }
  static T Max(T a, T b) { return _mm512_max_ps(a, b); }
  static T Fma(T a, T b, T c) { return _mm512_fmadd_ps(a, b, c); }
  static T Exp(T x) {
    // 2^n by scalef, from n as a float.
    x = _mm512_max_ps(_mm512_set1_ps(kExpLowest), x);
    const T t = _mm512_fmadd_ps(x, _mm512_set1_ps(kLog2e), _mm512_set1_ps(kRoundBias));
    const T n = _mm512_sub_ps(t, _mm512_set1_ps(kRoundBias));
    T r = _mm512_fnmadd_ps(n, _mm512_set1_ps(kLn2Hi), x);
    r = _mm512_fnmadd_ps(n, _mm512_set1_ps(kLn2Lo), r);
    T y = _mm512_set1_ps(kExpPoly[5]);
    for (int i = 4; i >= 0; --i) y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(kExpPoly[i]));
    return _mm512_scalef_ps(y, n);
  }
  static float ReduceMax(T x) { return _mm512_reduce_max_ps(x); }
  static float ReduceAdd(T x) { return _mm512_reduce_add_ps(x); }
};
// 32 zmm registers: 6 x 4 accumulators, 4 of B and the broadcast.
constexpr int kRows = 6;
constexpr int kCols = 4;

#include "attention_tiles.inc"

}  // namespace avx512
#if !defined(__clang__)
#pragma GCC diagnostic pop
#endif
NBS_TARGET_END

#endif  // NBS_X86

#if NBS_NEON

// NEON is baseline on aarch64: no target attribute needed.
namespace neon {

struct Vec {
  using T = float32x4_t;
  static constexpr int kLanes = 4;
  static T Zero() { return vdupq_n_f32(0.0f); }
  static T Set1(float x) { return vdupq_n_f32(x); }
  static T Load(const float* p) { return vld1q_f32(p); }
  static void Store(float* p, T x) { vst1q_f32(p, x); }
  static T Add(T a, T b) { return vaddq_f32(a, b); }
  static T Sub(T a, T b) { return vsubq_f32(a, b); }
  static T Mul(T a, T b) { return vmulq_f32(a, b); }
  static T Max(T a, T b) { return vmaxq_f32(a, b); }  // NaN if either is
  static T Fma(T a, T b, T c) { return vfmaq_f32(c, a, b); }
  static T Exp(T x) {
    x = vmaxq_f32(vdupq_n_f32(kExpLowest), x);
    const T t = vfmaq_f32(vdupq_n_f32(kRoundBias), x, vdupq_n_f32(kLog2e));
    const T n = vsubq_f32(t, vdupq_n_f32(kRoundBias));
    T r = vfmsq_f32(x, n, vdupq_n_f32(kLn2Hi));
    r = vfmsq_f32(r, n, vdupq_n_f32(kLn2Lo));
    T y = vdupq_n_f32(kExpPoly[5]);
    for (int i = 4; i >= 0; --i) y = vfmaq_f32(vdupq_n_f32(kExpPoly[i]), y, r);
    return vmulq_f32(y, vreinterpretq_f32_s32(vshlq_n_s32(vreinterpretq_s32_f32(t), 23)));
  }
  static float ReduceMax(T x) { return vmaxvq_f32(x); }
  static float ReduceAdd(T x) { return vaddvq_f32(x); }
};
// 32 q registers: 6 x 4 accumulators, 4 of B and the broadcast.
constexpr int kRows = 6;
constexpr int kCols = 4;

#include "attention_tiles.inc"

}  // namespace neon

#endif  // NBS_NEON

}  // namespace

// ----------------------------------------------------------------- dispatch

const char* IsaName(Isa isa) {
  switch (isa) {
    case Isa::kAvx2: return "avx2";
    case Isa::kAvx512: return "avx512";
    case Isa::kNeon: return "neon";
    default: return "generic";
  }
}

bool ParseIsa(std::string_view name, Isa* isa) {
  if (name.empty() || name == "auto") {
    *isa = BestIsa();
    return true;
  }
  for (Isa candidate : {Isa::kGeneric, Isa::kAvx2, Isa::kAvx512, Isa::kNeon}) {
    if (name == IsaName(candidate)) {
      *isa = candidate;
      return true;
    }
  }
  return false;
}

bool IsaSupported(Isa isa) {
  switch (isa) {
    case Isa::kGeneric: return true;
#if NBS_X86
    // libgcc's checks include the OS's support for the wider registers (XCR0).
    case Isa::kAvx2: return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
    case Isa::kAvx512:
      return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx2") &&
             __builtin_cpu_supports("fma");
#endif
#if NBS_NEON
    case Isa::kNeon: return true;
#endif
    default: return false;
  }
}

Isa BestIsa() {
  for (Isa isa : {Isa::kAvx512, Isa::kAvx2, Isa::kNeon}) {
    if (IsaSupported(isa)) return isa;
  }
  return Isa::kGeneric;
}

const char* Forward(Isa isa, const Shape& shape, const float* q, const float* k, const float* v,
                    float scale, int64_t block_q, const Threads& threads, float* out, float* lse) {
  if (!IsaSupported(isa)) return "nbs_attention: this CPU does not run the requested kernels";
  const ForwardArgs args{shape, q, k, v, out, lse, scale, block_q};
  switch (isa) {
#if NBS_X86
    case Isa::kAvx2: return avx2::Forward(args, threads);
    case Isa::kAvx512: return avx512::Forward(args, threads);
#endif
#if NBS_NEON
    case Isa::kNeon: return neon::Forward(args, threads);
#endif
    default: return generic::Forward(args, threads);
  }
}

const char* Backward(Isa isa, const Shape& shape, const float* q, const float* k, const float* v,
                     const float* out, const float* lse, const float* dout, float scale,
                     const Threads& threads, float* dq, float* dk, float* dv) {
  if (!IsaSupported(isa)) return "nbs_attention: this CPU does not run the requested kernels";
  std::unique_ptr<std::mutex[]> locks(new std::mutex[std::max<int64_t>(1, shape.batch * shape.heads)]);
  const BackwardArgs args{shape, q, k, v, out, lse, dout, dq, dk, dv, scale, locks.get()};
  switch (isa) {
#if NBS_X86
    case Isa::kAvx2: return avx2::Backward(args, threads);
    case Isa::kAvx512: return avx512::Backward(args, threads);
#endif
#if NBS_NEON
    case Isa::kNeon: return neon::Backward(args, threads);
#endif
    default: return generic::Backward(args, threads);
  }
}

}  // namespace nbs
