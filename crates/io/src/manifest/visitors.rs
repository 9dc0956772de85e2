//! The serde visitors of `case.json`: each object read into its raw fields (a scalar where
//! one is expected, else what was found instead), its keys noted, and the point limits
//! enforced while streaming. The fields are judged in validate.rs, once the fragment id is
//! known.

use super::CaseError;
use crate::error::{limit_detail, LIMIT_ADVICE_CASE};
use crate::limits::{LimitName, Limits, MAX_COORDINATE_MM};
use serde::de::{self, DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::Deserializer;
use serde_json::Value;
use std::cell::{Cell, RefCell};
use std::fmt;

/// State shared by the visitors: limits, counters and the structured error that aborted the
/// parse (serde's error type cannot carry it).
pub(super) struct Ctx<'l> {
    pub(super) limits: &'l Limits,
    pub(super) failure: RefCell<Option<CaseError>>,
    /// JSON path of the innermost value whose parse failed.
    pub(super) at: RefCell<Option<String>>,
    pub(super) total_points: Cell<usize>,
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
pub(super) enum Leaf {
    Str(String),
    Bool(bool),
    Num(f64),
    Null,
    Compound(&'static str),
}

impl Leaf {
    /// What was found, for a message saying what was expected instead.
    pub(super) fn describe(&self) -> String {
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
pub(super) fn quote(s: &str) -> String {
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
pub(super) struct KeyNotes {
    pub(super) unknown: Option<String>,
    pub(super) duplicate: Option<String>,
}

impl KeyNotes {
    fn dup<T>(&mut self, slot: &Option<T>, key: &str) {
        if slot.is_some() && self.duplicate.is_none() {
            self.duplicate = Some(key.to_string());
        }
    }
}

/// The manifest's top level as read: each known field as it came, checked by `validate`.
#[derive(Default)]
pub(super) struct RawTop {
    pub(super) format: Option<Leaf>,
    pub(super) units: Option<Leaf>,
    pub(super) case_id: Option<Leaf>,
    pub(super) name: Option<Leaf>,
    pub(super) fragments: Option<FragmentsField>,
    pub(super) parameters: Option<Value>,
    pub(super) study: Option<Value>,
    pub(super) volume: Option<Leaf>,
    pub(super) keys: KeyNotes,
}

/// Reads the whole manifest, which must be a JSON object.
pub(super) struct TopSeed<'c, 'l> {
    pub(super) ctx: &'c Ctx<'l>,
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

/// The `fragments` value: an array of fragment objects (each, or what was found instead), or
/// what was found instead of the array.
pub(super) type FragmentsField = Result<Vec<Result<RawFragment, &'static str>>, &'static str>;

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

/// One fragment object as read.
#[derive(Default)]
pub(super) struct RawFragment {
    pub(super) id: Option<Leaf>,
    pub(super) mesh: Option<Leaf>,
    pub(super) label: Option<Leaf>,
    pub(super) role: Option<Leaf>,
    pub(super) lines: Option<LinesField>,
    pub(super) keys: KeyNotes,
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

/// The `fracture_lines` value, as [`FragmentsField`] is for fragments.
pub(super) type LinesField = Result<Vec<Result<RawLine, &'static str>>, &'static str>;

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

/// One fracture line object as read.
#[derive(Default)]
pub(super) struct RawLine {
    pub(super) points: Option<Result<RawPoints, &'static str>>,
    pub(super) closed: Option<Leaf>,
    pub(super) keys: KeyNotes,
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
pub(super) struct RawPoints {
    pub(super) points: Vec<[f64; 3]>,
    pub(super) count: usize,
    pub(super) first_bad: Option<(usize, PointProblem)>,
}

/// What is wrong with a point, with the index of the offending element.
pub(super) enum PointProblem {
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
