"""The public API: everything ``__all__`` names exists, and the optional modules are discoverable."""

from __future__ import annotations

import batchik


def test_every_public_name_resolves_and_is_documented():
    for name in batchik.__all__:
        obj = getattr(batchik, name)
        if callable(obj) or isinstance(obj, type):
            assert obj.__doc__, f"batchik.{name} has no docstring"


def test_dir_lists_the_lazily_imported_optional_modules():
    assert {"viz", "plots", "report"} <= set(dir(batchik))
    assert set(batchik.__all__) <= set(dir(batchik))


def test_user_cost_terms_subclass_the_exported_base():
    assert issubclass(batchik.PostureCost, batchik.CostTerm)
    assert issubclass(batchik.ScalarCost, batchik.CostTerm)
