#!/usr/bin/env python3
"""Rewrite a generated volume case (`boneset synth --format volume`: case.json and
labels.nii.gz) in another format with that format's reference library, for the per-format
accuracy rows of tests/volume_reconstruction.rs.

Usage: convert_volume.py CASE_DIR FORMAT OUT_DIR, FORMAT one of
  nrrd  a 3D Slicer segmentation, OUT_DIR/labels.seg.nrrd, written by pynrrd in Slicer's
        left-posterior-superior space with its Segment<N>_* fields (gzip encoding);
  seg   a DICOM Segmentation (BINARY, one frame per slice and segment), OUT_DIR/labels.dcm,
        written by highdicom over a CT series made here with pydicom on the label map's
        grid (OUT_DIR/ct/).
OUT_DIR/case.json is the case's, with `volume` renamed and, for SEG, each fragment's `label`
its segment number (highdicom numbers segments 1..n).

Both formats store DICOM patient coordinates (LPS): the world point x of the NIfTI (RAS) is
diag(-1, -1, 1) x here, so a transform T of the NIfTI case is F T F of these.
Needs numpy, nibabel, pynrrd, pydicom and highdicom.
"""
import json
import os
import sys

import nibabel as nib
import numpy as np

RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


def read_case(case_dir):
    with open(os.path.join(case_dir, "case.json")) as f:
        manifest = json.load(f)
    img = nib.load(os.path.join(case_dir, manifest["volume"]))
    labels = np.asanyarray(img.dataobj).astype(np.uint16)
    return manifest, labels, RAS_TO_LPS @ img.affine


def write_nrrd(manifest, labels, affine, out):
    import nrrd

    header = {
        "type": "unsigned char" if labels.max() < 256 else "unsigned short",
        "dimension": 3,
        "space": "left-posterior-superior",
        "space directions": affine[:3, :3].T,
        "space origin": affine[:3, 3],
        "kinds": ["domain", "domain", "domain"],
        "encoding": "gzip",
    }
    for n, frag in enumerate(manifest["fragments"]):
        header[f"Segment{n}_ID"] = f"Segment_{frag['label']}"
        header[f"Segment{n}_Name"] = frag.get("id", f"label-{frag['label']}")
        header[f"Segment{n}_LabelValue"] = str(frag["label"])
        header[f"Segment{n}_Layer"] = "0"
    name = "labels.seg.nrrd"
    dtype = np.uint8 if labels.max() < 256 else np.uint16
    nrrd.write(os.path.join(out, name), labels.astype(dtype), header,
               custom_field_map={k: "string" for k in header if k.startswith("Segment")})
    manifest["volume"] = name
    return manifest


def ct_series(labels, affine):
    """One CT slice per k (make_segs.py's slices): column index i, row index j, their
    directions and spacings taken from the label map's voxel-to-LPS transform."""
    from make_segs import ct_slice
    from pydicom.uid import generate_uid

    nx, ny, nz = labels.shape
    col_step, row_step = affine[:3, 0], affine[:3, 1]  # along i (a row), along j (a column)
    col_spacing, row_spacing = np.linalg.norm(col_step), np.linalg.norm(row_step)
    row_dir, col_dir = col_step / col_spacing, row_step / row_spacing
    slice_step = float(np.linalg.norm(affine[:3, 2]))
    series_uid = generate_uid(entropy_srcs=["boneset-convert-ct"])
    study = {"study_uid": generate_uid(entropy_srcs=["boneset-convert-study"]),
             "frame_uid": generate_uid(entropy_srcs=["boneset-convert-frame"]),
             "patient_id": "BONESET-CONVERT", "patient_name": "Convert^Volume",
             "accession": "CONVERT1", "study_date": "20261224"}
    return [ct_slice(series_uid, k, row_dir, col_dir, (affine @ [0.0, 0.0, k, 1.0])[:3],
                     [row_spacing, col_spacing], slice_step, (ny, nx), study=study)
            for k in range(nz)]


def write_seg(manifest, labels, affine, out):
    import highdicom as hd
    from pydicom.sr.codedict import codes
    from pydicom.uid import generate_uid

    ct = ct_series(labels, affine)
    os.makedirs(os.path.join(out, "ct"), exist_ok=True)
    for k, ds in enumerate(ct):
        ds.save_as(os.path.join(out, "ct", f"ct{k:04d}.dcm"), enforce_file_format=True)
    frags = manifest["fragments"]
    # highdicom numbers segments 1..n; the fragments keep their ids, their labels follow.
    numbered = np.zeros(labels.shape, dtype=np.uint16)
    descriptions = []
    for n, frag in enumerate(frags, start=1):
        numbered[labels == frag["label"]] = n
        frag["label"] = n
        descriptions.append(hd.seg.SegmentDescription(
            segment_number=n,
            segment_label=frag.get("id", f"segment-{n}"),
            segmented_property_category=codes.SCT.Tissue,
            segmented_property_type=codes.SCT.Bone,
            algorithm_type=hd.seg.SegmentAlgorithmTypeValues.MANUAL,
        ))
    # (frames, rows, columns, segments), frame k the slice k, rows along j, columns along i.
    planes = np.transpose(numbered, (2, 1, 0))
    stack = np.stack([planes == n for n in range(1, len(frags) + 1)], axis=-1)
    seg = hd.seg.Segmentation(
        source_images=ct,
        pixel_array=stack.astype(np.uint8),
        segmentation_type="BINARY",
        segment_descriptions=descriptions,
        series_instance_uid=generate_uid(entropy_srcs=["boneset-convert-seg"]),
        series_number=100,
        sop_instance_uid=generate_uid(entropy_srcs=["boneset-convert-seg-sop"]),
        instance_number=1,
        manufacturer="boneset-test",
        manufacturer_model_name="convert_volume.py",
        software_versions="1",
        device_serial_number="1",
    )
    name = "labels.dcm"
    seg.save_as(os.path.join(out, name))
    manifest["volume"] = name
    return manifest


def main():
    case_dir, fmt, out = sys.argv[1:4]
    os.makedirs(out, exist_ok=True)
    manifest, labels, affine = read_case(case_dir)
    writers = {"nrrd": write_nrrd, "seg": write_seg}
    if fmt not in writers:
        sys.exit(f"format {fmt!r}: one of {', '.join(writers)}")
    manifest = writers[fmt](manifest, labels, affine, out)
    with open(os.path.join(out, "case.json"), "w") as f:
        json.dump(manifest, f, indent=1)


if __name__ == "__main__":
    main()
