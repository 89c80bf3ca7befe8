"""Build of livip3d: the csrc/ operators as livip3d._C, with CUDA kernels when CUDA is usable.

Environment: FORCE_CUDA=1 builds the CUDA kernels without a visible GPU (CUDA_HOME must point to
nvcc); TORCH_CUDA_ARCH_LIST picks the GPU architectures; MAX_JOBS caps parallel compilation;
NVCC_FLAGS adds nvcc flags; DEBUG=1 compiles without optimisation and with debug symbols;
LIVIP3D_UNITY=0 turns off the unity build (below).

The objects go to build/temp.* in the source tree and stay there (also for `pip install -e .`,
whose own build folder is a fresh temporary one each time): ninja recompiles only the sources
whose text, included headers or compile command changed, so a rebuild of an unchanged tree only
links. `pip install -v ...` shows ninja's [n/N] progress.

Unity build (unity): the registration files and the CPU kernel files are compiled as two files
that #include them, build/unity/registration.cpp and build/unity/cpu_kernels.cpp (the sources
stay one set of files per op). LIVIP3D_UNITY=0 compiles each file on its own.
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


# Not in a unity group: python_module.cpp includes Python.h, which must come first.
UNITY_SKIP = ("csrc/python_module.cpp",)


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


# Unity build: the files of a group compiled as one, build/unity/<group>.cpp, which #includes
# them. Most of a file's compile time is torch code it shares with the others (the dispatcher's
# boxing wrappers, autograd, at:: inline functions), instantiated and compiled again in each, so
# a group costs about a third of the sum of its files. Groups: the registration files csrc/*.cpp
# and csrc/autograd/*.cpp (schemas, checks, autograd) but csrc/python_module.cpp (Python.h
# first), and the CPU kernel files csrc/cpu/*_kernel.cpp (the ISA-specific ones, e.g. *_avx2.cpp
# with its target pragma, stay apart). The files of a group share one namespace scope: two of
# them must not define the same name in an anonymous namespace or as a macro (a compile error,
# not a silent mix-up).
# LIVIP3D_UNITY=0 compiles each file on its own; with it, editing one file recompiles its group.
UNITY_DIR = os.path.join("build", "unity")
UNITY_GROUPS = {
    "registration": lambda src: os.path.dirname(src) in ("csrc", os.path.join("csrc", "autograd"))
    and src not in UNITY_SKIP,
    "cpu_kernels": lambda src: os.path.dirname(src) == os.path.join("csrc", "cpu")
    and src.endswith("_kernel.cpp"),
}


def unity(sources: list[str]) -> list[str]:
    if os.environ.get("LIVIP3D_UNITY", "1") == "0":
        return sources
    for name, member in UNITY_GROUPS.items():
        group = [src for src in sources if member(src)]
        if len(group) < 2:
            continue
        path = os.path.join(UNITY_DIR, f"{name}.cpp")
        text = f"// Written by setup.py (unity build, group {name}): do not edit.\n" + "".join(
            f'#include "{os.path.relpath(src, UNITY_DIR)}"\n' for src in group)
        os.makedirs(UNITY_DIR, exist_ok=True)
        # Rewritten only when it changes: ninja would recompile it for a new mtime.
        if not os.path.exists(path) or open(path).read() != text:
            with open(path, "w") as f:
                f.write(text)
        sources = [path] + [src for src in sources if src not in group]  # longest first
    return sources


def extensions():
    with_cuda = build_cuda()
    write_build_info(with_cuda)
    debug = os.environ.get("DEBUG", "0") == "1"
    # -g0: Python's sysconfig CFLAGS (which setuptools puts first) carry -g; debug info is 95% of
    # the library (41 MB against 1.9 MB) and a large part of the compile time. -s strips at link.
    opt = ["-O0", "-g"] if debug else ["-O3", "-g0"]
    sources = unity(sorted(glob.glob("csrc/*.cpp") + glob.glob("csrc/cpu/*.cpp") + glob.glob("csrc/autograd/*.cpp")))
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
