# ivpost_core: the library. Explicit source lists, one block per module
# (docs/architecture.md has the module map and what each may include).
set(IVPOST_FLOWS_SOURCES
  flows/fast_math.cc
  flows/fused_adam.cc
  flows/fused_flow.cc
  flows/fused/autograd.cc
  flows/fused/blas.cc
  flows/fused/chunks.cc
  flows/fused/kernels_avx2.cc
  flows/fused/kernels_avx512.cc
  flows/fused/passes.cc
  flows/fused/plan.cc
  flows/made.cc
  flows/maf.cc
)
set(IVPOST_INFERENCE_SOURCES
  inference/parameter_space.cc
  inference/dataset.cc
  inference/apt_trainer.cc
  inference/posterior.cc
  inference/sequential.cc
  inference/certificate.cc
  inference/certificate_export.cc
)
set(IVPOST_ENVS_SOURCES
  envs/registry.cc
  envs/analytic/linear_gaussian.cc
  envs/command/command_protocol.cc
  envs/analytic/linear_gaussian_options.cc
  envs/command/command_options.cc
  envs/command/command_simulator.cc
  envs/kitchen2d/kitchen2d_options.cc
  envs/kitchen2d/kitchen2d_simulator.cc
  envs/kitchen2d/snapshot.cc
  envs/fetch/fetch_env.cc
  envs/fetchbox/fetchbox.cc
  envs/fetchbox/fetchbox_options.cc
  envs/fetchbox/fetchbox_simulator.cc
)
# The only sources that include Box2D (see ivpost_box2d below).
set(IVPOST_BOX2D_SOURCES
  envs/kitchen2d/pour.cc
)
set(IVPOST_POLICIES_SOURCES
  policies/torchscript_policy.cc
)
set(IVPOST_RL_SOURCES
  rl/normalizer.cc
  rl/replay_buffer.cc
  rl/networks.cc
  rl/ddpg.cc
  rl/her_trainer.cc
  rl/evaluate.cc
)
set(IVPOST_ROLLOUT_SOURCES
  rollout/fetch_rollout.cc
)
set(IVPOST_SELECTION_SOURCES
  selection/selection.cc
  selection/trials.cc
  selection/explain.cc
)
set(IVPOST_EXPERIMENT_SOURCES
  experiment/spec_tree.cc
  experiment/spec_values.cc
  experiment/spec_section.cc
  experiment/spec.cc
  experiment/her_spec.cc
  experiment/task_selection_spec.cc
  experiment/task_selection.cc
  experiment/run.cc
  experiment/report.cc
  experiment/simulate.cc
)
set(IVPOST_IO_SOURCES
  io/csv.cc
  io/log.cc
  io/progress.cc
  io/tfevents.cc
  util/atomic_file.cc
  util/paths.cc
  util/worker_pool.cc
  util/subprocess.cc
)

# Box2D code is compiled apart: box2d::box2d's usage requirements (B2_SHARED,
# only visibility attributes on Linux) would otherwise reach ivpost_core's
# precompiled header and make it unusable for every target that reuses it.
add_library(ivpost_box2d OBJECT ${IVPOST_BOX2D_SOURCES})
target_include_directories(ivpost_box2d PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(ivpost_box2d PRIVATE box2d::box2d)
target_compile_options(ivpost_box2d PRIVATE ${IVPOST_TORCH_CXX_FLAGS} -Wall -Wextra -Wno-unused-parameter)

add_library(ivpost_core STATIC
  ${IVPOST_FLOWS_SOURCES}
  ${IVPOST_INFERENCE_SOURCES}
  ${IVPOST_ENVS_SOURCES}
  ${IVPOST_ROLLOUT_SOURCES}
  ${IVPOST_POLICIES_SOURCES}
  ${IVPOST_RL_SOURCES}
  ${IVPOST_SELECTION_SOURCES}
  $<TARGET_OBJECTS:ivpost_box2d>
  ${IVPOST_EXPERIMENT_SOURCES}
  ${IVPOST_IO_SOURCES}
)
target_include_directories(ivpost_core PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(ivpost_core PUBLIC ${TORCH_LIBRARIES} yaml-cpp spdlog::spdlog Threads::Threads mujoco::mujoco)
target_link_libraries(ivpost_core PUBLIC nlohmann_json::nlohmann_json)  # io/json.h
# envs/kitchen2d: the Box2D library file only (no usage requirements, see above), zlib for PNGs.
target_link_libraries(ivpost_core PRIVATE $<TARGET_LINKER_FILE:box2d::box2d> ZLIB::ZLIB)
target_compile_options(ivpost_core PUBLIC ${IVPOST_TORCH_CXX_FLAGS})
target_compile_options(ivpost_core PRIVATE -Wall -Wextra -Wno-unused-parameter)
target_precompile_headers(ivpost_core PRIVATE pch.h)
# assets/ and tools/ are found in the source tree unless IVPOST_ASSETS_DIR or
# IVPOST_TOOLS_DIR says otherwise (util/paths.cc).
set_source_files_properties(util/paths.cc experiment/report.cc PROPERTIES
  COMPILE_DEFINITIONS "IVPOST_SOURCE_DIR=\"${PROJECT_SOURCE_DIR}\"")

# The fast elementwise kernels are written so that GCC vectorises them; they are
# the only code compiled with AVX2/FMA or AVX-512 (target attributes, no -m
# flags), behind a runtime CPU check (fast_math.cc, flows/fused/kernels.h).
# The whole fused pass keeps these flags, so that its numbers stay the same.
set_source_files_properties(flows/fast_math.cc flows/fused_adam.cc flows/fused_flow.cc
  flows/fused/autograd.cc flows/fused/blas.cc flows/fused/chunks.cc flows/fused/kernels_avx2.cc
  flows/fused/kernels_avx512.cc flows/fused/passes.cc flows/fused/plan.cc PROPERTIES
  COMPILE_OPTIONS "-O3;-fno-math-errno" SKIP_PRECOMPILE_HEADERS ON)

add_executable(ivpost
  cli/main.cc
  cli/bench.cc
  cli/bench_pour.cc
  cli/bench_memory.cc
  cli/bench_her.cc
  cli/bench_rollout.cc
  cli/version.cc
)
target_link_libraries(ivpost PRIVATE ivpost_core CLI11::CLI11)
# `ivpost --version`: the commit this tree was configured at ("unknown" outside git).
execute_process(COMMAND git rev-parse --short HEAD WORKING_DIRECTORY ${PROJECT_SOURCE_DIR}
  OUTPUT_VARIABLE IVPOST_GIT_HASH OUTPUT_STRIP_TRAILING_WHITESPACE ERROR_QUIET RESULT_VARIABLE IVPOST_GIT_RC)
if(NOT IVPOST_GIT_RC EQUAL 0 OR IVPOST_GIT_HASH STREQUAL "")
  set(IVPOST_GIT_HASH "unknown")
endif()
set_source_files_properties(cli/version.cc PROPERTIES COMPILE_DEFINITIONS
  "IVPOST_VERSION=\"${PROJECT_VERSION}\";IVPOST_GIT_HASH=\"${IVPOST_GIT_HASH}\";IVPOST_BOX2D_PACKAGE_VERSION=\"${box2d_VERSION}\""
  SKIP_PRECOMPILE_HEADERS ON)
target_precompile_headers(ivpost REUSE_FROM ivpost_core)
set_target_properties(ivpost PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/bin)
