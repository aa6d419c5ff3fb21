"""Physical cameras from the photos (issue 18): turned cameras that project exactly like the turned
images, groups from EXIF, model and size whatever the fitted intrinsics, the turn direction,
and the round trip into a group's frame and back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from colporf.colmap.cameras import (apply_groups, photo_tags, physical_groups, regrouped, turn_pixels, turn_rotation,
                                    turned)
from colporf.colmap.workspace import registered_ids
from variants import TRUE, layouts


@pytest.mark.parametrize("model, params", [
    ("SIMPLE_RADIAL", [500.0, 330.0, 250.0, 0.05]),
    ("OPENCV", [500.0, 480.0, 330.0, 250.0, -0.1, 0.02, 0.003, -0.002]),
    ("FULL_OPENCV", [500.0, 480.0, 330.0, 250.0, -0.1, 0.02, 0.003, -0.002, 0.01, 0.0, 0.0, 0.0]),
    ("THIN_PRISM_FISHEYE", [500.0, 480.0, 330.0, 250.0, 0.01, 0.002, 0.001, -0.002, 0.0, 0.0, 0.003, -0.001]),
])
@pytest.mark.parametrize("turn", [1, -1])
def test_a_turned_camera_sees_what_the_turned_image_shows(model: str, params: list[float], turn: int):
    """A point seen by ``cam`` at pixel p is seen by the turned camera, through the turned camera
    axes, at the turned p; turning back gives the parameters again."""
    cam = pycolmap.Camera(model=model, width=640, height=480, params=params)
    x = np.c_[np.random.default_rng(0).uniform(-0.4, 0.4, (200, 2)), np.ones(200)]
    uv = cam.img_from_cam(x)
    other = turned(cam, turn)
    assert (other.width, other.height) == (480, 640)
    uv_turned = other.img_from_cam(x @ turn_rotation(turn).T)
    assert np.abs(turn_pixels(uv_turned, turn, (640, 480)) - uv).max() < 1e-9
    assert np.abs(np.array(turned(other, -turn).params) - params).max() < 1e-12


def test_exif_tags_are_read_where_present(tmp_path: Path):
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = "Canon", "EOS 5D"
    exif.get_ifd(0x8769)[0x920A] = 24.0
    Image.fromarray(np.zeros((8, 10, 3), np.uint8)).save(tmp_path / "a.jpg", exif=exif)
    Image.fromarray(np.zeros((8, 10, 3), np.uint8)).save(tmp_path / "b.png")
    assert photo_tags(tmp_path / "a.jpg") == ("Canon", "EOS 5D", 24.0)
    assert photo_tags(tmp_path / "b.png") == ()
    assert photo_tags(tmp_path / "missing.jpg") == ()


def per_image_cameras(f: list[float], pp=(160.0, 120.0)) -> pycolmap.Reconstruction:
    """One SIMPLE_RADIAL 320x240 camera per image, focal lengths ``f``."""
    rec = pycolmap.Reconstruction()
    for k, fk in enumerate(f, start=1):
        cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=320, height=240, params=[fk, *pp, 0.0])
        cam.camera_id = k
        rec.add_camera_with_trivial_rig(cam)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{k}.png", camera_id=k, image_id=k), pycolmap.Rigid3d())
    return rec


def test_groups_come_from_the_photos_not_from_the_fit():
    """Focal lengths 250-400 px (what SfM over-fits leave) are still one camera; another EXIF
    model or another image size is another camera; the start is the members' median, and the
    tolerance for what the bundle adjustment may move grows with their spread."""
    rec = per_image_cameras([250.0, 300.0, 310.0, 400.0, 305.0])
    groups = physical_groups(rec, registered_ids(rec), {})
    assert len(groups) == 1 and groups[0].camera_ids == [1, 2, 3, 4, 5]
    assert groups[0].camera.params[0] == 305.0
    assert groups[0].focal_tolerance > 0.05 and groups[0].pp_tolerance > 0.02
    tags = {i: ("Canon", "A", 4.2) if i <= 3 else ("Canon", "B", 4.2) for i in rec.images}
    assert sorted(g.camera_ids for g in physical_groups(rec, registered_ids(rec), tags)) == [[1, 2, 3], [4, 5]]
    agreeing = physical_groups(per_image_cameras([300.0, 301.0, 299.0]), [1, 2, 3], {})[0]
    assert agreeing.focal_tolerance == 0.05 and agreeing.pp_tolerance == 0.02


def test_portrait_photos_join_their_camera_turned(tmp_path: Path):
    """The layouts scene: 12 landscape and 12 portrait cameras (turned clockwise) are one group;
    each portrait camera is the group's turned; into the group's frame and back is exact."""
    project = layouts(tmp_path / "project")
    rec = pycolmap.Reconstruction(str(project / "gt"))
    groups = physical_groups(rec, registered_ids(rec), {})
    assert len(groups) == 1
    g = groups[0]
    portrait = sorted(c for c, cam in rec.cameras.items() if cam.height > cam.width)
    assert len(portrait) == 12 and sorted(g.turns) == portrait and set(g.turns.values()) == {1}
    assert np.abs(np.array(g.camera.params) - TRUE.params).max() < 1e-9
    for c in portrait:
        assert np.abs(np.array(g.member(c).params) - rec.cameras[c].params).max() < 1e-9
    back = apply_groups(rec, regrouped(rec, groups), groups)
    for i, im in rec.images.items():
        assert np.abs(back.images[i].cam_from_world().matrix() - im.cam_from_world().matrix()).max() < 1e-12
        assert np.abs(np.array(back.cameras[im.camera_id].params) - rec.cameras[im.camera_id].params).max() < 1e-9
    # the same portrait photos turned the other way: their principal points say so
    for c in portrait:
        rec.cameras[c].params = turned(TRUE, -1).params
    assert set(physical_groups(rec, registered_ids(rec), {})[0].turns.values()) == {-1}
