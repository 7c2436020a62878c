// `ivpost upgrade FILE...`: adds the integrity record (io/verified_archive.h)
// to certificates, checkpoints and dataset files written before ivpost checked
// file integrity. The records are copied byte for byte and compared on the
// re-read bytes before the file is replaced, so the numbers cannot change; a
// certificate is then loaded in full (every check LoadCertificate makes).
#include <CLI/CLI.hpp>
#include <iostream>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "ivpost/cli/commands.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/io/verified_archive.h"

namespace ivpost::cli {
namespace {

bool IsCertificate(const std::string& path) {
  torch::serialize::InputArchive archive =
      io::LoadVerifiedArchive(path, "not an ivpost file").archive;
  c10::IValue format;
  return archive.try_read("format", format) && format.isString() &&
         format.toStringRef() == "ivpost-certificate";
}

int Upgrade(const std::vector<std::string>& files) {
  int failed = 0;
  for (const std::string& path : files) {
    try {
      const io::UpgradeResult r = io::UpgradeArchive(path);
      if (IsCertificate(path)) inference::LoadCertificate(path);
      std::cerr << path
                << (r == io::UpgradeResult::kUpgraded
                        ? ": upgraded (integrity format " +
                              std::to_string(io::kIntegrityFormatVersion) + ", contents unchanged)"
                        : ": already verified, left as it is")
                << "\n";
    } catch (const std::exception& e) {
      std::cerr << "ivpost upgrade: " << e.what() << "\n";
      ++failed;
    }
  }
  return failed == 0 ? 0 : 1;
}

}  // namespace

void AddUpgrade(CLI::App* app, Action* action) {
  auto files = std::make_shared<std::vector<std::string>>();
  CLI::App* cmd = app->add_subcommand(
      "upgrade",
      "add a checksum to certificates and checkpoints written before ivpost verified files");
  cmd->add_option("FILE", *files,
                  "certificate.pt, checkpoint/state.pt, HER state.pt or dataset .pt; each is "
                  "rewritten in place with the same records plus an integrity record "
                  "(docs/certificates.md, \"The certificate file and its integrity\"); files that "
                  "have one are left as "
                  "they are. Exit 1 if any file failed (the others are still upgraded)")
      ->required();
  cmd->callback([files, action] { *action = [files] { return Upgrade(*files); }; });
}

}  // namespace ivpost::cli
