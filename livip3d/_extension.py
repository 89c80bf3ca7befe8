"""Loads the compiled operators (livip3d._C) after checking they were built for this torch."""
from __future__ import annotations

import importlib
import os

import torch

_REBUILD = "rebuild it with `pip install --no-build-isolation -e .` from the livip3d source tree"


def _source_tree() -> bool:
    """True when this livip3d is a source checkout (setup.py beside the package), not an
    installed wheel."""
    return os.path.isfile(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "setup.py"))


def _install_torch(version: str) -> str:
    """The pip command that installs this exact torch build (its local label picks the index)."""
    label = version.partition("+")[2]
    index = f" --index-url https://download.pytorch.org/whl/{label}" if label else ""
    return f"pip install torch=={version}{index}"


def _hint(built_for: str | None) -> str:
    if _source_tree() or built_for is None:
        return _REBUILD
    return (f"this livip3d wheel needs exactly torch {built_for}: `{_install_torch(built_for)}`, or a livip3d "
            f"wheel built for your torch {torch.__version__} (or build it from the source tree)")


def load() -> None:
    try:
        build_info = importlib.import_module("livip3d._build_info")
    except ImportError as error:
        raise ImportError(f"livip3d's compiled operators are missing: {_REBUILD}") from error
    if build_info.TORCH_VERSION != torch.__version__:
        raise ImportError(
            f"livip3d was compiled against torch {build_info.TORCH_VERSION} but torch "
            f"{torch.__version__} is installed; {_hint(build_info.TORCH_VERSION)}"
        )
    try:
        importlib.import_module("livip3d._C")
    except (ImportError, OSError) as error:
        raise ImportError(f"livip3d's compiled operators failed to load ({error}); "
                          f"{_hint(build_info.TORCH_VERSION)}") from error


def cuda_available() -> bool:
    """True when this build of livip3d has CUDA kernels and torch sees a CUDA device."""
    return cuda_compiled() and torch.cuda.is_available()


def cuda_compiled() -> bool:
    """True when this build of livip3d was compiled with its CUDA kernels (False when the
    compiled library is not loaded)."""
    return try_load() and torch._C._dispatch_has_kernel_for_dispatch_key("livip3d::hard_voxelize", "CUDA")


# Loaded lazily, as torchvision's `extension._assert_has_ops` does: `import livip3d` (and the
# pure-torch `livip3d.reference`) works without the compiled library; an op raises on first use.
_load_error = None  # the ImportError of a failed load
_loaded = False


def try_load() -> bool:
    """Loads the compiled operators (`load`) the first time it is called; True when they are
    loaded, False when they cannot be (the ImportError is kept for `assert_has_ops`)."""
    global _load_error, _loaded
    if not _loaded and _load_error is None:
        try:
            load()
            _loaded = True
        except ImportError as error:
            _load_error = error
    return _loaded


def assert_has_ops() -> None:
    """Raises the ImportError that says why the compiled operators are not loaded (no-op when
    they are); every `livip3d.ops` op calls it when the library is missing."""
    if not try_load():
        raise ImportError(str(_load_error)) from _load_error
