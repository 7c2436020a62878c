// The simulator part of a parsed spec, owned by envs/ so that the spec parser
// (experiment/) can fill it without envs/ depending on experiment/. Each env's
// own option struct lives in its folder (command/command_options.h, ...) and
// is held here type-erased, so that adding an env does not touch this file.
#pragma once

#include <any>
#include <cstdint>
#include <string>
#include <utility>
#include <vector>

namespace ivpost::envs {

struct SimulatorSpec {
  std::string type;  ///< a name in the env registry: "command", "linear_gaussian", ...
  int64_t workers = 1;
  std::string policy;  ///< TorchScript policy file, for envs that take one
  /// The theta column names, in order (filled by the spec parser from
  /// `parameters[i].name`), for simulators that map columns by name (fetchbox).
  std::vector<std::string> parameter_names;

  /// The options of type T (e.g. Kitchen2dSpec) as the spec gave them, or T's
  /// defaults when the spec has no such section. The parser stores one per
  /// registered env type.
  template <class T>
  const T& options() const {
    for (const auto& o : options_) {
      if (const T* p = std::any_cast<T>(&o)) return *p;
    }
    static const T kDefaults{};
    return kDefaults;
  }
  /// The options of type T for writing (added with T's defaults when absent).
  template <class T>
  T& mutable_options() {
    for (auto& o : options_) {
      if (T* p = std::any_cast<T>(&o)) return *p;
    }
    return std::any_cast<T&>(options_.emplace_back(T{}));
  }
  /// Stores `value` (one env's option struct), replacing one of the same type.
  void set_options(std::any value) {
    for (auto& o : options_) {
      if (o.type() == value.type()) {
        o = std::move(value);
        return;
      }
    }
    options_.push_back(std::move(value));
  }

 private:
  std::vector<std::any> options_;
};

}  // namespace ivpost::envs
