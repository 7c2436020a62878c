// A PNG picture of a pour's final state (SceneShape list from SimulatePour
// with keep_scene). Written with zlib only: filter 0 scanlines, one IDAT.
#pragma once

#include <string>
#include <vector>

#include "ivpost/envs/kitchen2d/pour.h"

namespace ivpost::envs::kitchen2d {

/// Draws the scene over world x in [-16, 16] m, y in [-2, 18] m at 20 px/m
/// (640 x 400 px): kitchen grey, target cup dark blue, source cup purple,
/// fingers orange, particles counted in x blue and the others red. Throws
/// std::runtime_error if the file cannot be written.
void WriteScenePng(const std::vector<SceneShape>& scene, const std::string& path);

/// Encodes an 8-bit RGB image (rgb.size() == 3 * width * height) as PNG bytes.
std::string EncodePng(const std::vector<unsigned char>& rgb, int width, int height);

}  // namespace ivpost::envs::kitchen2d
