"""The one registry lookup (polyhop.plugins) and the registries that use it."""

from __future__ import annotations

import pytest

from polyhop.plugins import PluginImportError, UnknownNameError, load, lookup, resolve

TABLE = {
    "ordered": "collections:OrderedDict",
    "path": "pathlib:Path",
    "nested": "pathlib:Path.home",
    "gone": "polyhop._no_such_module:Thing",
    "typo": "collections:OrderdDict",
}


def test_lookup_and_resolve_import_on_demand() -> None:
    import collections
    import pathlib

    assert lookup(TABLE, "path", what="thing") == "pathlib:Path"
    assert resolve(TABLE, "ordered", what="thing") is collections.OrderedDict
    assert resolve(TABLE, "nested", what="thing") == pathlib.Path.home  # dotted attribute


def test_unknown_name_lists_the_known_ones_and_suggests_the_closest() -> None:
    with pytest.raises(KeyError) as info:
        resolve(TABLE, "pth", what="thing")
    e = info.value
    assert isinstance(e, UnknownNameError)
    assert str(e) == (
        "unknown thing 'pth'; did you mean 'path'? (known: gone, nested, ordered, path, typo)"
    )
    assert e.args[0] == str(e)  # the message itself, not KeyError's quoted repr
    assert e.name == "pth" and e.suggestion == "path" and e.known[0] == "gone"
    # nothing close: no suggestion; a value that is no name at all is an unknown name too
    with pytest.raises(UnknownNameError, match=r"^unknown thing 'zzzzzz' \(known: gone,"):
        lookup(TABLE, "zzzzzz", what="thing")
    with pytest.raises(UnknownNameError, match=r"unknown thing None"):
        lookup(TABLE, None, what="thing")
    with pytest.raises(UnknownNameError, match=r"unknown thing \['path'\]"):
        lookup(TABLE, ["path"], what="thing")  # unhashable


def test_missing_module_names_the_target_and_the_cause() -> None:
    with pytest.raises(ImportError) as info:
        resolve(TABLE, "gone", what="thing")
    e = info.value
    assert isinstance(e, PluginImportError) and e.target == "polyhop._no_such_module:Thing"
    assert str(e) == (
        "cannot load thing 'gone' (polyhop._no_such_module:Thing): "
        "ModuleNotFoundError: No module named 'polyhop._no_such_module'"
    )
    assert isinstance(e.__cause__, ModuleNotFoundError) and e.name == "polyhop._no_such_module"


def test_a_dependency_missing_inside_the_module_is_named(tmp_path, monkeypatch) -> None:
    (tmp_path / "_plugin_needs_dep.py").write_text("import _no_such_dependency\nclass X: pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(PluginImportError) as info:
        load("_plugin_needs_dep:X", what="thing 'x'")
    assert "cannot load thing 'x' (_plugin_needs_dep:X)" in str(info.value)
    assert "No module named '_no_such_dependency'" in str(info.value)
    assert info.value.name == "_no_such_dependency"  # the module that is missing


def test_missing_attribute_names_the_target() -> None:
    with pytest.raises(PluginImportError) as info:
        resolve(TABLE, "typo", what="thing")
    assert str(info.value) == (
        "cannot load thing 'typo' (collections:OrderdDict): "
        "module 'collections' has no attribute 'OrderdDict'"
    )
    assert isinstance(info.value.__cause__, AttributeError)
    assert info.value.target == "collections:OrderdDict"


def test_a_malformed_target_is_a_value_error() -> None:
    for bad in ("collections", "collections:", ":OrderedDict"):
        with pytest.raises(ValueError, match="not of the form 'module:Attribute'"):
            load(bad)


# -- the three registries keep their public errors -------------------------------------------


def test_service_registry(monkeypatch) -> None:
    from polyhop.deploy import registry

    with pytest.raises(KeyError, match=r"unknown service 'planer'; did you mean 'planner'\?"):
        registry.service_class("planer")
    monkeypatch.setitem(registry.SERVICES, "broken", "polyhop.deploy._gone:Service")
    with pytest.raises(ImportError, match=r"cannot load service 'broken' \(polyhop.deploy._gone"):
        registry.service_class("broken")


def test_perception_registry(monkeypatch) -> None:
    from polyhop.perception import registry

    assert registry.implementation("camera", "fake").__name__ == "FakeCamera"
    with pytest.raises(KeyError, match=r"unknown camera type 'vidoe'; did you mean 'video'\?"):
        registry.implementation("camera", "vidoe")
    with pytest.raises(KeyError, match=r"unknown device kind 'camra'; did you mean 'camera'\?"):
        registry.implementation("camra", "fake")
    with pytest.raises(KeyError, match=r"unknown device kind 'camra'"):
        registry.kinds("camra")
    monkeypatch.setitem(registry.REGISTRY["camera"], "broken", "polyhop.perception.cameras:Nope")
    with pytest.raises(ImportError, match=r"cannot load camera type 'broken'.*no attribute 'Nope'"):
        registry.implementation("camera", "broken")


def test_link_registry(robot, monkeypatch) -> None:
    from polyhop.control import link

    with pytest.raises(ValueError, match=r"unknown link type 'upd'; did you mean 'udp'\?"):
        link.make_link(type("Cfg", (), {"type": "upd"})(), robot)
    with pytest.raises(ValueError, match=r"unknown link type None"):
        link.make_link(object(), robot)  # no type at all
    monkeypatch.setitem(
        link.LINK_TYPES, "fake", (link.FakeLinkConfig, "polyhop.control._gone:FakeLink")
    )
    with pytest.raises(ImportError, match=r"cannot load link type 'fake' \(polyhop.control._gone"):
        link.make_link(link.FakeLinkConfig(), robot)
