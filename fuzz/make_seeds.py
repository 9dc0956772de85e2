#!/usr/bin/env python3
"""Write the small seed inputs of the fuzz targets to fuzz/seeds/<target>/ (committed)."""
import gzip, json, os, struct

HERE = os.path.dirname(os.path.abspath(__file__))
V = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
T = [(0, 2, 1), (0, 3, 2), (4, 5, 6), (4, 6, 7), (0, 1, 5), (0, 5, 4),
     (1, 2, 6), (1, 6, 5), (2, 3, 7), (2, 7, 6), (3, 0, 4), (3, 4, 7)]
S = 20.0
verts = [(x * S, y * S, z * S) for x, y, z in V]


def put(target, name, data):
    d = os.path.join(HERE, "seeds", target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode())


def stl_binary(header=b"boneset seed"):
    out = header.ljust(80, b"\0") + struct.pack("<I", len(T))
    for t in T:
        out += struct.pack("<3f", 0, 0, 0)
        for i in t:
            out += struct.pack("<3f", *verts[i])
        out += b"\0\0"
    return out


def stl_ascii():
    s = "solid box\n"
    for t in T:
        s += " facet normal 0 0 0\n  outer loop\n"
        for i in t:
            s += "   vertex %g %g %g\n" % verts[i]
        s += "  endloop\n endfacet\n"
    return s + "endsolid box\n"


def ply(fmt, quads=False):
    faces = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)] if quads else T
    head = "ply\nformat %s 1.0\ncomment seed\nelement vertex %d\nproperty float x\nproperty float y\nproperty float z\n" \
           "element face %d\nproperty list uchar int vertex_indices\nend_header\n" % (fmt, len(verts), len(faces))
    if fmt == "ascii":
        body = "".join("%g %g %g\n" % v for v in verts) + "".join(
            "%d %s\n" % (len(f), " ".join(map(str, f))) for f in faces)
        return (head + body).encode()
    e = "<" if fmt == "binary_little_endian" else ">"
    body = b"".join(struct.pack(e + "3f", *v) for v in verts)
    body += b"".join(struct.pack(e + "B", len(f)) + struct.pack(e + "%di" % len(f), *f) for f in faces)
    return head.encode() + body


def obj(negative=False):
    s = "# seed\no box\n" + "".join("v %g %g %g\n" % v for v in verts) + "vn 0 0 1\nvt 0 0\n"
    for t in T:
        if negative:
            s += "f %s\n" % " ".join(str(i - len(verts)) for i in t)
        else:
            s += "f %s\n" % " ".join("%d/1/1" % (i + 1) for i in t)
    return s


def loop(o, n=16):
    pts = []
    for i in range(n):
        t = i / n * 4.0
        side, f = int(t), (t - int(t)) * S
        x, y = [(f, 0), (S, f), (S - f, S), (0, S - f)][side]
        pts.append([o[0] + x, o[1] + y, o[2] + S / 2])
    return pts


def manifest(meshes):
    frags = [{"id": "f%d" % i, "mesh": m, "fracture_lines": [{"points": loop([0, 0, 0]), "closed": True}]}
             for i, m in enumerate(meshes)]
    frags[0]["role"] = "shaft"
    return json.dumps({"format": "boneset-case/1", "units": "mm", "parameters": {"b_max": 10},
                       "fragments": frags}, indent=1)


put("stl", "binary.stl", stl_binary())
put("stl", "binary-solid-header.stl", stl_binary(b"solid but binary"))
put("stl", "ascii.stl", stl_ascii())
put("ply", "ascii.ply", ply("ascii"))
put("ply", "ascii-quads.ply", ply("ascii", quads=True))
put("ply", "le.ply", ply("binary_little_endian"))
put("ply", "be.ply", ply("binary_big_endian", quads=True))
put("obj", "plain.obj", obj())
put("obj", "negative.obj", obj(negative=True))
put("manifest", "two.json", manifest(["a.stl", "b.ply"]))
put("manifest", "three.json", manifest(["a.stl", "b.ply", "c.obj"]))
case = manifest(["a.stl", "b.ply", "c.obj"]).encode()
case += b"\n--part a.stl\n" + stl_binary() + b"\n--part b.ply\n" + ply("ascii") + b"\n--part c.obj\n" + obj().encode()
put("case", "three.case", case)
put("case", "two-ascii.case", manifest(["a.stl", "b.ply"]).encode() + b"\n--part a.stl\n" + stl_ascii().encode()
    + b"\n--part b.ply\n" + ply("binary_little_endian"))


def label_grid(n=(10, 8, 6)):
    """Two boxes of labels 1 (4 x 6 x 4 voxels) and 2 (3 x 6 x 4) in a grid of n voxels, i
    fastest: large enough not to be noise at 1 x 1 x 2.5 mm."""
    out = bytearray()
    for k in range(n[2]):
        for j in range(n[1]):
            for i in range(n[0]):
                inside = 1 <= j <= 6 and 1 <= k <= 4
                out.append(1 if inside and 1 <= i <= 4 else 2 if inside and 6 <= i <= 8 else 0)
    return bytes(out)


def nrrd_seed(encoding):
    data = label_grid()
    head = ("NRRD0004\ntype: uint8\ndimension: 3\nsizes: 10 8 6\nspace: left-posterior-superior\n"
            "space directions: (1,0,0) (0,1,0.1) (0,0,2.5)\nspace origin: (-10,5,30)\n"
            "encoding: %s\nSegment0_Name:=shaft\nSegment0_LabelValue:=1\nSegment1_Name:=head\n"
            "Segment1_LabelValue:=2\n\n" % encoding).encode()
    if encoding == "gzip":
        return head + gzip.compress(data, mtime=0)
    if encoding == "ascii":
        return head + " ".join(str(b) for b in data).encode()
    return head + data


def nifti_seed(compress):
    """A NIfTI-1 header (uint8, sform and qform) and the label grid."""
    h = bytearray(352)
    struct.pack_into("<i", h, 0, 348)
    struct.pack_into("<8h", h, 40, 3, 10, 8, 6, 1, 1, 1, 1)
    struct.pack_into("<hh", h, 70, 2, 8)  # datatype uint8, bitpix
    struct.pack_into("<8f", h, 76, 1, 1, 1, 2.5, 1, 1, 1, 1)
    struct.pack_into("<f", h, 108, 352.0)  # vox_offset
    struct.pack_into("<B", h, 123, 2)  # xyzt_units: mm
    struct.pack_into("<hh", h, 252, 1, 1)  # qform_code, sform_code
    struct.pack_into("<6f", h, 256, 0, 0, 0, -10, 5, 30)
    struct.pack_into("<12f", h, 280, 1, 0, 0, -10, 0, 1, 0, 5, 0, 0, 2.5, 30)
    h[344:348] = b"n+1\0"
    data = bytes(h) + label_grid()
    return gzip.compress(data, mtime=0) if compress else data


def seg_seed():
    """A DICOM SEG (BINARY) of the label grid by highdicom over a 6-slice CT made with pydicom
    (needs numpy, pydicom and highdicom; the seed is committed, so only to remake it)."""
    import io
    import highdicom as hd
    import numpy as np
    import pydicom
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.sr.codedict import codes
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    ct = []
    for k in range(6):
        ds = Dataset()
        ds.file_meta = FileMetaDataset()
        ds.file_meta.MediaStorageSOPClassUID = pydicom.uid.CTImageStorage
        ds.file_meta.MediaStorageSOPInstanceUID = generate_uid(entropy_srcs=["seed", str(k)])
        ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID
        ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID
        ds.PatientName, ds.PatientID, ds.PatientBirthDate, ds.PatientSex = "Seed^Fuzz", "S1", "", ""
        ds.StudyInstanceUID, ds.StudyID, ds.AccessionNumber = "1.2.3.4", "1", "A1"
        ds.StudyDate, ds.StudyTime, ds.ReferringPhysicianName = "20260101", "000000", ""
        ds.SeriesInstanceUID, ds.SeriesNumber, ds.Modality = "1.2.3.4.1", 1, "CT"
        ds.Manufacturer, ds.InstanceNumber = "seed", k + 1
        ds.FrameOfReferenceUID, ds.PositionReferenceIndicator = "1.2.3.4.2", ""
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.ImagePositionPatient = [-10, 5, 30 + 2.5 * k]
        ds.PixelSpacing, ds.SliceThickness, ds.SpacingBetweenSlices = [1, 1], 2.5, 2.5
        ds.Rows, ds.Columns, ds.SamplesPerPixel = 8, 10, 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
        ds.PixelData = bytes(160)
        ct.append(ds)
    grid = np.frombuffer(label_grid(), dtype=np.uint8).reshape(6, 8, 10)
    masks = np.stack([grid == 1, grid == 2], axis=-1).astype(np.uint8)
    desc = [hd.seg.SegmentDescription(
        segment_number=n, segment_label=label, segmented_property_category=codes.SCT.Tissue,
        segmented_property_type=codes.SCT.Bone,
        algorithm_type=hd.seg.SegmentAlgorithmTypeValues.MANUAL) for n, label in
        [(1, "shaft"), (2, "head")]]
    seg = hd.seg.Segmentation(
        source_images=ct, pixel_array=masks, segmentation_type="BINARY",
        segment_descriptions=desc, series_instance_uid="1.2.3.4.3", series_number=2,
        sop_instance_uid="1.2.3.4.3.1", instance_number=1, manufacturer="seed",
        manufacturer_model_name="seed", software_versions="1", device_serial_number="1")
    out = io.BytesIO()
    seg.save_as(out)
    return out.getvalue()


put("volume", "raw.nrrd", nrrd_seed("raw"))
put("volume", "gzip.seg.nrrd", nrrd_seed("gzip"))
put("volume", "ascii.nrrd", nrrd_seed("ascii"))
put("volume", "labels.nii", nifti_seed(False))
put("volume", "labels.nii.gz", nifti_seed(True))
put("volume", "binary.seg.dcm", seg_seed())
vcase = json.dumps({"format": "boneset-case/1", "units": "mm", "volume": "v.seg.nrrd"}).encode()
put("case", "volume.case", vcase + b"\n--part v.seg.nrrd\n" + nrrd_seed("gzip"))
