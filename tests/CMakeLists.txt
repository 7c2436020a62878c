include(GoogleTest)

# ivpost_test(<name> [CLI] <source>...): one gtest binary per area, discovered
# by ctest. Oracle tests that train flows are named *Slow (ctest -E Slow skips
# them). CLI: the tests start the ivpost binary (IVPOST_BINARY), so they wait
# for it; the others do not, and the TSan stage (tools/test.sh
# --sanitize=thread) builds only the library for them.
function(ivpost_test_binary name)
  cmake_parse_arguments(PARSE_ARGV 1 arg "CLI" "" "")
  add_executable(${name} ${arg_UNPARSED_ARGUMENTS})
  target_link_libraries(${name} PRIVATE ivpost_core GTest::gtest GTest::gtest_main)
  target_precompile_headers(${name} REUSE_FROM ivpost_pch)
  target_compile_definitions(${name} PRIVATE IVPOST_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  if(arg_CLI)
    target_compile_definitions(${name} PRIVATE IVPOST_BINARY="$<TARGET_FILE:ivpost>")
    add_dependencies(${name} ivpost)
  endif()
endfunction()

# IVPOST_TESTS_PER_BINARY: one ctest test per gtest binary, running all of its
# tests in one process, instead of one ctest test (and process) per test. Every
# process start loads LibTorch and runs its operator registrations, which under
# ASan take about 1 s of CPU (0.4 s in Release), so the ASan stage
# (tools/test.sh --sanitize=address turns this on) starts 40 processes instead
# of some 400. The ctest arguments then select binaries (-R test_nsf) and
# gtest's own GTEST_FILTER variable selects tests (GTEST_FILTER='-*Slow*').
option(IVPOST_TESTS_PER_BINARY "One ctest test per gtest binary (the sanitizer stage)" OFF)

# ivpost_register_tests(<binary> [ctest properties]...)
function(ivpost_register_tests name)
  if(IVPOST_TESTS_PER_BINARY)
    add_test(NAME ${name} COMMAND ${name})
    set_tests_properties(${name} PROPERTIES ENVIRONMENT "OMP_NUM_THREADS=1" ${ARGN})
  else()
    gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60
      PROPERTIES ENVIRONMENT "OMP_NUM_THREADS=1" ${ARGN})
  endif()
endfunction()

function(ivpost_test name)
  ivpost_test_binary(${name} ${ARGN})
  ivpost_register_tests(${name})
endfunction()

# Tests that start `mpirun -np 2` (docs/distributed.md; they skip in a build
# without MPI): label mpi, one at a time (each takes both cores), with a
# deadline so that a hang fails.
function(ivpost_mpi_test name)
  ivpost_test_binary(${name} ${ARGN})
  # The deadline is per test, or per binary (all of its tests) with
  # IVPOST_TESTS_PER_BINARY.
  if(IVPOST_TESTS_PER_BINARY)
    set(deadline 2400)
  else()
    set(deadline 400)
  endif()
  ivpost_register_tests(${name} LABELS mpi TIMEOUT ${deadline} RUN_SERIAL TRUE)
endfunction()

ivpost_test(test_flows test_flows.cc)
ivpost_test(test_nsf test_nsf.cc)
ivpost_test(test_spline_kernel test_spline_kernel.cc)
ivpost_test(test_flow_type CLI test_flow_type.cc)
ivpost_test(test_mdn CLI test_mdn.cc)
ivpost_test(test_inference test_inference.cc)
ivpost_test(test_apt test_apt.cc)
ivpost_test(test_certificate CLI test_certificate.cc)
ivpost_test(test_certificate_export CLI test_certificate_export.cc)
ivpost_test(test_certificate_export_nsf test_certificate_export_nsf.cc)
ivpost_test(test_certificate_export_mdn test_certificate_export_mdn.cc)
ivpost_test(test_command_simulator test_command_simulator.cc)
ivpost_test(test_subprocess test_subprocess.cc)
ivpost_test(test_spec test_spec.cc)
ivpost_test(test_env_registry test_env_registry.cc)
ivpost_test(test_atomic_file test_atomic_file.cc)
ivpost_test(test_csv test_csv.cc)
ivpost_test(test_rollout test_rollout.cc)
ivpost_test(test_kitchen2d test_kitchen2d.cc)
ivpost_test(test_tfevents test_tfevents.cc)
ivpost_test(test_resume CLI test_resume.cc)
ivpost_test(test_run_dir CLI test_run_dir.cc)
ivpost_test(test_signals CLI test_signals.cc)
ivpost_test(test_apt_step test_apt_step.cc)
ivpost_test(test_fetch_env test_fetch_env.cc)
ivpost_test(test_policy test_policy.cc)
ivpost_test(test_rl test_rl.cc)
ivpost_test(test_fetchbox test_fetchbox.cc)
ivpost_test(test_selection CLI test_selection.cc)
ivpost_test(test_compare CLI test_compare.cc)
ivpost_test(test_cli CLI test_cli.cc)
ivpost_test(test_integrity CLI test_integrity.cc)
ivpost_test(test_diagnose CLI test_diagnose.cc)
ivpost_test(test_concurrency test_concurrency.cc)
ivpost_test(test_runs CLI test_runs.cc)
ivpost_test(test_benchmark_tasks test_benchmark_tasks.cc)
ivpost_test(test_bench_estimators CLI test_bench_estimators.cc)
ivpost_mpi_test(test_mpi_run CLI test_mpi_run.cc)
ivpost_mpi_test(test_her_mpi CLI test_her_mpi.cc)
ivpost_mpi_test(test_selection_mpi CLI test_selection_mpi.cc)

# Every repository path that README.md, docs/*.md and results/**/*.md cite exists.
add_test(NAME DocPaths COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/tools/check_doc_paths.py
         --root ${PROJECT_SOURCE_DIR})

# The layer table of docs/architecture.md against every include and ivpost_layer() line.
add_test(NAME Layers COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/tools/check_layers.py ${PROJECT_SOURCE_DIR})

# cmake --install into a temporary prefix, examples/consumer built against it
# as an outside project and run, and cpack -G DEB checked (tests/test_install.sh,
# docs/library.md). Not in the sanitizer or fuzzing builds: their -fsanitize
# flags are the tree's own and would not reach the outside project.
if(IVPOST_SANITIZE STREQUAL "" AND NOT IVPOST_FUZZ)
  add_test(NAME Install COMMAND bash ${PROJECT_SOURCE_DIR}/tests/test_install.sh
           ${PROJECT_BINARY_DIR} ${PROJECT_SOURCE_DIR} ${CMAKE_CXX_COMPILER})
  set_tests_properties(Install PROPERTIES LABELS install TIMEOUT 600)
endif()
