"""The generic registry helpers: nearest-name errors, lazy "module:Name" entries, the missing-extra error."""

import sys

import pytest

from pointact.registry import Registry, UnknownNameError, import_string, missing_extra, require_extra


def test_register_get_and_nearest_names():
    reg = Registry[type]("env", hint="see `pointact eval --help`")

    @reg.register("door-open")
    class Door:
        pass

    reg.register("drawer-open", dict)
    assert reg.get("door-open") is Door and "drawer-open" in reg and reg.names() == ["door-open", "drawer-open"]
    with pytest.raises(UnknownNameError, match=r"did you mean 'door-open'.*pointact eval --help") as info:
        reg.get("door-opne")
    assert isinstance(info.value, ValueError) and isinstance(info.value, LookupError)
    with pytest.raises(ValueError, match="registered twice"):
        reg.register("door-open", list)
    reg.register("door-open", list, replace=True)
    assert reg.get("door-open") is list
    with pytest.raises(ValueError, match="not lazy"):
        reg.register("x", "collections:OrderedDict")


def test_lazy_entries_import_on_first_get():
    reg = Registry("policy class", lazy=True)
    reg.register("od", "collections:OrderedDict")
    assert reg.target("od") == "collections:OrderedDict"  # not imported yet
    from collections import OrderedDict

    assert reg.get("od") is OrderedDict and reg.target("od") is OrderedDict
    reg.register("od", OrderedDict)  # the object a lazy entry names is the same registration


def test_import_string():
    assert import_string("os.path:join") is __import__("os").path.join
    assert import_string("collections:OrderedDict.fromkeys") == __import__("collections").OrderedDict.fromkeys
    with pytest.raises(ValueError, match=r"package\.module:Name"):
        import_string("os.path.join")
    with pytest.raises(ImportError, match=r"no 'nope'"):
        import_string("os:nope")
    with pytest.raises(ModuleNotFoundError):
        import_string("pointact_no_such_module:X")


def test_missing_extra_names_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "pointact_fake_extra_mod", None)  # None in sys.modules -> ImportError
    with pytest.raises(ImportError, match=r"Meta-World needs the 'sim' extra: pip install 'pointact\[sim\]'") as info:
        require_extra("pointact_fake_extra_mod", "sim", "Meta-World")
    assert isinstance(info.value.__cause__, ImportError)
    assert require_extra("json", "data", "json") is __import__("json")
    assert "(a note)" in str(missing_extra("viz", "plots", note="a note"))
