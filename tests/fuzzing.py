"""Hostile projects for ``colporf refine`` and ``colporf export``: mutations of the bundled scene,
and the judge of each run.

A case mutates a fresh copy of the bundled project (model files, database, images) or the command
line, runs ``colporf refine`` with a short budget (or ``colporf export``, class ``export``) as a
subprocess, and is judged: success (and then a valid model, or valid camera files, for the input's
images) or exactly one ``colporf: error:`` line and a non-zero exit. Failures: a traceback, an internal error, several or no error lines, a hang (timeout), a
crash (killed by a signal), a modified input (every input file hashed before and after), a half
output (OUT_DIR or its run folder left after a failure), an invalid output after a success.

``tests/test_fuzz.py`` runs a fixed sample in CI; ``benchmarks/fuzz.py`` runs hundreds.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from PIL import Image

from colporf.config import BOUNDS, RefineConfig
from conftest import TINY_JOINT_ARGS, copy_project

COLPORF = Path(sys.executable).with_name("colporf")
MODEL_FILES = ("cameras", "images", "points3D", "rigs", "frames")
# a short run: the point is how colporf meets its input, not the refinement (keypoint adjustment works on
# the images and keypoints colporf has already read and checked; tests/test_keypoints.py is its own)
BUDGET = ["--iters", "2", "--device", "cpu", "--set", "features.densify=false", "--set", "keypoints.adjust=false",
          *TINY_JOINT_ARGS, "-q"]
# the cases that reach SIFT: the denser features are read from the images the case mutated; the stage again on the
# database's own matches and the refit read nothing new
DENSE = ["--set", "features.densify=true", "--set", "features.max_features=400", "--set", "features.max_rounds=1",
         "--set", "features.user_tracks=false", "--set", "features.refit=false"]
FAILURES = ("traceback", "internal-error", "not-one-error-line", "hang", "crash", "modified-input", "half-output",
            "invalid-output")

Rng = np.random.Generator


@dataclass
class Case:
    """One mutation: ``mutate(project, out, rng)`` changes the copy and returns the argv after
    ``colporf VERB`` (``default_argv`` for most refine cases)."""

    cls: str  # model | database | images | arguments | export
    name: str
    mutate: Callable[[Path, Path, Rng], list[str]]
    random: bool = True  # False: the same for every seed (one run is enough)
    verb: str = "refine"


@dataclass
class Outcome:
    cls: str
    name: str
    seed: int
    kind: str  # success | error | one of FAILURES
    detail: str
    seconds: float


def default_argv(p: Path, out: Path, *extra: str) -> list[str]:
    return [str(p / "sparse" / "0"), str(p / "images"), "-o", str(out), *BUDGET, *extra]


# ---- model ---------------------------------------------------------------------------------

def _model_file(p: Path, rng: Rng) -> Path:
    files = sorted((p / "sparse" / "0").iterdir())
    return files[rng.integers(len(files))]


def truncate_model(p: Path, out: Path, rng: Rng) -> list[str]:
    f = _model_file(p, rng)
    data = f.read_bytes()
    f.write_bytes(data[: int(rng.integers(0, max(len(data), 1)))])
    return default_argv(p, out)


def flip_model_bytes(p: Path, out: Path, rng: Rng) -> list[str]:
    f = _model_file(p, rng)
    data = bytearray(f.read_bytes())
    for _ in range(int(rng.integers(1, 9))):
        data[rng.integers(len(data))] ^= 1 << int(rng.integers(8))
    f.write_bytes(bytes(data))
    return default_argv(p, out)


def swap_model_files(p: Path, out: Path, rng: Rng) -> list[str]:
    a, b = rng.choice(MODEL_FILES, 2, replace=False)
    fa, fb = p / "sparse" / "0" / f"{a}.bin", p / "sparse" / "0" / f"{b}.bin"
    da, db = fa.read_bytes(), fb.read_bytes()
    fa.write_bytes(db)
    fb.write_bytes(da)
    return default_argv(p, out)


def missing_model_file(p: Path, out: Path, rng: Rng) -> list[str]:
    (p / "sparse" / "0" / f"{rng.choice(MODEL_FILES)}.bin").unlink()
    return default_argv(p, out)


def _as_text(p: Path) -> Path:
    model = p / "sparse" / "0"
    pycolmap.Reconstruction(str(model)).write_text(str(model))
    for name in MODEL_FILES:
        (model / f"{name}.bin").unlink()
    return model


def malformed_text_line(p: Path, out: Path, rng: Rng) -> list[str]:
    f = _as_text(p) / f"{rng.choice(MODEL_FILES)}.txt"
    lines = f.read_text().splitlines()
    data = [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")]
    k = data[rng.integers(len(data))]
    tokens = lines[k].split()
    op = int(rng.integers(6))
    if op == 0:  # drop the last token
        lines[k] = " ".join(tokens[:-1])
    elif op == 1:  # a token replaced by garbage
        tokens[rng.integers(len(tokens))] = str(rng.choice(["abc", "nan", "1e999", "-1", "0", "", "9999999999999"]))
        lines[k] = " ".join(tokens)
    elif op == 2:  # a line twice
        lines.insert(k, lines[k])
    elif op == 3:  # a garbage line
        lines.insert(k, "this is not a COLMAP line")
    elif op == 4:  # the line removed
        del lines[k]
    else:  # cut in the middle
        lines[k] = lines[k][: len(lines[k]) // 2]
    f.write_text("\n".join(lines) + "\n")
    return default_argv(p, out)


def _edit_text(p: Path, name: str, column: int, value: str, rng: Rng) -> None:
    f = _as_text(p) / f"{name}.txt"
    lines = f.read_text().splitlines()
    data = [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")]
    if name == "images":
        data = data[::2]  # the pose lines, not the POINTS2D lines
    k = data[rng.integers(len(data))]
    tokens = lines[k].split()
    tokens[column] = value
    lines[k] = " ".join(tokens)
    f.write_text("\n".join(lines) + "\n")


def non_finite_pose(p: Path, out: Path, rng: Rng) -> list[str]:
    _edit_text(p, "frames", int(rng.integers(2, 9)), str(rng.choice(["nan", "inf", "-inf"])), rng)
    return default_argv(p, out)


def bad_intrinsics(p: Path, out: Path, rng: Rng) -> list[str]:
    _edit_text(p, "cameras", int(rng.integers(4, 8)), str(rng.choice(["nan", "inf", "0", "-300", "1e30"])), rng)
    return default_argv(p, out)


def bad_camera_size(p: Path, out: Path, rng: Rng) -> list[str]:
    _edit_text(p, "cameras", int(rng.integers(2, 4)), str(rng.choice(["0", "-1", "100000", "321"])), rng)
    return default_argv(p, out)


def missing_camera(p: Path, out: Path, rng: Rng) -> list[str]:
    _edit_text(p, "images", 8, str(rng.choice(["2", "999", "0"])), rng)
    return default_argv(p, out)


def duplicate_names(p: Path, out: Path, rng: Rng) -> list[str]:
    rec = pycolmap.Reconstruction(str(p / "sparse" / "0"))
    a, b = rng.choice(sorted(rec.images), 2, replace=False)
    rec.images[int(a)].name = rec.images[int(b)].name
    _as_text(p)
    rec.write_text(str(p / "sparse" / "0"))
    return default_argv(p, out)


def unregistered_images(p: Path, out: Path, rng: Rng) -> list[str]:
    rec = pycolmap.Reconstruction(str(p / "sparse" / "0"))
    ids = sorted(rec.images)
    for i in rng.choice(ids, int(rng.integers(1, len(ids) + 1)), replace=False):
        rec.deregister_frame(rec.images[int(i)].frame_id)
    rec.write_binary(str(p / "sparse" / "0"))
    return default_argv(p, out)


def junk_in_model_folder(p: Path, out: Path, rng: Rng) -> list[str]:
    (p / "sparse" / "0" / "notes.txt").write_text("not part of the model")
    (p / "sparse" / "0" / "project.ini").write_bytes(rng.bytes(64))
    return default_argv(p, out)


# ---- database ------------------------------------------------------------------------------

def _db(p: Path) -> Path:
    return p / "database.db"


@contextmanager
def _connect(db: Path) -> Iterator[sqlite3.Connection]:
    """A connection committed and closed at the end of the block. sqlite3's own context manager only
    commits: a connection the garbage collector closes later, while colporf runs, checkpoints its
    WAL into the database then, and the judge counts that as a modified input (seen once in 76)."""
    con = sqlite3.connect(db)
    try:
        with con:
            yield con
    finally:
        con.close()


def truncate_database(p: Path, out: Path, rng: Rng) -> list[str]:
    data = _db(p).read_bytes()
    _db(p).write_bytes(data[: int(rng.integers(0, len(data)))])
    return default_argv(p, out)


def flip_database_bytes(p: Path, out: Path, rng: Rng) -> list[str]:
    data = bytearray(_db(p).read_bytes())
    for _ in range(int(rng.integers(1, 33))):
        data[rng.integers(len(data))] ^= 1 << int(rng.integers(8))
    _db(p).write_bytes(bytes(data))
    return default_argv(p, out)


def drop_table(p: Path, out: Path, rng: Rng) -> list[str]:
    with _connect(_db(p)) as con:
        tables = sorted(r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
                        if not r[0].startswith("sqlite_"))
        con.execute(f"DROP TABLE {rng.choice(tables)}")
    return default_argv(p, out)


def foreign_sqlite(p: Path, out: Path, rng: Rng) -> list[str]:
    _db(p).unlink()
    with _connect(_db(p)) as con:
        con.execute("CREATE TABLE images (x TEXT)")
    return default_argv(p, out)


def plain_text_database(p: Path, out: Path, rng: Rng) -> list[str]:
    _db(p).write_text("just some text\n" * int(rng.integers(0, 200)))
    return default_argv(p, out)


def database_is_a_folder(p: Path, out: Path, rng: Rng) -> list[str]:
    _db(p).unlink()
    _db(p).mkdir()
    return default_argv(p, out)


def no_matches(p: Path, out: Path, rng: Rng) -> list[str]:
    db = pycolmap.Database.open(str(_db(p)))
    (db.clear_two_view_geometries if rng.integers(2) else db.clear_matches)()
    db.close()
    return default_argv(p, out)


def keypoints_out_of_bounds(p: Path, out: Path, rng: Rng) -> list[str]:
    db = pycolmap.Database.open(str(_db(p)))
    image_id = int(rng.integers(1, 25))
    kp = db.read_keypoints(image_id)
    rows = rng.choice(len(kp), int(rng.integers(1, len(kp) + 1)), replace=False)
    kp[rows, int(rng.integers(2))] += float(rng.choice([-1e4, -5.0, 1.0, 3.0, 500.0, np.nan, np.inf]))
    db.update_keypoints(image_id, kp)
    db.close()
    return default_argv(p, out)


def inliers_out_of_range(p: Path, out: Path, rng: Rng) -> list[str]:
    db = pycolmap.Database.open(str(_db(p)))
    pair_ids, geoms = db.read_two_view_geometries()
    k = int(rng.integers(len(pair_ids)))
    id1, id2 = pycolmap.pair_id_to_image_pair(pair_ids[k])
    geom = geoms[k]
    inl = np.array(geom.inlier_matches).reshape(-1, 2)
    inl[rng.integers(len(inl)), int(rng.integers(2))] = int(rng.choice([10**6, 2**31 - 1, 5000]))
    geom.inlier_matches = inl
    db.update_two_view_geometry(id1, id2, geom)
    db.close()
    return default_argv(p, out)


def renamed_database_images(p: Path, out: Path, rng: Rng) -> list[str]:
    n = int(rng.integers(1, 25))
    with _connect(_db(p)) as con:
        con.execute(f"UPDATE images SET name = 'x_' || name WHERE image_id <= {n}")
    return default_argv(p, out)


WAL_WRITER = ("import sqlite3, sys, time\n"
              "con = sqlite3.connect(sys.argv[1])\n"
              "con.execute('PRAGMA journal_mode=WAL'); con.execute('PRAGMA wal_autocheckpoint=0')\n"
              "con.execute('UPDATE cameras SET prior_focal_length = prior_focal_length'); con.commit()\n"
              "print('ready', flush=True)\n"
              "time.sleep(600)\n")
LOCK_HOLDER = ("import sqlite3, sys, time\n"
               "con = sqlite3.connect(sys.argv[1], isolation_level=None)\n"
               "con.execute('BEGIN EXCLUSIVE')\n"
               "print('ready', flush=True)\n"
               "time.sleep(600)\n")
_held = threading.local()  # per case (cases run in threads): processes to stop once the run ended


def _hold(script: str, db: Path) -> None:
    holder = subprocess.Popen([sys.executable, "-c", script, str(db)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "ready"
    _held.processes.append(holder)


def database_in_wal_mode(p: Path, out: Path, rng: Rng) -> list[str]:
    """A live writer in WAL mode: its committed change is in the -wal file, not yet in the database."""
    _hold(WAL_WRITER, _db(p))
    return default_argv(p, out)


def locked_database(p: Path, out: Path, rng: Rng) -> list[str]:
    """Another process holds an exclusive lock on the database for the whole run (COLMAP's GUI
    in the middle of a write): colporf reads a byte copy and never waits for the lock."""
    _hold(LOCK_HOLDER, _db(p))
    return default_argv(p, out)


# ---- images --------------------------------------------------------------------------------

def _image(p: Path, rng: Rng) -> Path:
    return p / "images" / f"{int(rng.integers(24)):03d}.png"


def zero_byte_image(p: Path, out: Path, rng: Rng) -> list[str]:
    _image(p, rng).write_bytes(b"")
    return default_argv(p, out, *DENSE)


def truncated_image(p: Path, out: Path, rng: Rng) -> list[str]:
    f = _image(p, rng)
    data = f.read_bytes()
    f.write_bytes(data[: int(rng.integers(1, len(data)))])
    return default_argv(p, out, *DENSE)


def garbage_image(p: Path, out: Path, rng: Rng) -> list[str]:
    _image(p, rng).write_bytes(rng.bytes(int(rng.integers(1, 50000))))
    return default_argv(p, out, *DENSE)


def _reencode(p: Path, rng: Rng, convert: Callable[[Image.Image], Image.Image], fmt: str, **save: object) -> None:
    f = _image(p, rng)
    with Image.open(f) as im:
        new = convert(im.convert("RGB"))
    buf = io.BytesIO()
    new.save(buf, fmt, **save)
    f.write_bytes(buf.getvalue())  # content sniffed by every reader, whatever the file's extension


def grayscale_image(p: Path, out: Path, rng: Rng) -> list[str]:
    _reencode(p, rng, lambda im: im.convert("L"), "PNG")
    return default_argv(p, out, *DENSE)


def rgba_image(p: Path, out: Path, rng: Rng) -> list[str]:
    _reencode(p, rng, lambda im: im.convert("RGBA"), "PNG")
    return default_argv(p, out, *DENSE)


def sixteen_bit_png(p: Path, out: Path, rng: Rng) -> list[str]:
    f = _image(p, rng)
    img = cv2.imread(str(f), cv2.IMREAD_COLOR).astype(np.uint16) * 257
    cv2.imwrite(str(f), img)
    return default_argv(p, out, *DENSE)


def cmyk_jpeg(p: Path, out: Path, rng: Rng) -> list[str]:
    _reencode(p, rng, lambda im: im.convert("CMYK"), "JPEG", quality=95)
    return default_argv(p, out, *DENSE)


def exif_rotated_jpeg(p: Path, out: Path, rng: Rng) -> list[str]:
    exif = Image.Exif()
    exif[0x0112] = int(rng.choice([3, 6, 8]))  # orientation: the pixels stay 320x240, viewers turn them
    _reencode(p, rng, lambda im: im, "JPEG", quality=95, exif=exif.tobytes())
    return default_argv(p, out, *DENSE)


def wrong_size_image(p: Path, out: Path, rng: Rng) -> list[str]:
    f = _image(p, rng)
    img = cv2.imread(str(f))
    w, h = (int(rng.integers(8, 700)), int(rng.integers(8, 700)))
    cv2.imwrite(str(f), cv2.resize(img, (w, h)))
    return default_argv(p, out, *DENSE)


def image_is_a_folder(p: Path, out: Path, rng: Rng) -> list[str]:
    f = _image(p, rng)
    f.unlink()
    f.mkdir()
    return default_argv(p, out, *DENSE)


def unreadable_image(p: Path, out: Path, rng: Rng) -> list[str]:
    _image(p, rng).chmod(0)  # root reads it anyway: then a success is right
    return default_argv(p, out, *DENSE)


def missing_image(p: Path, out: Path, rng: Rng) -> list[str]:
    _image(p, rng).unlink()
    return default_argv(p, out, *DENSE)


def awkward_names(p: Path, out: Path, rng: Rng) -> list[str]:
    """Images renamed (model, database and file) to names with spaces, non-ASCII characters,
    sub-folders."""
    rec = pycolmap.Reconstruction(str(p / "sparse" / "0"))
    names = ["a photo ", "façade é", "日本", "sub dir/x y", "'quote'", "semi;colon", "hash#", "-dash"]
    with _connect(_db(p)) as con:
        for image_id in rng.choice(sorted(rec.images), int(rng.integers(1, 8)), replace=False):
            image = rec.images[int(image_id)]
            new = f"{rng.choice(names)}{image_id}.png"
            (p / "images" / new).parent.mkdir(parents=True, exist_ok=True)
            os.replace(p / "images" / image.name, p / "images" / new)
            con.execute("UPDATE images SET name = ? WHERE name = ?", (new, image.name))
            image.name = new
    rec.write_binary(str(p / "sparse" / "0"))
    return default_argv(p, out, *DENSE)


def swapped_images(p: Path, out: Path, rng: Rng) -> list[str]:
    a, b = _image(p, rng), _image(p, rng)
    da, db = a.read_bytes(), b.read_bytes()
    a.write_bytes(db)
    b.write_bytes(da)
    return default_argv(p, out, *DENSE)


# ---- arguments -----------------------------------------------------------------------------

def _args(*extra: str, replace: dict[int, str] | None = None) -> Callable[[Path, Path, Rng], list[str]]:
    def mutate(p: Path, out: Path, rng: Rng) -> list[str]:
        argv = default_argv(p, out, *extra)
        for k, v in (replace or {}).items():
            argv[k] = v.format(p=p, out=out)
        return argv
    return mutate


def _setup_then(prepare: Callable[[Path, Path], None], *extra: str,
                replace: dict[int, str] | None = None) -> Callable[[Path, Path, Rng], list[str]]:
    def mutate(p: Path, out: Path, rng: Rng) -> list[str]:
        prepare(p, out)
        return _args(*extra, replace=replace)(p, out, rng)
    return mutate


def setting_cases() -> list[Case]:
    """Every bounded setting at its lower bound, just below it, just above its upper bound, and
    non-finite; plus malformed ``--set`` items and each ``Literal`` setting with a wrong choice."""
    cases = []
    for key, (low, high) in BOUNDS.items():
        current = RefineConfig()
        for part in key.split("."):
            current = getattr(current, part)
        integer = isinstance(current, int) or (isinstance(current, tuple) and all(isinstance(v, int) for v in current))
        n = len(current) if isinstance(current, tuple) and key == "field.coarse_to_fine" else 1

        def fmt(v: float) -> str:
            return ",".join([str(int(v)) if integer and np.isfinite(v) else repr(float(v))] * n)

        values = {"at-low": low, "below-low": low - (1 if integer else max(abs(low) * 0.5, 1e-3))}
        if np.isfinite(high):
            values["above-high"] = high + (1 if integer else max(abs(high) * 0.5, 1e-3))
        values["nan"] = float("nan")
        for label, v in values.items():
            if label == "at-low" and key in ("seed",):
                continue  # the default
            cases.append(Case("arguments", f"--set {key} {label}", _args("--set", f"{key}={fmt(v)}"), random=False))
    for item in ["render.rays", "=3", "render.raysx=3", "nosuch.key=1", "render.rays=abc", "features.densify=maybe",
                 "field.resolutions=8,x", "render.rays.more=1", "render.rays=1e3", "pose.model=bogus",
                 "intrinsics.mode=everything", "field.kind=hash", "device=tpu", "render.rays= 64",
                 "features.densify=TRUE", "field.coarse_to_fine=0.5,0.1", "field.resolutions=", "holdout=0"]:
        cases.append(Case("arguments", f"--set {item!r}", _args("--set", item), random=False))
    return cases


def argument_cases() -> list[Case]:
    def write_file(rel: str) -> Callable[[Path, Path], None]:
        return lambda p, out: (p.parent / rel).write_text("x")

    def make_dir(rel: str) -> Callable[[Path, Path], None]:
        return lambda p, out: (p.parent / rel).mkdir(parents=True, exist_ok=True)

    opts = [
        ("--iters 0", ["--iters", "0"]), ("--iters -1", ["--iters", "-1"]), ("--iters 1", ["--iters", "1"]),
        ("--iters abc", ["--iters", "abc"]), ("--seed -1", ["--seed", "-1"]), ("--seed 2^70", ["--seed", str(2**70)]),
        ("--seed 7", ["--seed", "7"]), ("--device cuda", ["--device", "cuda"]), ("--device tpu", ["--device", "tpu"]),
        ("--pose-model bogus", ["--pose-model", "bogus"]), ("--pose-model per-frame", ["--pose-model", "per-frame"]),
        ("--refine-intrinsics none", ["--refine-intrinsics", "none"]),
        ("--refine-intrinsics focal-pp", ["--refine-intrinsics", "focal-pp"]),
        ("--refine-intrinsics x", ["--refine-intrinsics", "x"]), ("--no-epipolar", ["--no-epipolar"]),
        ("--no-feature-stage", ["--no-feature-stage"]), ("--preset paper", ["--preset", "paper"]),
        ("--preset fast", ["--preset", "fast"]), ("--resume without a run", ["--resume"]),
        ("--overwrite without an output", ["--overwrite"]), ("unknown option", ["--frobnicate"]),
        ("--database missing", ["--database", "/nonexistent/db.db"]), ("-v", ["-v"]),
    ]
    cases = [Case("arguments", name, _args(*extra), random=False) for name, extra in opts]
    paths = [  # (name, prepare, argv index -> replacement)
        ("model folder missing", None, {0: "{p}/sparse/9"}), ("model is a file", None, {0: "{p}/database.db"}),
        ("model folder empty", make_dir("project/sparse/empty"), {0: "{p}/sparse/empty"}),
        ("images folder missing", None, {1: "{p}/nope"}), ("images folder is a file", None, {1: "{p}/database.db"}),
        ("images folder empty", make_dir("project/empty"), {1: "{p}/empty"}),
        ("output is an existing file", write_file("out"), {}),
        ("output is an existing folder", make_dir("out"), {}),
        ("output under a file", write_file("file"), {3: "{p}/../file/out"}),
        ("output inside the model", None, {3: "{p}/sparse/0/out"}),
        ("output is the images folder", None, {3: "{p}/images"}),
        ("output is the project", None, {3: "{p}"}),
        ("output is an empty string", None, {3: ""}),
        ("output with spaces and unicode", None, {3: "{p}/../out put é"}),
        ("images folder is the model folder", None, {1: "{p}/sparse/0"}),
    ]
    for name, prepare, replace in paths:
        mutate = _setup_then(prepare, replace=replace) if prepare else _args(replace=replace)
        cases.append(Case("arguments", name, mutate, random=False))
    cases.append(Case("arguments", "--database is a folder", _args("--database", "/tmp"), random=False))
    cases.append(Case("arguments", "--database is an image",
                      lambda p, out, rng: default_argv(p, out, "--database", str(p / "images" / "000.png")), random=False))
    cases.append(Case("arguments", "--overwrite an existing output",
                      _setup_then(make_dir("out"), "--overwrite"), random=False))
    return cases


def all_cases() -> list[Case]:
    model = [truncate_model, flip_model_bytes, swap_model_files, missing_model_file, malformed_text_line,
             non_finite_pose, bad_intrinsics, bad_camera_size, missing_camera, duplicate_names, unregistered_images,
             junk_in_model_folder]
    database = [truncate_database, flip_database_bytes, drop_table, foreign_sqlite, plain_text_database,
                database_is_a_folder, no_matches, keypoints_out_of_bounds, inliers_out_of_range,
                renamed_database_images, locked_database, database_in_wal_mode]
    images = [zero_byte_image, truncated_image, garbage_image, grayscale_image, rgba_image, sixteen_bit_png,
              cmyk_jpeg, exif_rotated_jpeg, wrong_size_image, image_is_a_folder, unreadable_image, missing_image,
              awkward_names, swapped_images]
    cases = [Case("model", f.__name__, f) for f in model]
    cases += [Case("database", f.__name__, f) for f in database]
    cases += [Case("images", f.__name__, f) for f in images]
    cases += [Case("export", f"export {f.__name__}", as_export(f), verb="export") for f in model + images]
    return cases + argument_cases() + setting_cases()


EXPORT_FORMATS = (["neus"], ["nerfstudio"], ["instant-ngp"], ["nerfstudio", "--undistort"])


def as_export(mutate: Callable[[Path, Path, Rng], list[str]]) -> Callable[[Path, Path, Rng], list[str]]:
    """The same hostile model or images for ``colporf export``, in a format picked by the seed."""
    def export(p: Path, out: Path, rng: Rng) -> list[str]:
        model, images, flag, target = mutate(p, out, rng)[:4]
        fmt = EXPORT_FORMATS[int(rng.integers(len(EXPORT_FORMATS)))]
        return [model, images, flag, target, "--format", *fmt, "-q"]
    return export


# ---- the judge -----------------------------------------------------------------------------

def hashes(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and not p.is_symlink():
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest() if os.access(p, os.R_OK) or \
                os.geteuid() == 0 else f"mode {p.stat().st_mode:o}"
        elif p.is_dir():
            out[str(p.relative_to(root)) + "/"] = "dir"
    return out


def _registered(project: Path) -> set[str] | None:
    try:
        src = pycolmap.Reconstruction(str(project / "sparse" / "0"))
        return {im.name for im in src.images.values() if im.has_pose}
    except Exception:
        return None  # the input itself is odd but was accepted; check the output alone


def _valid_export(out: Path, project: Path) -> str:
    """'' if ``out`` holds one camera per registered image of the input, with finite numbers."""
    want = _registered(project)
    if (out / "cameras_sphere.npz").is_file():
        frames = json.loads((out / "cameras.json").read_text())["frames"]
        mats = np.load(out / "cameras_sphere.npz")
        numbers = [mats[k] for k in mats.files]
        files = [f["file"] for f in frames]
    elif (out / "transforms.json").is_file():
        meta = json.loads((out / "transforms.json").read_text())
        frames = meta["frames"]
        numbers = [np.array(f["transform_matrix"]) for f in frames]
        files = [f["file_path"] for f in frames]
    else:
        return "no cameras_sphere.npz or transforms.json"
    if want is not None and len(frames) != len(want):
        return f"export has {len(frames)} frames, the input {len(want)} registered images"
    if not all(np.all(np.isfinite(m)) for m in numbers):
        return "non-finite camera in the export"
    missing = [f for f in files if not (out / f).is_file()]
    return f"exported frame file missing: {missing[0]}" if missing else ""


def _valid_output(out: Path, project: Path) -> str:
    """'' if ``out`` is a complete model of the input's registered images, else why not."""
    try:
        rec = pycolmap.Reconstruction(str(out))
    except Exception as e:
        return f"output unreadable: {e}"
    want = _registered(project)
    got = {im.name for im in rec.images.values() if im.has_pose}
    if want is not None and got != want:
        return f"output has {len(got)} registered images, the input {len(want)}"
    for cam in rec.cameras.values():
        if not np.all(np.isfinite(cam.params)):
            return "non-finite camera in the output"
    for im in rec.images.values():
        if im.has_pose and not np.all(np.isfinite(im.cam_from_world().matrix())):
            return "non-finite pose in the output"
    if not (out / "report.json").is_file():
        return "no report.json"
    return ""


def run_case(case: Case, seed: int, work: Path, timeout: float = 300) -> Outcome:
    """Mutate a fresh copy of the bundled project in ``work``, run, judge, clean up."""
    work.mkdir(parents=True)
    project, out = copy_project(work / "project"), work / "out"
    t0 = time.perf_counter()
    _held.processes = []
    try:
        argv = case.mutate(project, out, np.random.default_rng(seed))
        before = hashes(work)
        try:
            proc = subprocess.run([str(COLPORF), case.verb, *argv], capture_output=True, text=True, errors="replace",
                                  timeout=timeout, cwd=work, env={**os.environ, "OMP_NUM_THREADS": "1"})
            code, stderr = proc.returncode, proc.stderr
        except subprocess.TimeoutExpired as e:
            code, stderr = None, (e.stderr or b"").decode(errors="replace") if isinstance(e.stderr, bytes) else ""
        after = hashes(work)
    finally:
        for holder in _held.processes:
            holder.kill()
            holder.wait()
    seconds = time.perf_counter() - t0
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("colporf:")]
    target = argv[3] if len(argv) > 3 and argv[2] == "-o" else ""
    out_key = str((work / target).resolve().relative_to(work.resolve())) if target and \
        (work / target).resolve().is_relative_to(work.resolve()) else None
    inside_out = (lambda k: out_key is not None and (k == out_key + "/" or k.startswith(out_key + "/")))
    new = sorted(k for k in after if k not in before)
    changed = sorted(k for k in before if after.get(k) != before[k])

    def outcome(kind: str, detail: str) -> Outcome:
        return Outcome(case.cls, case.name, seed, kind, detail[-300:], seconds)

    if code is None:
        return outcome("hang", f"no exit after {timeout:.0f} s")
    if code < 0:
        return outcome("crash", f"killed by signal {-code}: {stderr[-200:]}")
    if "Traceback" in stderr:
        return outcome("traceback", stderr[-300:])
    if code == 0:  # only OUT_DIR may have changed (an --overwrite replaces it)
        if [k for k in changed if not inside_out(k)]:
            return outcome("modified-input", ", ".join(k for k in changed if not inside_out(k))[:300])
        if [k for k in new if not inside_out(k)]:
            return outcome("half-output", "written beside the output: " + ", ".join(k for k in new if not inside_out(k)))
        why = (_valid_export if case.verb == "export" else _valid_output)(work / target, project)
        return outcome("invalid-output", why) if why else outcome("success", errors[-1] if errors else "")
    if changed:
        return outcome("modified-input", ", ".join(changed)[:300])
    if new:
        return outcome("half-output", ", ".join(new)[:300])
    if any("internal error" in ln for ln in errors):
        return outcome("internal-error", errors[-1])
    if len(errors) != 1 or not errors[0].startswith("colporf: error:") or lines[-1] != errors[0]:
        return outcome("not-one-error-line", "\n".join(lines[-3:]))
    return outcome("error", errors[0])


def cleanup(work: Path) -> None:
    for p in work.rglob("*"):
        if not p.is_symlink():
            try:
                p.chmod(0o755 if p.is_dir() else 0o644)
            except OSError:
                pass
    shutil.rmtree(work, ignore_errors=True)
