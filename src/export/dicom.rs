//! DICOM export of one solution: one Encapsulated STL instance (SOP Class
//! 1.2.840.10008.5.1.4.1.1.104.3, modality `M3D`, PS3.3 A.85.1) per fragment, its mesh moved
//! into its reconstructed pose. The reference fragment's transform is the identity, so the
//! poses are in the coordinates of the uploaded meshes, i.e. of the CT they were segmented
//! from, and the instances carry that CT's Frame of Reference UID when the case gave it.
//!
//! All instances of a solution form a new series; with the case's study context it is a
//! series of the source study (and carries its patient identifiers), without it a new study
//! with a generated UID and empty patient attributes. Written with dicom-rs
//! (`dicom-object`), not by hand.
//!
//! UIDs are derived from the job id, the rank and the fragment (UUID-derived `2.25.` UIDs,
//! PS3.5 B.2, from a name-based RFC 9562 version 8 UUID), so the same solution always gives
//! the same instances: an export served twice is byte for byte the same, and a STOW-RS push
//! retried after a lost answer stores the same SOP Instances again instead of duplicates.

use boneset_engine::{Mesh, Solution, Warning};
use boneset_io::{MeshFormat, StudyContext};
use dicom_core::value::{DataSetSequence, PrimitiveValue};
use dicom_core::{dicom_value, DataElement, Length, Tag, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::meta::FileMetaTableBuilder;
use dicom_object::InMemDicomObject;
use sha2::{Digest, Sha256};

/// SOP Class UID of Encapsulated STL Storage.
pub const ENCAPSULATED_STL: &str = uids::ENCAPSULATED_STL_STORAGE;
/// The media type of one DICOM instance (PS3.18).
pub const APPLICATION_DICOM: &str = "application/dicom";
/// Series Number of a solution's series: this plus the rank (high, so it does not collide
/// with the scanner's own series in the source study).
pub const SERIES_NUMBER_BASE: u32 = 9000;

/// The Implementation Class UID written into every file's meta header: a UUID-derived UID
/// fixed for boneset (derived like the instance UIDs, from the name below).
pub fn implementation_class_uid() -> String {
    derived_uid(&["boneset implementation class"])
}

/// One fragment to export.
pub struct DicomFragment<'a> {
    /// Fragment id.
    pub id: &'a str,
    /// Its mesh, in uploaded (CT) coordinates.
    pub mesh: &'a Mesh,
    /// Row-major rigid transform into the reconstructed pose.
    pub transform: [[f64; 4]; 4],
}

/// What the series is about.
pub struct SeriesInfo<'a> {
    /// The job id (UIDs are derived from it).
    pub job_id: &'a str,
    /// The solution.
    pub solution: &'a Solution,
    /// Warnings about the whole reconstruction (shown with the solution's own).
    pub result_warnings: &'a [Warning],
    /// The case's DICOM identifiers, when it had any.
    pub study: Option<&'a StudyContext>,
    /// When the job finished, ms since the epoch (the instances' content date and time).
    pub finished_at_ms: i64,
}

/// One written instance.
#[derive(Debug, Clone, PartialEq)]
pub struct DicomInstance {
    /// Its SOP Instance UID.
    pub sop_instance_uid: String,
    /// The fragment it shows.
    pub fragment: String,
    /// The DICOM Part 10 file (preamble, meta header, data set).
    pub bytes: Vec<u8>,
}

/// The instances of one solution's series.
#[derive(Debug, Clone, PartialEq)]
pub struct DicomSeries {
    /// Study Instance UID (the source study's, or a generated one).
    pub study_instance_uid: String,
    /// The new series.
    pub series_instance_uid: String,
    /// One instance per fragment, in the order given.
    pub instances: Vec<DicomInstance>,
}

/// A `2.25.` UID from a name-based UUID (version 8, RFC 9562) of the SHA-256 of `parts`.
pub fn derived_uid(parts: &[&str]) -> String {
    let mut h = Sha256::new();
    for p in parts {
        h.update((p.len() as u64).to_le_bytes());
        h.update(p.as_bytes());
    }
    let d = h.finalize();
    let mut b = [0u8; 16];
    b.copy_from_slice(&d[..16]);
    b[6] = (b[6] & 0x0f) | 0x80; // version 8
    b[8] = (b[8] & 0x3f) | 0x80; // RFC 9562 variant
    format!("2.25.{}", u128::from_be_bytes(b))
}

/// A Content Label (CS: upper-case letters, digits, space and underscore, at most 16) for a
/// fragment id, unique within the series (a suffix of its position when the short form of
/// two ids would collide).
fn content_label(id: &str, index: usize, taken: &mut Vec<String>) -> String {
    let mut s: String = id
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_uppercase()
            } else {
                '_'
            }
        })
        .take(16)
        .collect();
    if taken.contains(&s) {
        let suffix = format!("_{}", index + 1);
        s.truncate(16 - suffix.len());
        s.push_str(&suffix);
    }
    taken.push(s.clone());
    s
}

/// Series Description (LO, at most 64 characters): rank, frem and the warnings' codes, as
/// many codes as fit and the count of the rest.
pub fn series_description(solution: &Solution, result_warnings: &[Warning]) -> String {
    let mut codes: Vec<&str> = Vec::new();
    for w in result_warnings.iter().chain(&solution.warnings) {
        if !codes.contains(&w.code.as_str()) {
            codes.push(w.code.as_str());
        }
    }
    let head = format!(
        "boneset rank {} frem {:.2} mm",
        solution.rank, solution.frem
    );
    if codes.is_empty() {
        return format!("{head}, no warnings");
    }
    let mut out = format!("{head}, warn");
    for (i, c) in codes.iter().enumerate() {
        let rest = codes.len() - i - 1;
        let more = if rest > 0 {
            format!(" +{rest}")
        } else {
            String::new()
        };
        let sep = if i == 0 { " " } else { "," };
        if out.len() + sep.len() + c.len() + more.len() > 64 {
            out.push_str(&format!(" +{}", codes.len() - i));
            break;
        }
        out.push_str(sep);
        out.push_str(c);
    }
    out.truncate(64);
    out
}

fn dicom_date_time(ms: i64) -> (String, String) {
    let t = time::OffsetDateTime::from_unix_timestamp(ms.div_euclid(1000))
        .unwrap_or(time::OffsetDateTime::UNIX_EPOCH);
    (
        format!("{:04}{:02}{:02}", t.year(), t.month() as u8, t.day()),
        format!("{:02}{:02}{:02}", t.hour(), t.minute(), t.second()),
    )
}

fn moved(mesh: &Mesh, m: &[[f64; 4]; 4]) -> Mesh {
    let vertices = mesh
        .vertices
        .iter()
        .map(|p| {
            let r = |i: usize| m[i][0] * p.x + m[i][1] * p.y + m[i][2] * p.z + m[i][3];
            nalgebra::Point3::new(r(0), r(1), r(2))
        })
        .collect();
    Mesh {
        vertices,
        triangles: mesh.triangles.clone(),
    }
}

fn put_str(o: &mut InMemDicomObject, tag: Tag, vr: VR, v: &str) {
    o.put(DataElement::new(tag, vr, PrimitiveValue::from(v)));
}

fn put_empty(o: &mut InMemDicomObject, tag: Tag, vr: VR) {
    o.put(DataElement::new(tag, vr, PrimitiveValue::Empty));
}

fn code_item(value: &str, scheme: &str, meaning: &str) -> InMemDicomObject {
    let mut item = InMemDicomObject::new_empty();
    put_str(&mut item, tags::CODE_VALUE, VR::SH, value);
    put_str(&mut item, tags::CODING_SCHEME_DESIGNATOR, VR::SH, scheme);
    put_str(&mut item, tags::CODE_MEANING, VR::LO, meaning);
    item
}

/// The identifiers and texts every instance of one solution's series shares, worked out once
/// so each instance is written from the same values.
struct SeriesContext {
    rank: String,
    study: StudyContext,
    study_uid: String,
    series_uid: String,
    frame_uid: String,
    description: String,
    date: String,
    time: String,
}

/// Derives the series-wide UIDs, description and dates: the source study's where the case gave
/// them, otherwise generated from the job id so a second export gives the same ones.
fn series_context(info: &SeriesInfo<'_>) -> SeriesContext {
    let rank = info.solution.rank.to_string();
    let study = info.study.cloned().unwrap_or_default();
    let study_uid = study
        .study_instance_uid
        .clone()
        .unwrap_or_else(|| derived_uid(&["study", info.job_id]));
    let series_uid = derived_uid(&["series", info.job_id, &rank]);
    let frame_uid = study
        .frame_of_reference_uid
        .clone()
        .unwrap_or_else(|| derived_uid(&["frame", info.job_id]));
    let description = series_description(info.solution, info.result_warnings);
    let (date, time) = dicom_date_time(info.finished_at_ms);
    SeriesContext {
        rank,
        study,
        study_uid,
        series_uid,
        frame_uid,
        description,
        date,
        time,
    }
}

/// Write the series of one solution.
pub fn solution_series(
    info: &SeriesInfo<'_>,
    fragments: &[DicomFragment<'_>],
) -> Result<DicomSeries, String> {
    let ctx = series_context(info);
    let mut labels = Vec::new();
    let mut instances = Vec::with_capacity(fragments.len());
    for (i, f) in fragments.iter().enumerate() {
        instances.push(fragment_instance(info, &ctx, i, f, &mut labels)?);
    }
    Ok(DicomSeries {
        study_instance_uid: ctx.study_uid,
        series_instance_uid: ctx.series_uid,
        instances,
    })
}

/// One fragment's instance: its mesh moved into the pose as binary STL, wrapped in the
/// Encapsulated STL data set and written as a Part 10 file. `labels` keeps the Content Labels
/// unique across the series.
fn fragment_instance(
    info: &SeriesInfo<'_>,
    ctx: &SeriesContext,
    index: usize,
    f: &DicomFragment<'_>,
    labels: &mut Vec<String>,
) -> Result<DicomInstance, String> {
    let sop_uid = derived_uid(&["instance", info.job_id, &ctx.rank, f.id]);
    let stl = boneset_io::encode_mesh(&moved(f.mesh, &f.transform), MeshFormat::StlBinary)
        .map_err(|e| format!("fragment `{}`: {e}", f.id))?;
    let stl_len = u32::try_from(stl.len())
        .map_err(|_| format!("fragment `{}`: the STL exceeds 4 GiB", f.id))?;
    let mut o = InMemDicomObject::new_empty();
    put_sop_common(&mut o, ctx, &sop_uid);
    put_patient_and_study(&mut o, ctx);
    put_series_and_equipment(&mut o, info, ctx);
    let label = content_label(f.id, index, labels);
    put_document_description(&mut o, info, ctx, index, f.id, &label);
    put_stl(&mut o, stl, stl_len);
    let bytes = part10_bytes(o, f.id)?;
    Ok(DicomInstance {
        sop_instance_uid: sop_uid,
        fragment: f.id.to_string(),
        bytes,
    })
}

/// The SOP Common module, UTF-8 so patient names with any letters are written as given.
fn put_sop_common(o: &mut InMemDicomObject, ctx: &SeriesContext, sop_uid: &str) {
    put_str(o, tags::SPECIFIC_CHARACTER_SET, VR::CS, "ISO_IR 192");
    put_str(o, tags::SOP_CLASS_UID, VR::UI, ENCAPSULATED_STL);
    put_str(o, tags::SOP_INSTANCE_UID, VR::UI, sop_uid);
    put_str(o, tags::INSTANCE_CREATION_DATE, VR::DA, &ctx.date);
    put_str(o, tags::INSTANCE_CREATION_TIME, VR::TM, &ctx.time);
}

/// The Patient and General Study modules: the source study's identifiers when the case gave
/// them, the type 2 attributes present but empty when not.
fn put_patient_and_study(o: &mut InMemDicomObject, ctx: &SeriesContext) {
    let study = &ctx.study;
    match &study.patient_name {
        Some(n) => put_str(o, tags::PATIENT_NAME, VR::PN, n),
        None => put_empty(o, tags::PATIENT_NAME, VR::PN),
    }
    match &study.patient_id {
        Some(n) => put_str(o, tags::PATIENT_ID, VR::LO, n),
        None => put_empty(o, tags::PATIENT_ID, VR::LO),
    }
    put_empty(o, tags::PATIENT_BIRTH_DATE, VR::DA);
    put_empty(o, tags::PATIENT_SEX, VR::CS);
    put_str(o, tags::STUDY_INSTANCE_UID, VR::UI, &ctx.study_uid);
    match study.study_date_da() {
        Some(d) => put_str(o, tags::STUDY_DATE, VR::DA, &d),
        None => put_empty(o, tags::STUDY_DATE, VR::DA),
    }
    put_empty(o, tags::STUDY_TIME, VR::TM);
    put_empty(o, tags::REFERRING_PHYSICIAN_NAME, VR::PN);
    put_empty(o, tags::STUDY_ID, VR::SH);
    match &study.accession_number {
        Some(a) => put_str(o, tags::ACCESSION_NUMBER, VR::SH, a),
        None => put_empty(o, tags::ACCESSION_NUMBER, VR::SH),
    }
}

/// The series, equipment, frame of reference and 3D model modules, the same for every
/// instance of the series.
fn put_series_and_equipment(o: &mut InMemDicomObject, info: &SeriesInfo<'_>, ctx: &SeriesContext) {
    // Encapsulated Document Series.
    put_str(o, tags::MODALITY, VR::CS, "M3D");
    put_str(o, tags::SERIES_INSTANCE_UID, VR::UI, &ctx.series_uid);
    o.put(DataElement::new(
        tags::SERIES_NUMBER,
        VR::IS,
        PrimitiveValue::from((SERIES_NUMBER_BASE + info.solution.rank as u32).to_string()),
    ));
    put_str(o, tags::SERIES_DESCRIPTION, VR::LO, &ctx.description);
    // General and Enhanced General Equipment.
    put_str(o, tags::MANUFACTURER, VR::LO, "boneset");
    put_str(
        o,
        tags::MANUFACTURER_MODEL_NAME,
        VR::LO,
        "boneset fracture reconstruction",
    );
    put_str(o, tags::DEVICE_SERIAL_NUMBER, VR::LO, "0");
    put_str(
        o,
        tags::SOFTWARE_VERSIONS,
        VR::LO,
        env!("CARGO_PKG_VERSION"),
    );
    // Frame of Reference: the CT's, since the poses are in its coordinates.
    put_str(o, tags::FRAME_OF_REFERENCE_UID, VR::UI, &ctx.frame_uid);
    put_empty(o, tags::POSITION_REFERENCE_INDICATOR, VR::LO);
    // Manufacturing 3D Model: the STL's unit.
    o.put(DataElement::new(
        tags::MEASUREMENT_UNITS_CODE_SEQUENCE,
        VR::SQ,
        DataSetSequence::new(vec![code_item("mm", "UCUM", "mm")], Length::UNDEFINED),
    ));
}

/// The Encapsulated Document module's descriptive attributes: what tells this instance's
/// fragment apart from the others of the series.
fn put_document_description(
    o: &mut InMemDicomObject,
    info: &SeriesInfo<'_>,
    ctx: &SeriesContext,
    index: usize,
    fragment: &str,
    label: &str,
) {
    o.put(DataElement::new(
        tags::INSTANCE_NUMBER,
        VR::IS,
        PrimitiveValue::from((index + 1).to_string()),
    ));
    put_str(o, tags::CONTENT_DATE, VR::DA, &ctx.date);
    put_str(o, tags::CONTENT_TIME, VR::TM, &ctx.time);
    put_empty(o, tags::ACQUISITION_DATE_TIME, VR::DT);
    put_str(o, tags::BURNED_IN_ANNOTATION, VR::CS, "NO");
    // Content Label is not in the Encapsulated STL IOD (dciodvfy: a Standard Extended
    // SOP Class); kept because a PACS shows it and it names the fragment in 16 characters.
    put_str(o, tags::CONTENT_LABEL, VR::CS, label);
    put_str(
        o,
        tags::CONTENT_DESCRIPTION,
        VR::LO,
        &format!("fragment {fragment} in its reduced pose")
            .chars()
            .take(64)
            .collect::<String>(),
    );
    put_str(
        o,
        tags::DOCUMENT_TITLE,
        VR::ST,
        &format!(
            "Fragment {fragment} (boneset job {}, rank {})",
            info.job_id, ctx.rank
        ),
    );
    o.put(DataElement::new(
        tags::CONCEPT_NAME_CODE_SEQUENCE,
        VR::SQ,
        DataSetSequence::<InMemDicomObject>::empty(),
    ));
    put_str(
        o,
        tags::MIME_TYPE_OF_ENCAPSULATED_DOCUMENT,
        VR::LO,
        "model/stl",
    );
}

/// The encapsulated STL and its length (the length before any padding to an even size).
fn put_stl(o: &mut InMemDicomObject, stl: Vec<u8>, stl_len: u32) {
    o.put(DataElement::new(
        tags::ENCAPSULATED_DOCUMENT_LENGTH,
        VR::UL,
        dicom_value!(U32, [stl_len]),
    ));
    o.put(DataElement::new(
        tags::ENCAPSULATED_DOCUMENT,
        VR::OB,
        PrimitiveValue::from(stl),
    ));
}

/// The data set as a Part 10 file (preamble and meta header naming boneset), so a PACS or a
/// viewer can read it on its own.
fn part10_bytes(o: InMemDicomObject, fragment: &str) -> Result<Vec<u8>, String> {
    let version = env!("CARGO_PKG_VERSION");
    let file = o
        .with_meta(
            FileMetaTableBuilder::new()
                .transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN)
                .implementation_class_uid(implementation_class_uid())
                .implementation_version_name(
                    format!("BONESET_{}", version.replace('.', "_"))
                        .chars()
                        .take(16)
                        .collect::<String>(),
                ),
        )
        .map_err(|e| format!("DICOM meta header: {e}"))?;
    let mut bytes = Vec::new();
    file.write_all(&mut bytes)
        .map_err(|e| format!("writing the DICOM instance of `{fragment}`: {e}"))?;
    Ok(bytes)
}

/// The instances as one `multipart/related; type="application/dicom"` body (PS3.18, the
/// body of a WADO-RS answer and of a STOW-RS request); returns (content type, body).
pub fn multipart_related(series: &DicomSeries) -> (String, Vec<u8>) {
    // A boundary from the content's hash: stable for the same series, and checked not to
    // occur in any part (it never will in practice, but a collision would corrupt the body).
    let mut h = Sha256::new();
    for i in &series.instances {
        h.update(&i.bytes);
    }
    let mut boundary = format!("boneset-{}", hex::encode(&h.finalize()[..16]));
    while series.instances.iter().any(|i| {
        i.bytes
            .windows(boundary.len())
            .any(|w| w == boundary.as_bytes())
    }) {
        boundary.push('x');
    }
    let mut body = Vec::new();
    for i in &series.instances {
        body.extend_from_slice(
            format!("--{boundary}\r\nContent-Type: {APPLICATION_DICOM}\r\n\r\n").as_bytes(),
        );
        body.extend_from_slice(&i.bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (
        format!("multipart/related; type=\"{APPLICATION_DICOM}\"; boundary={boundary}"),
        body,
    )
}

/// The instances as a zip archive (stored, not deflated: a fragment's binary STL of float
/// coordinates shrinks little, and this keeps the zip crate without compression backends),
/// one `<fragment>.dcm` per instance.
pub fn zip(series: &DicomSeries) -> Result<Vec<u8>, String> {
    use std::io::Write;
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        // A fixed time keeps the archive identical for the same series (strong ETag).
        .last_modified_time(zip::DateTime::default());
    for i in &series.instances {
        w.start_file(format!("{}.dcm", i.fragment), opts)
            .map_err(|e| e.to_string())?;
        w.write_all(&i.bytes).map_err(|e| e.to_string())?;
    }
    Ok(w.finish().map_err(|e| e.to_string())?.into_inner())
}

/// Why a job's series could not be written.
#[derive(Debug)]
pub enum LoadError {
    /// No solution of that rank: (rank asked, number of solutions).
    NoSuchRank(String, usize),
    /// The case is gone (deleted after the job).
    CaseGone,
    /// The store failed.
    Store(crate::store::StoreError),
    /// The stored case or result does not parse, or writing failed (a bug: logged).
    Internal(String),
}

impl From<crate::store::StoreError> for LoadError {
    fn from(e: crate::store::StoreError) -> Self {
        LoadError::Store(e)
    }
}

/// Read a succeeded job's result and case from the store and write the series of the
/// solution of `rank` (the CPU part off the async threads).
pub async fn load_series(
    store: &dyn crate::store::JobStore,
    limits: &boneset_io::Limits,
    job: &crate::store::JobRecord,
    rank: &str,
) -> Result<DicomSeries, LoadError> {
    let r = store
        .get_result(&job.tenant, &job.id)
        .await?
        .ok_or_else(|| LoadError::Internal("succeeded job without a result".into()))?;
    let result: boneset_engine::Reconstruction = serde_json::from_str(&r.body)
        .map_err(|e| LoadError::Internal(format!("stored result does not parse: {e}")))?;
    let solution = rank
        .parse::<usize>()
        .ok()
        .and_then(|n| result.solutions.iter().find(|s| s.rank == n).cloned())
        .ok_or_else(|| LoadError::NoSuchRank(rank.to_string(), result.solutions.len()))?;
    let case = store
        .get_case(&job.tenant, &job.case_id)
        .await?
        .ok_or(LoadError::CaseGone)?;
    let bytes = store.read_case(&case).await?;
    let limits = *limits;
    let job_id = job.id.clone();
    let finished = job.finished_at.unwrap_or(job.created_at);
    tokio::task::spawn_blocking(move || {
        let loaded = boneset_io::build_case(&bytes.manifest, &bytes.files, &limits)
            .map_err(|e| LoadError::Internal(format!("stored case does not parse: {e}")))?;
        let frags: Vec<DicomFragment> = loaded
            .case
            .fragments
            .iter()
            .filter_map(|f| {
                solution.transforms.get(&f.id).map(|t| DicomFragment {
                    id: &f.id,
                    mesh: &f.mesh,
                    transform: *t,
                })
            })
            .collect();
        let info = SeriesInfo {
            job_id: &job_id,
            solution: &solution,
            result_warnings: &result.warnings,
            study: loaded.manifest.study.as_ref(),
            finished_at_ms: finished,
        };
        solution_series(&info, &frags).map_err(LoadError::Internal)
    })
    .await
    .map_err(|e| LoadError::Internal(format!("DICOM export task: {e}")))?
}

#[cfg(test)]
mod tests {
    use super::*;
    use boneset_engine::WarningCode;
    use std::collections::BTreeMap;

    fn solution(warnings: &[WarningCode]) -> Solution {
        // Through JSON, as a stored result is read: the fields a test does not care about
        // take their defaults.
        serde_json::from_value(serde_json::json!({
            "rank": 1,
            "frem": 0.4242,
            "transforms": BTreeMap::<String, [[f64; 4]; 4]>::new(),
            "merge_tree": "",
            "warnings": warnings
                .iter()
                .map(|c| serde_json::json!({"code": c, "message": "m"}))
                .collect::<Vec<_>>(),
            "confidence": 1.0,
            "unmatched_line_mm": {},
        }))
        .expect("a solution")
    }

    #[test]
    fn derived_uids_are_valid_stable_and_distinct() {
        let a = derived_uid(&["instance", "job_1", "1", "head"]);
        assert_eq!(a, derived_uid(&["instance", "job_1", "1", "head"]));
        assert_ne!(a, derived_uid(&["instance", "job_1", "2", "head"]));
        // Length-prefixed parts: ("ab","c") and ("a","bc") differ.
        assert_ne!(derived_uid(&["ab", "c"]), derived_uid(&["a", "bc"]));
        boneset_io::check_uid(&a).unwrap();
        assert!(a.starts_with("2.25.") && a.len() <= 64);
    }

    #[test]
    fn series_description_fits_lo() {
        let s = solution(&[]);
        assert_eq!(
            series_description(&s, &[]),
            "boneset rank 1 frem 0.42 mm, no warnings"
        );
        let many = solution(&[
            WarningCode::IncompleteReconstruction,
            WarningCode::AmbiguousSolution,
            WarningCode::LowMargin,
            WarningCode::RoleInferred,
        ]);
        let d = series_description(&many, &[Warning::new(WarningCode::LowMargin, "x")]);
        assert!(d.len() <= 64, "{d}");
        assert!(d.contains("low_margin") && d.contains('+'), "{d}");
    }

    #[test]
    fn content_labels_are_cs_and_unique() {
        let mut taken = Vec::new();
        assert_eq!(content_label("head", 0, &mut taken), "HEAD");
        assert_eq!(
            content_label("tuberosity.major-1", 1, &mut taken),
            "TUBEROSITY_MAJOR"
        );
        assert_eq!(
            content_label("tuberosity.major-2", 2, &mut taken),
            "TUBEROSITY_MAJ_3"
        );
    }
}
