"""Loading the compiled library: the build-metadata guard and the CUDA query."""
import importlib

import pytest
import torch

import livip3d
from livip3d import _extension


def test_load_refuses_a_library_built_for_another_torch(monkeypatch):
    build_info = importlib.import_module("livip3d._build_info")
    monkeypatch.setattr(build_info, "TORCH_VERSION", "0.0.1+other")
    with pytest.raises(ImportError, match=r"compiled against torch 0\.0\.1\+other but torch .* is installed"):
        _extension.load()


def test_load_explains_a_missing_build(monkeypatch):
    real_import = importlib.import_module

    def missing_build_info(name, *args, **kwargs):
        if name == "livip3d._build_info":
            raise ModuleNotFoundError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(importlib, "import_module", missing_build_info)
    with pytest.raises(ImportError, match="compiled operators are missing"):
        _extension.load()


def test_cuda_query_matches_the_build():
    build_info = importlib.import_module("livip3d._build_info")
    assert livip3d.ops.cuda_compiled() == build_info.WITH_CUDA
    assert livip3d.ops.cuda_available() == (build_info.WITH_CUDA and torch.cuda.is_available())



def test_wheel_user_is_told_which_torch_to_install(monkeypatch):
    # An installed wheel has no source tree to rebuild from: the message names the torch to install.
    build_info = importlib.import_module("livip3d._build_info")
    monkeypatch.setattr(build_info, "TORCH_VERSION", "2.13.0+cpu")
    monkeypatch.setattr(_extension, "_source_tree", lambda: False)
    monkeypatch.setattr(torch, "__version__", "2.14.1+cu130")
    with pytest.raises(ImportError, match=r"pip install torch==2\.13\.0\+cpu --index-url "
                                          r"https://download\.pytorch\.org/whl/cpu"):
        _extension.load()
