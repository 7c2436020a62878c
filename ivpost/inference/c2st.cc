#include "ivpost/inference/c2st.h"

#include <ATen/ATen.h>
#include <ATen/CPUGeneratorImpl.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

#include "ivpost/util/random.h"

namespace ivpost::inference {
namespace {

/// scikit-learn's MLPClassifier for two classes (relu hidden layers, one
/// logistic output), trained by its Adam loop ("_fit_stochastic"), with its
/// loss (mean log loss + 0.5 alpha |W|^2 / batch rows), gradients and
/// stopping rule, written out by hand: the net is small enough that the
/// explicit backward pass costs less than autograd's bookkeeping.
class Classifier {
 public:
  Classifier(int64_t d, int64_t hidden, const C2stOptions& o, at::Generator gen)
      : o_(o), gen_(std::move(gen)) {
    const int64_t sizes[4] = {d, hidden, hidden, 1};
    for (int l = 0; l < 3; ++l) {
      // sklearn's _init_coef: U(-b, b), b = sqrt(6 / (fan_in + fan_out)) for
      // relu nets (its factor 2 is only for logistic hidden layers), weights
      // then biases, layer by layer.
      const double bound = std::sqrt(6.0 / static_cast<double>(sizes[l] + sizes[l + 1]));
      w_[l] = at::empty({sizes[l], sizes[l + 1]}, at::kDouble).uniform_(-bound, bound, gen_);
      b_[l] = at::empty({sizes[l + 1]}, at::kDouble).uniform_(-bound, bound, gen_);
    }
    for (int k = 0; k < 6; ++k) {
      m_[k] = at::zeros_like(Param(k));
      v_[k] = at::zeros_like(Param(k));
    }
  }

  void Fit(const at::Tensor& x, const at::Tensor& y) {
    const int64_t n = x.size(0);
    const int64_t batch = std::min(o_.batch_size, n);
    double best = std::numeric_limits<double>::infinity();
    int64_t no_improvement = 0;
    for (int64_t epoch = 0; epoch < o_.max_epochs; ++epoch) {
      const at::Tensor order = at::randperm(n, gen_, at::kLong);  // sklearn's shuffle=True
      double total = 0;
      for (int64_t start = 0; start < n; start += batch) {
        const at::Tensor idx = order.slice(0, start, std::min(start + batch, n));
        total += Step(x.index_select(0, idx), y.index_select(0, idx)) * idx.size(0);
      }
      const double loss = total / static_cast<double>(n);
      // sklearn's _update_no_improvement_count without early stopping.
      if (loss > best - o_.tol) {
        ++no_improvement;
      } else {
        no_improvement = 0;
      }
      best = std::min(best, loss);
      if (no_improvement > o_.epochs_no_change) break;
    }
  }

  /// Logits [n].
  at::Tensor Logits(const at::Tensor& x) const {
    const at::Tensor h1 = at::relu(at::addmm(b_[0], x, w_[0]));
    const at::Tensor h2 = at::relu(at::addmm(b_[1], h1, w_[1]));
    return at::addmm(b_[2], h2, w_[2]).reshape({-1});
  }

 private:
  at::Tensor& Param(int k) { return k % 2 == 0 ? w_[k / 2] : b_[k / 2]; }

  /// One Adam step on a batch; returns the batch loss.
  double Step(const at::Tensor& x, const at::Tensor& y) {
    const auto rows = static_cast<double>(x.size(0));
    const at::Tensor h1 = at::relu(at::addmm(b_[0], x, w_[0]));
    const at::Tensor h2 = at::relu(at::addmm(b_[1], h1, w_[1]));
    const at::Tensor z = at::addmm(b_[2], h2, w_[2]).reshape({-1});
    // log loss from the logits: softplus(z) - y z (sklearn clips p to
    // [eps, 1 - eps] instead; the two differ only for |z| > 36).
    const double data_loss = (at::softplus(z) - y * z).mean().item<double>();
    const double squares =
        (w_[0].square().sum() + w_[1].square().sum() + w_[2].square().sum()).item<double>();
    const double loss = data_loss + 0.5 * o_.alpha * squares / rows;
    // Backward: delta of the output is p - y; grads are (a^T delta + alpha W) / rows.
    const at::Tensor d3 = (at::sigmoid(z) - y).reshape({-1, 1});
    const at::Tensor d2 = d3.mm(w_[2].t()) * (h2 > 0);
    const at::Tensor d1 = d2.mm(w_[1].t()) * (h1 > 0);
    const at::Tensor grads[6] = {(x.t().mm(d1) + o_.alpha * w_[0]) / rows,  d1.mean(0),
                                 (h1.t().mm(d2) + o_.alpha * w_[1]) / rows, d2.mean(0),
                                 (h2.t().mm(d3) + o_.alpha * w_[2]) / rows, d3.mean(0)};
    // sklearn's AdamOptimizer: beta1 0.9, beta2 0.999, epsilon 1e-8, bias
    // correction folded into the learning rate.
    constexpr double kBeta1 = 0.9, kBeta2 = 0.999, kEpsilon = 1e-8;
    ++t_;
    const double lr =
        o_.learning_rate * std::sqrt(1 - std::pow(kBeta2, t_)) / (1 - std::pow(kBeta1, t_));
    for (int k = 0; k < 6; ++k) {
      m_[k].mul_(kBeta1).add_(grads[k], 1 - kBeta1);
      v_[k].mul_(kBeta2).addcmul_(grads[k], grads[k], 1 - kBeta2);
      Param(k).sub_(lr * m_[k] / (v_[k].sqrt() + kEpsilon));
    }
    return loss;
  }

  C2stOptions o_;
  at::Generator gen_;
  at::Tensor w_[3], b_[3], m_[6], v_[6];
  int64_t t_ = 0;
};

at::Tensor Checked(const at::Tensor& t, const char* name) {
  if (t.dim() != 2 || t.size(0) < 1 || t.size(1) < 1) {
    throw std::invalid_argument(std::string("C2st: ") + name + " must be [n, D]");
  }
  at::Tensor out = t.to(at::kCPU, at::kDouble).contiguous();
  if (!at::isfinite(out).all().item<bool>()) {
    throw std::invalid_argument(std::string("C2st: ") + name + " has a value that is not finite");
  }
  return out;
}

}  // namespace

double C2st(const at::Tensor& a_in, const at::Tensor& b_in, const C2stOptions& o) {
  at::Tensor a = Checked(a_in, "A");
  at::Tensor b = Checked(b_in, "B");
  const int64_t d = a.size(1);
  if (b.size(1) != d) {
    throw std::invalid_argument("C2st: A has " + std::to_string(d) + " columns, B " +
                                std::to_string(b.size(1)));
  }
  if (o.folds < 2 || a.size(0) + b.size(0) < o.folds) {
    throw std::invalid_argument("C2st: need folds >= 2 and at least as many rows as folds");
  }
  if (o.z_score) {
    // sbibm: z-score both by the first sample's mean and (unbiased) std.
    const at::Tensor mean = a.mean(0);
    const at::Tensor sd = a.std(0);
    if (!(sd > 0).all().item<bool>()) {
      throw std::invalid_argument("C2st: a column of A is constant; it cannot be z-scored");
    }
    a = (a - mean) / sd;
    b = (b - mean) / sd;
  }
  const at::Tensor x = at::cat({a, b}, 0);
  const at::Tensor y =
      at::cat({at::zeros({a.size(0)}, at::kDouble), at::ones({b.size(0)}, at::kDouble)});
  const int64_t n = x.size(0);
  const int64_t hidden = o.hidden > 0 ? o.hidden : 10 * d;

  // KFold(n_splits, shuffle=True): one permutation, then contiguous folds, the
  // first n % folds of them one row longer (sklearn's fold sizes).
  at::Generator split = at::detail::createCPUGenerator(util::Mix64(o.seed ^ 0x4b666f6c64));
  const at::Tensor perm = at::randperm(n, split, at::kLong);
  double sum = 0;
  int64_t start = 0;
  for (int64_t f = 0; f < o.folds; ++f) {
    const int64_t size = n / o.folds + (f < n % o.folds ? 1 : 0);
    const at::Tensor test = perm.slice(0, start, start + size);
    const at::Tensor train = at::cat({perm.slice(0, 0, start), perm.slice(0, start + size, n)});
    start += size;
    // sbibm passes one random_state to the classifier that cross_val_score
    // clones for every fold: each fold's net starts from the same stream.
    Classifier net(d, hidden, o, at::detail::createCPUGenerator(util::Mix64(o.seed)));
    net.Fit(x.index_select(0, train), y.index_select(0, train));
    const at::Tensor predicted = (net.Logits(x.index_select(0, test)) > 0).to(at::kDouble);
    sum += predicted.eq(y.index_select(0, test)).to(at::kDouble).mean().item<double>();
  }
  return sum / static_cast<double>(o.folds);
}

}  // namespace ivpost::inference
