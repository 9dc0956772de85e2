//! `case.json` parsing: every rejection, with its kind, path and fragment.

use boneset_engine::Role;
use boneset_io::{parse_manifest, write_manifest, CaseError, LimitName, Limits, Manifest};
use serde_json::{json, Value};

fn line(n: usize) -> Value {
    let pts: Vec<Value> = (0..n).map(|k| json!([k as f64, 1.5, -2])).collect();
    json!({ "points": pts })
}

fn valid() -> Value {
    json!({
        "format": "boneset-case/1",
        "units": "mm",
        "fragments": [
            { "id": "shaft", "mesh": "shaft.stl", "role": "shaft", "fracture_lines": [line(12)] },
            { "id": "head", "mesh": "head.PLY", "fracture_lines": [line(10), { "points": line(11)["points"], "closed": false }] },
            { "id": "gt.1", "mesh": "gt-1.obj", "role": "other", "fracture_lines": [line(10)] }
        ],
        "parameters": { "b_max": 7 }
    })
}

fn parse(v: &Value) -> Result<Manifest, CaseError> {
    parse_manifest(v.to_string().as_bytes(), &Limits::default())
}

/// Parse `v` after `edit`, expect an error of `kind` at `path` about `fragment`.
fn reject(
    edit: impl FnOnce(&mut Value),
    kind: &str,
    path: &str,
    fragment: Option<&str>,
) -> CaseError {
    let mut v = valid();
    edit(&mut v);
    let e = parse(&v).expect_err("must be rejected");
    check(&e, kind, path, fragment);
    e
}

fn check(e: &CaseError, kind: &str, path: &str, fragment: Option<&str>) {
    assert_eq!(e.kind(), kind, "{e}");
    assert_eq!(e.path(), Some(path), "{e}");
    assert_eq!(e.fragment(), fragment, "{e}");
    let msg = e.to_string();
    if !path.is_empty() {
        assert!(
            msg.contains(path),
            "message must name the place `{path}`: {msg}"
        );
    }
    if let Some(f) = fragment {
        assert!(
            msg.contains(f),
            "message must name the fragment `{f}`: {msg}"
        );
    }
}

fn ptr<'a>(v: &'a mut Value, p: &str) -> &'a mut Value {
    v.pointer_mut(p).unwrap_or_else(|| panic!("no {p}"))
}

fn obj<'a>(v: &'a mut Value, p: &str) -> &'a mut serde_json::Map<String, Value> {
    ptr(v, p).as_object_mut().unwrap()
}

#[test]
fn valid_manifest_parses() {
    let m = parse(&valid()).unwrap();
    assert_eq!(m.fragments.len(), 3);
    assert_eq!(m.fragments[0].role, Some(Role::Shaft));
    assert_eq!(m.fragments[1].role, None);
    assert_eq!(m.fragments[1].fracture_lines.len(), 2);
    assert!(
        m.fragments[1].fracture_lines[0].closed,
        "closed defaults to true"
    );
    assert!(!m.fragments[1].fracture_lines[1].closed);
    assert_eq!(m.fragments[0].fracture_lines[0].points[3], [3.0, 1.5, -2.0]);
    assert_eq!(m.parameters.as_ref().unwrap()["b_max"], 7);
    // Optional top-level fields.
    let mut v = valid();
    obj(&mut v, "").insert("case_id".into(), json!("case-42"));
    obj(&mut v, "").insert("name".into(), json!("left humerus, test"));
    obj(&mut v, "").remove("parameters");
    let m = parse(&v).unwrap();
    assert_eq!(m.case_id.as_deref(), Some("case-42"));
    assert_eq!(m.parameters, None);
}

#[test]
fn manifest_round_trips_through_write_manifest() {
    let mut v = valid();
    obj(&mut v, "").insert("case_id".into(), json!("c1"));
    let m = parse(&v).unwrap();
    let bytes = write_manifest(&m).unwrap();
    assert_eq!(parse_manifest(&bytes, &Limits::default()).unwrap(), m);
    let mut bad = m.clone();
    bad.fragments[2].fracture_lines[0].points[4][1] = f64::NAN;
    let e = write_manifest(&bad).unwrap_err();
    check(
        &e,
        "non_finite",
        "fragments[2].fracture_lines[0].points[4]",
        Some("gt.1"),
    );
}

#[test]
fn unknown_keys_at_every_level() {
    let e = reject(
        |v| {
            obj(v, "").insert("fromat".into(), json!(1));
        },
        "unknown_key",
        "",
        None,
    );
    assert!(
        e.to_string().contains("`fromat`") && e.to_string().contains("format, units"),
        "{e}"
    );
    reject(
        |v| {
            obj(v, "/fragments/1").insert("colour".into(), json!("red"));
        },
        "unknown_key",
        "fragments[1]",
        Some("head"),
    );
    reject(
        |v| {
            obj(v, "/fragments/2/fracture_lines/0").insert("open".into(), json!(true));
        },
        "unknown_key",
        "fragments[2].fracture_lines[0]",
        Some("gt.1"),
    );
    // Even before the id: the fragment is still named once known.
    let text = valid()
        .to_string()
        .replace(r#"{"fracture_lines""#, r#"{"bogus":1,"fracture_lines""#);
    let e = parse_manifest(text.as_bytes(), &Limits::default()).unwrap_err();
    assert_eq!(e.kind(), "unknown_key", "{e}");
    assert!(e.fragment().is_some(), "{e}");
}

#[test]
fn duplicate_keys() {
    let text = r#"{"format":"boneset-case/1","units":"mm","units":"mm","fragments":[]}"#;
    let e = parse_manifest(text.as_bytes(), &Limits::default()).unwrap_err();
    assert_eq!(e.kind(), "bad_manifest");
    assert!(e.to_string().contains("`units` appears twice"), "{e}");
}

#[test]
fn format_units_and_missing_fields() {
    reject(
        |v| *ptr(v, "/format") = json!("boneset-case/2"),
        "bad_format",
        "format",
        None,
    );
    reject(
        |v| *ptr(v, "/units") = json!("cm"),
        "bad_units",
        "units",
        None,
    );
    reject(
        |v| {
            obj(v, "").remove("format");
        },
        "missing_field",
        "",
        None,
    );
    reject(
        |v| {
            obj(v, "").remove("fragments");
        },
        "missing_field",
        "",
        None,
    );
    let e = reject(
        |v| {
            obj(v, "/fragments/0").remove("mesh");
        },
        "missing_field",
        "fragments[0]",
        Some("shaft"),
    );
    assert!(e.to_string().contains("`mesh`"), "{e}");
    reject(
        |v| {
            obj(v, "/fragments/1").remove("id");
        },
        "missing_field",
        "fragments[1]",
        None,
    );
    reject(
        |v| {
            obj(v, "/fragments/1/fracture_lines/1").remove("points");
        },
        "missing_field",
        "fragments[1].fracture_lines[1]",
        Some("head"),
    );
}

#[test]
fn wrong_types() {
    reject(
        |v| *ptr(v, "/fragments") = json!({}),
        "bad_value",
        "fragments",
        None,
    );
    reject(
        |v| *ptr(v, "/fragments/1") = json!("head"),
        "bad_value",
        "fragments[1]",
        None,
    );
    reject(
        |v| *ptr(v, "/fragments/1/fracture_lines") = json!(3),
        "bad_value",
        "fragments[1].fracture_lines",
        Some("head"),
    );
    reject(
        |v| *ptr(v, "/fragments/1/fracture_lines/0") = json!([1]),
        "bad_value",
        "fragments[1].fracture_lines[0]",
        Some("head"),
    );
    reject(
        |v| *ptr(v, "/fragments/1/fracture_lines/0/points") = json!("many"),
        "bad_value",
        "fragments[1].fracture_lines[0].points",
        Some("head"),
    );
    reject(
        |v| *ptr(v, "/fragments/1/fracture_lines/1/closed") = json!("yes"),
        "bad_value",
        "fragments[1].fracture_lines[1].closed",
        Some("head"),
    );
    let e = reject(
        |v| *ptr(v, "/fragments/0/role") = json!("humerus"),
        "bad_value",
        "fragments[0].role",
        Some("shaft"),
    );
    assert!(e.to_string().contains("\"humerus\""), "{e}");
    reject(
        |v| *ptr(v, "/fragments/0/role") = json!(null),
        "bad_value",
        "fragments[0].role",
        Some("shaft"),
    );
    reject(
        |v| {
            obj(v, "").insert("name".into(), json!("x".repeat(300)));
        },
        "bad_value",
        "name",
        None,
    );
    reject(
        |v| {
            obj(v, "").insert("name".into(), json!("a\u{7}b"));
        },
        "bad_value",
        "name",
        None,
    );
    reject(
        |v| {
            obj(v, "").insert("case_id".into(), json!(12));
        },
        "bad_value",
        "case_id",
        None,
    );
    reject(
        |v| {
            obj(v, "").insert("case_id".into(), json!("has space"));
        },
        "bad_id",
        "case_id",
        None,
    );
}

#[test]
fn ids() {
    for bad in [
        json!(""),
        json!("a b"),
        json!("x".repeat(65)),
        json!("é"),
        json!("a/b"),
        json!(7),
        json!(null),
    ] {
        reject(
            |v| *ptr(v, "/fragments/2/id") = bad,
            "bad_id",
            "fragments[2].id",
            None,
        );
    }
    // 64 characters of every allowed class are fine.
    let mut v = valid();
    let id = format!("{}_.-", "aZ9".repeat(20));
    *ptr(&mut v, "/fragments/2/id") = json!(id);
    assert_eq!(parse(&v).unwrap().fragments[2].id, id);
    let e = reject(
        |v| *ptr(v, "/fragments/2/id") = json!("shaft"),
        "duplicate_id",
        "fragments[2].id",
        Some("shaft"),
    );
    assert!(e.to_string().contains("fragments[0]"), "{e}");
}

#[test]
fn mesh_names() {
    for (name, why) in [
        ("", "empty"),
        ("../shaft.stl", "separator"),
        ("sub/shaft.stl", "separator"),
        ("sub\\shaft.stl", "separator"),
        ("/etc/shaft.stl", "separator"),
        ("C:shaft.stl", "`:`"),
        ("..stl", "`..`"),
        ("a..stl", "`..`"),
        (".stl", "hidden"),
        ("sha\u{0}ft.stl", "control"),
        ("sha\nft.stl", "control"),
        (" shaft.stl", "white space"),
        ("shaft.stp", "unsupported extension `.stp`"),
        ("shaft", "no extension"),
        ("case.json", "unsupported extension"),
    ] {
        let e = reject(
            |v| *ptr(v, "/fragments/1/mesh") = json!(name),
            "bad_mesh_name",
            "fragments[1].mesh",
            Some("head"),
        );
        assert!(e.to_string().contains(why), "{name:?}: {e}");
        assert!(
            !e.to_string().contains('\0'),
            "control characters are escaped: {e:?}"
        );
    }
    reject(
        |v| *ptr(v, "/fragments/1/mesh") = json!(["a.stl"]),
        "bad_mesh_name",
        "fragments[1].mesh",
        Some("head"),
    );
    for ok in ["HEAD.Ply", "a.OBJ", "x-y_z.1.stl", "kopf ä.stl"] {
        let mut v = valid();
        *ptr(&mut v, "/fragments/1/mesh") = json!(ok);
        parse(&v).unwrap_or_else(|e| panic!("{ok}: {e}"));
    }
    let e = reject(
        |v| *ptr(v, "/fragments/2/mesh") = json!("SHAFT.stl"),
        "duplicate_mesh",
        "fragments[2].mesh",
        Some("gt.1"),
    );
    assert_eq!(e.part(), Some("SHAFT.stl"));
    assert!(e.to_string().contains("`shaft`"), "{e}");
}

#[test]
fn fragments_and_lines() {
    reject(
        |v| *ptr(v, "/fragments") = json!([]),
        "no_fragments",
        "fragments",
        None,
    );
    reject(
        |v| *ptr(v, "/fragments/0/fracture_lines") = json!([]),
        "no_fracture_lines",
        "fragments[0].fracture_lines",
        Some("shaft"),
    );
    let e = reject(
        |v| *ptr(v, "/fragments/1/fracture_lines/1") = line(9),
        "too_few_points",
        "fragments[1].fracture_lines[1].points",
        Some("head"),
    );
    assert!(
        e.to_string().contains("9 points") && e.to_string().contains("at least 10"),
        "{e}"
    );
    reject(
        |v| *ptr(v, "/fragments/1/fracture_lines/1") = line(0),
        "too_few_points",
        "fragments[1].fracture_lines[1].points",
        Some("head"),
    );
}

#[test]
fn points() {
    let at = "fragments[2].fracture_lines[0].points[5]";
    let e = reject(
        |v| *ptr(v, "/fragments/2/fracture_lines/0/points/5") = json!([1, 2]),
        "bad_point",
        at,
        Some("gt.1"),
    );
    assert!(e.to_string().contains("found 2 numbers"), "{e}");
    reject(
        |v| *ptr(v, "/fragments/2/fracture_lines/0/points/5") = json!([1, 2, 3, 4]),
        "bad_point",
        at,
        Some("gt.1"),
    );
    let e = reject(
        |v| *ptr(v, "/fragments/2/fracture_lines/0/points/5") = json!([1, "2", 3]),
        "bad_point",
        at,
        Some("gt.1"),
    );
    assert!(
        e.to_string().contains("element 1 is the string \"2\""),
        "{e}"
    );
    reject(
        |v| *ptr(v, "/fragments/2/fracture_lines/0/points/5") = json!([1, [2], 3]),
        "bad_point",
        at,
        Some("gt.1"),
    );
    reject(
        |v| *ptr(v, "/fragments/2/fracture_lines/0/points/5") = json!([1, null, 3]),
        "bad_point",
        at,
        Some("gt.1"),
    );
    reject(
        |v| *ptr(v, "/fragments/2/fracture_lines/0/points/5") = json!(5),
        "bad_point",
        at,
        Some("gt.1"),
    );
    reject(
        |v| *ptr(v, "/fragments/2/fracture_lines/0/points/5") = json!({"x": 1}),
        "bad_point",
        at,
        Some("gt.1"),
    );
    reject(
        |v| *ptr(v, "/fragments/2/fracture_lines/0/points/5") = json!([1, 2e7, 3]),
        "non_finite",
        at,
        Some("gt.1"),
    );
}

/// NaN and Infinity are not JSON; overflowing numbers are not finite: both get a clear message.
#[test]
fn non_finite_literals() {
    for lit in ["NaN", "Infinity", "-Infinity", "1e999", "-1e400"] {
        let text = valid()
            .to_string()
            .replacen("[5.0,1.5,-2]", &format!("[5.0,{lit},-2]"), 1);
        assert!(text.contains(lit));
        let e = parse_manifest(text.as_bytes(), &Limits::default()).unwrap_err();
        assert_eq!(e.kind(), "non_finite", "{lit}: {e}");
        assert_eq!(
            e.path(),
            Some("fragments[0].fracture_lines[0].points[5]"),
            "{lit}: {e}"
        );
        assert!(e.to_string().contains("line 1 column"), "{lit}: {e}");
    }
}

#[test]
fn not_json_or_not_an_object() {
    for (text, needle) in [
        ("", "empty"),
        ("   \n", "empty"),
        ("[1, 2]", "must be a JSON object, found an array"),
        ("\"case\"", "found a string"),
        ("{\"format\": \"boneset-case/1\",", "not valid JSON"),
        ("{\"format\": 'x'}", "line 1 column"),
        ("{} trailing", "trailing characters"),
    ] {
        let e = parse_manifest(text.as_bytes(), &Limits::default()).unwrap_err();
        assert_eq!(e.kind(), "bad_manifest", "{text:?}: {e}");
        assert!(e.to_string().contains(needle), "{text:?}: {e}");
    }
    let e = parse_manifest(b"{\"format\": \"boneset-case/1\",\n \"units\": \"mm\",\n \"fragments\": [ {\"id\": \"a\" x ] }", &Limits::default()).unwrap_err();
    assert_eq!(e.kind(), "bad_manifest");
    assert_eq!(e.path(), Some("fragments[0]"), "{e}");
    assert!(e.to_string().contains("line 3"), "{e}");
    // A syntax error next to a string that merely contains "inf" is not a non-finite number.
    let text = valid()
        .to_string()
        .replace(r#""mesh":"head.PLY""#, r#""mesh":"info.ply" x"#);
    let e = parse_manifest(text.as_bytes(), &Limits::default()).unwrap_err();
    assert_eq!(e.kind(), "bad_manifest", "{e}");
    assert_eq!(e.path(), Some("fragments[1]"), "{e}");
    let bom = format!("\u{feff}{}", valid());
    parse_manifest(bom.as_bytes(), &Limits::default()).unwrap();
    let e = parse_manifest(&[0xff, 0xfe, b'{', b'}'], &Limits::default()).unwrap_err();
    assert_eq!(e.kind(), "bad_manifest");
}

#[test]
fn deep_nesting_is_an_error_not_a_stack_overflow() {
    let deep = format!("{}{}", "[".repeat(100_000), "]".repeat(100_000));
    for text in [
        deep.clone(),
        format!("{{\"format\": {deep}}}"),
        format!("{{\"parameters\": {deep}}}"),
        format!("{{\"parameters\": {{\"b_max\": {deep}}}}}"),
        format!("{{\"fragments\": [{{\"fracture_lines\": [{{\"points\": [{deep}]}}]}}]}}"),
    ] {
        assert!(parse_manifest(text.as_bytes(), &Limits::default()).is_err());
    }
}

#[test]
fn limits() {
    let small = Limits {
        max_fragments: 2,
        ..Limits::default()
    };
    let e = parse_manifest(valid().to_string().as_bytes(), &small).unwrap_err();
    assert_eq!(e.kind(), "limit_exceeded");
    assert_eq!(e.limit(), Some((LimitName::MaxFragments, 2)));
    assert!(
        e.to_string().contains("max_fragments = 2") && e.to_string().contains("fragments[2]"),
        "{e}"
    );
    // Exactly at the limit is fine.
    let exact = Limits {
        max_fragments: 3,
        ..Limits::default()
    };
    parse_manifest(valid().to_string().as_bytes(), &exact).unwrap();

    let per_line = Limits {
        max_points_per_line: 11,
        ..Limits::default()
    };
    let e = parse_manifest(valid().to_string().as_bytes(), &per_line).unwrap_err();
    assert_eq!(e.limit(), Some((LimitName::MaxPointsPerLine, 11)));
    assert!(
        e.to_string()
            .contains("fragments[0].fracture_lines[0].points[11]"),
        "{e}"
    );

    let total = Limits {
        max_total_points: 40,
        ..Limits::default()
    };
    let e = parse_manifest(valid().to_string().as_bytes(), &total).unwrap_err();
    assert_eq!(e.limit(), Some((LimitName::MaxTotalPoints, 40)));

    let bytes = Limits {
        max_manifest_bytes: 100,
        ..Limits::default()
    };
    let e = parse_manifest(valid().to_string().as_bytes(), &bytes).unwrap_err();
    assert_eq!(e.limit(), Some((LimitName::MaxManifestBytes, 100)));

    let degenerate = Limits {
        max_fragments: 0,
        ..Limits::default()
    };
    let e = parse_manifest(valid().to_string().as_bytes(), &degenerate).unwrap_err();
    assert_eq!(e.kind(), "bad_limits");
    assert!(e.is_server_fault());
}

#[test]
fn parameters() {
    let e = reject(
        |v| *ptr(v, "/parameters") = json!({"bmax": 3}),
        "bad_parameters",
        "parameters",
        None,
    );
    assert!(e.to_string().contains("`bmax`"), "{e}");
    let e = reject(
        |v| *ptr(v, "/parameters") = json!({"b_max": "many"}),
        "bad_parameters",
        "parameters",
        None,
    );
    assert!(
        e.to_string().contains("b_max") || e.to_string().contains("invalid type"),
        "{e}"
    );
    reject(
        |v| *ptr(v, "/parameters") = json!({"b_max": 0}),
        "bad_parameters",
        "parameters",
        None,
    );
    reject(
        |v| *ptr(v, "/parameters") = json!([1]),
        "bad_parameters",
        "parameters",
        None,
    );
    reject(
        |v| *ptr(v, "/parameters") = json!(null),
        "bad_parameters",
        "parameters",
        None,
    );
    let mut v = valid();
    *ptr(&mut v, "/parameters") = json!({});
    assert_eq!(parse(&v).unwrap().parameters, Some(serde_json::Map::new()));
}

/// A fragment without `fracture_lines` is valid (the engine finds its lines), mixed with
/// fragments whose lines are given; it round-trips without the key.
#[test]
fn fracture_lines_are_optional() {
    let mut v = valid();
    obj(&mut v, "/fragments/1").remove("fracture_lines");
    let m = parse(&v).expect("a fragment without lines is valid");
    assert!(m.fragments[1].fracture_lines.is_empty());
    assert_eq!(
        m.fragments[0].fracture_lines.len(),
        1,
        "given lines are kept"
    );
    let written: Value = serde_json::from_slice(&write_manifest(&m).unwrap()).unwrap();
    assert!(written["fragments"][1].get("fracture_lines").is_none());
    assert_eq!(parse(&written).unwrap(), m);
}
