"""A fixed sample of the fuzz campaign (``tests/fuzzing.py``), two cases at a time: every case
ends in a success with a valid model or in one ``colporf: error:`` line, never a traceback, a
hang, a crash, a modified input or a half-written output. ``benchmarks/fuzz.py`` runs the rest."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from fuzzing import FAILURES, all_cases, cleanup, run_case

SAMPLE = [  # (case name, seed): each class, errors and successes, fast and dense runs
    ("truncate_model", 3), ("flip_model_bytes", 1), ("malformed_text_line", 2), ("non_finite_pose", 0),
    ("bad_intrinsics", 0), ("missing_camera", 0), ("unregistered_images", 0), ("swap_model_files", 0),
    ("truncate_database", 0), ("flip_database_bytes", 5), ("drop_table", 1), ("keypoints_out_of_bounds", 0),
    ("inliers_out_of_range", 0), ("locked_database", 0), ("database_in_wal_mode", 0),
    ("cmyk_jpeg", 0), ("exif_rotated_jpeg", 0), ("sixteen_bit_png", 0), ("zero_byte_image", 0),
    ("awkward_names", 0), ("--device tpu", 0), ("--set render.rays below-low", 0), ("--set 'nosuch.key=1'", 0),
    ("output is the images folder", 0), ("--set render.rays at-low", 0), ("--database is an image", 0),
    ("export truncate_model", 1), ("export awkward_names", 0), ("export exif_rotated_jpeg", 2),
]


def test_fuzz_sample(tmp_path: Path):
    cases = {c.name: c for c in all_cases()}
    assert {name for name, _ in SAMPLE} <= cases.keys()

    def one(k: int):
        name, seed = SAMPLE[k]
        work = tmp_path / f"case{k}"
        try:
            return run_case(cases[name], seed, work, timeout=300)
        finally:
            cleanup(work)

    with ThreadPoolExecutor(2) as pool:
        outcomes = list(pool.map(one, range(len(SAMPLE))))
    for o in outcomes:
        print(f"{o.cls:9s} {o.name:32s} seed {o.seed}: {o.kind:14s} {o.seconds:5.1f} s  {o.detail[:150]}")
    failed = [o for o in outcomes if o.kind in FAILURES]
    assert not failed, "\n".join(f"{o.name} (seed {o.seed}): {o.kind}: {o.detail}" for o in failed)
    kinds = {o.kind for o in outcomes}
    assert kinds == {"success", "error"}  # the sample holds both: a judge that passes everything fails here
