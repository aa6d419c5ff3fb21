"""A private COLMAP workspace that agrees with the model, built and checked before any COLMAP call.

Users bring models and databases that went through different tools: image, camera, rig and
frame ids renumbered, other camera models in the database (COLMAP 3.8's one-per-image default
against a calibrated model), old schemas, names with spaces or sub-folders. COLMAP itself
needs them to agree (its triangulator checks rig and frame ids, its pairs files split on
spaces), so everything COLMAP touches is rebuilt here, with the model as the truth:

- ``images/``: one symbolic link per registered image, named ``<image_id><ext>``, to the
  user's file (safe for COLMAP's space-separated pairs files; nothing is copied);
- ``database.db``: the model's cameras, rigs, frames and images (with those safe names and the
  model's ids), plus the user database's keypoints and verified two-view geometries, mapped
  onto the model by image name and checked (sizes, keypoint bounds, match indices);
- ``rec``: a copy of the model with the safe names, for COLMAP calls on the workspace;
- ``heldout``: a fixed share of the verified pairs, kept out of ``database.db``, so no stage is
  fitted to their matches: the final check between the feature and the joint stage
  (:func:`colporf.features.evidence.heldout_distances`).

The user's database is read from a byte copy (pycolmap upgrades old schemas on open) and
never opened in place.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
from PIL import Image as PILImage

from .. import ColporfError, logger
from ..profiling import step
from .colmap_io import MIN_INLIERS, VERIFIED
KEYPOINT_MARGIN = 2.0  # px outside the image a keypoint may lie before the database is refused


@dataclass
class Workspace:
    """The checked private workspace. ``rec`` has the safe names; ids are the model's."""

    root: Path
    images: Path
    database: Path
    rec: pycolmap.Reconstruction
    names: dict[int, str]  # image id -> the user's image name
    pairs: list[tuple[int, int]]  # image ids of the verified pairs written to ``database``
    heldout: list["HeldOutPair"] = field(default_factory=list)  # verified pairs kept out of ``database``


@dataclass
class HeldOutPair:
    """The user's verified matches of one image pair that no stage sees: keypoints [M x 2]."""

    image_id1: int
    image_id2: int
    uv1: np.ndarray
    uv2: np.ndarray
    geometry: pycolmap.TwoViewGeometry | None = None  # as verified (:func:`with_user_heldout_pairs`)


def split_heldout(pairs: list[tuple[int, int]], names: dict[int, str], fraction: float,
                  min_pairs: int = 3) -> set[tuple[int, int]]:
    """A deterministic ``fraction`` of the pairs (ordered by a hash of their image names, so the
    same project always gives the same split), skipping a pair whose images would keep fewer than
    ``min_pairs`` pairs: holding out must not cut an image off."""
    degree = Counter(i for pair in pairs for i in pair)
    target = int(fraction * len(pairs))
    order = sorted(pairs, key=lambda p: zlib.crc32("|".join(sorted((names[p[0]], names[p[1]]))).encode()))
    held: set[tuple[int, int]] = set()
    for a, b in order:
        if len(held) >= target:
            break
        if degree[a] > min_pairs and degree[b] > min_pairs:
            held.add((a, b))
            degree[a] -= 1
            degree[b] -= 1
    return held


def registered_ids(rec: pycolmap.Reconstruction) -> list[int]:
    """Posed image ids, ordered by name (the frame order of PoRF)."""
    return sorted((i for i, im in rec.images.items() if im.has_pose), key=lambda i: rec.images[i].name)


def check_images(rec: pycolmap.Reconstruction, images_dir: Path) -> None:
    """Every registered image exists, is an image and has its camera's size (headers only: fast)."""
    if not images_dir.is_dir():
        raise ColporfError(f"images folder {images_dir} does not exist")
    for image_id in registered_ids(rec):
        image = rec.images[image_id]
        path = images_dir / image.name
        if not path.is_file():
            what = "is not a file in" if path.exists() else "is missing from"
            raise ColporfError(f"image {image.name} (id {image_id}) of the model {what} {images_dir}")
        try:
            with PILImage.open(path) as im:
                size = im.size
        except Exception:
            raise ColporfError(f"cannot read image {path} (not an image file?)") from None
        cam = rec.cameras[image.camera_id]
        if size != (cam.width, cam.height):
            raise ColporfError(
                f"image {image.name} is {size[0]}x{size[1]} but its camera {image.camera_id} is"
                f" {cam.width}x{cam.height}: were the images resized after COLMAP ran?"
            )


def byte_copy(path: Path, dst: Path) -> Path:
    """Copy a COLMAP database (and its WAL file) into ``dst`` and check it is one, on the copy.

    The original is never opened by SQLite: even a read-only connection to a WAL-mode
    database creates -shm/-wal files beside it, and pycolmap upgrades old schemas on open.
    """
    if not path.is_file():
        raise ColporfError(f"database {path} {'is not a file' if path.exists() else 'does not exist'}")
    with open(path, "rb") as f:
        if f.read(16) != b"SQLite format 3\x00":
            raise ColporfError(f"database {path} is not an SQLite file")
    copy = dst / "user_database.db"
    shutil.copyfile(path, copy)
    wal = path.with_name(path.name + "-wal")
    if wal.is_file():  # committed pages not yet checkpointed into the main file
        shutil.copyfile(wal, dst / "user_database.db-wal")
    try:
        with sqlite3.connect(copy) as con:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.DatabaseError as e:
        raise ColporfError(f"database {path} is not a readable SQLite file ({e})") from None
    missing = {"cameras", "images", "keypoints", "two_view_geometries"} - tables
    if missing:
        raise ColporfError(f"{path} is not a COLMAP database (missing tables: {', '.join(sorted(missing))})")
    return copy


def safe_name(image_id: int, name: str) -> str:
    """``<image_id><ext>``: what COLMAP sees; no spaces, folders or non-ASCII characters."""
    suffix = Path(name).suffix.lower()
    return f"{image_id:06d}{suffix if suffix.isascii() and suffix[1:].isalnum() else ''}"


def _link_images(rec: pycolmap.Reconstruction, images_dir: Path, dst: Path) -> dict[int, str]:
    dst.mkdir()
    names = {}
    for image_id in registered_ids(rec):
        name = rec.images[image_id].name
        link = dst / safe_name(image_id, name)
        os.symlink((images_dir / name).resolve(), link)
        names[image_id] = name
    return names


Geometries = list[tuple[int, int, pycolmap.TwoViewGeometry]]  # (model image id 1, id 2, verified geometry)


def _read_user_matches(db: pycolmap.Database, source: Path, rec: pycolmap.Reconstruction,
                       by_name: dict[str, int]) -> tuple[dict[int, np.ndarray], Geometries]:
    """Keypoints (keyed by model id) and verified geometries of the user's database, checked."""
    db_images = {im.image_id: im for im in db.read_all_images()}
    db_cameras = {cam.camera_id: cam for cam in db.read_all_cameras()}
    to_model = {db_id: by_name[im.name] for db_id, im in db_images.items() if im.name in by_name}
    if not to_model:
        example = next(iter(by_name))
        raise ColporfError(
            f"none of the model's {len(by_name)} registered images is in database {source} (by name, e.g."
            f" {example!r}); pass the database made from these images with --database"
        )
    missing = len(by_name) - len(set(to_model.values()))
    if missing:
        logger.warning("%d of the model's registered images are not in the database; they get no matches", missing)
    keypoints: dict[int, np.ndarray] = {}
    for db_id, model_id in to_model.items():
        cam = rec.cameras[rec.images[model_id].camera_id]
        db_cam = db_cameras.get(db_images[db_id].camera_id)
        name = db_images[db_id].name
        if db_cam is not None and (db_cam.width, db_cam.height) != (cam.width, cam.height):
            raise ColporfError(
                f"database {source} has image {name} at {db_cam.width}x{db_cam.height}, the model at"
                f" {cam.width}x{cam.height}: the database was made from other (resized?) images"
            )
        kp = db.read_keypoints(db_id) if db.exists_keypoints(db_id) else np.zeros((0, 2), np.float32)
        if len(kp):
            if not np.all(np.isfinite(kp[:, :2])):
                raise ColporfError(f"database {source} has non-finite keypoints for image {name}")
            lo, hi = kp[:, :2].min(0), kp[:, :2].max(0)
            limit = np.array([cam.width, cam.height]) + KEYPOINT_MARGIN
            if (lo < -KEYPOINT_MARGIN).any() or (hi > limit).any():
                raise ColporfError(
                    f"database {source} has keypoints of image {name} outside its {cam.width}x{cam.height}"
                    " frame: the database was made from other images"
                )
        keypoints[model_id] = kp
    pairs = []
    pair_ids, geoms = db.read_two_view_geometries()
    for pair_id, geom in zip(pair_ids, geoms):
        id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
        m1, m2 = to_model.get(id1), to_model.get(id2)
        inl = np.asarray(geom.inlier_matches).reshape(-1, 2)
        if m1 is None or m2 is None or geom.config not in VERIFIED or len(inl) < MIN_INLIERS:
            continue
        if inl.min() < 0 or inl[:, 0].max() >= len(keypoints[m1]) or inl[:, 1].max() >= len(keypoints[m2]):
            raise ColporfError(
                f"database {source}: the matches of {db_images[id1].name} / {db_images[id2].name} index"
                " keypoints that do not exist (a corrupt or inconsistent database)"
            )
        pairs.append((m1, m2, geom))
    if not pairs:
        raise ColporfError(
            f"database {source} has no verified image pairs (two_view_geometries with >= {MIN_INLIERS}"
            " inliers) between the model's registered images; run COLMAP matching first"
        )
    return keypoints, pairs


@step("workspace")
def build_workspace(rec: pycolmap.Reconstruction, images_dir: Path, database: Path, root: Path,
                    holdout: float = 0.0) -> Workspace:
    """Check the images and the database against the model and build the private workspace in
    ``root``; a ``holdout`` share of the verified pairs goes to ``Workspace.heldout`` instead."""
    check_images(rec, images_dir)
    root.mkdir(parents=True, exist_ok=True)
    user_copy = byte_copy(database, root)
    names = _link_images(rec, images_dir, root / "images")
    by_name = {name: image_id for image_id, name in names.items()}
    try:
        db = pycolmap.Database.open(str(user_copy))
    except Exception as e:
        raise ColporfError(f"cannot open database {database}: {e}") from None
    try:
        keypoints, pairs = _read_user_matches(db, database, rec, by_name)
    except ColporfError:
        raise
    except Exception as e:  # pycolmap raises plain RuntimeError on broken tables
        raise ColporfError(f"cannot read database {database}: {str(e).strip().splitlines()[-1]}") from None
    finally:
        db.close()
    user_copy.unlink()

    held = split_heldout([(m1, m2) for m1, m2, _ in pairs], names, holdout)
    heldout = []
    for m1, m2, geom in pairs:
        if (m1, m2) in held:
            inl = np.asarray(geom.inlier_matches).reshape(-1, 2)
            heldout.append(HeldOutPair(m1, m2, keypoints[m1][inl[:, 0], :2].astype(np.float64),
                                       keypoints[m2][inl[:, 1], :2].astype(np.float64), geom))
    ws_rec = pycolmap.Reconstruction(rec)
    for image_id, name in names.items():
        ws_rec.images[image_id].name = safe_name(image_id, name)
    path = root / "database.db"
    _write_database(path, ws_rec, names, keypoints, [p for p in pairs if (p[0], p[1]) not in held])
    logger.info("workspace: %d images, %d cameras, %d verified pairs from %s (%d more held out)", len(names),
                len({ws_rec.images[i].camera_id for i in names}), len(pairs) - len(heldout), database, len(heldout))
    return Workspace(root=root, images=root / "images", database=path, rec=ws_rec, names=names,
                     pairs=[(m1, m2) for m1, m2, _ in pairs if (m1, m2) not in held], heldout=heldout)


def with_user_heldout_pairs(ws: Workspace, out: Path) -> Path:
    """``out``: a copy of the workspace database with the held-out pairs' verified matches written
    back, for a feature stage on the user's own matches refitted on all pairs (only then: most runs
    never need it)."""
    tmp = out.with_name(out.name + ".tmp")
    shutil.copyfile(ws.database, tmp)
    db = pycolmap.Database.open(str(tmp))
    try:
        for pair in ws.heldout:
            db.write_two_view_geometry(pair.image_id1, pair.image_id2, pair.geometry)
    finally:
        db.close()
    os.replace(tmp, out)
    return out


def _write_database(path: Path, ws_rec: pycolmap.Reconstruction, names: dict[int, str],
                    keypoints: dict[int, np.ndarray], pairs: Geometries) -> None:
    """A workspace database: the model's cameras, rigs, frames and images (safe names), the user's
    keypoints and the verified geometries of ``pairs``."""
    db = pycolmap.Database.open(str(path))
    try:
        for cam_id in sorted({ws_rec.images[i].camera_id for i in names}):
            db.write_camera(ws_rec.cameras[cam_id], use_camera_id=True)
        frame_ids = {ws_rec.images[i].frame_id for i in names}
        for rig_id in sorted({ws_rec.frames[f].rig_id for f in frame_ids}):
            db.write_rig(ws_rec.rigs[rig_id], use_rig_id=True)
        for frame_id in sorted(frame_ids):
            db.write_frame(ws_rec.frames[frame_id], use_frame_id=True)
        for image_id in sorted(names):
            db.write_image(ws_rec.images[image_id], use_image_id=True)
            kp = keypoints.get(image_id)
            if kp is not None and len(kp):
                db.write_keypoints(image_id, np.ascontiguousarray(kp, dtype=np.float32))
        for m1, m2, geom in pairs:
            db.write_two_view_geometry(m1, m2, geom)
    finally:
        db.close()


def to_user_names(ws_rec: pycolmap.Reconstruction, names: dict[int, str]) -> pycolmap.Reconstruction:
    """A copy of a workspace model with the user's image names back."""
    out = pycolmap.Reconstruction(ws_rec)
    for image_id, name in names.items():
        out.images[image_id].name = name
    return out
