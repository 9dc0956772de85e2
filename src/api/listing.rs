//! `GET /v1/cases` and `GET /v1/jobs`: a tenant's cases and jobs, newest first, filtered,
//! in pages with an opaque `next_page_token`, each item a summary a list view shows without
//! another request.
//!
//! A page token is a keyset cursor: the `(created_at, id)` of the last item served, so the
//! next page starts strictly after it and rows inserted meanwhile (newer than every listed
//! one) neither repeat nor push out an item. It is a plain position, `<ms>-<id>`: every
//! token of that form is accepted (the exact pattern in openapi.yaml), and the page after it
//! is taken under the request's own filters.

use super::auth::Caller;
use super::labels;
use super::AppState;
use crate::problem::Problem;
use crate::store::{JobListQuery, JobStatus, JobSummary, ListQuery, PageAfter};
use crate::util::{is_id, rfc3339};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, State};
use axum::Json;
use serde_json::{json, Value};

/// Items per page when `page_size` is not given.
pub const DEFAULT_PAGE_SIZE: u32 = 20;
/// The largest `page_size`.
pub const MAX_PAGE_SIZE: u32 = 100;
/// `label` filters per request, at most (as many as an item can carry).
const MAX_LABEL_FILTERS: usize = labels::MAX_LABELS;
/// `status` filters per request, at most: one per job status (openapi.yaml's `maxItems`).
const MAX_STATUS_FILTERS: usize = 5;

/// Which listing a request is for (a token of one is refused by the other).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Cases,
    Jobs,
}

impl Kind {
    /// The prefix of the ids it lists (`case_...`, `job_...`).
    fn id_prefix(self) -> &'static str {
        match self {
            Kind::Cases => "case",
            Kind::Jobs => "job",
        }
    }

    fn name(self) -> &'static str {
        match self {
            Kind::Cases => "cases",
            Kind::Jobs => "jobs",
        }
    }

    fn allowed(self) -> &'static [&'static str] {
        match self {
            Kind::Cases => &[
                "page_size",
                "page_token",
                "label",
                "created_after",
                "created_before",
            ],
            Kind::Jobs => &[
                "page_size",
                "page_token",
                "label",
                "created_after",
                "created_before",
                "status",
                "case_id",
            ],
        }
    }
}

/// A listing request, parsed and validated.
#[derive(Debug, Default)]
struct Request {
    page_size: u32,
    token: Option<String>,
    labels: Vec<(String, String)>,
    created_after: Option<i64>,
    created_before: Option<i64>,
    statuses: Vec<JobStatus>,
    case_id: Option<String>,
}

/// Milliseconds since the epoch of an RFC 3339 time, rounded up: `created_at >= after` and
/// `created_at < before` on whole milliseconds then mean the same as on the exact instant.
fn parse_time(field: &str, raw: &str) -> Result<i64, Problem> {
    use time::format_description::well_known::Rfc3339;
    // An unencoded `+` of a UTC offset arrives as a space; take it as meant.
    let t = time::OffsetDateTime::parse(raw, &Rfc3339)
        .or_else(|e| time::OffsetDateTime::parse(&raw.replace(' ', "+"), &Rfc3339).map_err(|_| e))
        .map_err(|e| {
            Problem::invalid(
                field,
                format!(
                    "`{field}` must be an RFC 3339 time such as 2026-12-16T08:00:00Z (encode a `+` offset as %2B): {e}"
                ),
            )
        })?;
    let ns = t.unix_timestamp_nanos();
    let ms = ns.div_euclid(1_000_000) + i128::from(ns.rem_euclid(1_000_000) != 0);
    i64::try_from(ms).map_err(|_| Problem::invalid(field, format!("`{field}` is out of range")))
}

fn parse_request(pairs: Vec<(String, String)>, kind: Kind) -> Result<Request, Problem> {
    let mut r = Request {
        page_size: DEFAULT_PAGE_SIZE,
        ..Default::default()
    };
    let mut seen: Vec<String> = Vec::new();
    for (k, v) in pairs {
        check_parameter(kind, &k, &seen)?;
        seen.push(k.clone());
        match k.as_str() {
            "page_size" => r.page_size = parse_page_size(&v)?,
            "page_token" => r.token = Some(v),
            "label" => add_label(&mut r, &v)?,
            "created_after" => r.created_after = Some(parse_time("created_after", &v)?),
            "created_before" => r.created_before = Some(parse_time("created_before", &v)?),
            "status" => add_status(&mut r, &v, &seen)?,
            "case_id" => r.case_id = Some(parse_case_id(v)?),
            _ => unreachable!("checked against the allowed parameters"),
        }
    }
    Ok(r)
}

/// Refuses a parameter the listing does not take, or a single-valued one given again, so a
/// misspelt or doubled filter is not silently ignored.
fn check_parameter(kind: Kind, k: &str, seen: &[String]) -> Result<(), Problem> {
    if !kind.allowed().contains(&k) {
        return Err(Problem::invalid(
            k,
            format!(
                "unknown query parameter `{}`; GET /v1/{} takes {}",
                k.escape_debug(),
                kind.name(),
                kind.allowed().join(", ")
            ),
        ));
    }
    let repeatable = matches!(k, "label" | "status");
    if !repeatable && seen.iter().any(|s| s == k) {
        return Err(Problem::invalid(
            k,
            format!("`{k}` is given twice; give it once"),
        ));
    }
    Ok(())
}

/// `page_size`, within the bounds the store is asked for.
fn parse_page_size(v: &str) -> Result<u32, Problem> {
    v.parse::<u32>()
        .ok()
        .filter(|n| (1..=MAX_PAGE_SIZE).contains(n))
        .ok_or_else(|| {
            Problem::invalid(
                "page_size",
                format!("`page_size` must be a whole number from 1 to {MAX_PAGE_SIZE} (default {DEFAULT_PAGE_SIZE})"),
            )
        })
}

/// One more `label` filter, up to as many as an item can carry.
fn add_label(r: &mut Request, v: &str) -> Result<(), Problem> {
    if r.labels.len() == MAX_LABEL_FILTERS {
        return Err(Problem::invalid(
            "label",
            format!("at most {MAX_LABEL_FILTERS} `label` filters are allowed"),
        ));
    }
    r.labels.push(labels::parse_filter(v)?);
    Ok(())
}

/// One more `status` filter; `seen` (the parameters so far, this one included) bounds how
/// many are given, repeats included, though a repeated status filters once.
fn add_status(r: &mut Request, v: &str, seen: &[String]) -> Result<(), Problem> {
    // Counted as given: repeated values are merged below, but still count.
    if seen.iter().filter(|s| *s == "status").count() > MAX_STATUS_FILTERS {
        return Err(Problem::invalid(
            "status",
            format!("at most {MAX_STATUS_FILTERS} `status` values are allowed, one per status"),
        ));
    }
    let st = JobStatus::parse(v).ok_or_else(|| {
        Problem::invalid(
            "status",
            format!(
                "unknown status `{}`; one of queued, running, succeeded, failed, canceled (repeat `status` for several)",
                v.escape_debug()
            ),
        )
    })?;
    if !r.statuses.contains(&st) {
        r.statuses.push(st);
    }
    Ok(())
}

/// `case_id`, refused unless it has the form of a case id (it goes into the store's query).
fn parse_case_id(v: String) -> Result<String, Problem> {
    if !is_id(&v, "case") {
        return Err(Problem::invalid(
            "case_id",
            "`case_id` must be a case id as POST /v1/cases returned it (case_ and 32 lowercase hex digits)",
        ));
    }
    Ok(v)
}

/// A page token: `<created_at ms>-<id>` of the last item served. Any token of this form is
/// a position, and the next page is the items strictly after it under the request's own
/// filters; so openapi.yaml can give the exact pattern the service accepts (a checksum or a
/// hash of the filters would make schema-valid tokens fail). Tokens carry nothing a caller
/// did not see on the page; another tenant's token is only a position in one's own listing.
fn encode_token(after: &PageAfter) -> String {
    format!("{}-{}", after.created_at, after.id)
}

fn decode_token(token: &str, kind: Kind) -> Result<PageAfter, Problem> {
    let refused = || {
        Problem::invalid(
            "page_token",
            format!(
                "`page_token` is not a page token of GET /v1/{}; send the `next_page_token` of the previous page as it came, or leave it out to start from the newest",
                kind.name()
            ),
        )
    };
    let (at, id) = token.split_once('-').ok_or_else(refused)?;
    let digits = !at.is_empty() && at.len() <= 16 && at.bytes().all(|b| b.is_ascii_digit());
    if !digits || !is_id(id, kind.id_prefix()) || (at.len() > 1 && at.starts_with('0')) {
        return Err(refused());
    }
    Ok(PageAfter {
        created_at: at.parse::<i64>().map_err(|_| refused())?,
        id: id.to_string(),
    })
}

/// The common part of a store query.
fn list_query(kind: Kind, caller: &Caller, r: &Request) -> Result<ListQuery, Problem> {
    let after = r
        .token
        .as_deref()
        .map(|t| decode_token(t, kind))
        .transpose()?;
    Ok(ListQuery {
        tenant: caller.tenant.clone(),
        labels: r.labels.clone(),
        created_after: r.created_after,
        created_before: r.created_before,
        after,
        // One more than asked: whether there is a next page, without an empty last page.
        limit: r.page_size + 1,
    })
}

fn pairs(
    q: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Result<Vec<(String, String)>, Problem> {
    q.map(|Query(p)| p).map_err(|e| {
        Problem::bad_request(format!(
            "the query string could not be read: {}",
            e.body_text()
        ))
    })
}

/// The page document: its items and the token of the next page (`null` on the last).
fn page(items: Vec<Value>, next: Option<String>) -> Json<Value> {
    Json(json!({ "items": items, "next_page_token": next }))
}

/// `GET /v1/cases`.
pub async fn cases(
    State(st): State<AppState>,
    caller: Caller,
    q: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Result<Json<Value>, Problem> {
    let r = parse_request(pairs(q)?, Kind::Cases)?;
    let query = list_query(Kind::Cases, &caller, &r)?;
    let mut rows = st.rt.store.list_cases(&query).await?;
    let next = (rows.len() > r.page_size as usize).then(|| {
        rows.truncate(r.page_size as usize);
        let last = rows.last().expect("a full page");
        encode_token(&PageAfter {
            created_at: last.created_at,
            id: last.id.clone(),
        })
    });
    let items = rows
        .iter()
        .map(|c| {
            json!({
                "id": c.id,
                "created_at": rfc3339(c.created_at),
                "fragments": c.fragments,
                "fragment_count": c.fragments.len(),
                "labels": c.labels,
                "links": {
                    "self": format!("/v1/cases/{}", c.id),
                    "jobs": format!("/v1/jobs?case_id={}", c.id),
                },
            })
        })
        .collect();
    Ok(page(items, next))
}

fn job_item(st: &AppState, s: &JobSummary) -> Value {
    let j = &s.job;
    let (mut progress, mut stage) = (j.progress, j.stage.clone());
    // Fresher progress than the last heartbeat when the job runs here (as GET /v1/jobs/{id}).
    if let (false, Some(step)) = (
        j.status.is_terminal(),
        st.rt.hub.get(&j.id).and_then(|c| c.last_step()),
    ) {
        if step.progress > progress {
            progress = step.progress;
            stage = Some(step.stage.to_string());
        }
    }
    let mut links = json!({
        "self": format!("/v1/jobs/{}", j.id),
        "case": format!("/v1/cases/{}", j.case_id),
    });
    let best = s.best.as_ref().map(|b| {
        links["result"] = json!(format!("/v1/jobs/{}/result", j.id));
        json!({ "rank": b.rank, "frem": b.frem, "warnings": b.warnings })
    });
    json!({
        "id": j.id,
        "case_id": j.case_id,
        "status": j.status,
        "progress": progress,
        "stage": stage,
        "created_at": rfc3339(j.created_at),
        "started_at": j.started_at.map(rfc3339),
        "finished_at": j.finished_at.map(rfc3339),
        "labels": j.labels,
        "best": best,
        "links": links,
    })
}

/// `GET /v1/jobs`.
pub async fn jobs(
    State(st): State<AppState>,
    caller: Caller,
    q: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Result<Json<Value>, Problem> {
    let r = parse_request(pairs(q)?, Kind::Jobs)?;
    let list = list_query(Kind::Jobs, &caller, &r)?;
    let query = JobListQuery {
        list,
        statuses: r.statuses.clone(),
        case_id: r.case_id.clone(),
    };
    let mut rows = st.rt.store.list_jobs(&query).await?;
    let next = (rows.len() > r.page_size as usize).then(|| {
        rows.truncate(r.page_size as usize);
        let last = &rows.last().expect("a full page").job;
        encode_token(&PageAfter {
            created_at: last.created_at,
            id: last.id.clone(),
        })
    });
    let items = rows.iter().map(|s| job_item(&st, s)).collect();
    Ok(page(items, next))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(q: &[(&str, &str)], kind: Kind) -> Result<Request, Problem> {
        parse_request(
            q.iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect(),
            kind,
        )
    }

    #[test]
    fn tokens_are_positions_of_the_listing_they_came_from() {
        let after = PageAfter {
            created_at: 1_765_870_000_123,
            id: "job_0123456789abcdef0123456789abcdef".into(),
        };
        let t = encode_token(&after);
        assert_eq!(t, "1765870000123-job_0123456789abcdef0123456789abcdef");
        assert_eq!(decode_token(&t, Kind::Jobs).unwrap(), after);
        // Another listing's ids, and anything not of the form, are refused.
        let case_token = "1765870000123-case_0123456789abcdef0123456789abcdef";
        assert!(decode_token(case_token, Kind::Cases).is_ok());
        for bad in [
            case_token,
            "",
            "-job_0123456789abcdef0123456789abcdef",
            "01765870000123-job_0123456789abcdef0123456789abcdef",
            "12345678901234567-job_0123456789abcdef0123456789abcdef",
            "1765870000123-job_0123456789ABCDEF0123456789abcdef",
            "1765870000123-job_0123456789abcdef0123456789abcde",
            "1765870000123-job_0123",
            "x-job_0123456789abcdef0123456789abcdef",
        ] {
            let p = decode_token(bad, Kind::Jobs).unwrap_err();
            assert_eq!(
                (p.status, p.extensions["field"].as_str()),
                (422, Some("page_token")),
                "{bad}"
            );
        }
    }

    #[test]
    fn parameters_are_checked() {
        assert_eq!(req(&[], Kind::Cases).unwrap().page_size, DEFAULT_PAGE_SIZE);
        assert_eq!(
            req(&[("page_size", "100")], Kind::Cases).unwrap().page_size,
            100
        );
        for (q, field) in [
            (vec![("page_size", "0")], "page_size"),
            (vec![("page_size", "101")], "page_size"),
            (vec![("page_size", "ten")], "page_size"),
            (vec![("page_size", "5"), ("page_size", "6")], "page_size"),
            (vec![("status", "done")], "status"),
            (vec![("status", "queued"); 6], "status"),
            (vec![("label", "nocolon")], "label"),
            (vec![("created_after", "yesterday")], "created_after"),
            (vec![("colour", "red")], "colour"),
        ] {
            let p = req(&q, Kind::Jobs).unwrap_err();
            assert_eq!(
                (p.status, p.extensions["field"].as_str()),
                (422, Some(field)),
                "{q:?}"
            );
        }
        let five = ["queued", "running", "succeeded", "failed", "canceled"].map(|v| ("status", v));
        assert_eq!(req(&five, Kind::Jobs).unwrap().statuses.len(), 5);
        let p = req(&[("status", "queued")], Kind::Cases).unwrap_err();
        assert!(
            p.detail.contains("unknown query parameter `status`"),
            "{}",
            p.detail
        );
        let r = req(
            &[
                ("created_after", "2026-12-16T08:00:00.0005Z"),
                ("created_before", "2026-12-16T09:00:00 01:00"),
            ],
            Kind::Cases,
        )
        .unwrap();
        assert_eq!(r.created_after, Some(1_797_408_000_001));
        assert_eq!(r.created_before, Some(1_797_408_000_000));
    }
}
