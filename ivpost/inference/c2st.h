// The classifier two-sample test (C2ST; Lopez-Paz & Oquab 2017, "Revisiting
// Classifier Two-Sample Tests", ICLR) as the simulation-based inference
// benchmark computes it (Lueckmann et al. 2021, AISTATS, Sec. 3; sbibm,
// sbibm/metrics/c2st.py): the cross-validated accuracy of an MLP that tells
// samples of A from samples of B. 0.5 means the classifier cannot tell them
// apart, 1.0 that it always can.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>

namespace ivpost::inference {

/// sbibm's c2st with scikit-learn's MLPClassifier defaults (sklearn,
/// sklearn/neural_network/_multilayer_perceptron.py).
struct C2stOptions {
  int64_t folds = 5;    ///< KFold(n_splits, shuffle=True), as sbibm
  uint64_t seed = 1;    ///< the folds and each fold's classifier (sbibm's random_state)
  bool z_score = true;  ///< z-score both sets by A's mean and standard deviation
  /// Hidden units per layer, two layers; 0 = 10 x D (sbibm).
  int64_t hidden = 0;
  int64_t max_epochs = 10000;     ///< sklearn's max_iter (epochs)
  int64_t batch_size = 200;       ///< min(200, n), sklearn's "auto"
  double learning_rate = 1e-3;    ///< Adam's, sklearn's learning_rate_init
  double alpha = 1e-4;            ///< L2 penalty on the weights
  double tol = 1e-4;              ///< training-loss improvement that counts
  int64_t epochs_no_change = 10;  ///< stop after more epochs than this without one
};

/// The C2ST accuracy of A (float [n, D]) against B (float [m, D]): the mean
/// over folds of the held-out accuracy. Deterministic in options.seed (float64
/// throughout, on the CPU). Throws std::invalid_argument when the column
/// counts differ, a set has fewer rows than folds, a value is not finite, or
/// a column of A is constant (it cannot be z-scored).
double C2st(const at::Tensor& a, const at::Tensor& b, const C2stOptions& options = {});

}  // namespace ivpost::inference
