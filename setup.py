"""Build of livip3d: the csrc/ operators as livip3d._C, with CUDA kernels when CUDA is usable.

Environment: FORCE_CUDA=1 builds the CUDA kernels without a visible GPU (CUDA_HOME must point to
nvcc); TORCH_CUDA_ARCH_LIST picks the GPU architectures; MAX_JOBS caps parallel compilation;
NVCC_FLAGS adds nvcc flags; DEBUG=1 compiles without optimisation and with debug symbols.
"""
import glob
import os
import sys

import torch
from setuptools import find_packages, setup
from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension

ROOT = os.path.dirname(os.path.abspath(__file__))


def build_cuda() -> bool:
    if os.environ.get("FORCE_CUDA", "0") == "1":
        return True
    return torch.cuda.is_available() and CUDA_HOME is not None


def write_build_info(with_cuda: bool) -> None:
    # Read at import time to refuse a library built against another torch (its ABI differs).
    with open(os.path.join(ROOT, "livip3d", "_build_info.py"), "w") as f:
        f.write("# Written by setup.py: the torch this copy of livip3d._C was compiled against.\n")
        f.write(f"TORCH_VERSION = {torch.__version__!r}\n")
        f.write(f"CUDA_VERSION = {torch.version.cuda if with_cuda else None!r}\n")
        f.write(f"WITH_CUDA = {with_cuda!r}\n")


def extensions():
    with_cuda = build_cuda()
    write_build_info(with_cuda)
    debug = os.environ.get("DEBUG", "0") == "1"
    opt = ["-O0", "-g"] if debug else ["-O3"]
    sources = sorted(glob.glob("csrc/*.cpp") + glob.glob("csrc/cpu/*.cpp"))
    cxx = list(opt)  # torch.utils.cpp_extension adds the C++ standard its headers need
    link = []
    if sys.platform.startswith("linux") and torch.backends.openmp.is_available():
        # at::parallel_for is inline (ATen/ParallelOpenMP.h): without -fopenmp its `omp parallel`
        # is ignored and every op here ran on one thread (CPU time == wall time at 2 threads).
        # The torch wheel's libgomp.so.1, loaded first, serves the extension too.
        cxx.append("-fopenmp")
        link.append("-fopenmp")
    define_macros = []
    if with_cuda:
        sources += sorted(glob.glob("csrc/cuda/*.cu"))
        define_macros.append(("WITH_CUDA", None))
        nvcc = opt + ["--expt-relaxed-constexpr", "-lineinfo"]
        nvcc += os.environ.get("NVCC_FLAGS", "").split()
        return [CUDAExtension("livip3d._C", sources, define_macros=define_macros,
                              extra_compile_args={"cxx": cxx, "nvcc": nvcc}, extra_link_args=link)]
    return [CppExtension("livip3d._C", sources, define_macros=define_macros,
                         extra_compile_args={"cxx": cxx}, extra_link_args=link)]


setup(
    packages=find_packages(include=["livip3d", "livip3d.*"]) + ["livip3d.bench"],
    package_dir={"livip3d.bench": "benchmarks"},
    ext_modules=extensions(),
    cmdclass={"build_ext": BuildExtension},
)
