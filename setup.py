"""Build of livip3d: the csrc/ operators as livip3d._C, with CUDA kernels when CUDA is usable.

Environment: FORCE_CUDA=1 builds the CUDA kernels without a visible GPU (CUDA_HOME must point to
nvcc); TORCH_CUDA_ARCH_LIST picks the GPU architectures; MAX_JOBS caps parallel compilation;
NVCC_FLAGS adds nvcc flags; DEBUG=1 compiles without optimisation and with debug symbols.

The objects go to build/temp.* in the source tree and stay there (also for `pip install -e .`,
whose own build folder is a fresh temporary one each time): ninja recompiles only the sources
whose text, included headers or compile command changed, so a rebuild of an unchanged tree only
links. `pip install -v ...` shows ninja's [n/N] progress.
"""
import glob
import os
import shutil
import sys
import sysconfig

import torch
from setuptools import find_packages, setup
from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension

ROOT = os.path.dirname(os.path.abspath(__file__))
VERSION = "0.1.0"


def build_cuda() -> bool:
    if os.environ.get("FORCE_CUDA", "0") == "1":
        return True
    return torch.cuda.is_available() and CUDA_HOME is not None


def variant(with_cuda: bool) -> str:
    """The local version label of this build: which kernels it holds. "cpu", or "cu" + torch's
    CUDA version without the dot (the CUDA runtime the CUDA kernels are linked against)."""
    return "cu" + torch.version.cuda.replace(".", "") if with_cuda else "cpu"


def torch_requirement() -> str:
    # The extension loads only with the torch it was compiled against (livip3d/_extension.py
    # checks it), so the package requires exactly that one, local label included.
    return f"torch=={torch.__version__}"


def write_build_info(with_cuda: bool) -> None:
    # Read at import time to refuse a library built against another torch (its ABI differs).
    with open(os.path.join(ROOT, "livip3d", "_build_info.py"), "w") as f:
        f.write("# Written by setup.py: the torch this copy of livip3d._C was compiled against.\n")
        f.write(f"TORCH_VERSION = {torch.__version__!r}\n")
        f.write(f"CUDA_VERSION = {torch.version.cuda if with_cuda else None!r}\n")
        f.write(f"WITH_CUDA = {with_cuda!r}\n")
        f.write(f"VARIANT = {variant(with_cuda)!r}\n")
        f.write(f"TORCH_REQUIREMENT = {torch_requirement()!r}\n")


class Build(BuildExtension):
    """torch's BuildExtension (ninja) with a persistent object folder, and always run: ninja
    decides what is out of date (setuptools' own check looks at the .cpp files only, not at the
    headers, the flags or a switch to CUDA)."""

    def finalize_options(self) -> None:
        super().finalize_options()
        tag = f"{sysconfig.get_platform()}-{sys.implementation.cache_tag}"
        self.build_temp = os.path.join(ROOT, "build", f"temp.{tag}")
        self.force = True

    def copy_extensions_to_source(self) -> None:
        # Into the source tree (inplace / editable builds) by rename, not by rewriting the file in
        # place: a Python process that has the old library loaded (a test run, a notebook) keeps
        # its copy instead of crashing on a truncated mapping.
        build_py = self.get_finalized_command("build_py")
        for ext in self.extensions:
            inplace_file, regular_file = self._get_inplace_equivalent(build_py, ext)
            os.makedirs(os.path.dirname(inplace_file) or ".", exist_ok=True)
            partial = f"{inplace_file}.partial"
            shutil.copyfile(regular_file, partial)
            shutil.copymode(regular_file, partial)
            os.replace(partial, inplace_file)


def extensions():
    with_cuda = build_cuda()
    write_build_info(with_cuda)
    debug = os.environ.get("DEBUG", "0") == "1"
    # -g0: Python's sysconfig CFLAGS (which setuptools puts first) carry -g; debug info is 95% of
    # the library (41 MB against 1.9 MB) and a large part of the compile time. -s strips at link.
    opt = ["-O0", "-g"] if debug else ["-O3", "-g0"]
    sources = sorted(glob.glob("csrc/*.cpp") + glob.glob("csrc/cpu/*.cpp") + glob.glob("csrc/autograd/*.cpp"))
    cxx = list(opt)  # torch.utils.cpp_extension adds the C++ standard its headers need
    link = [] if debug else ["-s"]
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
        nvcc = (["-O0", "-g"] if debug else ["-O3"]) + ["--expt-relaxed-constexpr", "-lineinfo"]
        nvcc += os.environ.get("NVCC_FLAGS", "").split()
        return [CUDAExtension("livip3d._C", sources, define_macros=define_macros,
                              extra_compile_args={"cxx": cxx, "nvcc": nvcc}, extra_link_args=link)]
    return [CppExtension("livip3d._C", sources, define_macros=define_macros,
                         extra_compile_args={"cxx": cxx}, extra_link_args=link)]


ext_modules = extensions()
with_cuda = any("WITH_CUDA" in dict(ext.define_macros) for ext in ext_modules)

setup(
    version=f"{VERSION}+{variant(with_cuda)}",
    install_requires=[torch_requirement(), "numpy", "scipy", "tqdm", "matplotlib", "pillow"],
    packages=find_packages(include=["livip3d", "livip3d.*"]) + ["livip3d.bench"],
    package_dir={"livip3d.bench": "benchmarks"},
    ext_modules=ext_modules,
    cmdclass={"build_ext": Build},
)
