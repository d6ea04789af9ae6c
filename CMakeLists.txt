# The compiled kernels of virtualskin (virtualskin._kernels), built by scikit-build-core at install.
cmake_minimum_required(VERSION 3.18)
project(virtualskin_kernels LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.11 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(nanobind CONFIG REQUIRED)
# libpinocchio, cmeel-eigen and cmeel-urdfdom-headers (the build requirements) install their
# CMake packages under <site-packages>/cmeel.prefix; libpinocchio's config needs all three
execute_process(COMMAND "${Python_EXECUTABLE}" -m cmeel cmake
                OUTPUT_VARIABLE CMEEL_PREFIXES OUTPUT_STRIP_TRAILING_WHITESPACE
                ERROR_QUIET COMMAND_ERROR_IS_FATAL ANY)
string(REPLACE ":" ";" CMEEL_PREFIXES "${CMEEL_PREFIXES}")
list(APPEND CMAKE_PREFIX_PATH ${CMEEL_PREFIXES})
find_package(pinocchio CONFIG REQUIRED)

# NOMINSIZE: nanobind would add -Os, which slows whatever Pinocchio code is inlined here
nanobind_add_module(_kernels NB_STATIC NOMINSIZE cpp/kernels.cpp)
# the explicit template instantiations of libpinocchio_default: the algorithms are compiled
# once in the library, this translation unit only calls them (short compile)
target_link_libraries(_kernels PRIVATE pinocchio::pinocchio_default)
# at run time libpinocchio comes from the installed `pin` wheel's cmeel prefix
# (site-packages/cmeel.prefix/lib); kernels.py also imports pinocchio first
set_target_properties(_kernels PROPERTIES
  INSTALL_RPATH "$ORIGIN/../cmeel.prefix/lib"
  BUILD_WITH_INSTALL_RPATH ON)
install(TARGETS _kernels LIBRARY DESTINATION virtualskin)
