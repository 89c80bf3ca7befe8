// The precompiled header of the C++ build: the torch headers that nearly every file of csrc/
// includes, parsed once per build instead of once per file. setup.py compiles it into a GCC .gch
// under build/ and -include's it in every C++ file (not the CUDA ones) except
// csrc/python_module.cpp; CMakeLists.txt does the same with target_precompile_headers. Files
// still include what they use themselves: the build is the same without it (LIVIP3D_PCH=0,
// -DLIVIP3D_PCH=OFF), only slower. Add a header here only if most files include it: the .gch
// grows with it and every file loads the whole .gch (docs/contributing.md §1 has the figures).
#pragma once

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <torch/library.h>
