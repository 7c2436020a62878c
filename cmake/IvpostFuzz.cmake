# IVPOST_FUZZ: the libFuzzer harnesses of fuzz/ (fuzz/README.md). libFuzzer
# ships with clang only (Debian: clang-14 and libclang-rt-14-dev), so the
# option refuses any other compiler. When ON, every target of the tree (the
# ivpost layers, the CLI, the tests and the harnesses) is compiled with
# coverage instrumentation for libFuzzer plus ASan and UBSan
# (https://llvm.org/docs/LibFuzzer.html, "Fuzzer usage"), and every
# executable links the two sanitizer runtimes, so the same build directory can
# also build and run the GoogleTest suite under ASan+UBSan. Only the harnesses
# (fuzz/CMakeLists.txt) link libFuzzer itself (IVPOST_FUZZ_LINK_OPTIONS).
#
# Included from the top CMakeLists.txt before add_subdirectory(ivpost), so the
# flags reach every library; it is independent of any other sanitizer option
# (the flags simply repeat when both are on).
option(IVPOST_FUZZ "Build the libFuzzer harnesses of fuzz/ (clang; instruments the whole tree with ASan+UBSan)" OFF)

if(IVPOST_FUZZ)
  if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR
      "IVPOST_FUZZ=ON needs clang with libFuzzer, not ${CMAKE_CXX_COMPILER_ID} "
      "(${CMAKE_CXX_COMPILER}): configure a fresh build directory with "
      "CC=clang CXX=clang++ (Debian packages clang and libclang-rt-14-dev), or run tools/fuzz.sh")
  endif()
  # -O1 after the build type's own -O flag, so it wins; the fused flow kernels
  # keep their per-file -O3 (ivpost/CMakeLists.txt), which comes later still.
  # -fno-sanitize-recover makes every UBSan report fatal, so libFuzzer keeps
  # the input that caused it.
  set(IVPOST_FUZZ_COMPILE_OPTIONS
    -fsanitize=fuzzer-no-link,address,undefined -fno-sanitize-recover=undefined
    -fno-omit-frame-pointer -g -O1)
  set(IVPOST_FUZZ_LINK_OPTIONS -fsanitize=fuzzer,address,undefined)
  add_compile_options(${IVPOST_FUZZ_COMPILE_OPTIONS})
  # Every executable (ivpost, the tests) needs the sanitizer runtimes; they
  # also hold the default coverage callbacks that fuzzer-no-link code calls.
  add_link_options(-fsanitize=address,undefined)
endif()
