# The fuzz harnesses (fuzz/README.md). Each fuzz_<target>.cc defines
# LLVMFuzzerTestOneInput for one loader. With IVPOST_FUZZ=ON (clang) each
# becomes a libFuzzer binary fuzz_<target>; otherwise each is linked with
# replay_main.cc into fuzz_<target>_replay, a plain program that feeds files
# through the same entry point, so that ctest FuzzRegressions replays the
# committed corpora and crash inputs in any build, GCC Release included.
set(IVPOST_FUZZ_TARGETS spec csv certificate checkpoint command_protocol tfevents)
set(IVPOST_FUZZ_LIBS_spec ivpost_experiment)
set(IVPOST_FUZZ_LIBS_csv ivpost_io)
set(IVPOST_FUZZ_LIBS_certificate ivpost_inference)
set(IVPOST_FUZZ_LIBS_checkpoint ivpost_experiment)  # LoadSpec, SpaceOf, MakeSimulator
set(IVPOST_FUZZ_LIBS_command_protocol ivpost_envs)
set(IVPOST_FUZZ_LIBS_tfevents ivpost_io)

# fuzz/fuzz_config.h: where fuzz/tiny_spec.yaml lies (a header rather than a
# compile definition, so that the harnesses can reuse the precompiled header).
configure_file(fuzz_config.h.in ${CMAKE_CURRENT_BINARY_DIR}/fuzz_config.h @ONLY)

foreach(target IN LISTS IVPOST_FUZZ_TARGETS)
  if(IVPOST_FUZZ)
    set(exe fuzz_${target})
    add_executable(${exe} fuzz_${target}.cc)
    target_link_options(${exe} PRIVATE ${IVPOST_FUZZ_LINK_OPTIONS})
  else()
    set(exe fuzz_${target}_replay)
    add_executable(${exe} fuzz_${target}.cc replay_main.cc)
  endif()
  target_link_libraries(${exe} PRIVATE ivpost_base ${IVPOST_FUZZ_LIBS_${target}})
  target_include_directories(${exe} PRIVATE ${PROJECT_BINARY_DIR})  # fuzz/fuzz_config.h
  target_compile_options(${exe} PRIVATE -Wall -Wextra -Wno-unused-parameter)
  target_precompile_headers(${exe} REUSE_FROM ivpost_pch)
  set_target_properties(${exe} PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/fuzz)
  list(APPEND IVPOST_FUZZ_EXES ${exe})

  if(IVPOST_BUILD_TESTS)
    # Every seed and every kept crash input must end in success or a clean
    # error. A libFuzzer binary given folders and -runs=0 runs each file once.
    # libFuzzer refuses a folder that does not exist, so a target's
    # regressions folder is named once it exists (rerun cmake after creating one).
    set(dirs ${CMAKE_CURRENT_SOURCE_DIR}/corpus/${target})
    if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/regressions/${target})
      list(APPEND dirs ${CMAKE_CURRENT_SOURCE_DIR}/regressions/${target})
    endif()
    if(IVPOST_FUZZ)
      add_test(NAME FuzzRegressions.${target} COMMAND ${exe} -runs=0 -rss_limit_mb=2048 ${dirs})
    else()
      # fuzz/upstream: inputs that expose a bug of a dependency under ASan
      # only (fuzz_support.h, RawTorchArchives); without ASan each must give
      # a clean error too. Not under IVPOST_SANITIZE=address either: ASan's
      # operator new reports the 31 GB request instead of throwing bad_alloc.
      if(NOT IVPOST_SANITIZE STREQUAL "address" AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/upstream/${target})
        list(APPEND dirs ${CMAKE_CURRENT_SOURCE_DIR}/upstream/${target})
      endif()
      add_test(NAME FuzzRegressions.${target} COMMAND ${exe} ${dirs})
    endif()
    # From the source root, as tools/fuzz.sh runs them: the spec seeds name
    # policies/ relative to it.
    set_tests_properties(FuzzRegressions.${target} PROPERTIES LABELS FuzzRegressions
      ENVIRONMENT "OMP_NUM_THREADS=1;LSAN_OPTIONS=suppressions=${PROJECT_SOURCE_DIR}/tools/sanitizers/lsan.supp;ASAN_OPTIONS=allocator_may_return_null=1"
      TIMEOUT 300 WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
  endif()
endforeach()

add_custom_target(fuzzers DEPENDS ${IVPOST_FUZZ_EXES})
