#include "ivpost/envs/kitchen2d/snapshot.h"

#include <zlib.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <stdexcept>

#include "ivpost/util/atomic_file.h"

namespace ivpost::envs::kitchen2d {
namespace {

constexpr double kPixelsPerMetre = 20.0;
constexpr double kViewX0 = -16.0, kViewX1 = 16.0, kViewY0 = -2.0, kViewY1 = 18.0;

struct Rgb {
  unsigned char r, g, b;
};

Rgb ColourOf(const SceneShape& s) {
  switch (s.kind) {
    case SceneShape::Kind::kStatic:
      return {90, 90, 90};
    case SceneShape::Kind::kTargetCup:
      return {20, 30, 120};
    case SceneShape::Kind::kSourceCup:
      return {120, 40, 140};
    case SceneShape::Kind::kFinger:
      return {244, 170, 66};
    case SceneShape::Kind::kParticle:
      return s.in_target ? Rgb{26, 130, 252} : Rgb{220, 40, 40};
  }
  return {0, 0, 0};
}

void Put32(std::string* out, uint32_t v) {
  for (int shift = 24; shift >= 0; shift -= 8)
    out->push_back(static_cast<char>((v >> shift) & 0xff));
}

void Chunk(std::string* out, const char* type, const std::string& data) {
  Put32(out, static_cast<uint32_t>(data.size()));
  const std::string body = std::string(type, 4) + data;
  out->append(body);
  Put32(out,
        static_cast<uint32_t>(crc32(0L, reinterpret_cast<const Bytef*>(body.data()), body.size())));
}

}  // namespace

std::string EncodePng(const std::vector<unsigned char>& rgb, int width, int height) {
  if (width <= 0 || height <= 0 || rgb.size() != size_t(3) * width * height) {
    throw std::invalid_argument("EncodePng: expected 3 * width * height bytes");
  }
  std::string raw;
  raw.reserve(size_t(height) * (1 + 3 * size_t(width)));
  for (int y = 0; y < height; ++y) {
    raw.push_back('\0');  // filter type 0 (none)
    raw.append(reinterpret_cast<const char*>(rgb.data()) + size_t(y) * 3 * width,
               size_t(3) * width);
  }
  uLongf packed_size = compressBound(raw.size());
  std::string packed(packed_size, '\0');
  if (compress2(reinterpret_cast<Bytef*>(&packed[0]), &packed_size,
                reinterpret_cast<const Bytef*>(raw.data()), raw.size(),
                Z_BEST_COMPRESSION) != Z_OK) {
    throw std::runtime_error("EncodePng: zlib compress failed");
  }
  packed.resize(packed_size);
  std::string png("\x89PNG\r\n\x1a\n", 8);
  std::string ihdr;
  Put32(&ihdr, static_cast<uint32_t>(width));
  Put32(&ihdr, static_cast<uint32_t>(height));
  ihdr += std::string("\x08\x02\x00\x00\x00", 5);  // 8-bit, RGB, deflate, filter 0, no interlace
  Chunk(&png, "IHDR", ihdr);
  Chunk(&png, "IDAT", packed);
  Chunk(&png, "IEND", "");
  return png;
}

void WriteScenePng(const std::vector<SceneShape>& scene, const std::string& path) {
  const int width = static_cast<int>(std::lround((kViewX1 - kViewX0) * kPixelsPerMetre));
  const int height = static_cast<int>(std::lround((kViewY1 - kViewY0) * kPixelsPerMetre));
  std::vector<unsigned char> rgb(size_t(3) * width * height, 255);
  // Pixel (i, j) has world centre (x0 + (i + 0.5) / ppm, y1 - (j + 0.5) / ppm).
  auto to_px = [&](double x) { return (x - kViewX0) * kPixelsPerMetre; };
  auto to_py = [&](double y) { return (kViewY1 - y) * kPixelsPerMetre; };
  auto fill = [&](int i, int j, Rgb c) {
    unsigned char* p = &rgb[(size_t(j) * width + i) * 3];
    p[0] = c.r;
    p[1] = c.g;
    p[2] = c.b;
  };
  // Particles last, so they are drawn over the cups.
  std::vector<const SceneShape*> order;
  for (const auto& s : scene) order.push_back(&s);
  std::stable_partition(order.begin(), order.end(),
                        [](const SceneShape* s) { return s->kind != SceneShape::Kind::kParticle; });
  for (const SceneShape* s : order) {
    const Rgb c = ColourOf(*s);
    if (s->kind == SceneShape::Kind::kParticle) {
      const double px = to_px(s->cx), py = to_py(s->cy);
      const double r = std::max(1.0, s->radius * kPixelsPerMetre);
      for (int j = std::max(0, int(py - r - 1)); j <= std::min(height - 1, int(py + r + 1)); ++j) {
        for (int i = std::max(0, int(px - r - 1)); i <= std::min(width - 1, int(px + r + 1)); ++i) {
          const double dx = i + 0.5 - px, dy = j + 0.5 - py;
          if (dx * dx + dy * dy <= r * r) fill(i, j, c);
        }
      }
      continue;
    }
    // Convex polygon, counter-clockwise in world coordinates (Box2D's order).
    const size_t n = s->xy.size() / 2;
    if (n < 3) continue;
    double xmin = 1e30, xmax = -1e30, ymin = 1e30, ymax = -1e30;
    for (size_t k = 0; k < n; ++k) {
      xmin = std::min(xmin, double(s->xy[2 * k]));
      xmax = std::max(xmax, double(s->xy[2 * k]));
      ymin = std::min(ymin, double(s->xy[2 * k + 1]));
      ymax = std::max(ymax, double(s->xy[2 * k + 1]));
    }
    const int i0 = std::max(0, int(std::floor(to_px(xmin)))),
              i1 = std::min(width - 1, int(std::ceil(to_px(xmax))));
    const int j0 = std::max(0, int(std::floor(to_py(ymax)))),
              j1 = std::min(height - 1, int(std::ceil(to_py(ymin))));
    for (int j = j0; j <= j1; ++j) {
      const double wy = kViewY1 - (j + 0.5) / kPixelsPerMetre;
      for (int i = i0; i <= i1; ++i) {
        const double wx = kViewX0 + (i + 0.5) / kPixelsPerMetre;
        bool inside = true;
        for (size_t k = 0; k < n && inside; ++k) {
          const double ax = s->xy[2 * k], ay = s->xy[2 * k + 1];
          const double bx = s->xy[2 * ((k + 1) % n)], by = s->xy[2 * ((k + 1) % n) + 1];
          inside = (bx - ax) * (wy - ay) - (by - ay) * (wx - ax) >= 0;
        }
        if (inside) fill(i, j, c);
      }
    }
  }
  util::AtomicWriteText(path, EncodePng(rgb, width, height));  // binary-safe: std::string bytes
}

}  // namespace ivpost::envs::kitchen2d
