cmake_minimum_required(VERSION 3.18)
project(sne_core LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(SNE_NO_OPENMP "Use std::thread instead of OpenMP for the C++ loops" OFF)
option(SNE_NATIVE "Tune for the build machine's CPU (-march=native); the wheel then needs that CPU" OFF)

find_package(Python REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)
find_package(Threads REQUIRED)
find_package(nanoflann CONFIG QUIET)
if(NOT nanoflann_FOUND)
  message(FATAL_ERROR
    "sne needs the nanoflann headers (>= 1.4) and none were found.\n"
    "Install them with one of:\n"
    "  Debian/Ubuntu:  sudo apt-get update && sudo apt-get install libnanoflann-dev\n"
    "  conda-forge:    conda install -c conda-forge nanoflann\n"
    "  Homebrew:       brew install nanoflann\n"
    "or point CMake at an install with -Dnanoflann_DIR=<dir containing nanoflannConfig.cmake>.")
endif()

pybind11_add_module(_core
  csrc/module.cpp
  csrc/knn.cpp
  csrc/patches.cpp
  csrc/graph.cpp
  csrc/edge.cpp
  csrc/normals.cpp
  csrc/attention.cpp
  csrc/pointwise.cpp
  csrc/merge.cpp
  csrc/raycast.cpp
  csrc/orient.cpp
  csrc/dipole.cpp
  csrc/engine.cpp
)
target_link_libraries(_core PRIVATE nanoflann::nanoflann Threads::Threads)
# OpenMP (libgomp, as torch uses) lets the C++ loops share torch's thread pool;
# without it they fall back to std::thread, correct but slower next to torch.
find_package(OpenMP COMPONENTS CXX)
if(OpenMP_CXX_FOUND AND NOT SNE_NO_OPENMP)
  target_link_libraries(_core PRIVATE OpenMP::OpenMP_CXX)
  target_compile_definitions(_core PRIVATE SNE_USE_OPENMP=1)
  set(SNE_THREADS "openmp")
else()
  set(SNE_THREADS "std::thread")
endif()
target_compile_options(_core PRIVATE -O3 -fno-math-errno)
if(SNE_NATIVE)
  target_compile_options(_core PRIVATE -march=native)
endif()
target_compile_definitions(_core PRIVATE
  SNE_NANOFLANN_VERSION_STR="${nanoflann_VERSION}"
  SNE_NATIVE_BUILD=$<BOOL:${SNE_NATIVE}>
  SNE_THREADS_STR="${SNE_THREADS}")

install(TARGETS _core LIBRARY DESTINATION sne)

# Developer builds (plain `cmake --build`) drop the module next to the sources
# so `python -m pytest` works from a checkout without reinstalling.
if(NOT SKBUILD)
  add_custom_command(TARGET _core POST_BUILD
    COMMAND ${CMAKE_COMMAND} -E copy $<TARGET_FILE:_core> ${CMAKE_CURRENT_SOURCE_DIR}/sne/$<TARGET_FILE_NAME:_core>.tmp
    COMMAND ${CMAKE_COMMAND} -E rename ${CMAKE_CURRENT_SOURCE_DIR}/sne/$<TARGET_FILE_NAME:_core>.tmp ${CMAKE_CURRENT_SOURCE_DIR}/sne/$<TARGET_FILE_NAME:_core>)
endif()
