"""Loads the compiled operators (livip3d._C) after checking they were built for this torch."""
import importlib

import torch

_HINT = "rebuild it with `pip install --no-build-isolation --force-reinstall .` from the livip3d source tree"


def load() -> None:
    try:
        build_info = importlib.import_module("livip3d._build_info")
    except ImportError as error:
        raise ImportError(f"livip3d's compiled operators are missing: {_HINT}") from error
    if build_info.TORCH_VERSION != torch.__version__:
        raise ImportError(
            f"livip3d was compiled against torch {build_info.TORCH_VERSION} but torch "
            f"{torch.__version__} is installed; {_HINT}"
        )
    try:
        importlib.import_module("livip3d._C")
    except (ImportError, OSError) as error:
        raise ImportError(f"livip3d's compiled operators failed to load ({error}); {_HINT}") from error


def cuda_available() -> bool:
    """True when this build of livip3d has CUDA kernels and torch sees a CUDA device."""
    return cuda_compiled() and torch.cuda.is_available()


def cuda_compiled() -> bool:
    """True when this build of livip3d was compiled with its CUDA kernels."""
    return torch._C._dispatch_has_kernel_for_dispatch_key("livip3d::hard_voxelize", "CUDA")
