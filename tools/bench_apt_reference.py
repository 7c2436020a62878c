#!/usr/bin/python3
"""Same-machine reference for `ivpost bench apt`: what nflows + sbi compute per
training step, re-implemented op for op with plain PyTorch (Debian's
python3-torch; nflows and sbi are not installed here).

Faithful to sbi (inference/trainers/npe/npe_c.py, neural_nets/net_builders/flow.py)
and nflows (transforms/made.py, transforms/autoregressive.py):
  * nflows MaskedLinear: F.linear(x, weight * mask, bias); MADE degrees and
    masks (hidden deg_out >= deg_in, output deg_out > deg_in, output degrees
    tile(1..D, 2) read through view(-1, D, 2));
  * MADE.forward: initial layer, `temps += tanh(context_layer(c))`, tanh, then
    num_blocks MaskedFeedforwardBlocks (linear, tanh, Dropout(0)), final layer;
  * MaskedAffineAutoregressiveTransform: scale = softplus(a) + 1e-3,
    outputs = scale * x + shift, logabsdet = sum log scale;
  * RandomPermutation via index_select (plus nflows' zeros logabsdet);
  * CompositeTransform accumulation from new_zeros, z-score
    PointwiseAffineTransform first, Standardize embedding of x;
  * StandardNormal log prob; Flow.log_prob = base + logabsdet;
  * sbi NPE-C: round 0 -log q (times the all-ones calibration kernel); later
    rounds the atomic loss with torch.multinomial atoms over (1 - I)/(B - 1),
    theta[choices], repeat_rows (repeat_interleave) of x, BoxUniform prior log
    prob, assert_all_finite checks, logsumexp;
  * the sbi loop: DataLoader(TensorDataset, SubsetRandomSampler, drop_last),
    zero_grad, backward, clip_grad_norm_(5.0), Adam(5e-4), loss.sum().item(),
    then the validation pass under no_grad in eval mode.

Prints one line per thread count:
  REFERENCE threads=T nll_epoch_s=X atomic_epoch_s=Y
(mean over epochs after the first, train + validation, as ivpost reports).
"""

import argparse
import math
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils import data


# ---- nflows -----------------------------------------------------------------

def tile(x, n):
    x_ = x.reshape(-1).repeat(n).reshape(n, -1).transpose(1, 0).reshape(-1)
    return x_


class MaskedLinear(nn.Linear):
    def __init__(self, in_degrees, out_features, autoregressive_features, is_output):
        super().__init__(len(in_degrees), out_features)
        if is_output:
            out_degrees = tile(torch.arange(1, autoregressive_features + 1),
                               out_features // autoregressive_features)
            mask = (out_degrees[..., None] > in_degrees).float()
        else:
            max_ = max(1, autoregressive_features - 1)
            min_ = min(1, autoregressive_features - 1)
            out_degrees = torch.arange(out_features) % max_ + min_
            mask = (out_degrees[..., None] >= in_degrees).float()
        self.register_buffer("mask", mask)
        self.degrees = out_degrees

    def forward(self, x):
        return F.linear(x, self.weight * self.mask, self.bias)


class MaskedFeedforwardBlock(nn.Module):
    def __init__(self, in_degrees, autoregressive_features):
        super().__init__()
        self.linear = MaskedLinear(in_degrees, len(in_degrees), autoregressive_features, False)
        self.degrees = self.linear.degrees
        self.activation = torch.tanh
        self.dropout = nn.Dropout(p=0.0)

    def forward(self, inputs, context=None):
        temps = self.linear(inputs)
        temps = self.activation(temps)
        return self.dropout(temps)


class MADE(nn.Module):
    def __init__(self, features, hidden, context_features, num_blocks, output_multiplier):
        super().__init__()
        input_degrees = torch.arange(1, features + 1)
        self.initial_layer = MaskedLinear(input_degrees, hidden, features, False)
        self.context_layer = nn.Linear(context_features, hidden)
        blocks = []
        prev = self.initial_layer.degrees
        for _ in range(num_blocks):
            blocks.append(MaskedFeedforwardBlock(prev, features))
            prev = blocks[-1].degrees
        self.blocks = nn.ModuleList(blocks)
        self.final_layer = MaskedLinear(prev, features * output_multiplier, features, True)
        self.activation = torch.tanh

    def forward(self, inputs, context=None):
        temps = self.initial_layer(inputs)
        if context is not None:
            temps += self.activation(self.context_layer(context))
        temps = self.activation(temps)
        for block in self.blocks:
            temps = block(temps, context)
        return self.final_layer(temps)


class MaskedAffineAutoregressiveTransform(nn.Module):
    def __init__(self, features, hidden, context_features, num_blocks):
        super().__init__()
        self.features = features
        self._epsilon = 1e-3
        self.autoregressive_net = MADE(features, hidden, context_features, num_blocks, 2)

    def forward(self, inputs, context=None):
        params = self.autoregressive_net(inputs, context)
        params = params.view(-1, self.features, 2)
        unconstrained_scale = params[..., 0]
        shift = params[..., 1]
        scale = F.softplus(unconstrained_scale) + self._epsilon
        log_scale = torch.log(scale)
        outputs = scale * inputs + shift
        logabsdet = log_scale.reshape(log_scale.shape[0], -1).sum(-1)
        return outputs, logabsdet


class RandomPermutation(nn.Module):
    def __init__(self, features):
        super().__init__()
        self.register_buffer("_permutation", torch.randperm(features))

    def forward(self, inputs, context=None):
        outputs = torch.index_select(inputs, 1, self._permutation)
        logabsdet = inputs.new_zeros(inputs.shape[0])
        return outputs, logabsdet


class PointwiseAffineTransform(nn.Module):
    def __init__(self, shift, scale):
        super().__init__()
        self.register_buffer("_shift", shift)
        self.register_buffer("_scale", scale)
        self.register_buffer("_log_abs_scale", torch.log(torch.abs(scale)))

    def forward(self, inputs, context=None):
        batch_size = inputs.shape[0]
        outputs = inputs * self._scale + self._shift
        logabsdet = torch.full([batch_size], self._log_abs_scale.sum().item(), dtype=outputs.dtype)
        return outputs, logabsdet


class CompositeTransform(nn.Module):
    def __init__(self, transforms):
        super().__init__()
        self._transforms = nn.ModuleList(transforms)

    def forward(self, inputs, context=None):
        outputs = inputs
        total = inputs.new_zeros(inputs.shape[0])
        for t in self._transforms:
            outputs, logabsdet = t(outputs, context)
            total += logabsdet
        return outputs, total


class Standardize(nn.Module):
    def __init__(self, mean, std):
        super().__init__()
        self.register_buffer("_mean", mean)
        self.register_buffer("_std", std)

    def forward(self, x):
        return (x - self._mean) / self._std


class StandardNormal(nn.Module):
    def __init__(self, features):
        super().__init__()
        self._log_z = 0.5 * features * math.log(2 * math.pi)

    def log_prob(self, inputs):
        neg_energy = -0.5 * (inputs ** 2).reshape(inputs.shape[0], -1).sum(-1)
        return neg_energy - self._log_z


class Flow(nn.Module):
    def __init__(self, transform, distribution, embedding_net):
        super().__init__()
        self._transform = transform
        self._distribution = distribution
        self._embedding_net = embedding_net

    def log_prob(self, inputs, context):
        embedded_context = self._embedding_net(context)
        noise, logabsdet = self._transform(inputs, context=embedded_context)
        return self._distribution.log_prob(noise) + logabsdet


def build_maf(theta, x, hidden=50, num_transforms=5, num_blocks=2):
    d, c = theta.shape[1], x.shape[1]
    mean, std = theta.mean(0), theta.std(0).clamp(min=1e-14)
    transforms = [PointwiseAffineTransform(-mean / std, 1 / std)]
    for _ in range(num_transforms):
        transforms += [MaskedAffineAutoregressiveTransform(d, hidden, c, num_blocks),
                       RandomPermutation(d)]
    xm, xs = x.mean(0), x.std(0).clamp(min=1e-7)
    embedding = nn.Sequential(Standardize(xm, xs), nn.Identity())
    return Flow(CompositeTransform(transforms), StandardNormal(d), embedding)


# ---- sbi ----------------------------------------------------------------------

class BoxUniform:
    def __init__(self, low, high):
        self.low, self.high = low, high

    def log_prob(self, value):
        lb = self.low.le(value).type_as(self.low)
        ub = self.high.gt(value).type_as(self.low)
        return (torch.log(lb.mul(ub)) - torch.log(self.high - self.low)).sum(-1)


def assert_all_finite(quantity, description):
    if not torch.isfinite(quantity).all():
        raise ValueError(f"NaN/Inf present in {description}.")


def repeat_rows(x, num_reps):
    shape = x.shape
    x = x.unsqueeze(1)
    x = x.expand(shape[0], num_reps, *shape[1:])
    return x.reshape(shape[0] * num_reps, *shape[1:])


def nll_loss(net, theta, x):
    calibration = torch.ones(x.shape[0])
    return -(calibration * net.log_prob(theta, x))


def atomic_loss(net, prior, theta, x, num_atoms=10):
    batch_size = theta.shape[0]
    num_atoms = max(2, min(num_atoms, batch_size))
    probs = torch.ones(batch_size, batch_size) * (1 - torch.eye(batch_size)) / (batch_size - 1)
    choices = torch.multinomial(probs, num_samples=num_atoms - 1, replacement=False)
    contrasting_theta = theta[choices]
    atomic_theta = torch.cat((theta[:, None, :], contrasting_theta), dim=1).reshape(
        batch_size * num_atoms, -1)
    repeated_x = repeat_rows(x, num_atoms)
    log_prob_posterior = net.log_prob(atomic_theta, repeated_x)
    assert_all_finite(log_prob_posterior, "posterior eval")
    log_prob_posterior = log_prob_posterior.reshape(batch_size, num_atoms)
    log_prob_prior = prior.log_prob(atomic_theta).reshape(batch_size, num_atoms)
    assert_all_finite(log_prob_prior, "prior eval")
    unnormalized = log_prob_posterior - log_prob_prior
    log_prob_proposal_posterior = unnormalized[:, 0] - torch.logsumexp(unnormalized, dim=-1)
    calibration = torch.ones(x.shape[0])
    return -(calibration * log_prob_proposal_posterior)


def train(net, prior, theta, x, atomic, epochs, batch_size=200, lr=5e-4, clip=5.0,
          validation_fraction=0.1):
    n = theta.shape[0]
    n_train = int((1 - validation_fraction) * n)
    perm = torch.randperm(n)
    train_idx, val_idx = perm[:n_train].tolist(), perm[n_train:].tolist()
    dataset = data.TensorDataset(theta, x, torch.ones(n, dtype=torch.bool))
    train_loader = data.DataLoader(dataset, batch_size=min(batch_size, n_train), drop_last=True,
                                   sampler=data.sampler.SubsetRandomSampler(train_idx))
    val_loader = data.DataLoader(dataset, batch_size=min(batch_size, n - n_train), shuffle=False,
                                 drop_last=True,
                                 sampler=data.sampler.SubsetRandomSampler(val_idx))
    optimizer = torch.optim.Adam(list(net.parameters()), lr=lr)
    loss_fn = (lambda t, xx: atomic_loss(net, prior, t, xx)) if atomic else (
        lambda t, xx: nll_loss(net, t, xx))
    times = []
    for _ in range(epochs):
        t0 = time.perf_counter()
        net.train()
        train_sum = 0.0
        for theta_b, x_b, _mask in train_loader:
            optimizer.zero_grad()
            losses = loss_fn(theta_b, x_b)
            loss = torch.mean(losses)
            train_sum += losses.sum().item()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), max_norm=clip)
            optimizer.step()
        net.eval()
        val_sum = 0.0
        with torch.no_grad():
            for theta_b, x_b, _mask in val_loader:
                val_sum += loss_fn(theta_b, x_b).sum().item()
        times.append(time.perf_counter() - t0)
    return sum(times[1:]) / max(1, len(times) - 1)


def make_data(rows, dim, seed):
    gen = torch.Generator().manual_seed(seed)
    theta = torch.rand(rows, dim, generator=gen)
    x = theta.sum(1, keepdim=True) + 0.1 * torch.randn(rows, 1, generator=gen)
    return theta, x


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--rows", type=int, default=3000)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--dim", type=int, default=4)
    args = ap.parse_args()
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        torch.manual_seed(1)
        theta0, x0 = make_data(args.rows, args.dim, 17)
        theta1, x1 = make_data(args.rows, args.dim, 18)
        prior = BoxUniform(torch.zeros(args.dim), torch.ones(args.dim))
        net = build_maf(theta0, x0)
        nll = train(net, prior, theta0, x0, atomic=False, epochs=args.epochs)
        atomic = train(net, prior, theta1, x1, atomic=True, epochs=args.epochs)
        print(f"REFERENCE threads={threads} nll_epoch_s={nll:.5f} atomic_epoch_s={atomic:.5f}",
              flush=True)


if __name__ == "__main__":
    main()
