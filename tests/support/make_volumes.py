#!/usr/bin/env python3
"""Write small labelled volumes with the reference libraries (nibabel for NIfTI-1, pynrrd for
NRRD with 3D Slicer's segment fields) for the volume reader tests, and what their labels must
come out as in world coordinates (expected.json), computed here with numpy.

Usage: make_volumes.py OUT_DIR. Needs numpy, nibabel and pynrrd (pip install nibabel pynrrd).

Every volume has anisotropic voxels (0.4 x 0.4 x 2.5 mm) and an oblique voxel-to-world
transform (rotated about two axes, shifted). Labels:
  1  a ball of radius 9 mm around a world point (voxels whose centre lies within it)
  2  a box of whole voxels, i 70..99, j 20..59, k 3..12 (its world centre and half-extents
     along the grid's axes are known)
  3  noise: three voxels
"""
import json
import math
import os
import sys

import nibabel as nib
import nrrd
import numpy as np

DIMS = (110, 80, 16)
SPACING = (0.4, 0.4, 2.5)


def rotation(axis, deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def affine():
    r = rotation("z", 25.0) @ rotation("x", 12.0)
    a = np.eye(4)
    a[:3, :3] = r @ np.diag(SPACING)
    a[:3, 3] = (-31.5, 17.25, 104.0)
    return a


def labels(a):
    i, j, k = np.meshgrid(*[np.arange(n) for n in DIMS], indexing="ij")
    ijk1 = np.stack([i, j, k, np.ones_like(i)], axis=-1).astype(float)
    world = ijk1 @ a.T
    ball_ijk = np.array([28.0, 40.0, 7.5, 1.0])
    ball_centre = (a @ ball_ijk)[:3]
    radius = 9.0
    vol = np.zeros(DIMS, dtype=np.uint8)
    d = np.linalg.norm(world[..., :3] - ball_centre, axis=-1)
    vol[d <= radius] = 1
    vol[70:100, 20:60, 3:13] = 2
    vol[5, 75, 1] = 3
    vol[5, 76, 1] = 3
    vol[6, 75, 1] = 3
    # The box of whole voxels spans index -0.5..+0.5 beyond its first and last voxel centres.
    box_lo = np.array([69.5, 19.5, 2.5])
    box_hi = np.array([99.5, 59.5, 12.5])
    box_centre = (a @ np.append((box_lo + box_hi) / 2, 1.0))[:3]
    half = (box_hi - box_lo) / 2 * np.array(SPACING)
    axes = [(a[:3, c] / np.linalg.norm(a[:3, c])).tolist() for c in range(3)]
    expected = {
        "dims": list(DIMS),
        "spacing": list(SPACING),
        "affine": a.tolist(),
        "ball": {"label": 1, "centre": ball_centre.tolist(), "radius": radius,
                 "voxels": int((vol == 1).sum())},
        "box": {"label": 2, "centre": box_centre.tolist(), "half_extents": half.tolist(),
                "axes": axes, "voxels": int((vol == 2).sum())},
        "noise": {"label": 3, "voxels": int((vol == 3).sum())},
    }
    return vol, expected


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    a = affine()
    vol, expected = labels(a)
    files = {}

    # NIfTI-1, gzip, int16, sform and qform both set (the sform is what counts).
    img = nib.Nifti1Image(vol.astype(np.int16), a)
    img.set_sform(a, code=2)
    img.set_qform(a, code=1)
    img.header.set_xyzt_units("mm")
    nib.save(img, os.path.join(out, "labels.nii.gz"))
    files["labels.nii.gz"] = {"frame": "RAS"}

    # NIfTI-1, uncompressed, uint8, qform only (sform_code 0).
    img = nib.Nifti1Image(vol, None)
    img.set_qform(a, code=1)
    img.set_sform(None, code=0)
    img.header.set_xyzt_units("mm")
    nib.save(img, os.path.join(out, "labels_qform.nii"))
    files["labels_qform.nii"] = {"frame": "RAS"}

    # 3D Slicer style segmentation: gzip, LPS, segment names and label values.
    header = {
        "type": "unsigned char",
        "space": "left-posterior-superior",
        "space directions": a[:3, :3].T,
        "space origin": a[:3, 3],
        "kinds": ["domain", "domain", "domain"],
        "encoding": "gzip",
        "Segment0_ID": "Segment_1",
        "Segment0_Name": "Humerus shaft",
        "Segment0_LabelValue": "1",
        "Segment0_Layer": "0",
        "Segment1_ID": "Segment_2",
        "Segment1_Name": "head fragment",
        "Segment1_LabelValue": "2",
        "Segment1_Layer": "0",
    }
    nrrd.write(os.path.join(out, "fracture.seg.nrrd"), vol, header)
    files["fracture.seg.nrrd"] = {"frame": "LPS",
                                  "segments": {"1": "Humerus shaft", "2": "head fragment"}}

    # Raw big-endian uint16 NRRD, RAS.
    header = {
        "type": "uint16",
        "space": "right-anterior-superior",
        "space directions": a[:3, :3].T,
        "space origin": a[:3, 3],
        "encoding": "raw",
        "endian": "big",
    }
    nrrd.write(os.path.join(out, "labels_raw.nrrd"), vol.astype(">u2"), header)
    files["labels_raw.nrrd"] = {"frame": "RAS"}

    expected["files"] = files
    with open(os.path.join(out, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)


if __name__ == "__main__":
    main()
