// The `command` simulator: an external program, written in any language, that
// answers batches over stdin/stdout (protocol in docs/command_simulator.md).
// The process plumbing (util/subprocess, poll, the stderr reader thread) stays
// in the .cc behind a pimpl so that this header pulls in nothing but ATen; the
// protocol's text is in command_protocol.h.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "ivpost/envs/command/command_options.h"
#include "ivpost/inference/simulator.h"

namespace ivpost::envs {

/// Runs `spec.argv` once and keeps it running for the simulator's lifetime.
/// Each simulate() call writes `batch <n> <d>` and n lines of d numbers to the
/// program's stdin and reads n lines of `spec.outputs` numbers from its stdout;
/// its stderr goes to the log line by line. The program is started lazily on
/// the first simulate() call with IVPOST_SEED and IVPOST_FIRST_ROW in its
/// environment, and restarted if a batch's seed differs or its first row does
/// not continue where the previous batch ended, so that a program that counts
/// rows itself stays deterministic given (seed, row).
///
/// Not a thread-safe parallel resource: one program serves one batch at a time,
/// concurrent calls are serialised.
///
/// After any SimulatorError (protocol violation, crash, timeout, start failure)
/// the program has been stopped and the simulator is unusable: every further
/// simulate() call throws SimulatorError repeating the first error.
class CommandSimulator : public inference::Simulator {
 public:
  /// Resolves the program and its arguments against `spec_dir` (a relative
  /// argument that names an existing file or folder there is rewritten to
  /// `spec_dir/arg`; otherwise argv[0] is looked up in PATH when it has no '/').
  /// Starts nothing. Throws std::invalid_argument for an empty argv,
  /// outputs < 1 or timeout_s <= 0, and SimulatorError when argv[0] cannot be
  /// found or is not executable.
  CommandSimulator(const CommandSimulatorSpec& spec, const std::string& spec_dir);

  /// Closes the program's stdin, gives it a moment to exit, then sends SIGTERM
  /// and finally SIGKILL to its process group, and reaps it (no zombies).
  ~CommandSimulator() override;

  CommandSimulator(const CommandSimulator&) = delete;
  CommandSimulator& operator=(const CommandSimulator&) = delete;

  /// theta [B, D] float32 -> x [B, C] float32, C = spec.outputs. Non-finite
  /// answers (`nan`, `inf`, `-inf`) pass through as failed rollouts. Throws
  /// std::invalid_argument for a theta that is not 2-D float32 (the simulator
  /// stays usable), SimulatorError when the program misbehaves (see class doc).
  at::Tensor simulate(const at::Tensor& theta, const inference::BatchInfo& batch) override;

  /// C = spec.outputs.
  int64_t output_dim() const override;

  /// "command".
  std::string name() const override;

  /// The argv that is executed, paths resolved (argv[0] is the program file).
  const std::vector<std::string>& resolved_argv() const;

  /// Process id of the running program, or -1 when none is running (not yet
  /// started, stopped after an error). For diagnostics and tests.
  int64_t child_pid() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace ivpost::envs
