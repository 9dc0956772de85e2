//! The case manifest `case.json` (`boneset-case/1`; for clients: docs/integrating.md, "The
//! case format").
//!
//! Parsing is a hand-written serde visitor rather than `#[derive(Deserialize)]` with
//! `deny_unknown_fields`: the same strictness, but every error carries its JSON path
//! (`fragments[2].fracture_lines[0].points[5]`) and the fragment id, and point limits are
//! enforced while streaming, before a huge manifest is held in memory.

use crate::error::{limit_detail, CaseError, LIMIT_ADVICE_CASE};
use crate::limits::{LimitName, Limits, MAX_COORDINATE_MM, MIN_LINE_POINTS};
use crate::study::StudyContext;
use boneset_engine::{Params, Role};
use serde::de::{self, DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::{Deserializer, Serialize};
use serde_json::{Map, Value};
use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::fmt;

/// The `format` tag of a manifest.
pub const CASE_FORMAT: &str = "boneset-case/1";
/// The only accepted `units`.
pub const CASE_UNITS: &str = "mm";
/// The manifest's file name in a case directory.
pub const MANIFEST_FILE: &str = "case.json";
/// Mesh file extensions accepted (compared case-insensitively).
pub const MESH_EXTENSIONS: [&str; 3] = ["stl", "ply", "obj"];
/// Longest accepted `name`, in characters.
pub const MAX_NAME_CHARS: usize = 256;

const TOP_KEYS: &[&str] = &[
    "format",
    "units",
    "case_id",
    "name",
    "fragments",
    "parameters",
    "study",
    "volume",
];
const FRAGMENT_KEYS: &[&str] = &["id", "mesh", "label", "role", "fracture_lines"];
const LINE_KEYS: &[&str] = &["points", "closed"];

/// A parsed and validated `case.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Manifest {
    /// Always [`CASE_FORMAT`].
    pub format: String,
    /// Always [`CASE_UNITS`].
    pub units: String,
    /// Optional client-chosen case id (same rules as fragment ids); when absent the case id is
    /// a content hash, see [`crate::build_case`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub case_id: Option<String>,
    /// Optional free-text label (at most [`MAX_NAME_CHARS`] characters, no control
    /// characters). It may hold patient data: never log it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The labelled volume (file name) whose labels are the fragments, instead of one mesh
    /// per fragment.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub volume: Option<String>,
    /// The fragments, in the manifest's order. In a volume case without `fragments` in
    /// case.json this is empty: every label of the volume is a fragment (see
    /// [`crate::build_case`], whose [`crate::LoadedCase::manifest`] lists them).
    pub fragments: Vec<FragmentSpec>,
    /// Parameter overrides, already checked against the engine's parameters.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub parameters: Option<Map<String, Value>>,
    /// DICOM identifiers of the source CT, when given. Patient data: never log it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub study: Option<StudyContext>,
}

/// One fragment of a manifest: a mesh file, or a label of the case's volume.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FragmentSpec {
    /// Unique id, `[A-Za-z0-9_.-]{1,64}`. Empty for a volume fragment whose case.json gives
    /// none: case assembly names it from the volume's segment name, else `label-<value>`.
    #[serde(skip_serializing_if = "String::is_empty")]
    pub id: String,
    /// File name of the mesh (a plain name ending in .stl, .ply or .obj); `None` in a volume
    /// case.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mesh: Option<String>,
    /// The fragment's voxel value in the case's volume (1-65535); `None` in a mesh case.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub label: Option<u16>,
    /// Anatomical role, when given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub role: Option<Role>,
    /// The fracture lines annotated on the fragment; empty when the manifest gives none and
    /// the engine is to find them on the mesh (a mesh's or a volume label's, in the volume's
    /// world coordinates).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub fracture_lines: Vec<FractureLineSpec>,
}

/// One fracture line of a manifest.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FractureLineSpec {
    /// At least [`MIN_LINE_POINTS`] points `[x, y, z]` in mm, in the mesh's coordinates.
    pub points: Vec<[f64; 3]>,
    /// Whether the line is a loop (default `true`).
    pub closed: bool,
}

impl Manifest {
    /// A manifest with the fixed `format` and `units` and no optional fields.
    pub fn new(fragments: Vec<FragmentSpec>) -> Self {
        Manifest {
            format: CASE_FORMAT.to_string(),
            units: CASE_UNITS.to_string(),
            case_id: None,
            name: None,
            volume: None,
            fragments,
            parameters: None,
            study: None,
        }
    }
}

/// Serialise a manifest as pretty-printed JSON (what the synthetic generator and tests write).
///
/// Fails only on values JSON cannot hold faithfully: a non-finite coordinate, which would
/// otherwise be written as `null`.
pub fn write_manifest(manifest: &Manifest) -> Result<Vec<u8>, CaseError> {
    for (i, f) in manifest.fragments.iter().enumerate() {
        for (j, l) in f.fracture_lines.iter().enumerate() {
            if let Some(k) = l
                .points
                .iter()
                .position(|p| p.iter().any(|c| !c.is_finite()))
            {
                return Err(CaseError::NonFinite {
                    path: format!("fragments[{i}].fracture_lines[{j}].points[{k}]"),
                    fragment: Some(f.id.clone()),
                    reason: "this point cannot be written as JSON".into(),
                });
            }
        }
    }
    let mut out = serde_json::to_vec_pretty(manifest).map_err(|e| CaseError::BadManifest {
        path: String::new(),
        message: format!("cannot serialise the manifest: {e}"),
    })?;
    out.push(b'\n');
    Ok(out)
}

/// Check a fragment or case id: 1-64 characters of `[A-Za-z0-9_.-]`. Returns what is wrong.
pub fn check_id(id: &str) -> Result<(), String> {
    if id.is_empty() {
        return Err("it is empty".into());
    }
    if id.chars().count() > 64 {
        return Err(format!(
            "it has {} characters, at most 64 are allowed",
            id.chars().count()
        ));
    }
    if let Some(c) = id
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-')))
    {
        return Err(format!("it contains {:?}", c));
    }
    Ok(())
}

/// Check a mesh file name: a plain file name (no directories, no `..`, no control characters)
/// with extension .stl, .ply or .obj. Returns what is wrong and what to do.
pub fn check_mesh_name(name: &str) -> Result<(), String> {
    check_plain_name(name, "shaft.stl")?;
    let ext = name.rsplit_once('.').map(|(_, e)| e).unwrap_or("");
    if !MESH_EXTENSIONS.iter().any(|e| e.eq_ignore_ascii_case(ext)) {
        return Err(if ext.is_empty() {
            "has no extension; name the file .stl, .ply or .obj after its format".into()
        } else {
            format!("has the unsupported extension `.{ext}`; supported are .stl, .ply and .obj")
        });
    }
    Ok(())
}

/// Check a volume file name: a plain file name (as for meshes) ending in .nii, .nii.gz,
/// .nrrd (.seg.nrrd included) or .dcm (a DICOM SEG). Returns what is wrong and what to do.
pub fn check_volume_name(name: &str) -> Result<(), String> {
    check_plain_name(name, "fracture.seg.nrrd")?;
    if !crate::volume::is_volume_name(name) {
        return Err(
            "does not end in .nii, .nii.gz, .nrrd or .dcm (a DICOM SEG); name the volume after its format".into(),
        );
    }
    Ok(())
}

/// The case.json of a labelled volume sent alone (`{"format": "boneset-case/1", "units":
/// "mm", "volume": name}`): every label a fragment, named and given roles by the volume's
/// segment names (a DICOM SEG's segment labels), so a SEG alone is a case. The service
/// stores these bytes as the case's manifest, so the case is rebuilt the same way.
pub fn volume_manifest(name: &str) -> Vec<u8> {
    let m = serde_json::json!({"format": CASE_FORMAT, "units": CASE_UNITS, "volume": name});
    let mut out = serde_json::to_vec_pretty(&m).unwrap_or_default();
    out.push(b'\n');
    out
}

/// Check the name of an uploaded part other than the manifest: a mesh or a volume name.
pub fn check_part_name(name: &str) -> Result<(), String> {
    if crate::volume::is_volume_name(name) {
        check_volume_name(name)
    } else {
        check_mesh_name(name)
            .map_err(|e| format!("{e} (or .nii, .nii.gz, .nrrd, .dcm for a labelled volume)"))
    }
}

/// The checks every file name of a case passes; `example` is shown in the advice.
fn check_plain_name(name: &str, example: &str) -> Result<(), String> {
    let plain = format!("give a plain file name such as `{example}`");
    if name.is_empty() {
        return Err(format!("is empty; {plain}"));
    }
    if name.len() > 255 {
        return Err(format!(
            "is {} bytes long, at most 255 are allowed",
            name.len()
        ));
    }
    if name.chars().any(char::is_control) {
        return Err(format!("contains a control character; {plain}"));
    }
    if name.contains(['/', '\\']) {
        return Err(format!(
            "contains a path separator; {plain} (the file must sit beside case.json)"
        ));
    }
    if name.contains(':') {
        return Err(format!("contains `:` (a drive or stream name); {plain}"));
    }
    if name.contains("..") {
        return Err(format!("contains `..`; {plain}"));
    }
    if name.starts_with('.') {
        return Err(format!("starts with `.` (a hidden file); {plain}"));
    }
    if name.trim() != name {
        return Err(format!("starts or ends with white space; {plain}"));
    }
    Ok(())
}

/// Parse and validate `case.json`: syntax, keys, types, ids, mesh names, point counts,
/// limits and parameter overrides. Meshes are not looked at (see [`crate::build_case`]).
pub fn parse_manifest(bytes: &[u8], limits: &Limits) -> Result<Manifest, CaseError> {
    limits.validate()?;
    if bytes.len() as u64 > limits.max_manifest_bytes {
        return Err(CaseError::LimitExceeded {
            limit: LimitName::MaxManifestBytes,
            max: limits.max_manifest_bytes,
            detail: limit_detail(
                format!("a manifest of {} bytes", bytes.len()),
                LimitName::MaxManifestBytes,
                limits.max_manifest_bytes,
                LIMIT_ADVICE_CASE,
            ),
            fragment: None,
            part: None,
            place: String::new(),
        });
    }
    // Editors on Windows like to prepend a BOM; it is not JSON but harmless.
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let ctx = Ctx {
        limits,
        failure: RefCell::new(None),
        at: RefCell::new(None),
        total_points: Cell::new(0),
    };
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let raw = TopSeed { ctx: &ctx }
        .deserialize(&mut de)
        .and_then(|raw| de.end().map(|()| raw));
    match raw {
        Ok(raw) => validate(raw),
        Err(e) => Err(ctx
            .failure
            .take()
            .unwrap_or_else(|| json_error(bytes, ctx.at.take().unwrap_or_default(), &e))),
    }
}

/// Turn serde_json's error into ours, recognising NaN/Infinity (not JSON) and overflowing
/// numbers as the non-finite coordinates they are meant to be.
fn json_error(bytes: &[u8], path: String, e: &serde_json::Error) -> CaseError {
    let msg = e.to_string();
    // serde_json's column (1-based) points at the token it could not parse.
    let at_non_finite_literal = || {
        let line = bytes.split(|&c| c == b'\n').nth(e.line().saturating_sub(1));
        let rest = line.unwrap_or_default();
        let rest = rest.get(e.column().saturating_sub(1)..).unwrap_or_default();
        let rest = rest.strip_prefix(b"-").unwrap_or(rest);
        let head = rest.get(..3).unwrap_or(rest);
        head.eq_ignore_ascii_case(b"nan") || head.eq_ignore_ascii_case(b"inf")
    };
    let non_finite = msg.starts_with("number out of range")
        || (e.classify() == serde_json::error::Category::Syntax && at_non_finite_literal());
    if non_finite {
        return CaseError::NonFinite {
            path,
            fragment: None,
            reason: format!("found a NaN, Infinity or overflowing number ({msg})"),
        };
    }
    let message = match e.classify() {
        serde_json::error::Category::Eof if bytes.iter().all(u8::is_ascii_whitespace) => {
            "the manifest is empty; it must be a JSON object".to_string()
        }
        serde_json::error::Category::Syntax | serde_json::error::Category::Eof => {
            format!("not valid JSON: {msg}")
        }
        _ => msg,
    };
    CaseError::BadManifest { path, message }
}

/// State shared by the visitors: limits, counters and the structured error that aborted the
/// parse (serde's error type cannot carry it).
struct Ctx<'l> {
    limits: &'l Limits,
    failure: RefCell<Option<CaseError>>,
    /// JSON path of the innermost value whose parse failed.
    at: RefCell<Option<String>>,
    total_points: Cell<usize>,
}

impl Ctx<'_> {
    fn fail<E: de::Error>(&self, e: CaseError) -> E {
        *self.failure.borrow_mut() = Some(e);
        E::custom("aborted")
    }

    fn note<'s, E, P: FnOnce() -> String + 's>(&'s self, path: P) -> impl FnOnce(E) -> E + 's {
        move |e| {
            let mut at = self.at.borrow_mut();
            if at.is_none() {
                *at = Some(path());
            }
            e
        }
    }

    fn limit<E: de::Error>(&self, limit: LimitName, max: usize, found: String, path: String) -> E {
        self.fail(CaseError::LimitExceeded {
            limit,
            max: max as u64,
            detail: limit_detail(found, limit, max as u64, LIMIT_ADVICE_CASE),
            fragment: None,
            part: None,
            place: path,
        })
    }
}

/// A scalar where one is expected, or a description of what was found instead.
enum Leaf {
    Str(String),
    Bool(bool),
    Num(f64),
    Null,
    Compound(&'static str),
}

impl Leaf {
    fn describe(&self) -> String {
        match self {
            Leaf::Str(s) => format!("the string {}", quote(s)),
            Leaf::Bool(b) => format!("`{b}`"),
            Leaf::Num(n) => format!("the number {n}"),
            Leaf::Null => "`null`".into(),
            Leaf::Compound(what) => (*what).into(),
        }
    }
}

/// A string quoted for messages, shortened and with control characters escaped.
fn quote(s: &str) -> String {
    let mut out: String = s
        .chars()
        .take(64)
        .collect::<String>()
        .escape_debug()
        .collect();
    if s.chars().count() > 64 {
        out.push('…');
    }
    format!("\"{out}\"")
}

struct LeafSeed;

impl<'de> DeserializeSeed<'de> for LeafSeed {
    type Value = Leaf;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Leaf, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for LeafSeed {
    type Value = Leaf;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a JSON value")
    }
    fn visit_bool<E>(self, v: bool) -> Result<Leaf, E> {
        Ok(Leaf::Bool(v))
    }
    fn visit_i64<E>(self, v: i64) -> Result<Leaf, E> {
        Ok(Leaf::Num(v as f64))
    }
    fn visit_u64<E>(self, v: u64) -> Result<Leaf, E> {
        Ok(Leaf::Num(v as f64))
    }
    fn visit_f64<E>(self, v: f64) -> Result<Leaf, E> {
        Ok(Leaf::Num(v))
    }
    fn visit_str<E>(self, v: &str) -> Result<Leaf, E> {
        Ok(Leaf::Str(v.to_string()))
    }
    fn visit_string<E>(self, v: String) -> Result<Leaf, E> {
        Ok(Leaf::Str(v))
    }
    fn visit_unit<E>(self) -> Result<Leaf, E> {
        Ok(Leaf::Null)
    }
    fn visit_none<E>(self) -> Result<Leaf, E> {
        Ok(Leaf::Null)
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Leaf, A::Error> {
        while seq.next_element::<IgnoredAny>()?.is_some() {}
        Ok(Leaf::Compound("an array"))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Leaf, A::Error> {
        while map.next_entry::<IgnoredAny, IgnoredAny>()?.is_some() {}
        Ok(Leaf::Compound("an object"))
    }
}

/// For values that must be an array or object: the scalar cases become "found ..." results.
macro_rules! scalars_are_wrong {
    ($t:ty) => {
        fn visit_bool<E>(self, _: bool) -> Result<$t, E> {
            Ok(Err("a boolean"))
        }
        fn visit_i64<E>(self, _: i64) -> Result<$t, E> {
            Ok(Err("a number"))
        }
        fn visit_u64<E>(self, _: u64) -> Result<$t, E> {
            Ok(Err("a number"))
        }
        fn visit_f64<E>(self, _: f64) -> Result<$t, E> {
            Ok(Err("a number"))
        }
        fn visit_str<E>(self, _: &str) -> Result<$t, E> {
            Ok(Err("a string"))
        }
        fn visit_unit<E>(self) -> Result<$t, E> {
            Ok(Err("`null`"))
        }
        fn visit_none<E>(self) -> Result<$t, E> {
            Ok(Err("`null`"))
        }
    };
}

/// An object's keys as they came: known values, plus the first unknown and duplicate key.
#[derive(Default)]
struct KeyNotes {
    unknown: Option<String>,
    duplicate: Option<String>,
}

impl KeyNotes {
    fn dup<T>(&mut self, slot: &Option<T>, key: &str) {
        if slot.is_some() && self.duplicate.is_none() {
            self.duplicate = Some(key.to_string());
        }
    }
}

#[derive(Default)]
struct RawTop {
    format: Option<Leaf>,
    units: Option<Leaf>,
    case_id: Option<Leaf>,
    name: Option<Leaf>,
    fragments: Option<Result<Vec<Result<RawFragment, &'static str>>, &'static str>>,
    parameters: Option<Value>,
    study: Option<Value>,
    volume: Option<Leaf>,
    keys: KeyNotes,
}

struct TopSeed<'c, 'l> {
    ctx: &'c Ctx<'l>,
}

impl<'de> DeserializeSeed<'de> for TopSeed<'_, '_> {
    type Value = RawTop;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<RawTop, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for TopSeed<'_, '_> {
    type Value = RawTop;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a JSON object (the case manifest)")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<RawTop, A::Error> {
        let ctx = self.ctx;
        let mut raw = RawTop::default();
        while let Some(key) = map.next_key::<String>().map_err(ctx.note(String::new))? {
            let note = ctx.note(|| key.clone());
            match key.as_str() {
                "format" => {
                    raw.keys.dup(&raw.format, &key);
                    raw.format = Some(map.next_value_seed(LeafSeed).map_err(note)?);
                }
                "units" => {
                    raw.keys.dup(&raw.units, &key);
                    raw.units = Some(map.next_value_seed(LeafSeed).map_err(note)?);
                }
                "case_id" => {
                    raw.keys.dup(&raw.case_id, &key);
                    raw.case_id = Some(map.next_value_seed(LeafSeed).map_err(note)?);
                }
                "name" => {
                    raw.keys.dup(&raw.name, &key);
                    raw.name = Some(map.next_value_seed(LeafSeed).map_err(note)?);
                }
                "fragments" => {
                    raw.keys.dup(&raw.fragments, &key);
                    raw.fragments = Some(map.next_value_seed(FragmentsSeed { ctx }).map_err(note)?);
                }
                "parameters" => {
                    raw.keys.dup(&raw.parameters, &key);
                    raw.parameters = Some(map.next_value::<Value>().map_err(note)?);
                }
                "study" => {
                    raw.keys.dup(&raw.study, &key);
                    raw.study = Some(map.next_value::<Value>().map_err(note)?);
                }
                "volume" => {
                    raw.keys.dup(&raw.volume, &key);
                    raw.volume = Some(map.next_value_seed(LeafSeed).map_err(note)?);
                }
                _ => {
                    if raw.keys.unknown.is_none() {
                        raw.keys.unknown = Some(key.clone());
                    }
                    map.next_value::<IgnoredAny>().map_err(note)?;
                }
            }
        }
        Ok(raw)
    }
    fn visit_seq<A: SeqAccess<'de>>(self, _: A) -> Result<RawTop, A::Error> {
        Err(self.ctx.fail(not_an_object("an array")))
    }
    fn visit_bool<E: de::Error>(self, _: bool) -> Result<RawTop, E> {
        Err(self.ctx.fail(not_an_object("a boolean")))
    }
    fn visit_i64<E: de::Error>(self, _: i64) -> Result<RawTop, E> {
        Err(self.ctx.fail(not_an_object("a number")))
    }
    fn visit_u64<E: de::Error>(self, _: u64) -> Result<RawTop, E> {
        Err(self.ctx.fail(not_an_object("a number")))
    }
    fn visit_f64<E: de::Error>(self, _: f64) -> Result<RawTop, E> {
        Err(self.ctx.fail(not_an_object("a number")))
    }
    fn visit_str<E: de::Error>(self, _: &str) -> Result<RawTop, E> {
        Err(self.ctx.fail(not_an_object("a string")))
    }
    fn visit_unit<E: de::Error>(self) -> Result<RawTop, E> {
        Err(self.ctx.fail(not_an_object("`null`")))
    }
}

fn not_an_object(found: &str) -> CaseError {
    CaseError::BadManifest {
        path: String::new(),
        message: format!("the manifest must be a JSON object, found {found}"),
    }
}

struct FragmentsSeed<'c, 'l> {
    ctx: &'c Ctx<'l>,
}

type FragmentsField = Result<Vec<Result<RawFragment, &'static str>>, &'static str>;

impl<'de> DeserializeSeed<'de> for FragmentsSeed<'_, '_> {
    type Value = FragmentsField;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for FragmentsSeed<'_, '_> {
    type Value = FragmentsField;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of fragments")
    }
    scalars_are_wrong!(FragmentsField);
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<FragmentsField, A::Error> {
        while map.next_entry::<IgnoredAny, IgnoredAny>()?.is_some() {}
        Ok(Err("an object"))
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<FragmentsField, A::Error> {
        let ctx = self.ctx;
        let mut out = Vec::new();
        loop {
            let i = out.len();
            if i == ctx.limits.max_fragments {
                // One more element is an error, but `]` is fine: peek by parsing it.
                if seq
                    .next_element::<IgnoredAny>()
                    .map_err(ctx.note(|| format!("fragments[{i}]")))?
                    .is_some()
                {
                    return Err(ctx.limit(
                        LimitName::MaxFragments,
                        ctx.limits.max_fragments,
                        "more fragments".into(),
                        format!("fragments[{i}]"),
                    ));
                }
                break;
            }
            match seq
                .next_element_seed(FragmentSeed { ctx, i })
                .map_err(ctx.note(|| format!("fragments[{i}]")))?
            {
                Some(f) => out.push(f),
                None => break,
            }
        }
        Ok(Ok(out))
    }
}

#[derive(Default)]
struct RawFragment {
    id: Option<Leaf>,
    mesh: Option<Leaf>,
    label: Option<Leaf>,
    role: Option<Leaf>,
    lines: Option<Result<Vec<Result<RawLine, &'static str>>, &'static str>>,
    keys: KeyNotes,
}

struct FragmentSeed<'c, 'l> {
    ctx: &'c Ctx<'l>,
    i: usize,
}

impl<'de> DeserializeSeed<'de> for FragmentSeed<'_, '_> {
    type Value = Result<RawFragment, &'static str>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for FragmentSeed<'_, '_> {
    type Value = Result<RawFragment, &'static str>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a fragment object")
    }
    scalars_are_wrong!(Result<RawFragment, &'static str>);
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        while seq.next_element::<IgnoredAny>()?.is_some() {}
        Ok(Err("an array"))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let (ctx, i) = (self.ctx, self.i);
        let mut raw = RawFragment::default();
        let here = || format!("fragments[{i}]");
        while let Some(key) = map.next_key::<String>().map_err(ctx.note(here))? {
            let note = ctx.note(|| format!("fragments[{i}].{key}"));
            match key.as_str() {
                "id" => {
                    raw.keys.dup(&raw.id, &key);
                    raw.id = Some(map.next_value_seed(LeafSeed).map_err(note)?);
                }
                "mesh" => {
                    raw.keys.dup(&raw.mesh, &key);
                    raw.mesh = Some(map.next_value_seed(LeafSeed).map_err(note)?);
                }
                "label" => {
                    raw.keys.dup(&raw.label, &key);
                    raw.label = Some(map.next_value_seed(LeafSeed).map_err(note)?);
                }
                "role" => {
                    raw.keys.dup(&raw.role, &key);
                    raw.role = Some(map.next_value_seed(LeafSeed).map_err(note)?);
                }
                "fracture_lines" => {
                    raw.keys.dup(&raw.lines, &key);
                    raw.lines = Some(map.next_value_seed(LinesSeed { ctx, i }).map_err(note)?);
                }
                _ => {
                    if raw.keys.unknown.is_none() {
                        raw.keys.unknown = Some(key.clone());
                    }
                    map.next_value::<IgnoredAny>().map_err(note)?;
                }
            }
        }
        Ok(Ok(raw))
    }
}

type LinesField = Result<Vec<Result<RawLine, &'static str>>, &'static str>;

struct LinesSeed<'c, 'l> {
    ctx: &'c Ctx<'l>,
    i: usize,
}

impl<'de> DeserializeSeed<'de> for LinesSeed<'_, '_> {
    type Value = LinesField;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for LinesSeed<'_, '_> {
    type Value = LinesField;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of fracture lines")
    }
    scalars_are_wrong!(LinesField);
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<LinesField, A::Error> {
        while map.next_entry::<IgnoredAny, IgnoredAny>()?.is_some() {}
        Ok(Err("an object"))
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<LinesField, A::Error> {
        let (ctx, i) = (self.ctx, self.i);
        let mut out = Vec::new();
        loop {
            let j = out.len();
            match seq
                .next_element_seed(LineSeed { ctx, i, j })
                .map_err(ctx.note(|| format!("fragments[{i}].fracture_lines[{j}]")))?
            {
                Some(l) => out.push(l),
                None => break,
            }
        }
        Ok(Ok(out))
    }
}

#[derive(Default)]
struct RawLine {
    points: Option<Result<RawPoints, &'static str>>,
    closed: Option<Leaf>,
    keys: KeyNotes,
}

struct LineSeed<'c, 'l> {
    ctx: &'c Ctx<'l>,
    i: usize,
    j: usize,
}

impl<'de> DeserializeSeed<'de> for LineSeed<'_, '_> {
    type Value = Result<RawLine, &'static str>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for LineSeed<'_, '_> {
    type Value = Result<RawLine, &'static str>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a fracture line object")
    }
    scalars_are_wrong!(Result<RawLine, &'static str>);
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        while seq.next_element::<IgnoredAny>()?.is_some() {}
        Ok(Err("an array"))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let (ctx, i, j) = (self.ctx, self.i, self.j);
        let mut raw = RawLine::default();
        let here = || format!("fragments[{i}].fracture_lines[{j}]");
        while let Some(key) = map.next_key::<String>().map_err(ctx.note(here))? {
            let note = ctx.note(|| format!("fragments[{i}].fracture_lines[{j}].{key}"));
            match key.as_str() {
                "points" => {
                    raw.keys.dup(&raw.points, &key);
                    raw.points = Some(
                        map.next_value_seed(PointsSeed { ctx, i, j })
                            .map_err(note)?,
                    );
                }
                "closed" => {
                    raw.keys.dup(&raw.closed, &key);
                    raw.closed = Some(map.next_value_seed(LeafSeed).map_err(note)?);
                }
                _ => {
                    if raw.keys.unknown.is_none() {
                        raw.keys.unknown = Some(key.clone());
                    }
                    map.next_value::<IgnoredAny>().map_err(note)?;
                }
            }
        }
        Ok(Ok(raw))
    }
}

/// A line's points; the first bad point is remembered (with its index) and later ones are only
/// counted, so the error can name the fragment once its id is known.
struct RawPoints {
    points: Vec<[f64; 3]>,
    count: usize,
    first_bad: Option<(usize, PointProblem)>,
}

enum PointProblem {
    NotArray(&'static str),
    Arity(usize),
    NotNumber(usize, String),
    NonFinite(usize, f64),
}

struct PointsSeed<'c, 'l> {
    ctx: &'c Ctx<'l>,
    i: usize,
    j: usize,
}

impl<'de> DeserializeSeed<'de> for PointsSeed<'_, '_> {
    type Value = Result<RawPoints, &'static str>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for PointsSeed<'_, '_> {
    type Value = Result<RawPoints, &'static str>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of points")
    }
    scalars_are_wrong!(Result<RawPoints, &'static str>);
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        while map.next_entry::<IgnoredAny, IgnoredAny>()?.is_some() {}
        Ok(Err("an object"))
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let (ctx, i, j) = (self.ctx, self.i, self.j);
        let lim = ctx.limits;
        let mut raw = RawPoints {
            points: Vec::new(),
            count: 0,
            first_bad: None,
        };
        loop {
            let k = raw.count;
            let path = || format!("fragments[{i}].fracture_lines[{j}].points[{k}]");
            let Some(p) = seq.next_element_seed(PointSeed).map_err(ctx.note(path))? else {
                break;
            };
            raw.count += 1;
            let total = ctx.total_points.get() + 1;
            ctx.total_points.set(total);
            if raw.count > lim.max_points_per_line {
                return Err(ctx.limit(
                    LimitName::MaxPointsPerLine,
                    lim.max_points_per_line,
                    "more points in one fracture line".into(),
                    path(),
                ));
            }
            if total > lim.max_total_points {
                return Err(ctx.limit(
                    LimitName::MaxTotalPoints,
                    lim.max_total_points,
                    "more fracture line points in the case".into(),
                    path(),
                ));
            }
            match p {
                Ok(p) if raw.first_bad.is_none() => raw.points.push(p),
                Ok(_) => {}
                Err(e) => {
                    if raw.first_bad.is_none() {
                        raw.first_bad = Some((k, e));
                    }
                }
            }
        }
        Ok(Ok(raw))
    }
}

struct PointSeed;

impl<'de> DeserializeSeed<'de> for PointSeed {
    type Value = Result<[f64; 3], PointProblem>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for PointSeed {
    type Value = Result<[f64; 3], PointProblem>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a point [x, y, z]")
    }
    fn visit_bool<E>(self, _: bool) -> Result<Self::Value, E> {
        Ok(Err(PointProblem::NotArray("a boolean")))
    }
    fn visit_i64<E>(self, _: i64) -> Result<Self::Value, E> {
        Ok(Err(PointProblem::NotArray("a number")))
    }
    fn visit_u64<E>(self, _: u64) -> Result<Self::Value, E> {
        Ok(Err(PointProblem::NotArray("a number")))
    }
    fn visit_f64<E>(self, _: f64) -> Result<Self::Value, E> {
        Ok(Err(PointProblem::NotArray("a number")))
    }
    fn visit_str<E>(self, _: &str) -> Result<Self::Value, E> {
        Ok(Err(PointProblem::NotArray("a string")))
    }
    fn visit_unit<E>(self) -> Result<Self::Value, E> {
        Ok(Err(PointProblem::NotArray("`null`")))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        while map.next_entry::<IgnoredAny, IgnoredAny>()?.is_some() {}
        Ok(Err(PointProblem::NotArray("an object")))
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let mut p = [0f64; 3];
        let mut n = 0;
        let mut bad = None;
        while let Some(v) = seq.next_element_seed(LeafSeed)? {
            match v {
                Leaf::Num(x) if n < 3 => {
                    if !x.is_finite() || x.abs() > MAX_COORDINATE_MM {
                        bad.get_or_insert(PointProblem::NonFinite(n, x));
                    }
                    p[n] = x;
                }
                Leaf::Num(_) => {}
                other => {
                    bad.get_or_insert(PointProblem::NotNumber(n, other.describe()));
                }
            }
            n += 1;
        }
        if let Some(b) = bad {
            return Ok(Err(b));
        }
        if n != 3 {
            return Ok(Err(PointProblem::Arity(n)));
        }
        Ok(Ok(p))
    }
}

/// The checks that need a whole object (so the fragment id is known for every message).
fn validate(raw: RawTop) -> Result<Manifest, CaseError> {
    if let Some(key) = raw.keys.duplicate {
        return Err(CaseError::BadManifest {
            path: String::new(),
            message: format!("the key `{key}` appears twice"),
        });
    }
    if let Some(key) = raw.keys.unknown {
        return Err(CaseError::UnknownKey {
            path: String::new(),
            fragment: None,
            key,
            expected: TOP_KEYS,
        });
    }
    let missing = |key: &'static str| CaseError::MissingField {
        path: String::new(),
        fragment: None,
        key,
    };
    let format = match raw.format {
        None => return Err(missing("format")),
        Some(Leaf::Str(s)) if s == CASE_FORMAT => s,
        Some(other) => {
            return Err(CaseError::BadFormat {
                found: other.describe(),
            })
        }
    };
    let units = match raw.units {
        None => return Err(missing("units")),
        Some(Leaf::Str(s)) if s == CASE_UNITS => s,
        Some(other) => {
            return Err(CaseError::BadUnits {
                found: other.describe(),
            })
        }
    };
    let case_id = match raw.case_id {
        None => None,
        Some(Leaf::Str(s)) => {
            check_id(&s).map_err(|reason| CaseError::BadId {
                path: "case_id".into(),
                found: quote(&s),
                reason,
            })?;
            Some(s)
        }
        Some(other) => {
            return Err(CaseError::BadValue {
                path: "case_id".into(),
                fragment: None,
                expected: "a string".into(),
                found: other.describe(),
            })
        }
    };
    let name = match raw.name {
        None => None,
        Some(Leaf::Str(s))
            if s.chars().count() <= MAX_NAME_CHARS && !s.chars().any(char::is_control) =>
        {
            Some(s)
        }
        Some(other) => {
            return Err(CaseError::BadValue {
                path: "name".into(),
                fragment: None,
                expected: format!(
                    "a string of at most {MAX_NAME_CHARS} characters without control characters"
                ),
                found: match other {
                    Leaf::Str(s) => format!("a string of {} characters", s.chars().count()),
                    o => o.describe(),
                },
            })
        }
    };
    let volume = match raw.volume {
        None => None,
        Some(Leaf::Str(s)) => {
            check_volume_name(&s).map_err(|reason| CaseError::BadVolumeName {
                path: "volume".into(),
                found: quote(&s),
                reason,
            })?;
            Some(s)
        }
        Some(other) => {
            return Err(CaseError::BadVolumeName {
                path: "volume".into(),
                found: other.describe(),
                reason: "is not a string; give the volume's file name".into(),
            })
        }
    };
    let raw_fragments = match raw.fragments {
        // A volume alone: every label is a fragment.
        None if volume.is_some() => Vec::new(),
        None => return Err(missing("fragments")),
        Some(Err(found)) => {
            return Err(CaseError::BadValue {
                path: "fragments".into(),
                fragment: None,
                expected: "an array of fragment objects".into(),
                found: found.into(),
            })
        }
        Some(Ok(v)) if v.is_empty() => return Err(CaseError::NoFragments),
        Some(Ok(v)) => v,
    };
    let mut fragments = Vec::with_capacity(raw_fragments.len());
    let mut ids: HashMap<String, usize> = HashMap::new();
    let mut meshes: HashMap<String, String> = HashMap::new();
    let mut labels: HashMap<u16, String> = HashMap::new();
    for (i, rf) in raw_fragments.into_iter().enumerate() {
        let seen = Seen {
            ids: &mut ids,
            meshes: &mut meshes,
            labels: &mut labels,
        };
        fragments.push(validate_fragment(i, rf, volume.is_some(), seen)?);
    }
    let parameters = match raw.parameters {
        None => None,
        Some(Value::Object(m)) => {
            let v = Value::Object(m);
            Params::default()
                .with_overrides(&v)
                .map_err(|message| CaseError::BadParameters { message })?;
            match v {
                Value::Object(m) => Some(m),
                _ => None,
            }
        }
        Some(other) => {
            return Err(CaseError::BadParameters {
                message: format!(
                    "must be a JSON object of parameter overrides, found {}",
                    json_kind(&other)
                ),
            })
        }
    };
    let study = raw.study.map(crate::study::parse_study).transpose()?;
    Ok(Manifest {
        format,
        units,
        case_id,
        name,
        volume,
        fragments,
        parameters,
        study,
    })
}

fn json_kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "`null`",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// What earlier fragments used: ids (to their index), mesh names (lower case) and labels (to
/// their fragment).
struct Seen<'a> {
    ids: &'a mut HashMap<String, usize>,
    meshes: &'a mut HashMap<String, String>,
    labels: &'a mut HashMap<u16, String>,
}

/// One fragment: of a mesh case (`id`, `mesh`), or of a volume case (`label`, optional
/// `id`, no `mesh`).
fn validate_fragment(
    i: usize,
    rf: Result<RawFragment, &'static str>,
    volume: bool,
    seen: Seen<'_>,
) -> Result<FragmentSpec, CaseError> {
    let Seen {
        ids,
        meshes,
        labels,
    } = seen;
    let here = format!("fragments[{i}]");
    let rf = rf.map_err(|found| CaseError::BadValue {
        path: here.clone(),
        fragment: None,
        expected: "a fragment object".into(),
        found: found.into(),
    })?;
    // The id as far as it is usable, so every later message can name the fragment.
    let known = match &rf.id {
        Some(Leaf::Str(s)) if check_id(s).is_ok() => Some(s.clone()),
        _ => None,
    };
    if let Some(key) = rf.keys.duplicate {
        return Err(CaseError::BadManifest {
            path: here,
            message: format!("the key `{key}` appears twice"),
        });
    }
    if let Some(key) = rf.keys.unknown {
        return Err(CaseError::UnknownKey {
            path: here,
            fragment: known,
            key,
            expected: FRAGMENT_KEYS,
        });
    }
    let id = match rf.id {
        // Named from the volume at assembly.
        None if volume => String::new(),
        None => {
            return Err(CaseError::MissingField {
                path: here,
                fragment: None,
                key: "id",
            })
        }
        Some(Leaf::Str(s)) => {
            check_id(&s).map_err(|reason| CaseError::BadId {
                path: format!("{here}.id"),
                found: quote(&s),
                reason,
            })?;
            s
        }
        Some(other) => {
            return Err(CaseError::BadId {
                path: format!("{here}.id"),
                found: other.describe(),
                reason: "it is not a string".into(),
            })
        }
    };
    if let Some(&first) = ids.get(&id) {
        return Err(CaseError::DuplicateId {
            path: format!("{here}.id"),
            id,
            first,
        });
    }
    if !id.is_empty() {
        ids.insert(id.clone(), i);
    }
    let fragment = (!id.is_empty()).then(|| id.clone());
    let label = match (volume, rf.label) {
        (false, None) => None,
        (false, Some(_)) => {
            return Err(CaseError::BadValue {
                path: format!("{here}.label"),
                fragment,
                expected: "no `label` in a case of meshes (a label names a voxel value of the case's `volume`)".into(),
                found: "a `label`".into(),
            })
        }
        (true, None) => {
            return Err(CaseError::MissingField {
                path: here,
                fragment,
                key: "label",
            })
        }
        (true, Some(Leaf::Num(n)))
            if n.fract() == 0.0 && (1.0..=f64::from(crate::volume::MAX_LABEL_VALUE)).contains(&n) =>
        {
            Some(n as u16)
        }
        (true, Some(other)) => {
            return Err(CaseError::BadValue {
                path: format!("{here}.label"),
                fragment,
                expected: format!(
                    "a whole number 1 to {} (the fragment's voxel value in the volume; 0 is the background)",
                    crate::volume::MAX_LABEL_VALUE
                ),
                found: other.describe(),
            })
        }
    };
    if let Some(l) = label {
        if let Some(other) = labels.get(&l) {
            return Err(CaseError::DuplicateLabel {
                path: format!("{here}.label"),
                fragment: if id.is_empty() {
                    format!("label-{l}")
                } else {
                    id
                },
                label: l,
                other: other.clone(),
            });
        }
        labels.insert(
            l,
            if id.is_empty() {
                format!("fragments[{i}]")
            } else {
                id.clone()
            },
        );
    }
    let mesh = match rf.mesh {
        None if volume => None,
        Some(_) if volume => return Err(CaseError::BadValue {
            path: format!("{here}.mesh"),
            fragment,
            expected:
                "no `mesh` in a volume case (its fragments are the volume's labels: give `label`)"
                    .into(),
            found: "a `mesh`".into(),
        }),
        None => {
            return Err(CaseError::MissingField {
                path: here,
                fragment,
                key: "mesh",
            })
        }
        Some(Leaf::Str(s)) => Some(s),
        Some(other) => {
            return Err(CaseError::BadMeshName {
                path: format!("{here}.mesh"),
                fragment,
                found: other.describe(),
                reason: "is not a string; give the mesh's file name".into(),
            })
        }
    };
    if let Some(mesh) = &mesh {
        check_mesh_name(mesh).map_err(|reason| CaseError::BadMeshName {
            path: format!("{here}.mesh"),
            fragment: fragment.clone(),
            found: quote(mesh),
            reason,
        })?;
        if let Some(other) = meshes.get(&mesh.to_lowercase()) {
            return Err(CaseError::DuplicateMesh {
                path: format!("{here}.mesh"),
                fragment: id,
                mesh: mesh.clone(),
                other: other.clone(),
            });
        }
        meshes.insert(mesh.to_lowercase(), id.clone());
    }
    let role = match rf.role {
        None => None,
        Some(Leaf::Str(s)) if s == "shaft" => Some(Role::Shaft),
        Some(Leaf::Str(s)) if s == "head" => Some(Role::Head),
        Some(Leaf::Str(s)) if s == "other" => Some(Role::Other),
        Some(Leaf::Str(s)) if s == "greater_tuberosity" => Some(Role::GreaterTuberosity),
        Some(Leaf::Str(s)) if s == "lesser_tuberosity" => Some(Role::LesserTuberosity),
        Some(other) => return Err(CaseError::BadValue {
            path: format!("{here}.role"),
            fragment,
            expected:
                "one of \"shaft\", \"head\", \"greater_tuberosity\", \"lesser_tuberosity\", \"other\" (or no `role` to let the engine infer it)"
                    .into(),
            found: other.describe(),
        }),
    };
    let lines_path = format!("{here}.fracture_lines");
    let raw_lines = match rf.lines {
        // No annotation: the engine finds the fragment's fracture lines on its mesh.
        None => Vec::new(),
        Some(Err(found)) => {
            return Err(CaseError::BadValue {
                path: lines_path,
                fragment,
                expected: "an array of fracture line objects".into(),
                found: found.into(),
            })
        }
        Some(Ok(v)) if v.is_empty() && !volume => {
            return Err(CaseError::NoFractureLines {
                path: lines_path,
                fragment: id,
            })
        }
        Some(Ok(v)) => v,
    };
    let mut fracture_lines = Vec::with_capacity(raw_lines.len());
    for (j, rl) in raw_lines.into_iter().enumerate() {
        let here = format!("{lines_path}[{j}]");
        let rl = rl.map_err(|found| CaseError::BadValue {
            path: here.clone(),
            fragment: fragment.clone(),
            expected: "a fracture line object {\"points\": [...], \"closed\": true}".into(),
            found: found.into(),
        })?;
        if let Some(key) = rl.keys.duplicate {
            return Err(CaseError::BadManifest {
                path: here,
                message: format!("the key `{key}` appears twice"),
            });
        }
        if let Some(key) = rl.keys.unknown {
            return Err(CaseError::UnknownKey {
                path: here,
                fragment,
                key,
                expected: LINE_KEYS,
            });
        }
        let points = match rl.points {
            None => {
                return Err(CaseError::MissingField {
                    path: here,
                    fragment,
                    key: "points",
                })
            }
            Some(Err(found)) => {
                return Err(CaseError::BadValue {
                    path: format!("{here}.points"),
                    fragment,
                    expected: "an array of points [x, y, z]".into(),
                    found: found.into(),
                })
            }
            Some(Ok(p)) => p,
        };
        if let Some((k, problem)) = points.first_bad {
            let path = format!("{here}.points[{k}]");
            let fragment = fragment.clone();
            return Err(match problem {
                PointProblem::NotArray(found) => CaseError::BadPoint {
                    path,
                    fragment,
                    reason: format!("found {found}"),
                },
                PointProblem::Arity(n) => CaseError::BadPoint {
                    path,
                    fragment,
                    reason: format!("found {n} numbers"),
                },
                PointProblem::NotNumber(a, found) => CaseError::BadPoint {
                    path,
                    fragment,
                    reason: format!("element {a} is {found}"),
                },
                PointProblem::NonFinite(a, v) => CaseError::NonFinite {
                    path,
                    fragment,
                    reason: format!("element {a} is {v}, beyond ±{} mm", MAX_COORDINATE_MM),
                },
            });
        }
        if points.count < MIN_LINE_POINTS {
            return Err(CaseError::TooFewPoints {
                path: format!("{here}.points"),
                fragment: id,
                count: points.count,
                min: MIN_LINE_POINTS,
            });
        }
        let closed = match rl.closed {
            None => true,
            Some(Leaf::Bool(b)) => b,
            Some(other) => {
                return Err(CaseError::BadValue {
                    path: format!("{here}.closed"),
                    fragment,
                    expected: "`true` or `false`".into(),
                    found: other.describe(),
                })
            }
        };
        fracture_lines.push(FractureLineSpec {
            points: points.points,
            closed,
        });
    }
    Ok(FragmentSpec {
        id,
        mesh,
        label,
        role,
        fracture_lines,
    })
}
