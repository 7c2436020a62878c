#include "ivpost/util/atomic_file.h"

#include <fcntl.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <stdexcept>

namespace ivpost::util {
namespace {

void FsyncPath(const std::string& path, bool directory) {
  const int fd = ::open(path.c_str(), directory ? (O_RDONLY | O_DIRECTORY) : O_RDONLY);
  if (fd < 0) throw std::runtime_error(path + ": cannot open for fsync: " + std::strerror(errno));
  const int rc = ::fsync(fd);
  const int err = errno;
  ::close(fd);
  if (rc != 0 && !directory)
    throw std::runtime_error(path + ": fsync failed: " + std::strerror(err));
}

}  // namespace

void AtomicWrite(const std::string& path, const std::function<void(const std::string&)>& write) {
  const std::string tmp = path + ".tmp." + std::to_string(::getpid());
  try {
    write(tmp);
    FsyncPath(tmp, false);
    if (std::rename(tmp.c_str(), path.c_str()) != 0) {
      throw std::runtime_error(path +
                               ": cannot rename the new file into place: " + std::strerror(errno));
    }
  } catch (...) {
    std::remove(tmp.c_str());
    throw;
  }
  std::filesystem::path dir = std::filesystem::path(path).parent_path();
  FsyncPath(dir.empty() ? std::string(".") : dir.string(), true);
}

void AtomicWriteText(const std::string& path, const std::string& text) {
  AtomicWrite(path, [&](const std::string& tmp) {
    std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
    out << text;
    out.close();
    if (!out) throw std::runtime_error(tmp + ": write failed");
  });
}

}  // namespace ivpost::util
