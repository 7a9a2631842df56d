"""Output folders: cast-sim replaces only what it made, never loses a user's file, survives
signals and concurrent runs, and prints user text as text (real subprocess runs)."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from cast_sim.errors import CastSimError, InputError
from cast_sim.export.options import CoacdOptions, ExportOptions
from cast_sim.outdir import MARKER, claim_output, is_cast_sim_folder
from cast_sim.validate.report import ValidateOptions

EXAMPLE = Path(__file__).resolve().parents[1] / "assets" / "example"
RGBD = ["--depth", str(EXAMPLE / "depth.png"), "--intrinsics", str(EXAMPLE / "intrinsics.json"),
        "--masks", str(EXAMPLE / "masks.png"), "--labels", str(EXAMPLE / "labels.json")]


def cli(*args: str | Path, cwd: Path | None = None, env: dict | None = None,
        timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cast_sim.cli", *map(str, args)], capture_output=True, text=True,
        check=False, cwd=cwd, env={**os.environ, "MUJOCO_GL": "egl", **(env or {})}, timeout=timeout,
    )


def one_error(r: subprocess.CompletedProcess) -> str:
    """The run's stderr: exactly one line, an ``error:`` line, and no traceback."""
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name or ".old-" in p.name
                  or p.name.endswith(".lock"))


def user_folder(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "thesis.tex").write_text("two years of work")
    return path


# --------------------------------------------------------------------------- ownership


def test_out_on_the_current_directory_is_refused_even_with_overwrite(tmp_path):
    work = user_folder(tmp_path / "work")
    for extra in ([], ["--overwrite"]):
        line = one_error(cli("reconstruct", EXAMPLE / "rgb.png", "--out", ".", *extra, cwd=work))
        assert "current directory" in line
    assert (work / "thesis.tex").read_text() == "two years of work"
    assert sorted(p.name for p in work.iterdir()) == ["thesis.tex"]


def test_out_on_a_parent_of_the_current_directory_or_home_is_refused(tmp_path):
    inner = tmp_path / "a" / "b"
    inner.mkdir(parents=True)
    line = one_error(cli("reconstruct", EXAMPLE / "rgb.png", "--out", tmp_path / "a", "--overwrite",
                         cwd=inner))
    assert "current directory" in line
    home = user_folder(tmp_path / "home")
    line = one_error(cli("reconstruct", EXAMPLE / "rgb.png", "--out", home, "--overwrite",
                         env={"HOME": str(home)}))
    assert "home directory" in line
    assert (home / "thesis.tex").is_file()


def test_out_holding_the_inputs_is_refused_even_with_overwrite(tmp_path):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    photo = inputs / "rgb.png"
    photo.write_bytes((EXAMPLE / "rgb.png").read_bytes())
    line = one_error(cli("reconstruct", photo, "--out", inputs, "--overwrite"))
    assert "holds the input" in line
    assert photo.read_bytes() == (EXAMPLE / "rgb.png").read_bytes()
    line = one_error(cli("reconstruct", photo, "--out", tmp_path, "--overwrite", cwd=inputs))
    assert "refusing to replace" in line


def test_a_foreign_folder_is_refused_unless_overwrite(tmp_path):
    out = user_folder(tmp_path / "out")
    line = one_error(cli("export", EXAMPLE / "rgb.png", *RGBD, "--out", out))
    assert "not made by cast-sim" in line and "--overwrite" in line
    assert (out / "thesis.tex").read_text() == "two years of work"
    assert leftovers(tmp_path) == []
    r = cli("reconstruct", EXAMPLE / "rgb.png", *RGBD, "--out", out, "--overwrite")
    assert r.returncode == 0, r.stderr
    assert is_cast_sim_folder(out) and not (out / "thesis.tex").exists()
    assert (out / "scene.json").is_file()


def test_a_cast_sim_folder_is_replaced_unless_something_was_added(tmp_path):
    out = tmp_path / "out"
    for _ in range(2):  # replaced without asking
        with claim_output(out) as s:
            (s.path / "objects").mkdir()
            (s.path / "objects" / "visual.obj").write_text("v 0 0 0")
    (out / "settle.rrd").write_text("validate adds recordings later")
    with claim_output(out) as s:
        (s.path / "scene.json").write_text("{}")
    (out / "objects").mkdir()
    (out / "objects" / "notes.txt").write_text("mine")
    line = one_error(cli("reconstruct", EXAMPLE / "rgb.png", "--out", out))
    assert "objects/notes.txt" in line and "--overwrite" in line
    assert (out / "objects" / "notes.txt").read_text() == "mine"
    assert leftovers(tmp_path) == []


def test_out_naming_a_file_is_refused_and_the_file_kept(tmp_path):
    target = tmp_path / "scene"
    target.write_text("a file of the user's")
    line = one_error(cli("reconstruct", EXAMPLE / "rgb.png", "--out", target))
    assert "is not a folder" in line
    assert target.read_text() == "a file of the user's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


@pytest.mark.parametrize("where", ["under_a_file", "proc"])
def test_an_unusable_out_fails_before_any_work(tmp_path, where):
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" / "scene" if where == "under_a_file" else Path("/proc/cast-sim-out")
    # The photo does not exist: the error names --out, so --out was checked first.
    line = one_error(cli("export", tmp_path / "missing.png", "--out", out))
    assert str(out) in line and "missing.png" not in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_output_folders_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        with claim_output(tmp_path / "s") as s:
            (s.path / "objects").mkdir()
    finally:
        os.umask(old)
    assert (tmp_path / "s").stat().st_mode & 0o777 == 0o755
    assert (tmp_path / "s" / "objects").stat().st_mode & 0o777 == 0o755


def test_claim_removes_parents_it_created_on_failure(tmp_path):
    target = tmp_path / "new" / "deeper" / "scene"
    with pytest.raises(RuntimeError), claim_output(target):
        raise RuntimeError("the work failed")
    assert list(tmp_path.iterdir()) == []


def test_a_second_claim_of_the_same_folder_fails_with_one_line(tmp_path):
    target = tmp_path / "scene"
    with claim_output(target) as staging:
        (staging.path / "scene.json").write_text("{}")
        with pytest.raises(InputError, match="another cast-sim run is writing"), claim_output(target):
            pass
        line = one_error(cli("reconstruct", EXAMPLE / "rgb.png", "--out", target))
        assert "another cast-sim run" in line
    assert (target / "scene.json").is_file() and (target / MARKER).is_file()
    assert leftovers(tmp_path) == []


# --------------------------------------------------------------------------- signals


@pytest.fixture(autouse=True)
def _ctrl_c_reaches_the_children():
    """Children start with Ctrl-C at its default, as a command started from a terminal has it.

    A shell starts background jobs with SIGINT ignored, an ignored signal stays ignored across
    exec, and Python then never raises KeyboardInterrupt. A handled one is reset to the default.
    """
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def _wait_for(condition, proc: subprocess.Popen, limit_s: float = 120.0) -> None:
    t0 = time.monotonic()
    while not condition():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < limit_s, "the condition never came true"
        time.sleep(0.05)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_leaves_no_staging_folder(tmp_path, sig):
    out = tmp_path / "s"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cast_sim.cli", "reconstruct", str(EXAMPLE / "rgb.png"), *RGBD,
         "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "MUJOCO_GL": "egl"},
    )
    _wait_for(lambda: any(".tmp-" in p.name for p in tmp_path.iterdir()), proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == (130 if sig == signal.SIGINT else 128 + signal.SIGTERM), err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("error:")
    assert list(tmp_path.iterdir()) == []


def _torus(path: Path, major: float) -> None:
    trimesh.creation.torus(major, major / 3, major_sections=48, minor_sections=24).export(path)


def _workers_of(pid: int) -> list[int]:
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes()
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if b"_coacd_worker" in cmd and ppid == pid:
            found.append(int(d.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _decompose_run(tmp_path: Path) -> tuple[subprocess.Popen, list[int]]:
    meshes = []
    for k in range(4):
        meshes.append(tmp_path / f"torus_{k}.obj")
        _torus(meshes[-1], 0.05 + 0.01 * k)
    proc = subprocess.Popen(
        [sys.executable, "-m", "cast_sim.cli", "decompose", *map(str, meshes), "--out",
         str(tmp_path / "out"), "--jobs", "1", "--coacd-threshold", "0.01", "--no-construct"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "CAST_SIM_CACHE": str(tmp_path / "cache")},
    )
    workers: list[int] = []

    def started() -> bool:
        workers[:] = _workers_of(proc.pid)
        return bool(workers)

    _wait_for(started, proc)
    return proc, workers


def test_ctrl_c_during_decomposition_stops_the_workers_and_the_queue(tmp_path):
    proc, workers = _decompose_run(tmp_path)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=20)  # four queued CoACD jobs would take far longer
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert not any(_alive(w) for w in workers)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_coacd_workers_die_with_their_parent(tmp_path):
    proc, workers = _decompose_run(tmp_path)
    proc.kill()
    proc.communicate()
    t0 = time.monotonic()
    while any(_alive(w) for w in workers) and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers)


def test_correct_on_a_read_only_folder_leaks_no_staging_folder(tmp_path):
    scene = tmp_path / "scene"
    (scene / "objects").mkdir(parents=True)
    (scene / "scene.json").write_text("{}")
    (scene / "objects" / "a.obj").write_text("")
    for d in (scene / "objects", scene):
        os.chmod(d, 0o555)
    try:
        with pytest.raises(RuntimeError), claim_output(scene, seed_from=scene, overwrite=True) as s:
            # The copy is writable (a read-only copy would stop the rewrite and the clean-up
            # for any user but root, who writes anywhere).
            for d in (s.path, s.path / "objects"):
                assert d.stat().st_mode & 0o700 == 0o700
            (s.path / "objects" / "b.obj").write_text("x")
            raise RuntimeError("the correction failed")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]
        assert sorted(p.name for p in (scene / "objects").iterdir()) == ["a.obj"]
    finally:
        for d in (scene, scene / "objects"):
            os.chmod(d, 0o755)


# --------------------------------------------------------------------------- decompose


def test_decompose_keeps_every_mesh_inside_out_and_refuses_foreign_folders(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    box = trimesh.creation.box((0.05, 0.04, 0.03))
    box.export(src / "...obj")
    box.export(src / "crate.obj")
    (tmp_path / "collision_0.obj").write_text("the user's part")
    out = tmp_path / "out"
    r = cli("decompose", src / "...obj", "--out", out)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "collision_0.obj").read_text() == "the user's part"
    assert [p.name for p in out.iterdir()] == ["object"]
    assert (out / "object" / "collision_0.obj").is_file()
    user_folder(out / "crate")
    line = one_error(cli("decompose", src / "crate.obj", "--out", out))
    assert "crate" in line and "not made by cast-sim" in line
    assert (out / "crate" / "thesis.tex").is_file()
    (tmp_path / "afile").write_text("x")
    assert "is not a folder" in one_error(cli("decompose", src / "crate.obj", "--out", tmp_path / "afile"))


# --------------------------------------------------------------------------- batch


def test_batch_never_replaces_a_foreign_folder_named_like_a_photo(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.open(EXAMPLE / "rgb.png").save(photos / "Documents.png")
    home = tmp_path / "home"
    docs = user_folder(home / "Documents")
    r = cli("batch", photos, "--out", home, "--no-validate", "--format", "mjcf", "--jobs", "1")
    assert r.returncode == 1, r.stderr
    assert (docs / "thesis.tex").read_text() == "two years of work"
    rows = list(csv.DictReader((home / "summary.csv").open()))
    assert rows[0]["status"] == "failed" and "not made by cast-sim" in rows[0]["error"]
    assert leftovers(home) == []


def test_an_interrupted_batch_writes_the_summary_of_what_finished(tmp_path):
    from cast_sim.batch import BatchItem, BatchOptions, run_batch

    bad = tmp_path / "bad.png"
    bad.write_text("not a photo")
    items = [BatchItem("bad", bad), BatchItem("good", EXAMPLE / "rgb.png", depth=EXAMPLE / "depth.png")]

    def interrupt(row, done, total):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_batch(items, tmp_path / "out", BatchOptions(jobs=1, validate=False), progress=interrupt)
    rows = {r["name"]: r for r in csv.DictReader((tmp_path / "out" / "summary.csv").open())}
    assert rows["bad"]["status"] == "failed" and "bad.png" in rows["bad"]["error"]
    assert rows["good"]["error"] == "interrupted"
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["totals"]["inputs"] == 2
    assert leftovers(tmp_path / "out") == []


def test_resume_redoes_a_scene_whose_files_were_deleted(tmp_path):
    from cast_sim.batch import BatchItem, BatchOptions
    from cast_sim.batch.run import _write_marker, empty_row, finished_row

    item = BatchItem("s", EXAMPLE / "rgb.png")
    opts = BatchOptions()
    out = tmp_path / "s"
    (out / "objects" / "a").mkdir(parents=True)
    (out / "objects" / "a" / "visual.obj").write_text("v 0 0 0\n")
    (out / "scene.xml").write_text("<mujoco/>")
    (out / "scene.json").write_text(json.dumps({
        "files": {"mjcf": "scene.xml"},
        "objects": [{"name": "a", "mesh": "objects/a/visual.obj", "collision": []}],
    }))
    _write_marker(out, item.input_hash(), opts.options_hash(), {**empty_row("s"), "status": "done"})
    assert finished_row(item, tmp_path, opts.options_hash()) is not None
    (out / "objects" / "a" / "visual.obj").unlink()
    assert finished_row(item, tmp_path, opts.options_hash()) is None


def test_summary_csv_cells_cannot_be_formulas(tmp_path):
    from cast_sim.batch import BatchResult, write_summary
    from cast_sim.batch.run import empty_row

    rows = [{**empty_row(n), "error": e} for n, e in
            (("=cmd", "@SUM(A1)"), ("+1", "-2"), ("plain", "fine"))]
    rows[2].update(status="done", objects=3, stable_mujoco=-0.5)
    write_summary(BatchResult(rows=rows, seconds=1.0, scenes_per_minute=1.0, failures=2,
                              out_root=tmp_path), tmp_path)
    got = list(csv.DictReader((tmp_path / "summary.csv").open()))
    assert [r["name"] for r in got] == ["'=cmd", "'+1", "plain"]
    assert [r["error"] for r in got] == ["'@SUM(A1)", "'-2", "fine"]
    assert got[2]["stable_mujoco"] == "-0.5"  # numbers stay numbers
    assert json.loads((tmp_path / "summary.json").read_text())["rows"][0]["name"] == "=cmd"


# --------------------------------------------------------------------------- console text


@pytest.mark.parametrize("name", ["a[/x].png", "[bold]p.png", "ink\x1b[31mred.png"])
def test_user_paths_print_as_text(tmp_path, name):
    line = one_error(cli("reconstruct", tmp_path / name, "--out", tmp_path / "o"))
    assert "\x1b" not in line
    shown = name.replace("\x1b", "\\x1b")
    assert shown in line


def test_safe_shows_markup_and_control_codes_literally():
    from rich.console import Console

    from cast_sim.display import safe

    console = Console(record=True, width=200, color_system=None)
    console.print(safe("[bold]x[/bold] [/x] \x1b[2J\r"))
    assert console.export_text().strip() == "[bold]x[/bold] [/x] \\x1b[2J\\r"


@pytest.mark.parametrize("args", [
    ["--friction", "nan"], ["--seconds", "inf"], ["--depth-scale", "-inf"],
    ["--coacd-threshold", "nan"], ["--seed", str(10**30)], ["--max-hulls", str(2**40)],
])
def test_non_finite_or_huge_numbers_are_one_line(tmp_path, args):
    line = one_error(cli("export", tmp_path / "missing.png", *args, "--out", tmp_path / "o"))
    assert args[0] in line
    assert not (tmp_path / "o").exists()


def test_lock_is_released_when_the_work_raises(tmp_path):
    target = tmp_path / "s"
    for _ in range(2):
        with pytest.raises(ValueError), claim_output(target):
            raise ValueError("x")
    assert list(tmp_path.iterdir()) == []
    done = threading.Event()

    def claim():
        with claim_output(target) as s:
            (s.path / "a").write_text("1")
        done.set()

    t = threading.Thread(target=claim)
    t.start()
    t.join(30)
    assert done.is_set() and (target / "a").read_text() == "1"
    np.testing.assert_equal(sorted(p.name for p in target.iterdir()), [MARKER, "a"])


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("build", [
    lambda: ExportOptions(friction=NAN), lambda: ExportOptions(density=INF),
    lambda: CoacdOptions(timeout_s=NAN), lambda: CoacdOptions(refine_tolerance=INF),
    lambda: ValidateOptions(seconds=INF), lambda: ValidateOptions(translation_tol=NAN),
])
def test_options_reject_non_finite_values(build):
    with pytest.raises(CastSimError) as err:
        build()
    assert "\n" not in str(err.value) and ("nan" in str(err.value) or "inf" in str(err.value))


def test_a_recording_is_never_written_over_another_kind_of_file(tmp_path):
    with pytest.raises(InputError, match=r"\*\.rrd"):
        ValidateOptions(rerun=tmp_path / "thesis.tex")


@pytest.mark.parametrize("url", ["http://h:99999/v1", "ftp://h/v1", "http://[::1", "http://us:secret@h:99999/v1"])
def test_a_malformed_vlm_url_is_one_line_with_credentials_hidden(tmp_path, url):
    line = one_error(cli("export", EXAMPLE / "rgb.png", "--vlm-url", url, "--vlm-model", "m",
                         "--out", tmp_path / "o"))
    assert "--vlm-url" in line and "secret" not in line
    assert not (tmp_path / "o").exists()


def test_max_pixels_refuses_a_large_photo_before_decoding(tmp_path):
    line = one_error(cli("reconstruct", EXAMPLE / "rgb.png", "--max-pixels", "1000", "--out", tmp_path / "o"))
    assert "rgb.png" in line and "--max-pixels 307200" in line
    assert list(tmp_path.iterdir()) == []


def test_the_demo_example_ships_in_the_wheel(tmp_path):
    """``cast-sim demo`` from an installed wheel: the example is package data."""
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
         str(tmp_path / "dist"), str(root)],
        capture_output=True, text=True, check=False, timeout=300, cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    (wheel,) = (tmp_path / "dist").glob("cast_sim-*.whl")
    r = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(tmp_path / "site"),
         str(wheel)], capture_output=True, text=True, check=False, timeout=300,
    )
    assert r.returncode == 0, r.stderr
    code = (
        "import cast_sim.cli as c, pathlib\n"
        "from cast_sim.reconstruct import load_inputs\n"
        "e = c.ASSETS / 'example'\n"
        "assert pathlib.Path(c.__file__).is_relative_to(pathlib.Path.cwd()), c.__file__\n"
        "i = load_inputs(e / 'rgb.png', depth=e / 'depth.png', intrinsics=e / 'intrinsics.json',"
        " masks=e / 'masks.png', labels=e / 'labels.json')\n"
        "print(len(i.mask_ids))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False,
                       cwd=tmp_path / "site", env={**os.environ, "PYTHONPATH": str(tmp_path / "site")},
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.strip()) == 6


def test_visual_tolerance_is_checked():
    with pytest.raises(InputError, match="visual_tolerance"):
        ExportOptions(visual_tolerance=NAN)
    with pytest.raises(InputError, match="visual_tolerance"):
        ExportOptions(visual_tolerance=-1e-3)


def test_sigterm_during_a_batch_leaves_no_staging_folder_and_writes_the_summary(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("a", "b"):
        Image.open(EXAMPLE / "rgb.png").save(photos / f"{name}.png")
        (photos / f"{name}_depth.png").write_bytes((EXAMPLE / "depth.png").read_bytes())
    root = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cast_sim.cli", "batch", str(photos), "--out", str(root), "--jobs", "1",
         "--no-validate", "--format", "mjcf"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "MUJOCO_GL": "egl"},
    )
    _wait_for(lambda: root.is_dir() and any(".tmp-" in p.name for p in root.iterdir()), proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert leftovers(root) == [], sorted(p.name for p in root.iterdir())
    rows = {r["name"]: r for r in csv.DictReader((root / "summary.csv").open())}
    assert set(rows) == {"a", "b"} and "interrupted" in {r["error"] for r in rows.values()}


def test_batch_never_overwrites_a_summary_it_did_not_write(tmp_path):
    from cast_sim.batch import BatchItem, BatchOptions, run_batch

    root = tmp_path / "data"
    root.mkdir()
    (root / "summary.csv").write_text("subject,score\n1,2\n")
    with pytest.raises(InputError, match="not written by cast-sim"):
        run_batch([BatchItem("x", EXAMPLE / "rgb.png")], root, BatchOptions(jobs=1, validate=False))
    assert (root / "summary.csv").read_text() == "subject,score\n1,2\n"
    assert sorted(p.name for p in root.iterdir()) == ["summary.csv"]


def test_removing_a_tree_never_changes_the_users_folder_around_it(tmp_path, monkeypatch):
    from cast_sim.outdir import remove_tree

    parent = tmp_path / "users"
    (parent / "tree" / "sub").mkdir(parents=True)
    os.chmod(parent, 0o755)
    os.chmod(parent / "tree" / "sub", 0o555)
    real_rmdir, failed = os.rmdir, []

    def rmdir_failing_once(path, *args, **kwargs):  # as when the user's folder is read-only
        if str(path) == str(parent / "tree") and not failed:
            failed.append(path)
            raise PermissionError(13, "Permission denied", str(path))
        return real_rmdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "rmdir", rmdir_failing_once)
    remove_tree(parent / "tree")
    assert failed and not (parent / "tree").exists()
    assert parent.stat().st_mode & 0o777 == 0o755


def test_an_existing_recording_outside_the_scene_folder_is_never_replaced(tmp_path):
    from cast_sim.errors import ValidationError
    from cast_sim.validate.run import check_recording_path

    theirs = tmp_path / "runs" / "old.rrd"
    theirs.parent.mkdir()
    theirs.write_text("a recording of the user's")
    line = one_error(cli("export", EXAMPLE / "rgb.png", *RGBD, "--rerun", theirs, "--out", tmp_path / "o"))
    assert str(theirs) in line and "exists outside the scene folder" in line
    assert theirs.read_text() == "a recording of the user's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]
    with pytest.raises(ValidationError, match="exists outside"):
        check_recording_path(tmp_path / "scene", theirs)
    check_recording_path(tmp_path / "scene", tmp_path / "runs" / "new.rrd")  # a new file is fine
    check_recording_path(tmp_path / "scene", tmp_path / "scene" / "settle.rrd")  # inside: replaced
