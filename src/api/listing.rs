//! `GET /v1/cases` and `GET /v1/jobs`: a tenant's cases and jobs, newest first, filtered,
//! in pages with an opaque `next_page_token`, each item a summary a list view shows without
//! another request.
//!
//! A page token is a keyset cursor: the `(created_at, id)` of the last item served, so the
//! next page starts strictly after it and rows inserted meanwhile (newer than every listed
//! one) neither repeat nor push out an item. It also carries a hash of the tenant and the
//! filters it was issued for, and a checksum: a token that was altered, or is sent with other
//! filters, is refused with a problem rather than silently serving another listing.

use super::auth::Caller;
use super::labels;
use super::AppState;
use crate::problem::Problem;
use crate::store::{JobListQuery, JobStatus, JobSummary, ListQuery, PageAfter};
use crate::util::{rfc3339, sha256_hex};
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
/// Bytes of checksum at the end of a page token.
const CHECK_BYTES: usize = 8;

/// Which listing a request is for (a token of one is refused by the other).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Cases,
    Jobs,
}

impl Kind {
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
        if !kind.allowed().contains(&k.as_str()) {
            return Err(Problem::invalid(
                &k,
                format!(
                    "unknown query parameter `{}`; GET /v1/{} takes {}",
                    k.escape_debug(),
                    kind.name(),
                    kind.allowed().join(", ")
                ),
            ));
        }
        let repeatable = matches!(k.as_str(), "label" | "status");
        if !repeatable && seen.contains(&k) {
            return Err(Problem::invalid(
                &k,
                format!("`{k}` is given twice; give it once"),
            ));
        }
        seen.push(k.clone());
        match k.as_str() {
            "page_size" => {
                r.page_size = v
                    .parse::<u32>()
                    .ok()
                    .filter(|n| (1..=MAX_PAGE_SIZE).contains(n))
                    .ok_or_else(|| {
                        Problem::invalid(
                            "page_size",
                            format!("`page_size` must be a whole number from 1 to {MAX_PAGE_SIZE} (default {DEFAULT_PAGE_SIZE})"),
                        )
                    })?
            }
            "page_token" => r.token = Some(v),
            "label" => {
                if r.labels.len() == MAX_LABEL_FILTERS {
                    return Err(Problem::invalid(
                        "label",
                        format!("at most {MAX_LABEL_FILTERS} `label` filters are allowed"),
                    ));
                }
                r.labels.push(labels::parse_filter(&v)?);
            }
            "created_after" => r.created_after = Some(parse_time("created_after", &v)?),
            "created_before" => r.created_before = Some(parse_time("created_before", &v)?),
            "status" => {
                // Counted as given: repeated values are merged below, but still count.
                if seen.iter().filter(|s| *s == "status").count() > MAX_STATUS_FILTERS {
                    return Err(Problem::invalid(
                        "status",
                        format!("at most {MAX_STATUS_FILTERS} `status` values are allowed, one per status"),
                    ));
                }
                let st = JobStatus::parse(&v).ok_or_else(|| {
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
            }
            "case_id" => {
                if v.is_empty() {
                    return Err(Problem::invalid("case_id", "`case_id` is empty"));
                }
                r.case_id = Some(v)
            }
            _ => unreachable!("checked against the allowed parameters"),
        }
    }
    Ok(r)
}

/// What a token is bound to: the listing, the tenant and every filter (not the page size,
/// which may change between pages without harm).
fn query_hash(kind: Kind, tenant: &str, r: &Request) -> String {
    let mut labels = r.labels.clone();
    labels.sort();
    labels.dedup();
    let mut statuses: Vec<&str> = r.statuses.iter().map(|s| s.as_str()).collect();
    statuses.sort();
    let canonical = json!([
        kind.name(),
        tenant,
        labels,
        r.created_after,
        r.created_before,
        statuses,
        r.case_id,
    ]);
    sha256_hex(canonical.to_string().as_bytes())[..16].to_string()
}

fn encode_token(after: &PageAfter, hash: &str) -> String {
    let payload = format!("1|{}|{}|{hash}", after.created_at, after.id);
    let check = &sha256_hex(payload.as_bytes())[..CHECK_BYTES * 2];
    format!("{}{check}", hex::encode(payload))
}

fn decode_token(token: &str, hash: &str) -> Result<PageAfter, Problem> {
    let refused = || {
        Problem::invalid(
            "page_token",
            "`page_token` is not one this service issued, or it was altered; send the `next_page_token` of the previous page as it came, or leave it out to start from the newest",
        )
    };
    let bytes = hex::decode(token).map_err(|_| refused())?;
    if bytes.len() <= CHECK_BYTES {
        return Err(refused());
    }
    let (payload, check) = bytes.split_at(bytes.len() - CHECK_BYTES);
    let payload = std::str::from_utf8(payload).map_err(|_| refused())?;
    if sha256_hex(payload.as_bytes())[..CHECK_BYTES * 2] != hex::encode(check) {
        return Err(refused());
    }
    let mut parts = payload.split('|');
    let (Some("1"), Some(at), Some(id), Some(h), None) = (
        parts.next(),
        parts.next(),
        parts.next(),
        parts.next(),
        parts.next(),
    ) else {
        return Err(refused());
    };
    let created_at = at.parse::<i64>().map_err(|_| refused())?;
    if h != hash {
        return Err(Problem::invalid(
            "page_token",
            "`page_token` belongs to a listing with other filters (or of another tenant); repeat the filters of the first page with it, or leave it out to start over",
        ));
    }
    Ok(PageAfter {
        created_at,
        id: id.to_string(),
    })
}

/// The common part of a store query, and the hash tokens are bound to.
fn list_query(kind: Kind, caller: &Caller, r: &Request) -> Result<(ListQuery, String), Problem> {
    let hash = query_hash(kind, &caller.tenant, r);
    let after = r
        .token
        .as_deref()
        .map(|t| decode_token(t, &hash))
        .transpose()?;
    Ok((
        ListQuery {
            tenant: caller.tenant.clone(),
            labels: r.labels.clone(),
            created_after: r.created_after,
            created_before: r.created_before,
            after,
            // One more than asked: whether there is a next page, without an empty last page.
            limit: r.page_size + 1,
        },
        hash,
    ))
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
    let (query, hash) = list_query(Kind::Cases, &caller, &r)?;
    let mut rows = st.rt.store.list_cases(&query).await?;
    let next = (rows.len() > r.page_size as usize).then(|| {
        rows.truncate(r.page_size as usize);
        let last = rows.last().expect("a full page");
        encode_token(
            &PageAfter {
                created_at: last.created_at,
                id: last.id.clone(),
            },
            &hash,
        )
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
    let (list, hash) = list_query(Kind::Jobs, &caller, &r)?;
    let query = JobListQuery {
        list,
        statuses: r.statuses.clone(),
        case_id: r.case_id.clone(),
    };
    let mut rows = st.rt.store.list_jobs(&query).await?;
    let next = (rows.len() > r.page_size as usize).then(|| {
        rows.truncate(r.page_size as usize);
        let last = &rows.last().expect("a full page").job;
        encode_token(
            &PageAfter {
                created_at: last.created_at,
                id: last.id.clone(),
            },
            &hash,
        )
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
    fn tokens_round_trip_and_refuse_tampering_and_other_filters() {
        let r = req(&[("label", "a:b"), ("status", "queued")], Kind::Jobs).unwrap();
        let h = query_hash(Kind::Jobs, "t1", &r);
        let after = PageAfter {
            created_at: 1_765_870_000_123,
            id: "job_0123".into(),
        };
        let t = encode_token(&after, &h);
        assert_eq!(decode_token(&t, &h).unwrap(), after);
        // Any changed character is refused.
        for i in 0..t.len() {
            let mut b = t.clone().into_bytes();
            b[i] = if b[i] == b'0' { b'1' } else { b'0' };
            let p = decode_token(std::str::from_utf8(&b).unwrap(), &h).unwrap_err();
            assert_eq!(
                (p.status, p.extensions["field"].as_str()),
                (422, Some("page_token"))
            );
        }
        for bad in ["", "zz", "00", &t[..t.len() - 2]] {
            assert!(decode_token(bad, &h).is_err(), "{bad}");
        }
        // Bound to the filters, the tenant and the listing.
        let other = req(&[("label", "a:c"), ("status", "queued")], Kind::Jobs).unwrap();
        for h2 in [
            query_hash(Kind::Jobs, "t1", &other),
            query_hash(Kind::Jobs, "t2", &r),
            query_hash(Kind::Cases, "t1", &r),
        ] {
            assert!(decode_token(&t, &h2)
                .unwrap_err()
                .detail
                .contains("other filters"));
        }
        // Filter order does not matter.
        let swapped = req(&[("status", "queued"), ("label", "a:b")], Kind::Jobs).unwrap();
        assert_eq!(query_hash(Kind::Jobs, "t1", &swapped), h);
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
