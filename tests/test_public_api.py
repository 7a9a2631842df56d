"""The top-level API: a small set of names, each the one defined in its module, loaded lazily."""

from __future__ import annotations

import importlib
import subprocess
import sys

import cast_sim


def test_every_public_name_is_its_modules_own() -> None:
    for name in cast_sim.__all__:
        value = getattr(cast_sim, name)
        if name == "__version__":
            continue
        home = importlib.import_module(cast_sim._HOME[name])
        assert getattr(home, name) is value, name
        assert getattr(value, "__module__", home.__name__) == home.__name__, name
    assert sorted(dir(cast_sim)) == sorted(cast_sim.__all__)
    assert set(cast_sim.__all__) == {"__version__", *cast_sim._HOME}


def test_importing_the_package_loads_no_heavy_library() -> None:
    code = ("import sys, cast_sim; "
            "print(sorted(m for m in ('torch', 'open3d', 'mujoco', 'pybullet', 'trimesh', 'coacd') "
            "if m in sys.modules))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       check=False)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]"


def test_an_unknown_name_is_an_attribute_error() -> None:
    try:
        cast_sim.no_such_name  # noqa: B018
    except AttributeError as e:
        assert "no_such_name" in str(e)
    else:
        raise AssertionError("expected AttributeError")
