// Counter-based random numbers: a draw is a pure function of (seed, index), so
// simulators give the same numbers whatever the worker count or batch split.
#pragma once

#include <cmath>
#include <cstdint>

namespace ivpost::util {

/// SplitMix64 finaliser (Steele, Lea, Flood 2014): a bijective 64-bit mixer.
inline uint64_t Mix64(uint64_t z) {
  z += 0x9e3779b97f4a7c15ULL;
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
  return z ^ (z >> 31);
}

/// Uniform in (0, 1) from the top 53 bits; never exactly 0 or 1.
inline double CounterUniform(uint64_t seed, uint64_t index) {
  const uint64_t bits = Mix64(Mix64(seed) ^ index) >> 11;
  return (static_cast<double>(bits) + 0.5) * (1.0 / 9007199254740992.0);
}

/// Standard normal by Box-Muller over two counter uniforms.
inline double CounterNormal(uint64_t seed, uint64_t index) {
  constexpr double kTwoPi = 6.283185307179586;
  const double u1 = CounterUniform(seed, 2 * index);
  const double u2 = CounterUniform(seed, 2 * index + 1);
  return std::sqrt(-2.0 * std::log(u1)) * std::cos(kTwoPi * u2);
}

}  // namespace ivpost::util
