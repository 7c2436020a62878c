# IVPOST_SANITIZE: a sanitizer build of every ivpost target and test
# (tools/test.sh --sanitize=address|thread, docs/testing.md).
#   ""        none (the default; the Release build of the README)
#   address   AddressSanitizer + LeakSanitizer + UndefinedBehaviorSanitizer
#   thread    ThreadSanitizer
# The flags go on every target of this directory and below (add_compile_options
# and add_link_options before add_subdirectory), so the precompiled header, the
# layers, the CLI and the tests are all instrumented alike. Third-party
# libraries (LibTorch, MuJoCo, Box2D, OpenBLAS, libgomp) are the Debian
# binaries and stay uninstrumented; tools/sanitizers/ holds the suppressions
# that this makes necessary. Works with GCC and Clang.
set(IVPOST_SANITIZE "" CACHE STRING "Sanitizer build: empty, address (ASan+UBSan) or thread (TSan)")
set_property(CACHE IVPOST_SANITIZE PROPERTY STRINGS "" address thread)

if(IVPOST_SANITIZE STREQUAL "")
  return()
elseif(IVPOST_SANITIZE STREQUAL "address")
  # -fno-sanitize-recover=undefined: undefined behaviour aborts the test
  # instead of printing a line and going on.
  set(IVPOST_SANITIZER_FLAGS -fsanitize=address,undefined -fno-sanitize-recover=undefined)
elseif(IVPOST_SANITIZE STREQUAL "thread")
  set(IVPOST_SANITIZER_FLAGS -fsanitize=thread)
else()
  message(FATAL_ERROR "IVPOST_SANITIZE must be empty, address or thread, not '${IVPOST_SANITIZE}'")
endif()
message(STATUS "IV-Posterior: -fsanitize build (${IVPOST_SANITIZE}) with ${CMAKE_CXX_COMPILER_ID}")
# Frame pointers and debug lines give the reports full, symbolised stacks.
add_compile_options(${IVPOST_SANITIZER_FLAGS} -fno-omit-frame-pointer -g)
add_link_options(${IVPOST_SANITIZER_FLAGS})
