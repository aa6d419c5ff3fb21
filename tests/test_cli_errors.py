"""Every bad input: one clear error line, a non-zero exit, no traceback, no output folder."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Callable

import cv2
import pycolmap
import pytest

from conftest import TINY_JOINT_ARGS, copy_project, run_cli


def missing_model(p: Path) -> list[str]:
    return [str(p / "sparse" / "7")]


def empty_model(p: Path) -> list[str]:
    (p / "sparse" / "empty").mkdir()
    return [str(p / "sparse" / "empty")]


def truncated_model(p: Path) -> None:
    f = p / "sparse" / "0" / "images.bin"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])


def runaway_model_reader(p: Path) -> None:
    """Cut inside a track: COLMAP's binary reader has no end-of-file check and loops on garbage
    track lengths (12 GB in two minutes, found by the fuzz campaign); the bounded probe stops it."""
    f = p / "sparse" / "0" / "points3D.bin"
    f.write_bytes(f.read_bytes()[:378611])


def corrupt_model(p: Path) -> None:
    (p / "sparse" / "0" / "cameras.bin").write_bytes(b"\xff" * 40)


def missing_database(p: Path) -> None:
    (p / "database.db").unlink()


def not_a_database(p: Path) -> None:
    (p / "database.db").write_text("hello, I am not SQLite\n" * 100)


def foreign_sqlite(p: Path) -> None:
    (p / "database.db").unlink()
    with sqlite3.connect(p / "database.db") as con:
        con.execute("CREATE TABLE notes (x TEXT)")


def no_verified_pairs(p: Path) -> None:
    db = pycolmap.Database.open(str(p / "database.db"))
    db.clear_two_view_geometries()
    db.close()


def missing_image(p: Path) -> None:
    (p / "images" / "005.png").unlink()


def wrong_image_size(p: Path) -> None:
    img = cv2.imread(str(p / "images" / "003.png"))
    cv2.imwrite(str(p / "images" / "003.png"), cv2.resize(img, (160, 120)))


def truncated_image(p: Path) -> None:
    f = p / "images" / "007.png"
    f.write_bytes(f.read_bytes()[:2000])  # the header (size) survives, the pixels do not


def image_is_a_folder(p: Path) -> None:
    (p / "images" / "004.png").unlink()
    (p / "images" / "004.png").mkdir()


def _edit_database(p: Path, sql: str) -> None:
    with sqlite3.connect(p / "database.db") as con:
        con.execute(sql)


def database_of_other_images(p: Path) -> None:
    _edit_database(p, "UPDATE images SET name = 'other_' || name")


def database_at_other_size(p: Path) -> None:
    _edit_database(p, "UPDATE cameras SET width = 640, height = 480")


def keypoints_outside_the_image(p: Path) -> None:
    db = pycolmap.Database.open(str(p / "database.db"))
    kp = db.read_keypoints(3)
    kp[:, 0] += 400
    db.update_keypoints(3, kp)
    db.close()


def matches_beyond_the_keypoints(p: Path) -> None:
    db = pycolmap.Database.open(str(p / "database.db"))
    kp = db.read_keypoints(3)
    db.update_keypoints(3, kp[:10])  # the matches still index the old keypoints
    db.close()


def duplicate_image_names(p: Path) -> None:
    rec = pycolmap.Reconstruction(str(p / "sparse" / "0"))
    rec.images[2].name = rec.images[1].name
    rec.write_text(str(p / "sparse" / "0"))
    for f in ("cameras", "images", "points3D", "rigs", "frames"):
        (p / "sparse" / "0" / f"{f}.bin").unlink(missing_ok=True)


def unsupported_camera(p: Path) -> None:
    rec = pycolmap.Reconstruction(str(p / "sparse" / "0"))
    cam = rec.cameras[1]
    rec.cameras[1] = pycolmap.Camera(model="EQUIRECTANGULAR", width=cam.width, height=cam.height,
                                     params=[cam.width, cam.height], camera_id=1)
    rec.write_binary(str(p / "sparse" / "0"))


CASES: list[tuple[str, Callable, str]] = [
    ("missing model", missing_model, "does not exist"),
    ("empty model", empty_model, "holds no COLMAP model"),
    ("truncated model", truncated_model, "cannot read the COLMAP model"),
    ("corrupt model", corrupt_model, "cannot read the COLMAP model"),
    ("model reader runs away", runaway_model_reader, "COLMAP's reader ran out of memory"),
    ("missing database", missing_database, "no database.db found"),
    ("not a database", not_a_database, "is not an SQLite file"),
    ("foreign sqlite", foreign_sqlite, "is not a COLMAP database"),
    ("no verified pairs", no_verified_pairs, "no verified image pairs"),
    ("missing image", missing_image, "005.png"),
    ("wrong image size", wrong_image_size, "is 160x120 but its camera"),
    ("unsupported camera", unsupported_camera, "not a perspective camera"),
    ("truncated image", truncated_image, "cannot decode image"),
    ("image is a folder", image_is_a_folder, "004.png"),
    ("database of other images", database_of_other_images, "none of the model's 24 registered images"),
    ("database at another size", database_at_other_size, "the database was made from other"),
    ("keypoints outside the image", keypoints_outside_the_image, "outside its 320x240 frame"),
    ("matches beyond the keypoints", matches_beyond_the_keypoints, "index keypoints that do not exist"),
    ("duplicate image names", duplicate_image_names, "two images named"),
]


def assert_clean_failure(result, out: Path, needle: str) -> None:
    assert result.exit_code != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("colporf: error:") and needle in lines[0], lines[0]
    assert "Traceback" not in result.output + result.stderr
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")]  # no staging left


@pytest.fixture
def no_sift(monkeypatch: pytest.MonkeyPatch) -> None:
    """Validation must answer before any SIFT work: extraction or matching here is a failure."""
    def refuse(*args, **kwargs):
        raise AssertionError("SIFT work started before the input was checked")

    monkeypatch.setattr(pycolmap, "extract_features", refuse)
    monkeypatch.setattr(pycolmap, "match_image_pairs", refuse)


@pytest.mark.parametrize("name,breaker,needle", CASES, ids=[c[0] for c in CASES])
def test_bad_input(tmp_path: Path, name: str, breaker: Callable, needle: str, no_sift: None):
    project = copy_project(tmp_path / "project")
    model = breaker(project) or [str(project / "sparse" / "0")]
    out = tmp_path / "out"
    result = run_cli("refine", *model, project / "images", "-o", out, "--iters", "3", "-q")
    assert_clean_failure(result, out, needle)


def test_explicit_database_missing(tmp_path: Path):
    project = copy_project(tmp_path / "project")
    out = tmp_path / "out"
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out,
                     "--database", tmp_path / "nope.db", "-q")
    assert_clean_failure(result, out, "does not exist")


def test_existing_output_needs_overwrite(tmp_path: Path):
    project = copy_project(tmp_path / "project")
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, "-q")
    assert result.exit_code != 0 and "already exists" in result.stderr and "--overwrite" in result.stderr
    assert (out / "keep.txt").read_text() == "mine"


def test_non_finite_loss_stops_and_writes_nothing(tmp_path: Path):
    project = copy_project(tmp_path / "project")
    out = tmp_path / "out"
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, "--iters", "20",
                     "--set", "loss.colour=1e300", "--set", "features.densify=false",  # inf in float32
                     "--set", "keypoints.adjust=false", *TINY_JOINT_ARGS, "-q")
    assert_clean_failure(result, out, "non-finite loss (total)")
    assert "at iteration 0" in result.stderr


def test_bad_setting_is_one_line(tmp_path: Path):
    project = copy_project(tmp_path / "project")
    out = tmp_path / "out"
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, "--set", "render.raysx=3")
    assert_clean_failure(result, out, "unknown setting")
