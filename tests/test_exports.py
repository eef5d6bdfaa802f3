"""The packages re-export their main classes, the same objects as their modules'."""

from __future__ import annotations

import importlib

import pytest

PACKAGES = ["agents", "comm", "dynamics", "envs", "optim", "shaping"]


@pytest.mark.parametrize("name", PACKAGES)
def test_every_exported_name_is_its_modules_object(name: str) -> None:
    package = importlib.import_module(f"bumarl.{name}")
    assert package.__all__, name
    for export in package.__all__:
        obj = getattr(package, export)
        module = importlib.import_module(obj.__module__)
        assert getattr(module, export) is obj, f"bumarl.{name}.{export}"


def test_the_readmes_imports() -> None:
    from bumarl.envs import RewardShapingWrapper, ball_v0  # noqa: F401
    from bumarl.optim import TAdam  # noqa: F401
    from bumarl.shaping import InterestConfig, RewardShaper, ShaperConfig  # noqa: F401
