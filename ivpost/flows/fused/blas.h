// Internal: the BLAS and OpenMP entry points of the fused MAF pass, looked up
// in the process (libtorch_cpu links both). Calling sgemm_ directly skips
// ATen's per-call dispatch (~100 GEMMs a training step); without it the GEMMs
// go through at::mm.
#pragma once

#include <cstdint>

namespace ivpost::flows::fused {

/// True when sgemm_ was found in the process.
bool HaveBlas();

/// Sets the calling thread's OpenMP nthreads ICV to 1 (no-op without OpenMP):
/// an OpenMP BLAS reads it on every call.
void SetThreadBlasSerial();

/// Sets the calling thread's nthreads ICV to 1 where it is above 1; returns
/// the previous value for RestoreThreadBlas (0: nothing to restore).
int SerializeThreadBlas();
void RestoreThreadBlas(int saved);

/// On the calling thread, BLAS stays single-threaded while this lives (torch
/// restores nothing here); the previous ICV comes back at scope exit.
class SingleThreadedBlas {
 public:
  SingleThreadedBlas() : saved_(SerializeThreadBlas()) {}
  ~SingleThreadedBlas() { RestoreThreadBlas(saved_); }
  SingleThreadedBlas(const SingleThreadedBlas&) = delete;
  SingleThreadedBlas& operator=(const SingleThreadedBlas&) = delete;

 private:
  int saved_ = 0;
};

/// Row-major C[m, n] = op(A)[m, k] op(B)[k, n] + beta C, op = transpose when
/// ta / tb; lda, ldb, ldc are row strides in floats.
void Gemm(bool ta, bool tb, int64_t m, int64_t n, int64_t k, const float* a, int64_t lda,
          const float* b, int64_t ldb, float beta, float* c, int64_t ldc);

}  // namespace ivpost::flows::fused
