# ivpost_core: the library. Explicit source lists, one block per module
# (docs/architecture.md has the module map and what each may include).
set(IVPOST_FLOWS_SOURCES
  flows/fast_math.cc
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
)
set(IVPOST_ENVS_SOURCES
  envs/registry.cc
  envs/analytic/linear_gaussian.cc
  envs/command/command_simulator.cc
)
set(IVPOST_EXPERIMENT_SOURCES
  experiment/spec.cc
  experiment/run.cc
  experiment/report.cc
)
set(IVPOST_IO_SOURCES
  io/csv.cc
  io/log.cc
  io/progress.cc
  io/tfevents.cc
  util/atomic_file.cc
)

add_library(ivpost_core STATIC
  ${IVPOST_FLOWS_SOURCES}
  ${IVPOST_INFERENCE_SOURCES}
  ${IVPOST_ENVS_SOURCES}
  ${IVPOST_EXPERIMENT_SOURCES}
  ${IVPOST_IO_SOURCES}
)
target_include_directories(ivpost_core PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(ivpost_core PUBLIC ${TORCH_LIBRARIES} yaml-cpp spdlog::spdlog Threads::Threads)
target_compile_options(ivpost_core PUBLIC ${IVPOST_TORCH_CXX_FLAGS})
target_compile_options(ivpost_core PRIVATE -Wall -Wextra -Wno-unused-parameter)
target_precompile_headers(ivpost_core PRIVATE pch.h)
# tools/ scripts (plots) are found in the source tree unless IVPOST_TOOLS_DIR says otherwise.
set_source_files_properties(experiment/report.cc PROPERTIES
  COMPILE_DEFINITIONS "IVPOST_SOURCE_DIR=\"${PROJECT_SOURCE_DIR}\"")

# The fast elementwise kernels are written so that GCC vectorises them; they are
# the only code compiled with AVX2/FMA, behind a runtime CPU check (fast_math.cc).
set_source_files_properties(flows/fast_math.cc PROPERTIES
  COMPILE_OPTIONS "-O3;-fno-math-errno" SKIP_PRECOMPILE_HEADERS ON)

add_executable(ivpost
  cli/main.cc
  cli/bench.cc
)
target_link_libraries(ivpost PRIVATE ivpost_core)
target_precompile_headers(ivpost REUSE_FROM ivpost_core)
set_target_properties(ivpost PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/bin)
