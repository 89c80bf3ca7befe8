"""Build of livip3d: the csrc/ operators as livip3d._C, with CUDA kernels when CUDA is usable.

Environment: FORCE_CUDA=1 builds the CUDA kernels without a visible GPU (CUDA_HOME must point to
nvcc); TORCH_CUDA_ARCH_LIST picks the GPU architectures; MAX_JOBS caps parallel compilation;
NVCC_FLAGS adds nvcc flags; DEBUG=1 compiles without optimisation and with debug symbols;
LIVIP3D_PCH=1 turns on the precompiled header, LIVIP3D_UNITY=0 turns off the unity build (below).

The objects go to build/temp.* in the source tree and stay there (also for `pip install -e .`,
whose own build folder is a fresh temporary one each time): ninja recompiles only the sources
whose text, included headers or compile command changed, so a rebuild of an unchanged tree only
links. `pip install -v ...` shows ninja's [n/N] progress.

Precompiled header (add_pch), off by default: with LIVIP3D_PCH=1 and GCC, ninja first compiles
csrc/precompiled.h (the torch headers nearly every file includes) into
build/temp.*/pch/precompiled.h.gch with the C++ files' flags, and every C++ file but
csrc/python_module.cpp is compiled with -include of it and -Winvalid-pch; the nvcc files are not.
LIVIP3D_PCH=auto uses it when no compiler cache (ccache, sccache) runs the compiler. With the unity
build below it serves only the two unity files and costs more than it saves (clean CPU build, same
tree and load: 203 s of CPU time with it, 178 s without), hence off. docs/contributing.md §1.

Unity build (unity): the registration files and the CPU kernel files are compiled as two files
that #include them, build/unity/registration.cpp and build/unity/cpu_kernels.cpp (the sources
stay one set of files per op). LIVIP3D_UNITY=0 compiles each file on its own.
"""
import glob
import os
import shlex
import shutil
import subprocess
import sys
import sysconfig

import torch
import torch.utils.cpp_extension as cpp_extension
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


# The precompiled header: the torch headers nearly every C++ file includes, parsed once per build.
PCH_HEADER = os.path.join(ROOT, "csrc", "precompiled.h")
# C++ files compiled without it: python_module.cpp includes Python.h, which must come first.
PCH_SKIP = ("csrc/python_module.cpp",)


def use_pch() -> bool:
    """LIVIP3D_PCH=1: the precompiled header if the compiler is GCC; auto: if the compiler is GCC
    and no compiler cache (ccache, sccache) runs it; unset or 0: never (see the module docstring)."""
    setting = os.environ.get("LIVIP3D_PCH", "0")
    if setting not in ("1", "auto"):
        return False
    compiler = shlex.split(cpp_extension.get_cxx_compiler())
    # Recent torch puts ccache / sccache in front of the compiler when one is on PATH
    # (_wrap_compiler; TORCH_NO_COMPILER_WRAPPER=1 stops it); CXX or PATH may name one too. A cache
    # and a .gch do not mix: the .gch is remade in each build tree and, when it differs, every
    # object misses the cache, so the cache (fast for an unchanged file) wins by default.
    wrap = getattr(cpp_extension, "_wrap_compiler", lambda c: c)
    for program in wrap(list(compiler)):
        path = shutil.which(program) or program
        if setting != "1" and os.path.basename(os.path.realpath(path)) in ("ccache", "sccache"):
            return False
    # GCC only: it takes X.h.gch for an -include'd X.h; clang reads only its own PCH format
    # (through -include-pch), so other compilers build without.
    cmd = compiler + ["-dM", "-E", "-x", "c++", os.devnull]
    try:
        macros = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return False
    return "#define __GNUC__ " in macros and "__clang__" not in macros


def _ninja_path(path: str) -> str:
    return path.replace("$", "$$").replace(" ", "$ ").replace(":", "$:")


def add_pch(ninja_file: str) -> None:
    """Edits torch's build.ninja: a rule that compiles csrc/precompiled.h into a .gch with the
    flags of the C++ files ($cflags, $post_cflags: a .gch is valid only for the flags it was made
    with), and every C++ compile (not nvcc's) -include's it and depends on it. ninja rebuilds the
    .gch only when its command (flags, compiler) or a header it includes (torch's among them)
    changed, and then recompiles the objects; -Winvalid-pch warns if GCC cannot use it."""
    pch_dir = os.path.join(os.path.dirname(ninja_file), "pch")
    os.makedirs(pch_dir, exist_ok=True)
    # GCC takes X.h.gch instead of an -include'd X.h when it is valid, else it reads X.h: this
    # stub, which includes the real header, so a build that cannot use the .gch stays correct.
    stub = os.path.join(pch_dir, "precompiled.h")
    text = f'#include "{PCH_HEADER}"\n'
    if not os.path.exists(stub) or open(stub).read() != text:
        with open(stub, "w") as f:
            f.write(text)
    gch = _ninja_path(stub + ".gch")
    # torch's include folders as system ones (GCC then ignores their -I): GCC 12 does not keep the
    # `#pragma GCC diagnostic` regions of a header in its .gch, so the warnings torch's headers
    # silence that way (-Wsign-compare in c10) showed in every file. Same flags for the .gch.
    system = " ".join(f"-isystem {shlex.quote(path)}" for path in cpp_extension.include_paths())
    system = system.replace("$", "$$")
    include = f"-include {shlex.quote(stub)} -Winvalid-pch".replace("$", "$$")
    skip = [os.path.join(ROOT, path) for path in PCH_SKIP]
    lines = []
    with open(ninja_file) as f:
        for line in f.read().splitlines():
            _, sep, source = line.partition(": compile ")
            source = source.replace("$ ", " ").replace("$:", ":")
            if line.startswith("build ") and sep and source not in skip:
                lines += [f"{line} | {gch}", f"  cflags = {include} {system} $cflags"]
            else:
                lines.append(line)
    lines += [
        "",
        "rule compile_pch",
        f"  command = $cxx -x c++-header -MMD -MF $out.d {system} $cflags -c $in -o $out"
        " $post_cflags",
        "  depfile = $out.d",
        "  deps = gcc",
        f"build {gch}: compile_pch {_ninja_path(stub)}",
        "",
    ]
    with open(ninja_file, "w") as f:
        f.write("\n".join(lines))


class Build(BuildExtension):
    """torch's BuildExtension (ninja) with a persistent object folder, and always run: ninja
    decides what is out of date (setuptools' own check looks at the .cpp files only, not at the
    headers, the flags or a switch to CUDA)."""

    def finalize_options(self) -> None:
        super().finalize_options()
        tag = f"{sysconfig.get_platform()}-{sys.implementation.cache_tag}"
        self.build_temp = os.path.join(ROOT, "build", f"temp.{tag}")
        self.force = True

    def build_extensions(self) -> None:
        # The precompiled header (add_pch): see the docstring at the top and use_pch.
        # torch writes build.ninja with _write_ninja_file; a torch without it builds without.
        write_ninja_file = getattr(cpp_extension, "_write_ninja_file", None)
        if write_ninja_file is not None and use_pch():

            def write_with_pch(*args, **kwargs) -> None:
                write_ninja_file(*args, **kwargs)
                add_pch(kwargs["path"] if "path" in kwargs else args[0])

            cpp_extension._write_ninja_file = write_with_pch
        try:
            super().build_extensions()
        finally:
            if write_ninja_file is not None:
                cpp_extension._write_ninja_file = write_ninja_file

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
    and src not in PCH_SKIP,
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
