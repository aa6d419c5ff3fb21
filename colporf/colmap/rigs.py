"""Multi-camera rigs (COLMAP 4's rigs and frames): which images share one pose, and how each sensor
sits in its rig.

A frame is one instant of a rig; its images' poses are cam_from_world = sensor_from_rig *
rig_from_world, with each sensor's sensor_from_rig fixed (the reference sensor's is the
identity). colporf refines one pose per frame and keeps sensor_from_rig as it is, so the written
model stays a valid rig for COLMAP's own tools. A single-camera project is the special case of one
image per frame with identity sensor_from_rig, and goes through the same code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from .. import ColporfError
from ..geometry import rotation_angle_deg

BASELINE_EPS = 1e-9  # sensor_from_rig translations below this (world units) are a shared centre


def rig_cameras(rec: pycolmap.Reconstruction) -> set[int]:
    """Camera ids that are sensors of a rig with more than one sensor: physically distinct
    cameras, never grouped with each other or turned."""
    return {s.id for rig in rec.rigs.values() if rig.num_sensors() > 1 for s in rig.sensor_ids()
            if s.type == pycolmap.SensorType.CAMERA}


def non_reference_cameras(rec: pycolmap.Reconstruction) -> set[int]:
    """The rig cameras (:func:`rig_cameras`) that are not their rig's reference: those with a
    sensor_from_rig to keep or refine."""
    return rig_cameras(rec) - {rig.ref_sensor_id.id for rig in rec.rigs.values()}


def rig_from_sensor(rig: pycolmap.Rig, sensor: pycolmap.sensor_t) -> pycolmap.Rigid3d:
    """Where ``sensor`` sits in ``rig`` (the identity for the reference sensor)."""
    return pycolmap.Rigid3d() if rig.is_ref_sensor(sensor) else rig.sensor_from_rig(sensor).inverse()


def copy_rig(rig: pycolmap.Rig, rig_id: int) -> pycolmap.Rig:
    """``rig`` (its sensors and their sensor_from_rig) under another id."""
    out = pycolmap.Rig(rig_id=rig_id)
    out.add_ref_sensor(rig.ref_sensor_id)
    for sensor, sensor_from_rig in rig.non_ref_sensors.items():
        out.add_sensor(sensor, sensor_from_rig)
    return out


def rig_freedom(rec: pycolmap.Reconstruction, min_frames: int | None) -> set[int]:
    """The non-reference rig sensors (camera ids) whose sensor_from_rig a bundle adjustment may
    refine: none unless asked (``min_frames`` None), else those seen in at least ``min_frames``
    registered frames (fewer trade their offset off against those frames' poses)."""
    if min_frames is None:
        return set()
    frames: dict[int, int] = {}
    for image in rec.images.values():
        if image.has_pose and len(rec.frames[image.frame_id].image_ids) > 1:
            frames[image.camera_id] = frames.get(image.camera_id, 0) + 1
    return {c for c in non_reference_cameras(rec) if frames.get(c, 0) >= min_frames}


def describe_rigs(before: pycolmap.Reconstruction, after: pycolmap.Reconstruction) -> list[dict]:
    """What report.json records of each multi-camera rig: its sensors (camera ids), registered
    frames, and how far each non-reference sensor's sensor_from_rig moved (0 unless --refine-rigs)."""
    out = []
    for rig_id, rig in sorted(before.rigs.items()):
        if rig.num_sensors() < 2:
            continue
        moved = {}
        for sensor, pose in rig.non_ref_sensors.items():
            if pose is None:
                continue
            new = after.rigs[rig_id].sensor_from_rig(sensor)
            angle = rotation_angle_deg(pose.rotation.matrix()[None], new.rotation.matrix()[None])[0]
            moved[str(sensor.id)] = {"rotation_deg": float(angle),
                                     "translation": float(np.linalg.norm(new.translation - pose.translation))}
        out.append({"rig_id": rig_id,
                    "camera_ids": [rig.ref_sensor_id.id] + sorted(s.id for s in rig.non_ref_sensors),
                    "frames": sum(f.rig_id == rig_id and f.has_pose() for f in before.frames.values()),
                    "sensor_from_rig_change": moved})
    return out


def scale_fixed(rec: pycolmap.Reconstruction) -> bool:
    """Whether the rigs fix the model's scale: a registered frame with two images whose sensors'
    centres differ. Then only a rigid motion may align a result onto the input (a similarity
    would scale the sensor_from_rig translations too)."""
    for frame in rec.frames.values():
        if not (frame.has_pose() and len(frame.image_ids) > 1):
            continue
        rig = rec.rigs[frame.rig_id]
        centres = [rig_from_sensor(rig, d.sensor_id).translation for d in frame.image_ids]
        if np.ptp(np.array(centres), axis=0).max() > BASELINE_EPS:
            return True
    return False


def check_rigs(rec: pycolmap.Reconstruction, where: str) -> None:
    """One line for a rig layout colporf cannot refine: a registered frame whose rig has no
    sensor_from_rig for one of its images' cameras (a rig configured but never calibrated)."""
    for frame_id, frame in sorted(rec.frames.items()):
        if not frame.has_pose() or len(frame.image_ids) < 2:
            continue
        rig = rec.rigs[frame.rig_id]
        for d in frame.image_ids:
            if not (rig.is_ref_sensor(d.sensor_id) or rig.has_sensor_from_rig(d.sensor_id)):
                raise ColporfError(
                    f"frame {frame_id} of the model in {where}: rig {frame.rig_id} has no sensor_from_rig for"
                    f" camera {d.sensor_id.id} (image {rec.images[d.id].name}); calibrate the rig first"
                    " (COLMAP's rig_configurator with the sensor poses, or its mapper with rig refinement)")


@dataclass(frozen=True)
class FrameLayout:
    """Images [N] (in the order given) onto the frames [F] whose poses they share."""

    frame_ids: list[int]  # [F] in order of their first image
    frame_index: np.ndarray  # [N] the image's frame
    rig_R: np.ndarray  # [N x 3 x 3] rig_from_sensor rotation (sensor axes -> rig axes)
    rig_t: np.ndarray  # [N x 3] the sensor's centre in the rig (world units)


def frame_layout(rec: pycolmap.Reconstruction, image_ids: list[int]) -> FrameLayout:
    """The frames of ``image_ids`` and each image's rig_from_sensor."""
    index: dict[int, int] = {}
    frame_index, rig_R, rig_t = [], [], []
    for image_id in image_ids:
        image = rec.images[image_id]
        frame_index.append(index.setdefault(image.frame_id, len(index)))
        rig = rec.rigs[rec.frames[image.frame_id].rig_id]
        pose = rig_from_sensor(rig, rec.cameras[image.camera_id].sensor_id)
        rig_R.append(pose.rotation.matrix())
        rig_t.append(np.asarray(pose.translation))
    return FrameLayout(list(index), np.array(frame_index, np.int64), np.stack(rig_R), np.stack(rig_t))
