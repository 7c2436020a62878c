// Every random stream of an experiment is keyed by (seed, round, purpose), so a
// run resumed at round k draws exactly what an uninterrupted run would.
#pragma once

#include <ATen/CPUGeneratorImpl.h>
#include <ATen/core/Generator.h>

#include <cstdint>

#include "ivpost/util/random.h"

namespace ivpost::inference {

enum class Stream : uint64_t {
  kSplit = 1,       // train/validation split
  kShuffle = 2,     // minibatch order and atoms
  kValidation = 3,  // validation atoms
  kProposal = 4,    // theta draws for the next round's simulations
  kInit = 5,        // flow weight initialisation
  kSimulator = 6,   // seed handed to the simulator
  kSampling = 7,    // posterior samples written out for a round
};

inline uint64_t StreamSeed(uint64_t seed, int64_t round, Stream stream) {
  return util::Mix64(util::Mix64(seed) ^ util::Mix64(static_cast<uint64_t>(round) * 16 +
                                                     static_cast<uint64_t>(stream)));
}

inline at::Generator MakeGenerator(uint64_t seed, int64_t round, Stream stream) {
  return at::detail::createCPUGenerator(StreamSeed(seed, round, stream));
}

}  // namespace ivpost::inference
