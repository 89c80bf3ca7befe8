# Builds the livip3d operators against libtorch as liblivip3d_ops.so: a plain shared library (no
# Python module) whose static initializers register torch.ops.livip3d.*, for C++ users and for
# torch.ops.load_library(). The pip build (setup.py) is separate and makes livip3d._C instead.
#
#   cmake -S . -B build -DCMAKE_BUILD_TYPE=Release \
#     -DCMAKE_PREFIX_PATH="$(python -c 'import torch; print(torch.utils.cmake_prefix_path)')"
#   cmake --build build -j2
#   python -c "import torch; torch.ops.load_library('build/liblivip3d_ops.so'); print(torch.ops.livip3d.hard_voxelize)"
#
# CPU only by default. -DWITH_CUDA=ON adds the CUDA kernels, for CMAKE_CUDA_ARCHITECTURES
# (default 90, i.e. H100; e.g. -DCMAKE_CUDA_ARCHITECTURES="80;90"). nvcc must match torch's CUDA
# major version (torch.version.cuda).
cmake_minimum_required(VERSION 3.18)
project(livip3d LANGUAGES CXX)

option(WITH_CUDA "Build the CUDA kernels in csrc/cuda" OFF)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

# With a CUDA build of torch, find_package(Torch) runs torch's own CUDA setup (Caffe2's
# public/cuda.cmake) even for a CPU-only project, and that setup is fragile: it fails when FindCUDA
# cannot place the toolkit (here nvcc on PATH is a wrapper in /usr/local/bin), replaces
# CMAKE_CUDA_ARCHITECTURES by ~10 architectures of its own, and adds libnvrtc, which minimal
# toolkits lack, to TORCH_LIBRARIES (a link error). It returns at once if torch::cudart exists,
# the one thing torch's targets need from it, so define that first: empty for a CPU build (the CPU
# ops never call CUDA), the toolkit's shared CUDA runtime for a CUDA build.
if(NOT TARGET torch::cudart)
  add_library(torch::cudart INTERFACE IMPORTED)
endif()
if(WITH_CUDA)
  if(NOT DEFINED CMAKE_CUDA_ARCHITECTURES)
    set(CMAKE_CUDA_ARCHITECTURES 90)  # before enable_language, which would pick nvcc's default
  endif()
  enable_language(CUDA)
  if(NOT DEFINED CMAKE_CUDA20_STANDARD_COMPILE_OPTION)  # CMake < 3.25.2 lacks nvcc's C++20 flag
    set(CMAKE_CUDA20_STANDARD_COMPILE_OPTION -std=c++20)
    set(CMAKE_CUDA20_EXTENSION_COMPILE_OPTION -std=c++20)
  endif()
  find_package(CUDAToolkit REQUIRED)
  set_property(TARGET torch::cudart PROPERTY INTERFACE_LINK_LIBRARIES CUDA::cudart)
endif()

# Pip wheels of torch link kineto and MKL statically, so the "library kineto not found" warning
# is harmless; without an MKL install, though, torch's caffe2::mkl target links and rpaths
# "${MKL_ROOT}/lib/intel64" etc. with MKL_ROOT empty, i.e. /lib/intel64: keep only real folders.
find_package(Torch REQUIRED)
if(TARGET caffe2::mkl)
  get_target_property(_mkl_dirs caffe2::mkl INTERFACE_LINK_DIRECTORIES)
  set(_mkl_real_dirs "")
  foreach(_dir IN LISTS _mkl_dirs)
    if(IS_DIRECTORY "${_dir}")
      list(APPEND _mkl_real_dirs "${_dir}")
    endif()
  endforeach()
  set_property(TARGET caffe2::mkl PROPERTY INTERFACE_LINK_DIRECTORIES "${_mkl_real_dirs}")
endif()

# TorchConfig records the C++ standard its headers need on the torch target (20 since torch
# 2.10, 17 before); 17 if it is missing (torch >= 2.4, which pyproject.toml requires, needs 17).
get_target_property(LIVIP3D_CXX_STANDARD torch CXX_STANDARD)
if(NOT LIVIP3D_CXX_STANDARD)
  set(LIVIP3D_CXX_STANDARD 17)
endif()

# CONFIGURE_DEPENDS: the build re-globs, so a new op's files need no manual re-run of cmake.
file(GLOB LIVIP3D_SOURCES CONFIGURE_DEPENDS
  ${PROJECT_SOURCE_DIR}/csrc/*.cpp ${PROJECT_SOURCE_DIR}/csrc/cpu/*.cpp
  ${PROJECT_SOURCE_DIR}/csrc/autograd/*.cpp)
# python_module.cpp is the pip build's Python module (PyInit__C, Python.h).
list(FILTER LIVIP3D_SOURCES EXCLUDE REGEX "/csrc/python_module\\.cpp$")
if(WITH_CUDA)
  file(GLOB LIVIP3D_CUDA_SOURCES CONFIGURE_DEPENDS ${PROJECT_SOURCE_DIR}/csrc/cuda/*.cu)
  list(APPEND LIVIP3D_SOURCES ${LIVIP3D_CUDA_SOURCES})
endif()

add_library(livip3d_ops SHARED ${LIVIP3D_SOURCES})
target_include_directories(livip3d_ops PRIVATE ${PROJECT_SOURCE_DIR}/csrc)
target_link_libraries(livip3d_ops PRIVATE ${TORCH_LIBRARIES})
set_target_properties(livip3d_ops PROPERTIES
  CXX_STANDARD ${LIVIP3D_CXX_STANDARD} CXX_STANDARD_REQUIRED ON CXX_EXTENSIONS OFF
  CUDA_STANDARD ${LIVIP3D_CXX_STANDARD} CUDA_STANDARD_REQUIRED ON CUDA_EXTENSIONS OFF)
# CMake's Release flags already have -O3 for GCC, Clang and nvcc; explicit for toolchains whose
# Release flags don't, to match the pip build.
target_compile_options(livip3d_ops PRIVATE $<$<CONFIG:Release>:-O3>)

# OpenMP, as the pip build has it on Linux: at::parallel_for is inline (ATen/ParallelOpenMP.h), so
# without -fopenmp its `omp parallel` is ignored and every CPU kernel runs on one thread. torch's
# own libgomp.so.1, loaded first, serves the library too. -DWITH_OPENMP=OFF for a torch built
# without OpenMP (torch.backends.openmp.is_available() is False: macOS, some source builds).
option(WITH_OPENMP "Build the CPU kernels with OpenMP (torch's at::parallel_for)" ON)
if(WITH_OPENMP)
  find_package(OpenMP REQUIRED COMPONENTS CXX)
  target_link_libraries(livip3d_ops PRIVATE OpenMP::OpenMP_CXX)
endif()
if(WITH_CUDA)
  target_compile_definitions(livip3d_ops PRIVATE WITH_CUDA)
  # The libcudart.so that torch uses, not a second, static runtime (CMake's default).
  set_target_properties(livip3d_ops PROPERTIES CUDA_RUNTIME_LIBRARY Shared)
  # The nvcc flags of the pip build (torch.utils.cpp_extension's defaults plus setup.py's), so
  # kernels that compile there compile here.
  set(LIVIP3D_NVCC_FLAGS
    -D__CUDA_NO_HALF_OPERATORS__ -D__CUDA_NO_HALF_CONVERSIONS__
    -D__CUDA_NO_BFLOAT16_CONVERSIONS__ -D__CUDA_NO_HALF2_OPERATORS__
    --expt-relaxed-constexpr -lineinfo)
  target_compile_options(livip3d_ops PRIVATE "$<$<COMPILE_LANGUAGE:CUDA>:${LIVIP3D_NVCC_FLAGS}>")
endif()

# Unity build, as in the pip build (setup.py says more): the registration files csrc/*.cpp
# compiled as one file, and the CPU kernel files csrc/cpu/*_kernel.cpp as another (most of their
# compile time is the same torch code instantiated in each); the ISA-specific kernel files stay
# apart. -DLIVIP3D_UNITY=OFF compiles each file on its own.
option(LIVIP3D_UNITY "Compile csrc/*.cpp and csrc/cpu/*_kernel.cpp as two unity files" ON)
if(LIVIP3D_UNITY)
  set_target_properties(livip3d_ops PROPERTIES UNITY_BUILD ON UNITY_BUILD_MODE GROUP)
  file(GLOB LIVIP3D_REGISTRATION_SOURCES CONFIGURE_DEPENDS
    ${PROJECT_SOURCE_DIR}/csrc/*.cpp ${PROJECT_SOURCE_DIR}/csrc/autograd/*.cpp)
  set_source_files_properties(${LIVIP3D_REGISTRATION_SOURCES} PROPERTIES UNITY_GROUP registration)
  file(GLOB LIVIP3D_KERNEL_SOURCES CONFIGURE_DEPENDS ${PROJECT_SOURCE_DIR}/csrc/cpu/*_kernel.cpp)
  set_source_files_properties(${LIVIP3D_KERNEL_SOURCES} PROPERTIES UNITY_GROUP cpu_kernels)
endif()

include(GNUInstallDirs)
install(TARGETS livip3d_ops LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR})
