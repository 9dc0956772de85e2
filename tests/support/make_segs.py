#!/usr/bin/env python3
"""Write DICOM Segmentation objects with highdicom over a synthetic CT series made with pydicom,
for the SEG reader tests, and what their segments must come out as in DICOM patient
coordinates (expected.json), computed here with numpy.

Usage: make_segs.py OUT_DIR. Needs numpy, pydicom and highdicom (pip install highdicom).

The CT: 96 x 80 pixels of 0.8 x 0.7 mm (row spacing 0.8, column spacing 0.7), 24 slices 2.5 mm
apart, oblique (row and column directions rotated about two axes), shifted. Segments:
  1  "Humerus shaft": a ball of radius 9 mm around a patient point (pixels whose centre lies
     within it)
  2  "Humeral head fragment": a box of whole pixels, columns 55..79, rows 20..59, slices 4..13
highdicom leaves out the frames where a segment is empty, so the frames cover only part of
the stack: the reader must place them by their Plane Position alone.

Files:
  ct/                    the CT series (24 files), for the archive tests
  binary.dcm             BINARY, both segments
  fractional.dcm         FRACTIONAL (PROBABILITY, max 255): the ball as a soft mask whose 0.5
                         level is the sphere; the box exact
  nospacing.dcm          BINARY, the CT without SpacingBetweenSlices (the step is inferred)
  overlap.dcm            BINARY, segment 2 grown into segment 1 (shared voxels)
  missing_frame.dcm      binary.dcm with one frame of segment 2 removed from the middle
  noise.dcm              BINARY, segment 2 three voxels only
"""
import copy
import datetime
import json
import math
import os
import sys

import highdicom as hd
import numpy as np
import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sr.codedict import codes
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

ROWS, COLS, SLICES = 80, 96, 24
ROW_SPACING, COL_SPACING, STEP = 0.8, 0.7, 2.5  # PixelSpacing = [row, column]
STUDY_UID = "1.2.826.0.1.3680043.10.1066.5151.1"
FRAME_UID = "1.2.826.0.1.3680043.10.1066.5151.2"
PATIENT_ID = "BONESET-SEG-7"
PATIENT_NAME = "Seg^Test^Patient"
ACCESSION = "ACCSEG1"
STUDY_DATE = "20261130"


def rotation(axis, deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def geometry():
    """Row direction, column direction, normal, first slice position."""
    r = rotation("z", 20.0) @ rotation("y", 10.0)
    # Rounded so that each value fits a DS (16 characters) as written.
    row_dir, col_dir = np.round(r[:, 0], 10), np.round(r[:, 1], 10)
    normal = np.cross(row_dir, col_dir)
    origin = np.array([-40.25, -12.5, 88.0])
    return row_dir, col_dir, normal, origin


def world(i, j, k):
    """Patient position of column i, row j, slice k (arrays welcome)."""
    row_dir, col_dir, normal, origin = geometry()
    return (origin[None, :] + np.multiply.outer(i * COL_SPACING, row_dir)
            + np.multiply.outer(j * ROW_SPACING, col_dir) + np.multiply.outer(k * STEP, normal))


def ct_slice(series_uid, k, row_dir, col_dir, position, pixel_spacing, step, shape,
             spacing_between=True, study=None):
    """One slice of a synthetic CT series (zero pixels): slice k of `series_uid` at patient
    `position`, rows along `col_dir`, columns along `row_dir`, `pixel_spacing` [row, column]
    mm, `shape` (rows, columns). `study` overrides the patient and study attributes (keys as
    in STUDY below). Also the source images of convert_volume.py's SEG."""
    ident = dict(STUDY, **(study or {}))
    ds = Dataset()
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = pydicom.uid.CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid(entropy_srcs=[series_uid, str(k)])
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta = meta
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.PatientName = ident["patient_name"]
    ds.PatientID = ident["patient_id"]
    ds.PatientBirthDate = "19600101"
    ds.PatientSex = "F"
    ds.StudyInstanceUID = ident["study_uid"]
    ds.StudyID = "1"
    ds.AccessionNumber = ident["accession"]
    ds.StudyDate = ident["study_date"]
    ds.StudyTime = "101500"
    ds.ReferringPhysicianName = ""
    ds.SeriesInstanceUID = series_uid
    ds.SeriesNumber = 2
    ds.Modality = "CT"
    ds.Laterality = "R"
    ds.PatientPosition = "HFS"
    ds.BodyPartExamined = "SHOULDER"
    ds.Manufacturer = "boneset-test"
    ds.FrameOfReferenceUID = ident["frame_uid"]
    ds.PositionReferenceIndicator = ""
    ds.InstanceNumber = k + 1
    ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL"]
    ds.ImageOrientationPatient = [float(x) for x in list(row_dir) + list(col_dir)]
    ds.ImagePositionPatient = [round(float(x), 6) for x in position]
    ds.PixelSpacing = [float(x) for x in pixel_spacing]
    ds.SliceThickness = step
    if spacing_between:
        ds.SpacingBetweenSlices = step
    ds.Rows, ds.Columns = shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit = 16, 16, 15
    ds.PixelRepresentation = 1
    ds.RescaleIntercept, ds.RescaleSlope = -1024, 1
    ds.KVP = 120
    ds.AcquisitionNumber = 1
    ds.PixelData = np.zeros(shape, dtype=np.int16).tobytes()
    return ds


STUDY = {"study_uid": STUDY_UID, "frame_uid": FRAME_UID, "patient_id": PATIENT_ID,
         "patient_name": PATIENT_NAME, "accession": ACCESSION, "study_date": STUDY_DATE}


def ct_series(spacing_between=True):
    row_dir, col_dir, normal, origin = geometry()
    series_uid = generate_uid(entropy_srcs=["boneset-ct", str(spacing_between)])
    return [ct_slice(series_uid, k, row_dir, col_dir, origin + k * STEP * normal,
                     [ROW_SPACING, COL_SPACING], STEP, (ROWS, COLS), spacing_between)
            for k in range(SLICES)]


def masks():
    """(slices, rows, cols) arrays: the ball (binary and soft) and the box; expectations."""
    k, j, i = np.meshgrid(np.arange(SLICES), np.arange(ROWS), np.arange(COLS), indexing="ij")
    p = world(i.astype(float), j.astype(float), k.astype(float))
    centre = world(np.array(30.0), np.array(42.0), np.array(11.4))
    radius = 9.0
    d = np.linalg.norm(p - centre, axis=-1)
    ball = d <= radius
    # Probability 1 inside, 0 outside, linear across one in-plane pixel around the sphere.
    soft = np.clip((radius - d) / COL_SPACING + 0.5, 0.0, 1.0)
    box = np.zeros_like(ball)
    box[4:14, 20:60, 55:80] = True
    lo = np.array([54.5, 19.5, 3.5])   # i, j, k of the box's outer faces
    hi = np.array([79.5, 59.5, 13.5])
    mid = (lo + hi) / 2
    box_centre = world(np.array(mid[0]), np.array(mid[1]), np.array(mid[2]))
    half = (hi - lo) / 2 * np.array([COL_SPACING, ROW_SPACING, STEP])
    row_dir, col_dir, normal, _ = geometry()
    expected = {
        "ball": {"label": 1, "centre": centre.reshape(-1).tolist(), "radius": radius,
                 "voxels": int(ball.sum())},
        "box": {"label": 2, "centre": box_centre.reshape(-1).tolist(), "half_extents": half.tolist(),
                "axes": [row_dir.tolist(), col_dir.tolist(), normal.tolist()],
                "voxels": int(box.sum())},
    }
    return ball, soft, box, expected


def description(number, label):
    return hd.seg.SegmentDescription(
        segment_number=number,
        segment_label=label,
        segmented_property_category=codes.SCT.Tissue,
        segmented_property_type=codes.SCT.Bone,
        algorithm_type=hd.seg.SegmentAlgorithmTypeValues.MANUAL,
    )


DESCRIPTIONS = [description(1, "Humerus shaft"), description(2, "Humeral head fragment")]


def segmentation(ct, array, seg_type, name, **kw):
    return hd.seg.Segmentation(
        source_images=ct,
        pixel_array=array,
        segmentation_type=seg_type,
        segment_descriptions=DESCRIPTIONS,
        series_instance_uid=generate_uid(entropy_srcs=["boneset-seg", name]),
        series_number=100,
        sop_instance_uid=generate_uid(entropy_srcs=["boneset-seg-sop", name]),
        instance_number=1,
        manufacturer="boneset-test",
        manufacturer_model_name="make_segs.py",
        software_versions="1",
        device_serial_number="1",
        **kw,
    )


def remove_frame(seg, frame_index):
    """A copy of a BINARY SEG without frame `frame_index` (0-based)."""
    out = copy.deepcopy(seg)
    n = int(seg.NumberOfFrames)
    frame_px = int(seg.Rows) * int(seg.Columns)
    bits = np.unpackbits(np.frombuffer(seg.PixelData, dtype=np.uint8), bitorder="little")
    bits = bits[: n * frame_px].reshape(n, frame_px)
    bits = np.delete(bits, frame_index, axis=0)
    packed = np.packbits(bits.reshape(-1), bitorder="little")
    if len(packed) % 2:
        packed = np.append(packed, np.uint8(0))
    out.PixelData = packed.tobytes()
    out.NumberOfFrames = n - 1
    del out.PerFrameFunctionalGroupsSequence[frame_index]
    return out


def main():
    out = sys.argv[1]
    os.makedirs(os.path.join(out, "ct"), exist_ok=True)
    ct = ct_series()
    for k, ds in enumerate(ct):
        ds.save_as(os.path.join(out, "ct", f"ct{k:02d}.dcm"), enforce_file_format=True)
    ball, soft, box, expected = masks()
    both = np.stack([ball, box], axis=-1).astype(np.uint8)

    seg = segmentation(ct, both, "BINARY", "binary")
    seg.save_as(os.path.join(out, "binary.dcm"))

    frac = np.stack([soft, box.astype(float)], axis=-1).astype(np.float32)
    fractional = segmentation(ct, frac, "FRACTIONAL", "fractional",
                              fractional_type="PROBABILITY", max_fractional_value=255)
    fractional.save_as(os.path.join(out, "fractional.dcm"))
    # The ball's voxels at probability >= 0.5 as stored (highdicom's own rounding), read back
    # by pydicom: frames of segment 1, stored values of at least half of 255.
    stored = pydicom.dcmread(os.path.join(out, "fractional.dcm"))
    pixels = stored.pixel_array.reshape(int(stored.NumberOfFrames), ROWS, COLS)
    of_ball = [f for f, g in enumerate(stored.PerFrameFunctionalGroupsSequence)
               if g.SegmentIdentificationSequence[0].ReferencedSegmentNumber == 1]
    expected["ball"]["fractional_voxels"] = int((2 * pixels[of_ball].astype(int) >= 255).sum())

    segmentation(ct_series(spacing_between=False), both, "BINARY", "nospacing").save_as(
        os.path.join(out, "nospacing.dcm"))

    grown = box.copy()
    cells = np.argwhere(ball)
    grown[tuple(cells[: len(cells) // 4].T)] = True
    overlap = np.stack([ball, grown], axis=-1).astype(np.uint8)
    segmentation(ct, overlap, "BINARY", "overlap").save_as(os.path.join(out, "overlap.dcm"))

    # The frames of segment 2: the middle one goes.
    seg2 = [f for f, g in enumerate(seg.PerFrameFunctionalGroupsSequence)
            if g.SegmentIdentificationSequence[0].ReferencedSegmentNumber == 2]
    remove_frame(seg, seg2[len(seg2) // 2]).save_as(os.path.join(out, "missing_frame.dcm"))

    noise = np.zeros_like(box)
    noise[8, 30, 60] = noise[8, 31, 60] = noise[8, 30, 61] = True
    segmentation(ct, np.stack([ball, noise], axis=-1).astype(np.uint8), "BINARY", "noise").save_as(
        os.path.join(out, "noise.dcm"))

    expected.update({
        "rows": ROWS, "cols": COLS, "slices": SLICES,
        "spacing": [COL_SPACING, ROW_SPACING, STEP],
        "frames": {"binary": int(seg.NumberOfFrames)},
        "segment2_frames": len(seg2),
        "study": {"study_instance_uid": STUDY_UID, "frame_of_reference_uid": FRAME_UID,
                  "patient_id": PATIENT_ID, "patient_name": PATIENT_NAME,
                  "accession_number": ACCESSION,
                  "study_date": datetime.date(int(STUDY_DATE[:4]), int(STUDY_DATE[4:6]),
                                              int(STUDY_DATE[6:])).isoformat()},
        "series_instance_uid": str(seg.SeriesInstanceUID),
        "sop_instance_uid": str(seg.SOPInstanceUID),
    })
    with open(os.path.join(out, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)


if __name__ == "__main__":
    main()
