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


HEAVY = ("torch", "open3d", "mujoco", "pybullet", "trimesh", "coacd", "scipy")


def _heavy_loaded(code: str) -> str:
    """What of :data:`HEAVY` a fresh interpreter has loaded after ``code`` (printed as a list)."""
    code += f"\nimport sys\nprint(sorted(m for m in {HEAVY!r} if m in sys.modules))"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       check=False)
    assert p.returncode == 0, p.stderr
    return p.stdout.strip()


def test_importing_the_package_loads_no_heavy_library() -> None:
    assert _heavy_loaded("import cast_sim") == "[]"


def test_an_unknown_name_is_an_attribute_error() -> None:
    try:
        cast_sim.no_such_name  # noqa: B018
    except AttributeError as e:
        assert "no_such_name" in str(e)
    else:
        raise AssertionError("expected AttributeError")


def test_the_options_of_every_stage_load_no_heavy_library() -> None:
    """The CLI builds (and checks) every stage's options before any work: they stay cheap."""
    assert _heavy_loaded(
        "from cast_sim.reconstruct import ReconstructOptions\n"
        "from cast_sim.correct import CorrectOptions, SettleLoopOptions\n"
        "from cast_sim.export import CoacdOptions, ExportOptions\n"
        "from cast_sim.validate.report import ValidateOptions\n"
        "ReconstructOptions(); CorrectOptions(); SettleLoopOptions(); ExportOptions(); ValidateOptions()"
    ) == "[]"


def test_a_missing_photo_is_refused_before_the_stages_load(tmp_path) -> None:
    """A wrong path fails with its one line, and no heavy library was loaded for it."""
    code = ("import atexit, sys\n"
            "atexit.register(lambda: sys.stderr.write('LOADED ' + repr(sorted(m for m in "
            "('torch', 'open3d', 'mujoco', 'pybullet', 'trimesh', 'coacd') if m in sys.modules)) + '\\n'))\n"
            "from cast_sim.cli import main\n"
            f"sys.argv = ['cast-sim', 'export', {str(tmp_path / 'missing.png')!r}, '--out', {str(tmp_path / 'o')!r}]\n"
            "main()\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       check=False)
    assert p.returncode == 2, p.stderr
    assert "missing.png: photo file not found" in p.stderr
    assert "LOADED []" in p.stderr, p.stderr
    assert not (tmp_path / "o").exists()
