"""The core's docstring examples run, and every public core class has one.

The core modules are those :func:`disc_modules.layout.side_of` calls ``"core"``, found by
walking the package with :mod:`pkgutil` (the experiment side is never imported). Each
module's doctests run with ``ELLIPSIS | NORMALIZE_WHITESPACE``, ``torch.manual_seed(0)``
before every docstring (so no example depends on the order they run in) and the Hugging
Face hub offline (``tests/conftest.py``): the packaged MiniLM is a local directory.
"""

from __future__ import annotations

import doctest
import importlib
import inspect
import os
import pkgutil

import pytest
import torch

import disc_modules
from disc_modules.layout import PACKAGE, side_of

FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def core_modules() -> list[str]:
    """Dotted names of every core module, the package's ``__init__`` included.

    Only core packages are walked: :func:`pkgutil.walk_packages` imports each package it
    descends into, and the experiment side has no business being imported here.
    """
    names = {PACKAGE}
    for info in pkgutil.iter_modules(disc_modules.__path__, PACKAGE + "."):
        if side_of(info.name) != "core":
            continue
        names.add(info.name)
        if info.ispkg:
            package = importlib.import_module(info.name)
            names.update(m.name for m in pkgutil.walk_packages(package.__path__, info.name + "."))
    return sorted(name for name in names if side_of(name) == "core")


CORE_MODULES = core_modules()


def public_classes(module) -> list[type]:
    """The classes ``module.__all__`` names that ``module`` itself defines."""
    found = []
    for name in getattr(module, "__all__", ()):
        obj = getattr(module, name, None)
        if inspect.isclass(obj) and obj.__module__ == module.__name__:
            found.append(obj)
    return found


def has_example(cls: type) -> bool:
    """A Google-style ``Examples:`` section holding at least one ``>>>`` line."""
    doc = inspect.cleandoc(cls.__doc__ or "")
    _, heading, section = doc.partition("\nExamples:\n")
    return bool(heading) and any(line.lstrip().startswith(">>>") for line in section.splitlines())


def test_core_modules_found():
    assert {PACKAGE, "disc_modules.policy", "disc_modules.hyper.win"} <= set(CORE_MODULES)
    assert not any(side_of(name) != "core" for name in CORE_MODULES)


def test_hub_offline():
    """The examples load the packaged text encoder from its directory, never the Hub."""
    assert os.environ.get("HF_HUB_OFFLINE") == "1"
    assert os.environ.get("TRANSFORMERS_OFFLINE") == "1"


@pytest.mark.parametrize("name", CORE_MODULES)
def test_module_doctests(name):
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    report: list[str] = []
    failed = attempted = 0
    for test in sorted(finder.find(module, name), key=lambda t: t.name):
        torch.manual_seed(0)
        result = runner.run(test, out=report.append)
        failed += result.failed
        attempted += result.attempted
    if failed:
        pytest.fail(
            f"{failed} of {attempted} examples of {name} failed:\n" + "".join(report),
            pytrace=False,
        )


def test_public_classes_have_examples():
    missing = [
        f"{name}.{cls.__name__}"
        for name in CORE_MODULES
        for cls in public_classes(importlib.import_module(name))
        if not has_example(cls)
    ]
    if missing:
        pytest.fail(
            f"{len(missing)} public core classes have no 'Examples:' section with a '>>>' "
            "line in their docstring:\n  " + "\n  ".join(missing),
            pytrace=False,
        )
