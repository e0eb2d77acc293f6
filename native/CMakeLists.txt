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

nanobind_add_module(wbmpc_native NB_STATIC src/riccati_admm.cpp)
target_link_libraries(wbmpc_native PRIVATE Eigen3::Eigen)
# portable: no -march=native (the wheel may be built on one machine and run on another)
target_compile_options(wbmpc_native PRIVATE -O3 -fno-math-errno -DNDEBUG -DEIGEN_NO_DEBUG)
install(TARGETS wbmpc_native LIBRARY DESTINATION .)
