cmake_minimum_required(VERSION 3.18...3.30)
project(wbmpc_native LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.11 COMPONENTS Interpreter Development.Module REQUIRED)
# Eigen 3.4 from Debian's libeigen3-dev (the Makefile installs it when missing)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)

execute_process(
  COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
  OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE nanobind_ROOT)
find_package(nanobind CONFIG REQUIRED)

nanobind_add_module(wbmpc_native NB_STATIC src/riccati_admm.cpp src/site_distances.cpp)
target_link_libraries(wbmpc_native PRIVATE Eigen3::Eigen)
# Built from source on the machine that runs it (the set-up step), so tuned for its CPU by default
# (-march=native: AVX2/FMA made the factorisation ~1.3x faster here). For a wheel that runs on other
# machines: pip install ./native --config-settings=cmake.define.WBMPC_ARCH=x86-64-v2 (or "" for none).
set(WBMPC_ARCH "native" CACHE STRING "value of -march (empty: compiler default)")
target_compile_options(wbmpc_native PRIVATE -O3 -fno-math-errno -fopenmp-simd -DNDEBUG -DEIGEN_NO_DEBUG)
if(WBMPC_ARCH)
  target_compile_options(wbmpc_native PRIVATE -march=${WBMPC_ARCH})
endif()
install(TARGETS wbmpc_native LIBRARY DESTINATION .)
