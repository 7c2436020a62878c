# What `cmake --install build --prefix P` puts under P (docs/library.md):
#   bin/ivpost
#   include/ivpost/...            the public headers (IVPOST_PUBLIC_HEADERS)
#   lib/libivpost_<layer>.a       one static library per layer
#   lib/cmake/ivpost/             ivpostConfig.cmake, its version file, the exported targets
#   share/ivpost/assets/          the MuJoCo scenes
#   share/ivpost/tools/           the scripts the binary runs (plots)
# and what `cpack -G DEB` packages. The binary finds share/ivpost/ from its
# own location (ivpost/util/paths.cc), so the prefix can move.
include(CMakePackageConfigHelpers)

# The public headers: what examples/consumer includes (certificate, posterior,
# random streams, spec, run) and every ivpost header those include, so that an
# installed header never names one that is not installed. Adding an include to
# one of them means adding the included header here (the install test builds
# the example against the installed tree and fails otherwise).
set(IVPOST_PUBLIC_HEADERS
  envs/env_options.h
  experiment/run.h
  experiment/spec.h
  flows/box_support.h
  flows/standardize.h
  flows/conditional_flow.h
  flows/flow_options.h
  flows/fused_flow.h
  flows/made.h
  flows/maf.h
  flows/maf_options.h
  flows/mdn.h
  flows/mdn_options.h
  flows/nsf.h
  flows/nsf_options.h
  inference/apt_trainer.h
  inference/certificate.h
  inference/dataset.h
  inference/options.h
  inference/parameter_space.h
  inference/posterior.h
  inference/random_streams.h
  inference/sequential.h
  inference/simulator.h
  io/tfevents.h
  util/random.h
)
foreach(header IN LISTS IVPOST_PUBLIC_HEADERS)
  get_filename_component(folder ${header} DIRECTORY)
  install(FILES ivpost/${header} DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/ivpost/${folder}
          COMPONENT dev)
endforeach()

# ivpost::<layer> for each layer, ivpost::ivpost for all of them (ivpost_core);
# ivpost::base carries the include root, LibTorch's flags, spdlog and threads.
set(IVPOST_LAYERS util io dist flows inference policies envs rl selection experiment)
foreach(layer IN LISTS IVPOST_LAYERS)
  set_target_properties(ivpost_${layer} PROPERTIES EXPORT_NAME ${layer})
  list(APPEND IVPOST_LAYER_TARGETS ivpost_${layer})
endforeach()
set_target_properties(ivpost_base PROPERTIES EXPORT_NAME base)
set_target_properties(ivpost_core PROPERTIES EXPORT_NAME ivpost)
install(TARGETS ivpost_base ivpost_core ${IVPOST_LAYER_TARGETS} EXPORT ivpostTargets
        ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} COMPONENT dev)
install(TARGETS ivpost RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR} COMPONENT bin)

set(IVPOST_INSTALL_CMAKEDIR ${CMAKE_INSTALL_LIBDIR}/cmake/ivpost)
set(IVPOST_INSTALL_DATADIR ${CMAKE_INSTALL_DATADIR}/ivpost)
install(EXPORT ivpostTargets NAMESPACE ivpost:: DESTINATION ${IVPOST_INSTALL_CMAKEDIR}
        COMPONENT dev)
configure_package_config_file(cmake/ivpostConfig.cmake.in
  ${PROJECT_BINARY_DIR}/ivpostConfig.cmake
  INSTALL_DESTINATION ${IVPOST_INSTALL_CMAKEDIR}
  PATH_VARS IVPOST_INSTALL_DATADIR CMAKE_INSTALL_BINDIR)
# 0.x: a new minor version may change the API (docs/library.md).
write_basic_package_version_file(${PROJECT_BINARY_DIR}/ivpostConfigVersion.cmake
  COMPATIBILITY SameMinorVersion)
install(FILES ${PROJECT_BINARY_DIR}/ivpostConfig.cmake ${PROJECT_BINARY_DIR}/ivpostConfigVersion.cmake
        DESTINATION ${IVPOST_INSTALL_CMAKEDIR} COMPONENT dev)

install(DIRECTORY assets/ DESTINATION ${IVPOST_INSTALL_DATADIR}/assets COMPONENT bin)
# The scripts the binary runs: plot_run.py (every run's report),
# plot_selection.py (select-experiment), plot_regions.py (ivpost explain),
# plot_compare.py (ivpost compare), plot_diagnostics.py (ivpost diagnose).
install(PROGRAMS tools/plot_run.py tools/plot_selection.py tools/plot_regions.py
        tools/plot_compare.py tools/plot_diagnostics.py
        DESTINATION ${IVPOST_INSTALL_DATADIR}/tools COMPONENT bin)

# cpack -G DEB (in the build folder): one package with everything above. Its
# Depends are the Debian packages the build used (tools/install_deps.sh), the
# -dev ones because the package is for building against: the static libraries
# need their dependencies' headers and CMake configs at the user's link time.
set(CPACK_PACKAGE_NAME ivpost)
set(CPACK_PACKAGE_VENDOR "IV-Posterior")
set(CPACK_PACKAGE_CONTACT "IV-Posterior maintainers <ivpost@localhost>")
set(CPACK_PACKAGE_DESCRIPTION_SUMMARY
  "Certificates of success for robot policies: simulation-based inference in C++ (LibTorch)")
set(CPACK_PACKAGE_VERSION ${PROJECT_VERSION})
set(CPACK_GENERATOR DEB)
set(CPACK_DEBIAN_FILE_NAME DEB-DEFAULT)
set(CPACK_DEBIAN_PACKAGE_SECTION science)
set(CPACK_PACKAGING_INSTALL_PREFIX /usr)
set(IVPOST_DEB_DEPENDS
  "libtorch-dev (>= ${Torch_VERSION})"
  "libopenblas0-openmp"
  "libyaml-cpp-dev (>= ${yaml-cpp_VERSION})"
  "libspdlog-dev (>= ${spdlog_VERSION})"
  "libfmt-dev"
  "libmujoco-dev (>= ${mujoco_VERSION})"
  "libqhull-dev"
  "libbox2d-dev (>= ${box2d_VERSION})"
  "zlib1g-dev"
  "nlohmann-json3-dev (>= ${nlohmann_json_VERSION})"
  "python3-matplotlib"
  "python3-numpy"
  "python3-yaml"
)
if(IVPOST_WITH_MPI)
  list(APPEND IVPOST_DEB_DEPENDS "libopenmpi-dev" "openmpi-bin")
endif()
string(JOIN ", " CPACK_DEBIAN_PACKAGE_DEPENDS ${IVPOST_DEB_DEPENDS})
# And the run-time libraries bin/ivpost links, as dpkg-shlibdeps (dpkg-dev,
# which build-essential brings) reads them from the binary.
set(CPACK_DEBIAN_PACKAGE_SHLIBDEPS ON)
include(CPack)
