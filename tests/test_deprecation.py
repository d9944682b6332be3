"""Renamed functions keep their old names, with a DeprecationWarning."""

import importlib
import warnings

import pytest

import colmap_multimatch
from colmap_multimatch._deprecation import REEXPORTS, RENAMED, renamed_in

MODULES = sorted(set(RENAMED) | set(REEXPORTS))


@pytest.mark.parametrize("name", MODULES)
def test_old_names_resolve_to_the_new_functions_and_warn(name):
    module = importlib.import_module(name)
    renamed = renamed_in(name, vars(module))
    assert renamed
    for old, new in renamed.items():
        assert old not in vars(module), f"{name}.{old} is still defined"
        with pytest.warns(DeprecationWarning, match=f"{old} is renamed {new}"):
            value = getattr(module, old)
        assert value is getattr(module, new) and callable(value)


def test_packages_resolve_the_old_names_of_what_they_re_export():
    with pytest.warns(DeprecationWarning):
        from colmap_multimatch.database import image_names
    with pytest.warns(DeprecationWarning):
        from colmap_multimatch.game import disjoint_labels
    assert image_names is colmap_multimatch.database.reading.read_image_names
    assert disjoint_labels is colmap_multimatch.tracks.make_disjoint_labels


def test_unknown_names_still_raise_attribute_error():
    import colmap_multimatch.tracks

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
            colmap_multimatch.tracks.no_such_name  # noqa: B018
