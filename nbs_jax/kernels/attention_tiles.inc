// The kernels of one instruction set. attention_core.cc includes this file
// once per instruction set, inside that set's namespace and target pragma,
// after defining Vec (the vector type T of kLanes floats and its operations)
// and the register tile, kRows rows by kCols vectors; the algorithm is
// described there. Nothing here may include a header.

using V = Vec::T;
constexpr int64_t kLanes = Vec::kLanes;
constexpr int64_t kStrip = kCols * kLanes;  // keys per strip of the forward's packed K^T

// Forward: keys per PV pass (a panel of them by kStrip floats of V, 32 KB,
// stays in L1), and the query block. The default block is as many rows of
// kRows as keep the score tile within 3/4 of L2 (beside the packed strips and
// the V panel), from kMinBlockQ (fewer rows would stream K and V from L3 once
// per few rows) to kMaxDefaultBlockQ. NBS-L at 966x546 (2696 and 5392 keys)
// gets 96 and 72 rows with 2 MiB of L2 (AVX-512), 36 and 24 with 512 KiB (AVX2).
constexpr int64_t kKeyChunk = 8192 / kStrip;
constexpr int64_t kMinBlockQ = 4 * kRows;
constexpr int64_t kMaxDefaultBlockQ = 16 * kRows;
constexpr int64_t kMaxBlockQ = 1024;

// Backward: keys per tile (a multiple of every kLanes) and query rows per step.
constexpr int64_t kBlockK = 64;
constexpr int64_t kBlockQ = 16 * kRows;

// ----------------------------------------------------------------- micro-kernels

// acc[0:R][0:NZ] += A[0:R, 0:n] B[0:n, 0:NZ vectors], where A[r, i] is
// a[r * ars + i * ais] (a row-major A, or a transposed view of one) and row i
// of B starts at b + i * ldb: per step one row of B in NZ registers,
// broadcast-FMA'd with each of the R rows' element.
template <int R, int NZ>
inline void Panel(const float* a, int64_t ars, int64_t ais, const float* b, int64_t ldb,
                  int64_t n, V (&acc)[R][NZ]) {
#pragma GCC unroll 2
  for (int64_t i = 0; i < n; ++i) {
    V row[NZ];
#pragma GCC unroll 4
    for (int z = 0; z < NZ; ++z) row[z] = Vec::Load(b + i * ldb + z * kLanes);
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) {
      const V x = Vec::Set1(a[r * ars + i * ais]);
#pragma GCC unroll 4
      for (int z = 0; z < NZ; ++z) acc[r][z] = Vec::Fma(x, row[z], acc[r][z]);
    }
  }
}

// C[0:R, 0:NZ vectors] = A B, plus C itself where `accumulate`.
template <int R, int NZ>
void GemmTile(const float* a, int64_t ars, int64_t ais, const float* b, int64_t ldb, int64_t n,
              float* c, int64_t ldc, bool accumulate) {
  V acc[R][NZ];
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int z = 0; z < NZ; ++z)
      acc[r][z] = accumulate ? Vec::Load(c + r * ldc + z * kLanes) : Vec::Zero();
  Panel<R, NZ>(a, ars, ais, b, ldb, n, acc);
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int z = 0; z < NZ; ++z) Vec::Store(c + r * ldc + z * kLanes, acc[r][z]);
}

// S[0:R, strip] = Q[0:R] K^T[:, strip] (+ bias, -inf on padded keys), and
// each row's running max (kLanes floats per row, reduced later).
template <int R>
void ScoreTile(const float* q, int64_t ldq, const float* strip, int64_t dim, float* s,
               int64_t lds, float* rmax, const float* bias) {
  V acc[R][kCols];
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int z = 0; z < kCols; ++z) acc[r][z] = Vec::Zero();
  Panel<R, kCols>(q, ldq, 1, strip, kStrip, dim, acc);
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r) {
    V m = Vec::Load(rmax + r * kLanes);
#pragma GCC unroll 4
    for (int z = 0; z < kCols; ++z) {
      const V x = bias ? Vec::Add(acc[r][z], Vec::Load(bias + z * kLanes)) : acc[r][z];
      Vec::Store(s + r * lds + z * kLanes, x);
      m = Vec::Max(m, x);
    }
    Vec::Store(rmax + r * kLanes, m);
  }
}

// The tiles by their runtime size: kGemm[R - 1][NZ - 1], kScore[R - 1].
using GemmFn = void (*)(const float*, int64_t, int64_t, const float*, int64_t, int64_t, float*,
                        int64_t, bool);
using ScoreFn = void (*)(const float*, int64_t, const float*, int64_t, float*, int64_t, float*,
                         const float*);

template <int R, int... Z>
constexpr std::array<GemmFn, sizeof...(Z)> GemmRow(std::integer_sequence<int, Z...>) {
  return {{&GemmTile<R, Z + 1>...}};
}
template <int... R>
constexpr std::array<std::array<GemmFn, kCols>, sizeof...(R)> GemmTable(
    std::integer_sequence<int, R...>) {
  return {{GemmRow<R + 1>(std::make_integer_sequence<int, kCols>())...}};
}
template <int... R>
constexpr std::array<ScoreFn, sizeof...(R)> ScoreTable(std::integer_sequence<int, R...>) {
  return {{&ScoreTile<R + 1>...}};
}
constexpr auto kGemm = GemmTable(std::make_integer_sequence<int, kRows>());
constexpr auto kScore = ScoreTable(std::make_integer_sequence<int, kRows>());

// C[0:m, 0:cols vectors] = A[0:m, 0:n] B[0:n, 0:cols vectors] (+ C where
// `accumulate`), A and B as for Panel. Column panels outside, so that a panel
// of B stays in L1 across the row tiles.
void Gemm(int64_t m, int64_t cols, const float* a, int64_t ars, int64_t ais, const float* b,
          int64_t ldb, int64_t n, float* c, int64_t ldc, bool accumulate) {
  for (int64_t z0 = 0; z0 < cols; z0 += kCols) {
    const int nz = static_cast<int>(std::min<int64_t>(kCols, cols - z0));
    for (int64_t r0 = 0; r0 < m; r0 += kRows) {
      const int r = static_cast<int>(std::min<int64_t>(kRows, m - r0));
      kGemm[r - 1][nz - 1](a + r0 * ars, ars, ais, b + z0 * kLanes, ldb, n,
                           c + r0 * ldc + z0 * kLanes, ldc, accumulate);
    }
  }
}

// ----------------------------------------------------------------- forward

struct ForwardPlan {
  ForwardArgs a;
  int64_t block_q;  // query rows per tile
  int64_t num_qb;   // tiles per (batch, head)
  int64_t nkp;      // Nk rounded up to a strip
  int64_t dp;       // D rounded up to a vector
  int64_t lds;      // row stride of the score buffer
};

class ForwardWorker {
 public:
  explicit ForwardWorker(const ForwardPlan& plan) : p_(plan), s_(plan.a.s) {
    // The last strip's padded keys get -inf, so that neither the row max nor
    // the softmax sees them; the last vector of valid keys is masked after
    // the exp (the -inf would not survive its clamp).
    const int64_t last = p_.nkp - kStrip;
    for (int64_t j = 0; j < kStrip; ++j)
      bias_[j] = last + j < s_.nk ? 0.0f : -std::numeric_limits<float>::infinity();
    const int64_t valid = s_.nk % kLanes;
    for (int64_t j = 0; j < kLanes; ++j) tail_[j] = valid == 0 || j < valid ? 1.0f : 0.0f;
  }

  bool Allocate() {
    return kt_.Ensure(p_.nkp * s_.dim) && vp_.Ensure(s_.nk * p_.dp) &&
           qt_.Ensure(p_.block_q * s_.dim) && sc_.Ensure(p_.block_q * p_.lds) &&
           acc_.Ensure(p_.block_q * p_.dp) && rmax_.Ensure(p_.block_q * kLanes) &&
           rsum_.Ensure(p_.block_q);
  }

  void Tile(int64_t bh, int64_t qblock) {
    if (packed_ != bh) Pack(bh);
    const int64_t b = bh / s_.heads, h = bh % s_.heads;
    const int64_t q0 = qblock * p_.block_q;
    const int64_t rows = std::min(p_.block_q, s_.nq - q0);
    const int64_t row = s_.heads * s_.dim;  // stride between tokens
    const float* q = p_.a.q + ((b * s_.nq + q0) * s_.heads + h) * s_.dim;
    for (int64_t r = 0; r < rows; ++r) {
      float* dst = qt_.data + r * s_.dim;
      const float* src = q + r * row;
      for (int64_t d = 0; d < s_.dim; ++d) dst[d] = src[d] * p_.a.scale;
    }
    Scores(rows);
    Softmax(rows, p_.a.lse ? p_.a.lse + (b * s_.nq + q0) * s_.heads + h : nullptr);
    Values(rows);
    float* out = p_.a.out + ((b * s_.nq + q0) * s_.heads + h) * s_.dim;
    for (int64_t r = 0; r < rows; ++r) {
      const float sum = rsum_.data[r];
      const float* acc = acc_.data + r * p_.dp;
      float* dst = out + r * row;
      for (int64_t d = 0; d < s_.dim; ++d) dst[d] = acc[d] / sum;
    }
  }

 private:
  void Pack(int64_t bh) {
    const int64_t b = bh / s_.heads, h = bh % s_.heads;
    const int64_t row = s_.heads * s_.dim;
    const float* k0 = p_.a.k + (b * s_.nk * s_.heads + h) * s_.dim;
    const float* v0 = p_.a.v + (b * s_.nk * s_.heads + h) * s_.dim;
    for (int64_t j0 = 0; j0 < p_.nkp; j0 += kStrip) {
      float* strip = kt_.data + j0 * s_.dim;  // (D, kStrip)
      const int64_t valid = std::min(kStrip, s_.nk - j0);
      for (int64_t jj = 0; jj < valid; ++jj) {
        const float* src = k0 + (j0 + jj) * row;
        for (int64_t d = 0; d < s_.dim; ++d) strip[d * kStrip + jj] = src[d];
      }
      for (int64_t d = 0; d < s_.dim; ++d)
        for (int64_t jj = valid; jj < kStrip; ++jj) strip[d * kStrip + jj] = 0.0f;
    }
    for (int64_t j = 0; j < s_.nk; ++j) {
      float* dst = vp_.data + j * p_.dp;
      std::memcpy(dst, v0 + j * row, s_.dim * sizeof(float));
      std::fill(dst + s_.dim, dst + p_.dp, 0.0f);
    }
    packed_ = bh;
  }

  void Scores(int64_t rows) {
    const V lowest = Vec::Set1(-std::numeric_limits<float>::infinity());
    for (int64_t r = 0; r < rows; ++r) Vec::Store(rmax_.data + r * kLanes, lowest);
    for (int64_t j0 = 0; j0 < p_.nkp; j0 += kStrip) {
      const float* strip = kt_.data + j0 * s_.dim;
      const float* bias = j0 + kStrip > s_.nk ? bias_ : nullptr;
      for (int64_t r0 = 0; r0 < rows; r0 += kRows) {
        const int r = static_cast<int>(std::min<int64_t>(kRows, rows - r0));
        kScore[r - 1](qt_.data + r0 * s_.dim, s_.dim, strip, s_.dim, sc_.data + r0 * p_.lds + j0,
                      p_.lds, rmax_.data + r0 * kLanes, bias);
      }
    }
  }

  // P = exp(S - rowmax) in place over the valid keys, each row's sum, and
  // lse = rowmax + log(sum) at lse[r * heads] (where lse is not null).
  void Softmax(int64_t rows, float* lse) {
    const int64_t full = s_.nk / kLanes * kLanes;
    const V tail = Vec::Load(tail_);
    for (int64_t r = 0; r < rows; ++r) {
      const float mx = Vec::ReduceMax(Vec::Load(rmax_.data + r * kLanes));
      const V m = Vec::Set1(mx);
      float* s = sc_.data + r * p_.lds;
      V sum0 = Vec::Zero(), sum1 = Vec::Zero();
      int64_t j = 0;
      for (; j + 2 * kLanes <= full; j += 2 * kLanes) {
        const V e0 = Vec::Exp(Vec::Sub(Vec::Load(s + j), m));
        const V e1 = Vec::Exp(Vec::Sub(Vec::Load(s + j + kLanes), m));
        Vec::Store(s + j, e0);
        Vec::Store(s + j + kLanes, e1);
        sum0 = Vec::Add(sum0, e0);
        sum1 = Vec::Add(sum1, e1);
      }
      for (; j < full; j += kLanes) {
        const V e = Vec::Exp(Vec::Sub(Vec::Load(s + j), m));
        Vec::Store(s + j, e);
        sum0 = Vec::Add(sum0, e);
      }
      if (full < s_.nk) {
        const V e = Vec::Mul(Vec::Exp(Vec::Sub(Vec::Load(s + j), m)), tail);
        Vec::Store(s + j, e);
        sum0 = Vec::Add(sum0, e);
      }
      const float sum = Vec::ReduceAdd(Vec::Add(sum0, sum1));
      rsum_.data[r] = sum;
      if (lse) lse[r * s_.heads] = mx + std::log(sum);
    }
  }

  void Values(int64_t rows) {
    for (int64_t c0 = 0; c0 < s_.nk; c0 += kKeyChunk) {
      const int64_t keys = std::min(kKeyChunk, s_.nk - c0);
      Gemm(rows, p_.dp / kLanes, sc_.data + c0, p_.lds, 1, vp_.data + c0 * p_.dp, p_.dp, keys,
           acc_.data, p_.dp, c0 > 0);
    }
  }

  const ForwardPlan p_;
  const Shape s_;
  Buffer kt_;    // K^T in strips: the strip at key j0 starts at j0 * D, (D, kStrip) row-major
  Buffer vp_;    // V: (Nk, dp)
  Buffer qt_;    // scaled query rows: (block_q, D)
  Buffer sc_;    // scores, then probabilities: (block_q, lds)
  Buffer acc_;   // P V: (block_q, dp)
  Buffer rmax_;  // per-row running max: (block_q, kLanes)
  Buffer rsum_;  // per-row sum: (block_q)
  alignas(64) float bias_[kStrip];
  alignas(64) float tail_[kLanes];
  int64_t packed_ = -1;  // the (batch * head) whose K and V are packed
};

const char* Forward(const ForwardArgs& a, const Threads& threads) {
  const Shape& s = a.s;
  if (s.batch * s.nq * s.heads == 0) return nullptr;
  if (s.nk == 0) {
    // Softmax over no keys: 0 / 0, as the einsum reference gives.
    std::fill(a.out, a.out + s.batch * s.nq * s.heads * s.dim,
              std::numeric_limits<float>::quiet_NaN());
    if (a.lse)
      std::fill(a.lse, a.lse + s.batch * s.nq * s.heads, -std::numeric_limits<float>::infinity());
    return nullptr;
  }
  ForwardPlan p{a, 0, 0, RoundUp(s.nk, kStrip), RoundUp(s.dim, kLanes), 0};
  // Rows of the score buffer 4 KB apart would share L1 sets in the PV pass.
  p.lds = p.nkp % 1024 == 0 ? p.nkp + kLanes : p.nkp;
  if (a.block_q > 0) {
    p.block_q = std::min(a.block_q, kMaxBlockQ);
  } else {
    const int64_t fit = L2Bytes() * 3 / 4 / (p.lds * static_cast<int64_t>(sizeof(float)));
    p.block_q = std::clamp(fit / kRows * kRows, kMinBlockQ, kMaxDefaultBlockQ);
  }
  p.block_q = std::min(p.block_q, s.nq);
  p.num_qb = (s.nq + p.block_q - 1) / p.block_q;
  return RunTiles<ForwardWorker>(p, s.batch * s.heads, p.num_qb, threads);
}

// ----------------------------------------------------------------- backward

struct BackwardPlan {
  BackwardArgs a;
  int64_t dp;      // D rounded up to a vector
  int64_t num_kb;  // tiles (of kBlockK keys) per (batch, head)
};

class BackwardWorker {
 public:
  explicit BackwardWorker(const BackwardPlan& plan) : p_(plan), s_(plan.a.s) {}

  bool Allocate() {
    const int64_t dp = p_.dp;
    return qs_.Ensure(s_.nq * dp) && dos_.Ensure(s_.nq * dp) && lse_.Ensure(s_.nq) &&
           delta_.Ensure(s_.nq) && kt_.Ensure(s_.dim * kBlockK) && vt_.Ensure(s_.dim * kBlockK) &&
           kr_.Ensure(kBlockK * dp) && dk_.Ensure(kBlockK * dp) && dv_.Ensure(kBlockK * dp) &&
           pr_.Ensure(kBlockQ * kBlockK) && ds_.Ensure(kBlockQ * kBlockK) &&
           dqb_.Ensure(kBlockQ * dp);
  }

  void Tile(int64_t bh, int64_t kblock) {
    if (head_ != bh) PackHead(bh);
    const int64_t b = bh / s_.heads, h = bh % s_.heads, dp = p_.dp, cols = dp / kLanes;
    const int64_t k0 = kblock * kBlockK, keys = std::min(kBlockK, s_.nk - k0);
    const int64_t kv = RoundUp(keys, kLanes) / kLanes;  // vectors of keys
    PackKeys(bh, k0, keys);
    std::mutex& lock = p_.a.head_locks[bh];
    for (int64_t i0 = 0; i0 < s_.nq; i0 += kBlockQ) {
      const int64_t rows = std::min(kBlockQ, s_.nq - i0);
      const float* qs = qs_.data + i0 * dp;
      const float* dos = dos_.data + i0 * dp;
      Gemm(rows, kv, qs, dp, 1, kt_.data, kBlockK, s_.dim, pr_.data, kBlockK, false);   // S
      Gemm(rows, kv, dos, dp, 1, vt_.data, kBlockK, s_.dim, ds_.data, kBlockK, false);  // dP
      for (int64_t r = 0; r < rows; ++r) {
        const V lse = Vec::Set1(lse_.data[i0 + r]), delta = Vec::Set1(delta_.data[i0 + r]);
        float* pr = pr_.data + r * kBlockK;
        float* ds = ds_.data + r * kBlockK;
        for (int64_t z = 0; z < kv * kLanes; z += kLanes) {
          const V prob = Vec::Exp(Vec::Sub(Vec::Load(pr + z), lse));
          Vec::Store(pr + z, prob);
          Vec::Store(ds + z, Vec::Mul(prob, Vec::Sub(Vec::Load(ds + z), delta)));
        }
      }
      // Past `keys`, P and dS hold padding that these never read: the first
      // two produce only the tile's key rows, the third sums over them.
      Gemm(keys, cols, pr_.data, 1, kBlockK, dos, dp, rows, dv_.data, dp, i0 > 0);  // dV += P^T dO
      Gemm(keys, cols, ds_.data, 1, kBlockK, qs, dp, rows, dk_.data, dp, i0 > 0);   // dK += dS^T Q
      Gemm(rows, cols, ds_.data, kBlockK, 1, kr_.data, dp, keys, dqb_.data, dp, false);  // dS K
      const std::lock_guard<std::mutex> guard(lock);
      for (int64_t r = 0; r < rows; ++r) {
        float* dst = p_.a.dq + ((b * s_.nq + i0 + r) * s_.heads + h) * s_.dim;
        const float* src = dqb_.data + r * dp;
        for (int64_t d = 0; d < s_.dim; ++d) dst[d] += p_.a.scale * src[d];
      }
    }
    for (int64_t j = 0; j < keys; ++j) {
      const int64_t at = ((b * s_.nk + k0 + j) * s_.heads + h) * s_.dim;
      std::memcpy(p_.a.dk + at, dk_.data + j * dp, s_.dim * sizeof(float));
      std::memcpy(p_.a.dv + at, dv_.data + j * dp, s_.dim * sizeof(float));
    }
  }

 private:
  // The head's rows of scale * Q and of dO, padded to dp; its lse, and
  // delta = rowsum(dO * O).
  void PackHead(int64_t bh) {
    const int64_t b = bh / s_.heads, h = bh % s_.heads, dp = p_.dp;
    for (int64_t i = 0; i < s_.nq; ++i) {
      const int64_t at = ((b * s_.nq + i) * s_.heads + h) * s_.dim;
      const float *q = p_.a.q + at, *o = p_.a.out + at, *dout = p_.a.dout + at;
      float* qs = qs_.data + i * dp;
      float* dos = dos_.data + i * dp;
      float delta = 0.0f;
      for (int64_t d = 0; d < s_.dim; ++d) {
        qs[d] = q[d] * p_.a.scale;
        dos[d] = dout[d];
        delta += dout[d] * o[d];
      }
      std::fill(qs + s_.dim, qs + dp, 0.0f);
      std::fill(dos + s_.dim, dos + dp, 0.0f);
      lse_.data[i] = p_.a.lse[(b * s_.nq + i) * s_.heads + h];
      delta_.data[i] = delta;
    }
    head_ = bh;
  }

  // The tile's keys: K^T and V^T as (D, kBlockK), K as (kBlockK, dp) rows.
  void PackKeys(int64_t bh, int64_t k0, int64_t keys) {
    const int64_t b = bh / s_.heads, h = bh % s_.heads, dp = p_.dp;
    std::fill(kt_.data, kt_.data + s_.dim * kBlockK, 0.0f);
    std::fill(vt_.data, vt_.data + s_.dim * kBlockK, 0.0f);
    for (int64_t j = 0; j < keys; ++j) {
      const int64_t at = ((b * s_.nk + k0 + j) * s_.heads + h) * s_.dim;
      const float *k = p_.a.k + at, *v = p_.a.v + at;
      float* kr = kr_.data + j * dp;
      for (int64_t d = 0; d < s_.dim; ++d) {
        kt_.data[d * kBlockK + j] = k[d];
        vt_.data[d * kBlockK + j] = v[d];
        kr[d] = k[d];
      }
      std::fill(kr + s_.dim, kr + dp, 0.0f);
    }
  }

  const BackwardPlan p_;
  const Shape s_;
  Buffer qs_, dos_;     // the head's scale * Q and dO: (Nq, dp)
  Buffer lse_, delta_;  // the head's lse and rowsum(dO * O): (Nq)
  Buffer kt_, vt_;      // the tile's K^T and V^T: (D, kBlockK)
  Buffer kr_;           // the tile's K: (kBlockK, dp)
  Buffer dk_, dv_;      // the tile's dK and dV: (kBlockK, dp)
  Buffer pr_, ds_;      // S then P, and dP then dS, of one query block: (kBlockQ, kBlockK)
  Buffer dqb_;          // dS K of one query block: (kBlockQ, dp)
  int64_t head_ = -1;   // the (batch * head) packed in qs_, dos_, lse_, delta_
};

const char* Backward(const BackwardArgs& a, const Threads& threads) {
  const Shape& s = a.s;
  std::fill(a.dq, a.dq + s.batch * s.nq * s.heads * s.dim, 0.0f);
  if (s.nq == 0) {  // no query attends: nothing flows back to the keys
    std::fill(a.dk, a.dk + s.batch * s.nk * s.heads * s.dim, 0.0f);
    std::fill(a.dv, a.dv + s.batch * s.nk * s.heads * s.dim, 0.0f);
    return nullptr;
  }
  const BackwardPlan p{a, RoundUp(s.dim, kLanes), (s.nk + kBlockK - 1) / kBlockK};
  return RunTiles<BackwardWorker>(p, s.batch * s.heads, p.num_kb, threads);
}
