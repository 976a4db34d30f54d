// The XLA FFI handlers of the fused CPU attention (attention_core.h has the
// math): NbsAttentionF32 (q, k, v -> out, lse) and NbsAttentionBwdF32 (q, k, v,
// out, lse, dout -> dq, dk, dv), fp32, the layout of nbs_jax.attention, every
// leading axis a batch axis. Both run on XLA's intra-op thread pool
// (ffi::ThreadPool), with the instruction set their `isa` attribute names ("":
// the widest this CPU runs, chosen at run time, so one program runs on any
// CPU).

#include <algorithm>
#include <string>
#include <string_view>
#include <utility>

#include "attention_core.h"
#include "xla/ffi/api/ffi.h"

#ifndef NBS_KERNEL_SOURCE_HASH
#define NBS_KERNEL_SOURCE_HASH "unknown"
#endif

namespace ffi = xla::ffi;

namespace {

// The (batch, nq, nk, heads, dim) of q (..., Nq, H, D) against k (..., Nk, H, D).
ffi::ErrorOr<nbs::Shape> Attend(ffi::AnyBuffer::Dimensions qd, ffi::AnyBuffer::Dimensions kd) {
  const size_t rank = qd.size();
  if (rank < 3 || kd.size() != rank)
    return ffi::Unexpected(ffi::Error::InvalidArgument("nbs_attention: q and k must be (..., N, H, D)"));
  nbs::Shape s{1, qd[rank - 3], kd[rank - 3], qd[rank - 2], qd[rank - 1]};
  for (size_t i = 0; i + 3 < rank; ++i) {
    if (kd[i] != qd[i])
      return ffi::Unexpected(ffi::Error::InvalidArgument("nbs_attention: q and k batch axes differ"));
    s.batch *= qd[i];
  }
  if (kd[rank - 2] != s.heads || kd[rank - 1] != s.dim)
    return ffi::Unexpected(
        ffi::Error::InvalidArgument("nbs_attention: q and k heads or head_dim differ"));
  return s;
}

ffi::ErrorOr<nbs::Isa> Resolve(std::string_view name) {
  nbs::Isa isa;
  if (!nbs::ParseIsa(name, &isa))
    return ffi::Unexpected(ffi::Error::InvalidArgument("nbs_attention: unknown isa " + std::string(name)));
  if (!nbs::IsaSupported(isa))
    return ffi::Unexpected(ffi::Error::InvalidArgument(
        "nbs_attention: this CPU does not run the " + std::string(name) + " kernels"));
  return isa;
}

nbs::Threads PoolThreads(ffi::ThreadPool& pool, int64_t max_threads) {
  nbs::Threads threads;
  threads.count = std::max<int64_t>(1, pool.num_threads());
  if (max_threads > 0) threads.count = std::min(threads.count, max_threads);
  threads.schedule = [&pool](std::function<void()> task) { pool.Schedule(std::move(task)); };
  return threads;
}

ffi::Error Done(const char* error) {
  return error ? ffi::Error::Internal(error) : ffi::Error::Success();
}

ffi::Error Forward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                   ffi::Buffer<ffi::F32> v, ffi::ResultBuffer<ffi::F32> out,
                   ffi::ResultBuffer<ffi::F32> lse, float scale, int64_t block_q,
                   int64_t max_threads, std::string_view isa_name) {
  const auto shape = Attend(q.dimensions(), k.dimensions());
  if (shape.has_error()) return shape.error();
  if (!(k.dimensions() == v.dimensions()))
    return ffi::Error::InvalidArgument("nbs_attention: k and v differ");
  const auto isa = Resolve(isa_name);
  if (isa.has_error()) return isa.error();
  return Done(nbs::Forward(*isa, *shape, q.typed_data(), k.typed_data(), v.typed_data(), scale,
                           block_q, PoolThreads(pool, max_threads), out->typed_data(),
                           lse->typed_data()));
}

ffi::Error Backward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                    ffi::Buffer<ffi::F32> v, ffi::Buffer<ffi::F32> out, ffi::Buffer<ffi::F32> lse,
                    ffi::Buffer<ffi::F32> dout, ffi::ResultBuffer<ffi::F32> dq,
                    ffi::ResultBuffer<ffi::F32> dk, ffi::ResultBuffer<ffi::F32> dv, float scale,
                    int64_t max_threads, std::string_view isa_name) {
  const auto shape = Attend(q.dimensions(), k.dimensions());
  if (shape.has_error()) return shape.error();
  if (!(k.dimensions() == v.dimensions()) || !(q.dimensions() == out.dimensions()) ||
      !(q.dimensions() == dout.dimensions()) ||
      static_cast<int64_t>(lse.element_count()) != shape->batch * shape->nq * shape->heads)
    return ffi::Error::InvalidArgument("nbs_attention_bwd: operands of unlike shapes");
  const auto isa = Resolve(isa_name);
  if (isa.has_error()) return isa.error();
  return Done(nbs::Backward(*isa, *shape, q.typed_data(), k.typed_data(), v.typed_data(),
                            out.typed_data(), lse.typed_data(), dout.typed_data(), scale,
                            PoolThreads(pool, max_threads), dq->typed_data(), dk->typed_data(),
                            dv->typed_data()));
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(NbsAttentionF32, Forward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q
                                  .Arg<ffi::Buffer<ffi::F32>>()  // k
                                  .Arg<ffi::Buffer<ffi::F32>>()  // v
                                  .Ret<ffi::Buffer<ffi::F32>>()  // out
                                  .Ret<ffi::Buffer<ffi::F32>>()  // lse
                                  .Attr<float>("scale")
                                  .Attr<int64_t>("block_q")
                                  .Attr<int64_t>("max_threads")
                                  .Attr<std::string_view>("isa"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(NbsAttentionBwdF32, Backward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q
                                  .Arg<ffi::Buffer<ffi::F32>>()  // k
                                  .Arg<ffi::Buffer<ffi::F32>>()  // v
                                  .Arg<ffi::Buffer<ffi::F32>>()  // out
                                  .Arg<ffi::Buffer<ffi::F32>>()  // lse
                                  .Arg<ffi::Buffer<ffi::F32>>()  // dout
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dq
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dk
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dv
                                  .Attr<float>("scale")
                                  .Attr<int64_t>("max_threads")
                                  .Attr<std::string_view>("isa"));

// The source it was built from (nbs_jax.kernels refuses a library built from
// another version), and the instruction sets this CPU runs, widest first, as
// "avx512,avx2,generic".
extern "C" const char* NbsAttentionSourceHash() { return NBS_KERNEL_SOURCE_HASH; }

extern "C" const char* NbsAttentionIsas() {
  static const std::string names = [] {
    std::string joined;
    for (nbs::Isa isa : {nbs::Isa::kAvx512, nbs::Isa::kAvx2, nbs::Isa::kNeon, nbs::Isa::kGeneric}) {
      if (!nbs::IsaSupported(isa)) continue;
      if (!joined.empty()) joined += ",";
      joined += nbs::IsaName(isa);
    }
    return joined;
  }();
  return names.c_str();
}
