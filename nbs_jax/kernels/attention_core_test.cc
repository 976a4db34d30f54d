// Checks attention_core against a naive double-precision reference, without
// XLA: forward (out, lse) and backward (dq, dk, dv) on random inputs, for each
// instruction set this CPU runs (or those named on the command line), printing
// each case's largest error relative to the reference's largest magnitude.
// Exits 1 if one is over the tolerance, 2 on an unknown or unsupported name.
//
//   g++ -O2 -std=c++17 -pthread attention_core.cc attention_core_test.cc -o test && ./test [isa...]
//
// tests/test_kernels.py builds and runs it natively, and cross-compiled for
// aarch64 under qemu-aarch64 (where it checks the NEON kernels).

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "attention_core.h"

namespace {

using nbs::Shape;

struct Reference {
  std::vector<double> out, lse, dq, dk, dv;
};

// softmax(scale q k^T) v and its vjp, row by row, in double.
Reference Naive(const Shape& s, const std::vector<float>& q, const std::vector<float>& k,
                const std::vector<float>& v, const std::vector<float>& dout, float scale) {
  Reference ref;
  const size_t qn = s.batch * s.nq * s.heads * s.dim, kn = s.batch * s.nk * s.heads * s.dim;
  ref.out.assign(qn, 0.0);
  ref.dq.assign(qn, 0.0);
  ref.lse.assign(s.batch * s.nq * s.heads, 0.0);
  ref.dk.assign(kn, 0.0);
  ref.dv.assign(kn, 0.0);
  auto at = [&](int64_t b, int64_t n, int64_t len, int64_t h) {
    return ((b * len + n) * s.heads + h) * s.dim;
  };
  std::vector<double> p(s.nk), dp(s.nk);
  for (int64_t b = 0; b < s.batch; ++b)
    for (int64_t h = 0; h < s.heads; ++h)
      for (int64_t i = 0; i < s.nq; ++i) {
        const int64_t qi = at(b, i, s.nq, h);
        double mx = -INFINITY;
        for (int64_t j = 0; j < s.nk; ++j) {
          double dot = 0.0;
          for (int64_t d = 0; d < s.dim; ++d) dot += double(q[qi + d]) * k[at(b, j, s.nk, h) + d];
          p[j] = dot * scale;
          mx = std::max(mx, p[j]);
        }
        double sum = 0.0;
        for (int64_t j = 0; j < s.nk; ++j) sum += (p[j] = std::exp(p[j] - mx));
        for (int64_t j = 0; j < s.nk; ++j) p[j] /= sum;
        ref.lse[(b * s.nq + i) * s.heads + h] = mx + std::log(sum);
        for (int64_t j = 0; j < s.nk; ++j)
          for (int64_t d = 0; d < s.dim; ++d) ref.out[qi + d] += p[j] * v[at(b, j, s.nk, h) + d];
        double delta = 0.0;
        for (int64_t d = 0; d < s.dim; ++d) delta += ref.out[qi + d] * dout[qi + d];
        for (int64_t j = 0; j < s.nk; ++j) {
          const int64_t kj = at(b, j, s.nk, h);
          dp[j] = 0.0;
          for (int64_t d = 0; d < s.dim; ++d) dp[j] += double(dout[qi + d]) * v[kj + d];
          const double ds = p[j] * (dp[j] - delta);
          for (int64_t d = 0; d < s.dim; ++d) {
            ref.dv[kj + d] += p[j] * dout[qi + d];
            ref.dk[kj + d] += ds * scale * q[qi + d];
            ref.dq[qi + d] += ds * scale * k[kj + d];
          }
        }
      }
  return ref;
}

// The largest |got - want|, over the largest |want|.
double Error(const std::vector<float>& got, const std::vector<double>& want) {
  double err = 0.0, size = 1e-30;
  for (size_t i = 0; i < want.size(); ++i) {
    err = std::max(err, std::fabs(got[i] - want[i]));
    size = std::max(size, std::fabs(want[i]));
  }
  return err / size;
}

// Tasks on their own threads, joined when the call is over.
class Pool {
 public:
  explicit Pool(int64_t count) {
    threads_.count = count;
    threads_.schedule = [this](std::function<void()> task) { running_.emplace_back(task); };
  }
  const nbs::Threads& threads() const { return threads_; }
  void Join() {
    for (std::thread& t : running_) t.join();
    running_.clear();
  }

 private:
  nbs::Threads threads_;
  std::vector<std::thread> running_;
};

struct Case {
  Shape shape;
  int64_t block_q, threads;
};

}  // namespace

int main(int argc, char** argv) {
  std::vector<nbs::Isa> isas;
  for (int i = 1; i < argc; ++i) {
    nbs::Isa isa;
    if (!nbs::ParseIsa(argv[i], &isa) || !nbs::IsaSupported(isa)) {
      std::printf("unknown or unsupported here: %s\n", argv[i]);
      return 2;
    }
    isas.push_back(isa);
  }
  if (isas.empty()) {
    for (nbs::Isa isa : {nbs::Isa::kGeneric, nbs::Isa::kAvx2, nbs::Isa::kAvx512, nbs::Isa::kNeon})
      if (nbs::IsaSupported(isa)) isas.push_back(isa);
  }
  std::printf("best: %s\n", nbs::IsaName(nbs::BestIsa()));
  // No length a multiple of a block or a vector, cross lengths both ways,
  // head dims below, at and above a vector and one over 64; small and odd
  // query blocks; one thread and several.
  const Case cases[] = {
      {{2, 37, 53, 3, 64}, 0, 3}, {{1, 53, 37, 2, 64}, 7, 2}, {{1, 130, 70, 2, 24}, 0, 1},
      {{1, 49, 100, 1, 128}, 1000, 2}, {{2, 5, 3, 2, 8}, 0, 4}, {{1, 200, 150, 1, 16}, 48, 3},
  };
  const double tolerance = 1e-4;
  std::mt19937 rng(0);
  std::normal_distribution<float> normal;
  bool ok = true;
  for (const Case& c : cases) {
    const Shape& s = c.shape;
    const size_t qn = s.batch * s.nq * s.heads * s.dim, kn = s.batch * s.nk * s.heads * s.dim;
    std::vector<float> q(qn), k(kn), v(kn), dout(qn);
    for (auto* x : {&q, &k, &v, &dout})
      for (float& e : *x) e = normal(rng);
    const float scale = 1.0f / std::sqrt(float(s.dim));
    const Reference ref = Naive(s, q, k, v, dout, scale);
    for (nbs::Isa isa : isas) {
      std::vector<float> out(qn), lse(s.batch * s.nq * s.heads), dq(qn), dk(kn), dv(kn);
      Pool pool(c.threads);
      const char* error = nbs::Forward(isa, s, q.data(), k.data(), v.data(), scale, c.block_q,
                                       pool.threads(), out.data(), lse.data());
      pool.Join();
      if (!error)
        error = nbs::Backward(isa, s, q.data(), k.data(), v.data(), out.data(), lse.data(),
                              dout.data(), scale, pool.threads(), dq.data(), dk.data(), dv.data());
      pool.Join();
      const double errors[] = {Error(out, ref.out), Error(lse, ref.lse), Error(dq, ref.dq),
                               Error(dk, ref.dk), Error(dv, ref.dv)};
      const bool good = !error && *std::max_element(std::begin(errors), std::end(errors)) < tolerance;
      ok = ok && good;
      std::printf("%-7s (%lld, %lld, %lld, %lld, %lld) block_q %lld, %lld threads: out %.1e lse %.1e "
                  "dq %.1e dk %.1e dv %.1e%s%s\n",
                  nbs::IsaName(isa), (long long)s.batch, (long long)s.nq, (long long)s.nk,
                  (long long)s.heads, (long long)s.dim, (long long)c.block_q, (long long)c.threads,
                  errors[0], errors[1], errors[2], errors[3], errors[4], good ? "" : "  FAILED ",
                  error ? error : "");
    }
  }
  std::printf(ok ? "ok\n" : "FAILED\n");
  return ok ? 0 : 1;
}
