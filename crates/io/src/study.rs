//! The optional `study` object of a manifest: the DICOM identifiers of the CT the fragments
//! were segmented from, so results can go back into the source study (see the service's
//! DICOM export). Every field is optional; each is checked against the DICOM value
//! representation it will be written as, so an export never fails on a stored case.
//!
//! These values identify a patient: they are never written to logs, metrics or error
//! messages (a rejected value is described by its length and fault, not repeated).

use crate::json::json_kind;
use serde::Serialize;
use serde_json::Value;

/// Keys of the `study` object.
pub const STUDY_KEYS: &[&str] = &[
    "study_instance_uid",
    "frame_of_reference_uid",
    "patient_id",
    "patient_name",
    "accession_number",
    "study_date",
];

/// DICOM identifiers of the source CT (all optional).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct StudyContext {
    /// Study Instance UID (0020,000D): results go into a new series of this study.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub study_instance_uid: Option<String>,
    /// Frame of Reference UID (0020,0052) of the CT whose coordinates the meshes are in.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frame_of_reference_uid: Option<String>,
    /// Patient ID (0010,0020), LO: at most 64 characters.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub patient_id: Option<String>,
    /// Patient's Name (0010,0010), PN in DICOM form (`Family^Given^Middle^Prefix^Suffix`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub patient_name: Option<String>,
    /// Accession Number (0008,0050), SH: at most 16 characters.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accession_number: Option<String>,
    /// Study Date (0008,0020) as `YYYY-MM-DD` (written to DICOM as `YYYYMMDD`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub study_date: Option<String>,
}

impl StudyContext {
    /// The study date as a DICOM DA (`YYYYMMDD`).
    pub fn study_date_da(&self) -> Option<String> {
        self.study_date.as_ref().map(|d| d.replace('-', ""))
    }
}

/// Check a DICOM UID (PS3.5 9.1): 1-64 characters, dot-separated components of digits, no
/// component empty and none with a leading zero unless it is `0` itself.
pub fn check_uid(uid: &str) -> Result<(), String> {
    if uid.is_empty() {
        return Err("it is empty".into());
    }
    if uid.len() > 64 {
        return Err(format!(
            "it has {} characters, a DICOM UID has at most 64",
            uid.len()
        ));
    }
    for (i, c) in uid.split('.').enumerate() {
        if c.is_empty() {
            return Err(format!(
                "component {} is empty; a UID is digits separated by single dots, e.g. 1.2.840.10008.1.2",
                i + 1
            ));
        }
        if !c.bytes().all(|b| b.is_ascii_digit()) {
            return Err(format!(
                "component {} is not all digits; a UID is digits separated by dots",
                i + 1
            ));
        }
        if c.len() > 1 && c.starts_with('0') {
            return Err(format!(
                "component {} has a leading zero, which DICOM UIDs do not allow",
                i + 1
            ));
        }
    }
    Ok(())
}

/// A DICOM text value of the default character repertoire (ISO-IR 6 plus what a Specific
/// Character Set of ISO_IR 192 allows): no control characters, no backslash (the DICOM value
/// separator), at most `max` characters.
fn check_text(s: &str, max: usize, extra: &str) -> Result<(), String> {
    let n = s.chars().count();
    if n == 0 {
        return Err("it is empty; leave the field out instead".into());
    }
    if n > max {
        return Err(format!("it has {n} characters, at most {max} are allowed"));
    }
    if s.chars().any(char::is_control) {
        return Err("it contains a control character".into());
    }
    if s.contains('\\') {
        return Err("it contains a backslash, which DICOM uses to separate values".into());
    }
    if let Some(c) = s.chars().find(|c| extra.contains(*c)) {
        return Err(format!("it contains {c:?}, which is not allowed here"));
    }
    Ok(())
}

fn check_date(s: &str) -> Result<(), String> {
    let b = s.as_bytes();
    let shape = b.len() == 10
        && b[4] == b'-'
        && b[7] == b'-'
        && b.iter()
            .enumerate()
            .all(|(i, c)| i == 4 || i == 7 || c.is_ascii_digit());
    if !shape {
        return Err("expected a date as YYYY-MM-DD".into());
    }
    let y: u32 = s[0..4].parse().unwrap_or(0);
    let m: u32 = s[5..7].parse().unwrap_or(0);
    let d: u32 = s[8..10].parse().unwrap_or(0);
    let leap = (y.is_multiple_of(4) && !y.is_multiple_of(100)) || y.is_multiple_of(400);
    let days = match m {
        1 | 3 | 5 | 7 | 8 | 10 | 12 => 31,
        4 | 6 | 9 | 11 => 30,
        2 if leap => 29,
        2 => 28,
        _ => return Err(format!("month {m} does not exist; expected YYYY-MM-DD")),
    };
    if y == 0 || d == 0 || d > days {
        return Err("that day does not exist; expected YYYY-MM-DD".into());
    }
    Ok(())
}

/// What is wrong with a `study` value: turned into a [`crate::CaseError`] for a manifest
/// (`unknown_key`, `bad_value`), into a volume error for a DICOM SEG's attributes. Its own
/// type so that this module depends on nothing else of the crate.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum StudyFault {
    /// A key that is not one of [`STUDY_KEYS`].
    UnknownKey {
        /// The key.
        key: String,
    },
    /// A value that is not acceptable (never repeated: it may identify the patient).
    BadValue {
        /// JSON path of the value (`study.patient_id`).
        path: String,
        /// What is allowed.
        expected: String,
        /// What was there, described.
        found: String,
    },
}

impl StudyFault {
    /// The stable code of the manifest error it becomes.
    #[cfg(test)]
    fn kind(&self) -> &'static str {
        match self {
            StudyFault::UnknownKey { .. } => "unknown_key",
            StudyFault::BadValue { .. } => "bad_value",
        }
    }
}

impl std::fmt::Display for StudyFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StudyFault::UnknownKey { key } => write!(
                f,
                "`study` has the unknown key {key:?}; expected one of {}",
                STUDY_KEYS.join(", ")
            ),
            StudyFault::BadValue {
                path,
                expected,
                found,
            } => write!(f, "`{path}`: expected {expected}, found {found}"),
        }
    }
}

/// Validate the `study` value of a manifest (or the study attributes of a DICOM SEG, put in
/// the same shape).
pub(crate) fn parse_study(v: Value) -> Result<StudyContext, StudyFault> {
    let bad = |path: String, expected: String, found: String| StudyFault::BadValue {
        path,
        expected,
        found,
    };
    let Value::Object(map) = v else {
        return Err(bad(
            "study".into(),
            "an object of DICOM identifiers".into(),
            json_kind(&v).into(),
        ));
    };
    if let Some(key) = map.keys().find(|k| !STUDY_KEYS.contains(&k.as_str())) {
        return Err(StudyFault::UnknownKey { key: key.clone() });
    }
    let mut out = StudyContext::default();
    for (key, value) in map {
        let path = format!("study.{key}");
        let Value::String(s) = value else {
            return Err(bad(path, "a string".into(), json_kind(&value).into()));
        };
        // The value itself is never repeated in the message: it may identify the patient.
        let (check, slot, what): (Result<(), String>, &mut Option<String>, &str) =
            match key.as_str() {
                "study_instance_uid" => (check_uid(&s), &mut out.study_instance_uid, "a DICOM UID"),
                "frame_of_reference_uid" => (
                    check_uid(&s),
                    &mut out.frame_of_reference_uid,
                    "a DICOM UID",
                ),
                "patient_id" => (
                    check_text(&s, 64, ""),
                    &mut out.patient_id,
                    "a DICOM LO value (at most 64 characters)",
                ),
                "patient_name" => (
                    check_text(&s, 64, "=").and_then(|()| {
                        if s.matches('^').count() > 4 {
                            Err("it has more than the five `^`-separated components of a DICOM person name".into())
                        } else {
                            Ok(())
                        }
                    }),
                    &mut out.patient_name,
                    "a DICOM person name such as `Doe^Jane` (at most 64 characters)",
                ),
                "accession_number" => (
                    check_text(&s, 16, ""),
                    &mut out.accession_number,
                    "a DICOM SH value (at most 16 characters)",
                ),
                "study_date" => (check_date(&s), &mut out.study_date, "a date YYYY-MM-DD"),
                _ => unreachable!("keys were checked above"),
            };
        check.map_err(|why| bad(path, what.into(), format!("a value where {why}")))?;
        *slot = Some(s);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn uids_follow_the_dicom_grammar() {
        for ok in ["1.2.840.10008.5.1.4.1.1.104.3", "0", "2.25.0", "1.20.3"] {
            assert!(check_uid(ok).is_ok(), "{ok}");
        }
        let long = format!("1.{}", "2".repeat(63));
        for bad in ["", "1..2", "1.02", ".1", "1.", "1.2a", &long, "1.2 "] {
            assert!(check_uid(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn study_values_are_checked_without_repeating_them() {
        let ok = parse_study(json!({
            "study_instance_uid": "1.2.3.4", "patient_name": "Doe^Jane",
            "study_date": "2024-02-29", "accession_number": "A123"
        }))
        .unwrap();
        assert_eq!(ok.study_date_da().as_deref(), Some("20240229"));
        for (v, field) in [
            (
                json!({"study_instance_uid": "1.02"}),
                "study.study_instance_uid",
            ),
            (
                json!({"patient_name": "Secret\\Name"}),
                "study.patient_name",
            ),
            (
                json!({"accession_number": "SECRET-ACCESSION-1"}),
                "study.accession_number",
            ),
            (json!({"study_date": "2023-02-29"}), "study.study_date"),
            (json!({"patient_id": 7}), "study.patient_id"),
        ] {
            let e = parse_study(v).unwrap_err();
            let msg = e.to_string();
            assert!(msg.contains(field), "{msg}");
            assert!(!msg.contains("Secret") && !msg.contains("SECRET"), "{msg}");
        }
        assert_eq!(
            parse_study(json!({"patient_age": "1"})).unwrap_err().kind(),
            "unknown_key"
        );
    }
}
