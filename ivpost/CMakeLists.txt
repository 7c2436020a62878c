# The library, one STATIC library per layer (docs/architecture.md, "Layers"):
# ivpost_<layer> links only the layers its row of the table allows, so an
# include that points up fails to link; tools/check_layers.py (ctest Layers)
# checks every include, and the ivpost_layer() lines below, against the table.
#
# Sources: one explicit list per layer (add a new file to its layer's list).
set(IVPOST_UTIL_SOURCES
  util/atomic_file.cc
  util/paths.cc
  util/python_tool.cc
  util/sha256.cc
  util/signals.cc
  util/subprocess.cc
  util/worker_pool.cc
)
set(IVPOST_IO_SOURCES
  io/csv.cc
  io/log.cc
  io/progress.cc
  io/tfevents.cc
  io/verified_archive.cc
)
# dist/comm.cc, the only file that includes mpi.h, is compiled apart (below);
# the rest of the layer builds on it.
set(IVPOST_DIST_SOURCES
)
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
  flows/box_support.cc
  flows/standardize.cc
  flows/made.cc
  flows/conditional_flow.cc
  flows/maf.cc
  flows/mdn.cc
  flows/nsf.cc
  flows/spline.cc
)
set(IVPOST_INFERENCE_SOURCES
  inference/parameter_space.cc
  inference/dataset.cc
  inference/apt_trainer.cc
  inference/posterior.cc
  inference/sequential.cc
  inference/certificate.cc
  inference/certificate_export.cc
  inference/certificate_export_maf.cc
  inference/certificate_export_mdn.cc
  inference/certificate_export_nsf.cc
  inference/distributed_simulator.cc
  inference/c2st.cc
)
set(IVPOST_POLICIES_SOURCES
  policies/torchscript_policy.cc
)
set(IVPOST_ENVS_SOURCES
  envs/registry.cc
  envs/analytic/linear_gaussian.cc
  envs/analytic/linear_gaussian_options.cc
  envs/benchmark/benchmark_options.cc
  envs/benchmark/benchmark_tasks.cc
  envs/benchmark/reference.cc
  envs/command/command_options.cc
  envs/command/command_protocol.cc
  envs/command/command_simulator.cc
  envs/kitchen2d/kitchen2d_options.cc
  envs/kitchen2d/kitchen2d_simulator.cc
  envs/kitchen2d/snapshot.cc
  envs/fetch/fetch_env.cc
  envs/fetch/lockstep.cc
  envs/fetch/rollout_pool.cc
  envs/fetchbox/fetchbox.cc
  envs/fetchbox/fetchbox_options.cc
  envs/fetchbox/fetchbox_simulator.cc
)
# The only sources that include Box2D (see ivpost_box2d below).
set(IVPOST_ENVS_BOX2D_SOURCES
  envs/kitchen2d/pour.cc
)
set(IVPOST_RL_SOURCES
  rl/normalizer.cc
  rl/replay_buffer.cc
  rl/networks.cc
  rl/ddpg.cc
  rl/her_trainer.cc
  rl/evaluate.cc
)
set(IVPOST_SELECTION_SOURCES
  selection/selection.cc
  selection/trials.cc
  selection/explain.cc
  selection/compare.cc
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
  experiment/diagnose.cc
  experiment/distributed.cc
  experiment/run_index.cc
)
set(IVPOST_CLI_SOURCES
  cli/main.cc
  cli/bench.cc
  cli/bench_pour.cc
  cli/bench_memory.cc
  cli/bench_her.cc
  cli/bench_rollout.cc
  cli/bench_mpi.cc
  cli/version.cc
  cli/upgrade.cc
  cli/compare.cc
  cli/runs.cc
  cli/diagnose.cc
  cli/c2st.cc
  cli/bench_estimators.cc
)

# What every layer shares: the include root, LibTorch, spdlog (pch.h includes
# it, so its definitions must be the same everywhere the header is reused) and
# threads.
add_library(ivpost_base INTERFACE)
target_include_directories(ivpost_base INTERFACE $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}>
  $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_link_libraries(ivpost_base INTERFACE ${TORCH_LIBRARIES} spdlog::spdlog Threads::Threads)
target_compile_options(ivpost_base INTERFACE ${IVPOST_TORCH_CXX_FLAGS})
set(IVPOST_WARNINGS -Wall -Wextra -Wno-unused-parameter)

# One precompiled header for the whole tree: built once here, reused by every
# layer, the CLI and the tests (REUSE_FROM needs the same compile definitions,
# hence ivpost_base everywhere and nothing with definitions of its own, see
# ivpost_box2d).
add_library(ivpost_pch OBJECT pch.cc)
target_link_libraries(ivpost_pch PUBLIC ivpost_base)
target_compile_options(ivpost_pch PRIVATE ${IVPOST_WARNINGS})
target_precompile_headers(ivpost_pch PRIVATE pch.h)

# Box2D code is compiled apart: box2d::box2d's usage requirements (B2_SHARED,
# only visibility attributes on Linux) would otherwise reach the precompiled
# header's users and make it unusable for every target that reuses it. Its
# objects go into ivpost_envs.
add_library(ivpost_box2d OBJECT ${IVPOST_ENVS_BOX2D_SOURCES})
target_include_directories(ivpost_box2d PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(ivpost_box2d PRIVATE box2d::box2d)
target_compile_options(ivpost_box2d PRIVATE ${IVPOST_TORCH_CXX_FLAGS} ${IVPOST_WARNINGS})

# ivpost_layer(<layer> [<lower layer>...]): ivpost_<layer> from
# IVPOST_<LAYER>_SOURCES, linking the lower layers its table row allows.
function(ivpost_layer layer)
  string(TOUPPER ${layer} upper)
  add_library(ivpost_${layer} STATIC ${IVPOST_${upper}_SOURCES})
  target_link_libraries(ivpost_${layer} PUBLIC ivpost_base)
  foreach(lower IN LISTS ARGN)
    target_link_libraries(ivpost_${layer} PUBLIC ivpost_${lower})
  endforeach()
  target_compile_options(ivpost_${layer} PRIVATE ${IVPOST_WARNINGS})
  target_precompile_headers(ivpost_${layer} REUSE_FROM ivpost_pch)
endfunction()

# The layer order, bottom first; each line must match its row of the table.
ivpost_layer(util)
ivpost_layer(io util)
ivpost_layer(dist util io)
ivpost_layer(flows util io)
ivpost_layer(inference util io dist flows)
ivpost_layer(policies util io)
ivpost_layer(envs util io inference policies)
ivpost_layer(rl util io dist policies envs)
ivpost_layer(selection util io dist inference)
ivpost_layer(experiment util io dist flows inference policies envs rl selection)

# MPI (docs/distributed.md): dist/comm.cc alone sees mpi.h, in an object
# library without the precompiled header, so MPI's compile flags reach no other
# target (as with Box2D above); ivpost_dist gets its objects and MPI's library
# files. Without MPI the same file builds the one-rank version.
add_library(ivpost_dist_comm OBJECT dist/comm.cc)
target_include_directories(ivpost_dist_comm PRIVATE ${PROJECT_SOURCE_DIR})
target_compile_options(ivpost_dist_comm PRIVATE ${IVPOST_TORCH_CXX_FLAGS} ${IVPOST_WARNINGS})
target_link_libraries(ivpost_dist_comm PRIVATE ${TORCH_LIBRARIES})
if(IVPOST_WITH_MPI)
  target_include_directories(ivpost_dist_comm SYSTEM PRIVATE ${MPI_CXX_INCLUDE_DIRS})
  target_compile_definitions(ivpost_dist_comm PRIVATE IVPOST_WITH_MPI=1)
  target_link_libraries(ivpost_dist PUBLIC ${MPI_CXX_LIBRARIES})
else()
  target_compile_definitions(ivpost_dist_comm PRIVATE IVPOST_WITH_MPI=0)
endif()
target_sources(ivpost_dist PRIVATE $<TARGET_OBJECTS:ivpost_dist_comm>)

# Third-party code per layer.
target_link_libraries(ivpost_io PUBLIC nlohmann_json::nlohmann_json)  # io/json.h
target_link_libraries(ivpost_inference PUBLIC yaml-cpp)
target_link_libraries(ivpost_policies PUBLIC yaml-cpp)
target_link_libraries(ivpost_envs PUBLIC mujoco::mujoco)
# envs/kitchen2d: the Box2D objects and library file only (no usage
# requirements, see above), zlib for PNGs.
target_sources(ivpost_envs PRIVATE $<TARGET_OBJECTS:ivpost_box2d>)
target_link_libraries(ivpost_envs PRIVATE $<TARGET_LINKER_FILE:box2d::box2d> ZLIB::ZLIB)
target_link_libraries(ivpost_selection PUBLIC yaml-cpp)
target_link_libraries(ivpost_experiment PUBLIC yaml-cpp)

# assets/ and tools/: IVPOST_ASSETS_DIR / IVPOST_TOOLS_DIR, else beside the
# executable (an installed copy, cmake/IvpostInstall.cmake), else the source
# tree, else the configured install prefix (util/paths.cc).
file(RELATIVE_PATH IVPOST_DATA_FROM_BIN ${CMAKE_INSTALL_FULL_BINDIR}
  ${CMAKE_INSTALL_FULL_DATADIR}/ivpost)
set_source_files_properties(util/paths.cc PROPERTIES COMPILE_DEFINITIONS
  "IVPOST_SOURCE_DIR=\"${PROJECT_SOURCE_DIR}\";IVPOST_DATA_FROM_BIN=\"${IVPOST_DATA_FROM_BIN}\";IVPOST_INSTALL_DATA_DIR=\"${CMAKE_INSTALL_FULL_DATADIR}/ivpost\"")

# The fast elementwise kernels are written so that GCC vectorises them; they are
# the only code compiled with AVX2/FMA or AVX-512 (target attributes, no -m
# flags), behind a runtime CPU check (fast_math.cc, flows/fused/kernels.h).
# The whole fused pass keeps these flags, so that its numbers stay the same.
set_source_files_properties(flows/fast_math.cc flows/fused_adam.cc flows/fused_flow.cc
  flows/fused/autograd.cc flows/fused/blas.cc flows/fused/chunks.cc flows/fused/kernels_avx2.cc
  flows/fused/kernels_avx512.cc flows/fused/passes.cc flows/fused/plan.cc PROPERTIES
  COMPILE_OPTIONS "-O3;-fno-math-errno" SKIP_PRECOMPILE_HEADERS ON)

# Every layer at once, for the tests and tools that want the whole library.
add_library(ivpost_core INTERFACE)
target_link_libraries(ivpost_core INTERFACE ivpost_util ivpost_io ivpost_dist ivpost_flows ivpost_inference ivpost_policies
  ivpost_envs ivpost_rl ivpost_selection ivpost_experiment)

# The top layer: the `ivpost` command.
add_executable(ivpost ${IVPOST_CLI_SOURCES})
target_link_libraries(ivpost PRIVATE ivpost_base ivpost_util ivpost_io ivpost_dist ivpost_flows ivpost_inference ivpost_policies
  ivpost_envs ivpost_rl ivpost_selection ivpost_experiment CLI11::CLI11)
# `ivpost --version`: the commit this tree was configured at ("unknown" outside git).
execute_process(COMMAND git rev-parse --short HEAD WORKING_DIRECTORY ${PROJECT_SOURCE_DIR}
  OUTPUT_VARIABLE IVPOST_GIT_HASH OUTPUT_STRIP_TRAILING_WHITESPACE ERROR_QUIET RESULT_VARIABLE IVPOST_GIT_RC)
if(NOT IVPOST_GIT_RC EQUAL 0 OR IVPOST_GIT_HASH STREQUAL "")
  set(IVPOST_GIT_HASH "unknown")
endif()
set_source_files_properties(cli/version.cc PROPERTIES COMPILE_DEFINITIONS
  "IVPOST_VERSION=\"${PROJECT_VERSION}\";IVPOST_GIT_HASH=\"${IVPOST_GIT_HASH}\";IVPOST_BOX2D_PACKAGE_VERSION=\"${box2d_VERSION}\""
  SKIP_PRECOMPILE_HEADERS ON)
target_precompile_headers(ivpost REUSE_FROM ivpost_pch)
set_target_properties(ivpost PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/bin)
