"""A real COLMAP client: Debian's COLMAP 3.8 CLI reads colporf's output, and its projects refine."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from colmap38 import image_undistorter, make_project, model_analyzer, needs_colmap, parse_model_analyzer
from conftest import BUNDLED, run_cli


@needs_colmap
def test_colmap38_reads_and_undistorts_refined_model(default_refine: dict, tmp_path: Path):
    assert default_refine["result"].exit_code == 0, default_refine["result"].stderr
    stats = parse_model_analyzer(model_analyzer(default_refine["out"]))
    rout = pycolmap.Reconstruction(str(default_refine["out"]))
    assert int(stats["Registered images"]) == rout.num_reg_images()
    assert int(stats["Points"]) == rout.num_points3D()
    image_undistorter(default_refine["project"] / "images", default_refine["out"], tmp_path / "mvs")
    assert len(list((tmp_path / "mvs" / "images").iterdir())) == rout.num_images()


@needs_colmap
def test_project_made_by_colmap38_refines(tmp_path: Path):
    images = tmp_path / "project" / "images"
    images.mkdir(parents=True)
    for p in sorted((BUNDLED / "images").iterdir())[::2]:  # 12 views keep the 3.8 SfM quick
        (images / p.name).write_bytes(p.read_bytes())
    sparse = make_project(images, tmp_path / "project")
    assert not (sparse / "frames.bin").exists()  # really the old layout
    out = tmp_path / "refined"
    result = run_cli("refine", sparse, images, "-o", out, "-q")  # the CPU default
    assert result.exit_code == 0, result.stderr
    rin, rout = pycolmap.Reconstruction(str(sparse)), pycolmap.Reconstruction(str(out))
    assert {i: im.name for i, im in rin.images.items()} == {i: im.name for i, im in rout.images.items()}
    assert rout.num_points3D() > 100
    model_analyzer(out)


@needs_colmap
def test_colmap38_reads_a_refined_rig_as_its_images(rig_refine: dict, tmp_path: Path):
    """COLMAP 3.8 knows no rigs: it ignores rigs.bin and frames.bin and reads images.bin, where
    pycolmap writes every image's pose composed through its rig. So its undistorter (and MVS after
    it) sees each image where the refined rig puts it, as independent cameras."""
    assert rig_refine["result"].exit_code == 0, rig_refine["result"].stderr
    out = rig_refine["out"]
    rout = pycolmap.Reconstruction(str(out))
    stats = parse_model_analyzer(model_analyzer(out))
    assert int(stats["Registered images"]) == rout.num_reg_images() == 24
    image_undistorter(rig_refine["project"] / "images", out, tmp_path / "mvs")
    undistorted = pycolmap.Reconstruction(str(tmp_path / "mvs" / "sparse"))  # written by COLMAP 3.8
    assert undistorted.num_frames() == 24  # pycolmap reads it as 24 single-camera frames
    for image_id, image in rout.images.items():
        pose = undistorted.images[image_id].cam_from_world().matrix()
        assert np.abs(pose - image.cam_from_world().matrix()).max() < 1e-9
