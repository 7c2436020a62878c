#include "ivpost/flows/fused/blas.h"

#include <ATen/ATen.h>
#include <dlfcn.h>

#include "ivpost/flows/fused_flow.h"

namespace ivpost::flows::fused {
namespace {

using SgemmFn = void (*)(const char*, const char*, const int*, const int*, const int*, const float*,
                         const float*, const int*, const float*, const int*, const float*, float*,
                         const int*);
using OmpGetFn = int (*)();
using OmpSetFn = void (*)(int);

struct Runtime {
  SgemmFn sgemm = nullptr;
  OmpGetFn omp_get_max_threads = nullptr;
  OmpSetFn omp_set_num_threads = nullptr;
  Runtime() {
    sgemm = reinterpret_cast<SgemmFn>(dlsym(RTLD_DEFAULT, "sgemm_"));
    omp_get_max_threads = reinterpret_cast<OmpGetFn>(dlsym(RTLD_DEFAULT, "omp_get_max_threads"));
    omp_set_num_threads = reinterpret_cast<OmpSetFn>(dlsym(RTLD_DEFAULT, "omp_set_num_threads"));
  }
  bool HaveOmp() const { return omp_get_max_threads != nullptr && omp_set_num_threads != nullptr; }
};

const Runtime& Rt() {
  static const Runtime runtime;
  return runtime;
}

}  // namespace

bool HaveBlas() { return Rt().sgemm != nullptr; }

void SetThreadBlasSerial() {
  if (Rt().omp_set_num_threads != nullptr) Rt().omp_set_num_threads(1);
}

int SerializeThreadBlas() {
  const Runtime& rt = Rt();
  if (!rt.HaveOmp()) return 0;
  const int saved = rt.omp_get_max_threads();
  if (saved > 1) rt.omp_set_num_threads(1);
  return saved;
}

void RestoreThreadBlas(int saved) {
  if (saved > 1) Rt().omp_set_num_threads(saved);
}

void Gemm(bool ta, bool tb, int64_t m, int64_t n, int64_t k, const float* a, int64_t lda,
          const float* b, int64_t ldb, float beta, float* c, int64_t ldc) {
  if (m <= 0 || n <= 0) return;
  if (k <= 0) {
    for (int64_t i = 0; i < m; ++i) {
      for (int64_t j = 0; j < n; ++j) c[i * ldc + j] = beta == 0.0f ? 0.0f : beta * c[i * ldc + j];
    }
    return;
  }
  const Runtime& rt = Rt();
  if (rt.sgemm != nullptr) {
    // Row-major C = op(A) op(B) is column-major C^T = op(B)^T op(A)^T.
    const char tra = ta ? 'T' : 'N';
    const char trb = tb ? 'T' : 'N';
    const int im = static_cast<int>(m), in = static_cast<int>(n), ik = static_cast<int>(k);
    const int ilda = static_cast<int>(lda), ildb = static_cast<int>(ldb),
              ildc = static_cast<int>(ldc);
    const float alpha = 1.0f;
    rt.sgemm(&trb, &tra, &in, &im, &ik, &alpha, b, &ildb, a, &ilda, &beta, c, &ildc);
    return;
  }
  const auto opts = at::TensorOptions().dtype(at::kFloat);
  at::Tensor at_a = ta ? at::from_blob(const_cast<float*>(a), {k, m}, {lda, 1}, opts).t()
                       : at::from_blob(const_cast<float*>(a), {m, k}, {lda, 1}, opts);
  at::Tensor at_b = tb ? at::from_blob(const_cast<float*>(b), {n, k}, {ldb, 1}, opts).t()
                       : at::from_blob(const_cast<float*>(b), {k, n}, {ldb, 1}, opts);
  at::Tensor at_c = at::from_blob(c, {m, n}, {ldc, 1}, opts);
  at::Tensor prod = at::mm(at_a, at_b);
  if (beta == 0.0f) {
    at_c.copy_(prod);
  } else {
    at_c.mul_(beta).add_(prod);
  }
}

}  // namespace ivpost::flows::fused

namespace ivpost::flows::detail {
bool FusedFlowUsesBlas() { return fused::HaveBlas(); }
}  // namespace ivpost::flows::detail
