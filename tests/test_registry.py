import pytest

from panoptes import catalogue
from panoptes.registry import Registry, RegistryError


def test_register_get_names():
    r: Registry[int] = Registry("things", "thing")
    r.register("a")(1)
    r.add("b", 2)
    assert r.get("a") == 1 and r.names() == ["a", "b"] and "b" in r


def test_duplicate_raises():
    r: Registry[int] = Registry("things", "thing")
    r.add("a", 1)
    with pytest.raises(RegistryError, match="already registered"):
        r.add("a", 2)


def test_unknown_lists_known_names():
    r: Registry[int] = Registry("things", "thing")
    r.add("alpha", 1)
    r.add("beta", 2)
    with pytest.raises(RegistryError) as e:
        r.get("gamma")
    assert "alpha, beta" in str(e.value) and "panoptes.things" in str(e.value)


def test_builtin_module_failure_is_not_hidden():
    r: Registry[int] = Registry("things", "thing", builtins=("panoptes.no_such_module",))
    for _ in range(2):  # a failed import is retried and raised again, never silently empty
        with pytest.raises(ModuleNotFoundError):
            r.names()


def test_catalogue_has_every_family():
    regs = catalogue.registries()
    assert set(regs) >= {"robots", "encoders", "pose_encodings", "observations", "noise_schedulers", "tasks", "experts"}
    assert "robopanoptes" in regs["robots"].names()
    assert set(regs["observations"].names()) >= {"whole-body", "head", "neck", "top-down"}
