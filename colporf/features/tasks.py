"""SIFT extraction and matching as self-contained tasks, for the workers of a Dask cluster.

A task gets what it reads (image bytes; an empty copy of the database with the cameras and images,
and the keypoints and descriptors of its pairs' images), runs COLMAP on a private temporary database
and returns what COLMAP wrote there; this process writes it into the run's database
(:func:`write_features`, :func:`write_pairs`). The options are built by the functions the in-process
path uses, so both compute the same (tests/test_cluster.py compares the databases).
"""

from __future__ import annotations

import shutil
import sqlite3
import tempfile
from pathlib import Path

import numpy as np
import pycolmap

from ..config import FeatureConfig

Features = tuple[np.ndarray, pycolmap.FeatureDescriptors]  # keypoints (COLMAP's N x 6) and descriptors
PairResult = tuple[int, int, np.ndarray | None, pycolmap.TwoViewGeometry | None]  # ids, matches, verification


def extraction_options(conf: FeatureConfig, size: int, n_features: int,
                       peak: float) -> pycolmap.FeatureExtractionOptions:
    """The denser SIFT: at most ``n_features`` per image at <= ``size`` px, peak threshold ``peak``, on the CPU."""
    extract = pycolmap.FeatureExtractionOptions()
    extract.use_gpu, extract.num_threads = False, conf.threads
    extract.max_image_size = size
    extract.sift.max_num_features, extract.sift.peak_threshold = n_features, peak
    return extract


def matching_options(conf: FeatureConfig) -> tuple[pycolmap.FeatureMatchingOptions, pycolmap.TwoViewGeometryOptions]:
    """COLMAP's matcher and verification, on the CPU, with a fixed RANSAC seed (reproducible runs)."""
    match, verify = pycolmap.FeatureMatchingOptions(), pycolmap.TwoViewGeometryOptions()
    match.use_gpu, match.num_threads = False, conf.threads
    verify.ransac.random_seed = 0
    return match, verify


def empty_copy(source: Path, dst: Path) -> None:
    """``dst``: ``source``'s cameras, rigs, frames and images, without features or matches."""
    shutil.copyfile(source, dst)
    db = pycolmap.Database.open(str(dst))
    try:
        for clear in (db.clear_two_view_geometries, db.clear_matches, db.clear_descriptors, db.clear_keypoints):
            clear()
    finally:
        db.close()


def skeleton(source: Path) -> bytes:
    """An empty copy of ``source`` (:func:`empty_copy`), compacted, as the bytes a matching task starts from."""
    with tempfile.TemporaryDirectory(prefix="colporf-") as tmp:
        path = Path(tmp) / "skeleton.db"
        empty_copy(source, path)
        with sqlite3.connect(path) as con:  # the cleared tables' pages returned: the copy to send shrinks
            con.execute("VACUUM")
        return path.read_bytes()


def extract_task(files: dict[str, bytes], conf: FeatureConfig, size: int, n_features: int,
                 peak: float) -> dict[str, Features]:
    """Denser SIFT of the images ``files`` holds (name -> the file's bytes)."""
    with tempfile.TemporaryDirectory(prefix="colporf-") as tmp:
        root = Path(tmp) / "images"
        for name, data in files.items():
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            (root / name).write_bytes(data)
        database = Path(tmp) / "features.db"
        pycolmap.extract_features(database, root, image_names=list(files),
                                  extraction_options=extraction_options(conf, size, n_features, peak),
                                  device=pycolmap.Device.cpu)
        db = pycolmap.Database.open(str(database))
        try:
            return {im.name: (db.read_keypoints(im.image_id), db.read_descriptors(im.image_id))
                    for im in db.read_all_images() if db.exists_descriptors(im.image_id)}
        finally:
            db.close()


def match_task(job: tuple[list[tuple[int, int]], dict[int, Features]], base: bytes,
               conf: FeatureConfig) -> list[PairResult]:
    """Matching and verification of a chunk of pairs (image ids of ``base``, :func:`skeleton`) from
    the features of their images; for each pair what COLMAP wrote: its matches and two-view geometry."""
    pairs, features = job
    with tempfile.TemporaryDirectory(prefix="colporf-") as tmp:
        database = Path(tmp) / "matches.db"
        database.write_bytes(base)
        db = pycolmap.Database.open(str(database))
        try:
            for i, (kp, desc) in features.items():
                db.write_keypoints(i, kp)
                db.write_descriptors(i, desc)
            names = {i: db.read_image(i).name for i in features}
        finally:
            db.close()
        match_listed(database, Path(tmp) / "pairs.txt", [(names[a], names[b]) for a, b in pairs], conf)
        return read_pairs(database, pairs)


def match_listed(database: Path, pairs_file: Path, pairs: list[tuple[str, str]], conf: FeatureConfig) -> None:
    """COLMAP's matcher and verification (:func:`matching_options`) on the image pairs ``pairs``
    (names) of ``database``, listed in ``pairs_file`` for it."""
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pairs_file)
    match, verify = matching_options(conf)
    pycolmap.match_image_pairs(database, matching_options=match, pairing_options=pairing,
                               verification_options=verify, device=pycolmap.Device.cpu)


def read_pairs(database: Path, pairs: list[tuple[int, int]]) -> list[PairResult]:
    db = pycolmap.Database.open(str(database))
    try:
        return [(a, b, db.read_matches(a, b) if db.exists_matches(a, b) else None,
                 db.read_two_view_geometry(a, b) if db.exists_two_view_geometry(a, b) else None) for a, b in pairs]
    finally:
        db.close()


def write_features(db: pycolmap.Database, ids: dict[str, int], found: dict[str, Features]) -> None:
    """Keypoints, then descriptors (the order an interrupted run's clean-up expects), by image name."""
    for name, (kp, desc) in found.items():
        db.write_keypoints(ids[name], kp)
        db.write_descriptors(ids[name], desc)


def write_pairs(db: pycolmap.Database, results: list[PairResult]) -> None:
    """Matches, then the two-view geometry (the order an interrupted run's clean-up expects)."""
    for a, b, matches, geometry in results:
        if matches is not None:
            db.write_matches(a, b, matches)
        if geometry is not None:
            db.write_two_view_geometry(a, b, geometry)
