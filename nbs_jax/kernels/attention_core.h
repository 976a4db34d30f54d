// The fused exact attention of nbs_jax.kernels, free of XLA: the math, its
// per-instruction-set kernels and their scheduling over threads.
//
// attention_cpu.cc wraps it as XLA FFI handlers; attention_core_test.cc drives
// it directly (checked against a naive reference, natively and, cross-compiled,
// under qemu-aarch64), so it must build with nothing but a C++17 compiler.
//
// Layouts are those of nbs_jax.attention: q (batch, nq, heads, dim), k and v
// (batch, nk, heads, dim), out like q, and the logsumexp of each row of scaled
// scores, lse (batch, nq, heads). Every leading axis of the callers folds into
// `batch`.

#pragma once

#include <cstdint>
#include <functional>
#include <string_view>

namespace nbs {

// The kernels compiled into one library, each run only where the CPU has it.
enum class Isa { kGeneric, kAvx2, kAvx512, kNeon };

const char* IsaName(Isa isa);
// "" and "auto" name the widest instruction set this CPU runs (`BestIsa`);
// false for a name that is none of IsaName's.
bool ParseIsa(std::string_view name, Isa* isa);
// Whether `isa`'s kernels were compiled for this architecture and this CPU
// (and its operating system) runs them.
bool IsaSupported(Isa isa);
Isa BestIsa();

struct Shape {
  int64_t batch, nq, nk, heads, dim;
};

// The threads a call may use: `count`, the caller's included, which works
// too; `schedule` runs a task on another thread, sometime (late, or after the
// caller is done, is fine: the caller never waits on a task that has not
// started).
struct Threads {
  int64_t count = 1;
  std::function<void(std::function<void()>)> schedule;
};

// out = softmax(scale q k^T) v, and lse = the logsumexp of each row of scale q
// k^T (may be null). `block_q`: query rows per tile, 0 for the default.
// Returns null, or what went wrong.
const char* Forward(Isa isa, const Shape& shape, const float* q, const float* k, const float* v,
                    float scale, int64_t block_q, const Threads& threads, float* out, float* lse);

// The gradients of Forward's `out` with respect to q, k and v, given its `out`
// and `lse` and the cotangent `dout` (FlashAttention-2's backward: the
// probabilities are recomputed from lse, tile by tile; nothing of size nq x nk
// exists). Returns null, or what went wrong.
const char* Backward(Isa isa, const Shape& shape, const float* q, const float* k, const float* v,
                     const float* out, const float* lse, const float* dout, float scale,
                     const Threads& threads, float* dq, float* dk, float* dv);

}  // namespace nbs
