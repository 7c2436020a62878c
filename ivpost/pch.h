// Precompiled header for every ivpost target. Torch's headers dominate compile
// time; these are the narrow ones the library actually uses (no <torch/torch.h>).
#pragma once
#include <ATen/ATen.h>
#include <spdlog/spdlog.h>
#include <torch/nn/module.h>
#include <torch/nn/modules/container/moduledict.h>
#include <torch/nn/modules/container/modulelist.h>
#include <torch/nn/modules/linear.h>
#include <torch/optim/adam.h>
#include <torch/serialize.h>
#include <torch/utils.h>

#include <cstdint>
#include <memory>
#include <string>
#include <vector>
