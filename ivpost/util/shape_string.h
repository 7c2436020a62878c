// "[3, 25]": tensor shapes in error messages ("obs: expected [B, 25], got [3, 24]").
#pragma once

#include <c10/util/ArrayRef.h>

#include <cstdint>
#include <string>

namespace ivpost::util {

inline std::string ShapeString(c10::IntArrayRef sizes) {
  std::string s = "[";
  for (size_t i = 0; i < sizes.size(); ++i) s += (i ? ", " : "") + std::to_string(sizes[i]);
  return s + "]";
}

}  // namespace ivpost::util
