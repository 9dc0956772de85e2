//! The listings (`GET /v1/cases`, `GET /v1/jobs`) and client labels against the real server
//! (production mode, two tenants, SQLite): pages that stay whole while cases and jobs are
//! created between them, every filter, label validation with problems that say what to fix,
//! tokens that are positions (the next page under the request's filters, never another
//! tenant's items), and tenants kept apart.

mod common;

use common::*;
use serde_json::{json, Value};
use std::collections::BTreeSet;
use std::time::Duration;

const A: &str = "key-alpha-0123456789abcdef0123456789";
const B: &str = "key-beta-0123456789abcdef01234567890";

fn two_tenants() -> Server {
    let keys = format!("alpha:{},beta:{}", key_hash(A), key_hash(B));
    Server::start(&["--mode", "production"], &[("BONESET_API_KEYS", &keys)])
}

/// `tiny_case` with a `labels` part.
fn labelled(labels: &Value) -> Parts {
    let mut parts = tiny_case();
    parts.push(("labels".into(), serde_json::to_vec(labels).unwrap()));
    parts
}

async fn list(c: &reqwest::Client, s: &Server, key: &str, path: &str) -> Value {
    let (st, body) = get_json(c, s, Some(key), path).await;
    assert_eq!(st, 200, "{path}: {body}");
    body
}

fn ids(page: &Value) -> Vec<String> {
    page["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["id"].as_str().unwrap().to_string())
        .collect()
}

/// Every page of `path` (which has a query string), following `next_page_token`; `between`
/// runs after each page.
async fn pages(
    c: &reqwest::Client,
    s: &Server,
    key: &str,
    path: &str,
    mut between: impl AsyncFnMut(),
) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let mut token: Option<String> = None;
    loop {
        let url = match &token {
            Some(t) => format!("{path}&page_token={t}"),
            None => path.to_string(),
        };
        let page = list(c, s, key, &url).await;
        out.push(ids(&page));
        match page["next_page_token"].as_str() {
            Some(t) => token = Some(t.to_string()),
            None => return out,
        }
        between().await;
    }
}

async fn problem(c: &reqwest::Client, s: &Server, key: &str, path: &str) -> Value {
    let (st, body) = get_json(c, s, Some(key), path).await;
    assert_eq!(st, 422, "{path}: {body}");
    body
}

#[tokio::test]
async fn case_listings_page_filter_and_keep_tenants_apart() {
    let s = two_tenants();
    let c = client();
    let mut mine = Vec::new();
    for i in 0..7 {
        let site = if i % 2 == 0 { "north" } else { "south" };
        let l = json!({"site": site, "patient": format!("p-{i}")});
        mine.push(upload_ok(&c, &s, Some(A), &labelled(&l)).await);
    }
    let theirs = upload_ok(&c, &s, Some(B), &labelled(&json!({"site": "north"}))).await;

    let all = list(&c, &s, A, "/v1/cases?page_size=100").await;
    assert_eq!(all["next_page_token"], Value::Null);
    let listed = ids(&all);
    // Newest first: the reverse of the upload order (ties broken by id, so compare as sets
    // where two uploads share a millisecond, and check the order of the times).
    assert_eq!(
        listed.iter().cloned().collect::<BTreeSet<_>>(),
        mine.iter().cloned().collect::<BTreeSet<_>>(),
        "only the tenant's own cases"
    );
    let times: Vec<time::OffsetDateTime> = all["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| {
            let t = i["created_at"].as_str().unwrap();
            time::OffsetDateTime::parse(t, &time::format_description::well_known::Rfc3339).unwrap()
        })
        .collect();
    assert!(times.windows(2).all(|w| w[0] >= w[1]), "{times:?}");
    let item = &all["items"][0];
    assert_eq!(item["fragments"], json!(["a", "b"]));
    assert_eq!(item["fragment_count"], 2);
    assert_eq!(
        item["links"]["self"],
        format!("/v1/cases/{}", item["id"].as_str().unwrap())
    );
    assert_eq!(
        ids(&list(&c, &s, B, "/v1/cases").await),
        vec![theirs.clone()]
    );

    // The case document carries the labels too.
    let (_, doc) = get_json(&c, &s, Some(A), &format!("/v1/cases/{}", mine[3])).await;
    assert_eq!(doc["labels"], json!({"site": "south", "patient": "p-3"}));

    // Pages of 2 with a case uploaded after each page: every case that existed before comes
    // once, in the order of the full listing; the new ones (newer) in none of the pages.
    let mut added = Vec::new();
    let paged = pages(&c, &s, A, "/v1/cases?page_size=2", async || {
        added.push(upload_ok(&c, &s, Some(A), &tiny_case()).await);
    })
    .await;
    assert_eq!(paged.len(), 4);
    assert!(paged.iter().all(|p| p.len() <= 2));
    assert_eq!(paged.concat(), listed);
    assert_eq!(added.len(), 3);
    let now = ids(&list(&c, &s, A, "/v1/cases?page_size=100").await);
    assert_eq!(now.len(), 10);
    assert_eq!(&now[3..], &listed[..], "the new ones are the newest");

    // Labels: all must match; values match exactly; another tenant's labels find nothing.
    let north = ids(&list(&c, &s, A, "/v1/cases?label=site:north").await);
    let want: Vec<String> = listed
        .iter()
        .filter(|id| mine.iter().position(|m| m == *id).unwrap() % 2 == 0)
        .cloned()
        .collect();
    assert_eq!(north, want);
    assert_eq!(
        ids(&list(&c, &s, A, "/v1/cases?label=site:north&label=patient:p-4").await),
        vec![mine[4].clone()]
    );
    assert!(ids(&list(&c, &s, A, "/v1/cases?label=site:north&label=patient:p-3").await).is_empty());
    assert!(ids(&list(&c, &s, A, "/v1/cases?label=site:nort").await).is_empty());
    assert_eq!(
        ids(&list(&c, &s, B, "/v1/cases?label=site:north").await),
        vec![theirs.clone()]
    );

    // Creation time: `created_after` includes its instant, `created_before` excludes it.
    let at = all["items"][2]["created_at"].as_str().unwrap().to_string();
    let enc = |t: &str| t.replace('+', "%2B");
    let after = ids(&list(
        &c,
        &s,
        A,
        &format!("/v1/cases?created_after={}&page_size=100", enc(&at)),
    )
    .await);
    assert!(after.contains(&listed[2]) && !after.contains(&listed[6]));
    assert!(
        after.len() >= 6,
        "the three added later and the three newest of the first seven"
    );
    let before = ids(&list(&c, &s, A, &format!("/v1/cases?created_before={}", enc(&at))).await);
    assert!(!before.contains(&listed[2]) && before.contains(&listed[6]));
    assert_eq!(after.len() + before.len(), 10);
    // An unencoded `+` offset (a space once decoded) is read as meant.
    let (st, _) = get_json(
        &c,
        &s,
        Some(A),
        "/v1/cases?created_after=2026-01-01T00:00:00+01:00",
    )
    .await;
    assert_eq!(st, 200);

    // Tokens are positions: the next page under the request's own filters, never another
    // tenant's items, and only tokens of this listing's form.
    let first = list(&c, &s, A, "/v1/cases?page_size=2&label=site:north").await;
    let token = first["next_page_token"].as_str().unwrap().to_string();
    let next = list(
        &c,
        &s,
        A,
        &format!("/v1/cases?page_size=3&label=site:north&page_token={token}"),
    )
    .await;
    assert_eq!(
        ids(&next),
        want[2..].to_vec(),
        "page size may change between pages"
    );
    // Without the label filter: every case of the tenant older than the position.
    let pos = listed.iter().position(|i| *i == want[1]).unwrap();
    let unfiltered = ids(&list(
        &c,
        &s,
        A,
        &format!("/v1/cases?page_size=100&page_token={token}"),
    )
    .await);
    assert_eq!(unfiltered, listed[pos + 1..].to_vec());
    // Another tenant's token is a position in its own listing: none of A's cases.
    let theirs_after = ids(&list(
        &c,
        &s,
        B,
        &format!("/v1/cases?page_size=100&page_token={token}"),
    )
    .await);
    assert!(
        theirs_after.iter().all(|i| !listed.contains(i)),
        "another tenant's cases leaked: {theirs_after:?}"
    );
    assert!(
        theirs_after.iter().all(|i| *i == theirs),
        "{theirs_after:?}"
    );
    let (at, id) = token.split_once('-').unwrap();
    for bad in [
        format!("{at}-job_{}", &id[5..]),
        format!("{at}x-{id}"),
        format!("0{at}-{id}"),
        format!("{at}-{}", &id[..id.len() - 1]),
        id.to_string(),
    ] {
        let p = problem(&c, &s, A, &format!("/v1/cases?page_token={bad}")).await;
        assert_eq!(p["field"], "page_token", "{bad}: {p}");
    }
    for (q, field) in [
        ("page_size=0", "page_size"),
        ("page_size=101", "page_size"),
        ("page_size=x", "page_size"),
        ("label=Site:north", "label"),
        ("label=site", "label"),
        ("created_after=yesterday", "created_after"),
        ("status=queued", "status"),
        ("sort=asc", "sort"),
    ] {
        let p = problem(&c, &s, A, &format!("/v1/cases?{q}")).await;
        assert_eq!(p["field"], field, "{q}: {p}");
        assert_eq!(p["type"], "urn:boneset:problem:validation-failed");
    }
    let (st, _) = get_json(&c, &s, None, "/v1/cases").await;
    assert_eq!(st, 401);
}

#[tokio::test]
async fn labels_are_validated_with_problems_that_say_what_to_fix() {
    let s = two_tenants();
    let c = client();
    let many: serde_json::Map<String, Value> =
        (0..17).map(|i| (format!("k{i}"), json!("v"))).collect();
    for (labels, says) in [
        (json!({"Patient": "p-1"}), "contains `P`"),
        (json!({"": "p-1"}), "is empty"),
        (json!({"k".repeat(64): "v"}), "too long"),
        (json!({"patient": 17}), "must be a string"),
        (json!({"patient": "x".repeat(256)}), "256 characters"),
        (json!({"patient": "a\u{7}b"}), "control character"),
        (json!(["patient"]), "must be a JSON object"),
        (Value::Object(many.clone()), "17 labels"),
    ] {
        let r = upload(&c, &s, Some(A), &labelled(&labels)).await;
        assert_eq!(r.status(), 422);
        let p: Value = r.json().await.unwrap();
        assert_eq!(
            (&p["field"], &p["part"]),
            (&json!("labels"), &json!("labels")),
            "{p}"
        );
        assert!(
            p["detail"].as_str().unwrap().contains(says),
            "{labels}: {p}"
        );

        let case_id = upload_ok(&c, &s, Some(B), &tiny_case()).await;
        let r = create_job(
            &c,
            &s,
            Some(B),
            &json!({"case_id": case_id, "labels": labels}),
            None,
        )
        .await;
        assert_eq!(r.status(), 422);
        let p: Value = r.json().await.unwrap();
        assert_eq!(p["field"], "labels", "{p}");
        assert!(
            p["detail"].as_str().unwrap().contains(says),
            "{labels}: {p}"
        );
    }
    let case_id = upload_ok(&c, &s, Some(B), &tiny_case()).await;
    let r = create_job(
        &c,
        &s,
        Some(B),
        &json!({"case_id": case_id, "labels": null}),
        None,
    )
    .await;
    assert_eq!(r.status(), 422, "null is not an object of labels");
    let mut parts = tiny_case();
    parts.push(("labels".into(), b"{not json".to_vec()));
    let r = upload(&c, &s, Some(A), &parts).await;
    assert_eq!(r.status(), 422);
    let p: Value = r.json().await.unwrap();
    assert!(p["detail"].as_str().unwrap().contains("JSON object"), "{p}");
    // Nothing of a refused upload or job was stored.
    assert!(ids(&list(&c, &s, A, "/v1/cases").await).is_empty());
    assert!(ids(&list(&c, &s, B, "/v1/jobs").await).is_empty());
    // The bounds themselves are accepted: 16 labels, 63-character keys, 255-character values.
    let full: serde_json::Map<String, Value> = (0..16)
        .map(|i| (format!("{i:0>63}"), json!("é".repeat(255))))
        .collect();
    let id = upload_ok(&c, &s, Some(A), &labelled(&Value::Object(full.clone()))).await;
    let (_, doc) = get_json(&c, &s, Some(A), &format!("/v1/cases/{id}")).await;
    assert_eq!(doc["labels"], Value::Object(full));
}

#[tokio::test]
async fn job_listings_summarise_filter_and_page() {
    let s = two_tenants();
    let c = client();
    let tiny = upload_ok(&c, &s, Some(A), &tiny_case()).await;
    let phantom = upload_ok(&c, &s, Some(A), &phantom_case(5)).await;
    let theirs = upload_ok(&c, &s, Some(B), &tiny_case()).await;
    let mut jobs = Vec::new();
    for i in 0..5 {
        let body =
            json!({"case_id": tiny, "labels": {"batch": if i % 2 == 0 { "even" } else { "odd" }}});
        let r = create_job(&c, &s, Some(A), &body, None).await;
        assert_eq!(r.status(), 202);
        let j: Value = r.json().await.unwrap();
        assert_eq!(j["labels"]["batch"], body["labels"]["batch"]);
        jobs.push(j["id"].as_str().unwrap().to_string());
    }
    let r = create_job(
        &c,
        &s,
        Some(A),
        &json!({"case_id": phantom, "labels": {"batch": "real"}}),
        None,
    )
    .await;
    let good = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let foreign = job_ok(&c, &s, Some(B), &theirs).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    for id in jobs.iter().chain([&good]) {
        wait_job(&c, &s, Some(A), id, Duration::from_secs(180), terminal).await;
    }
    wait_job(&c, &s, Some(B), &foreign, Duration::from_secs(60), terminal).await;

    let all = list(&c, &s, A, "/v1/jobs?page_size=100").await;
    let listed = ids(&all);
    let mut expected: Vec<String> = jobs.clone();
    expected.push(good.clone());
    assert_eq!(
        listed.iter().cloned().collect::<BTreeSet<_>>(),
        expected.iter().cloned().collect::<BTreeSet<_>>(),
        "only the tenant's own jobs"
    );
    assert_eq!(listed[0], good, "newest first");
    assert_eq!(
        ids(&list(&c, &s, B, "/v1/jobs").await),
        vec![foreign.clone()]
    );

    // The summary of the succeeded job agrees with its result document.
    let item = &all["items"][0];
    assert_eq!(item["status"], "succeeded", "{item}");
    let (_, result) = get_json(&c, &s, Some(A), &format!("/v1/jobs/{good}/result")).await;
    let best = &result["solutions"][0];
    let warnings =
        best["warnings"].as_array().unwrap().len() + result["warnings"].as_array().unwrap().len();
    assert_eq!(item["best"]["rank"], best["rank"]);
    assert_eq!(item["best"]["frem"], best["frem"]);
    assert_eq!(item["best"]["warnings"], warnings);
    assert_eq!(item["links"]["result"], format!("/v1/jobs/{good}/result"));
    assert_eq!(item["labels"], json!({"batch": "real"}));
    assert_eq!(item["progress"], 1.0);
    assert!(item["finished_at"].is_string());
    // The tiny cases cannot be reconstructed: failed, no best solution.
    for it in all["items"].as_array().unwrap().iter().skip(1) {
        assert_eq!(
            (it["status"].as_str(), &it["best"]),
            (Some("failed"), &Value::Null),
            "{it}"
        );
    }
    let (_, doc) = get_json(&c, &s, Some(A), &format!("/v1/jobs/{}", jobs[1])).await;
    assert_eq!(doc["labels"], json!({"batch": "odd"}));

    // Filters: status (any of), case, labels, together; another tenant's case lists nothing.
    assert_eq!(
        ids(&list(&c, &s, A, "/v1/jobs?status=succeeded").await),
        vec![good.clone()]
    );
    assert_eq!(
        ids(&list(
            &c,
            &s,
            A,
            "/v1/jobs?status=succeeded&status=failed&page_size=100"
        )
        .await),
        listed
    );
    assert!(ids(&list(&c, &s, A, "/v1/jobs?status=queued&status=running").await).is_empty());
    assert_eq!(
        ids(&list(&c, &s, A, &format!("/v1/jobs?case_id={phantom}")).await),
        vec![good.clone()]
    );
    let even = ids(&list(
        &c,
        &s,
        A,
        &format!("/v1/jobs?case_id={tiny}&label=batch:even&status=failed"),
    )
    .await);
    let want: Vec<String> = listed
        .iter()
        .filter(|id| {
            jobs.iter()
                .position(|j| j == *id)
                .is_some_and(|i| i % 2 == 0)
        })
        .cloned()
        .collect();
    assert_eq!(even, want);
    assert!(ids(&list(&c, &s, A, &format!("/v1/jobs?case_id={theirs}")).await).is_empty());
    assert!(ids(&list(&c, &s, B, &format!("/v1/jobs?case_id={tiny}")).await).is_empty());
    assert!(ids(&list(&c, &s, B, "/v1/jobs?label=batch:even").await).is_empty());
    let p = problem(&c, &s, A, "/v1/jobs?status=done").await;
    assert_eq!(p["field"], "status");

    // Pages of 2 with a job created after each page: none twice, none missed.
    let mut added = Vec::new();
    let paged = pages(&c, &s, A, "/v1/jobs?page_size=2", async || {
        added.push(
            job_ok(&c, &s, Some(A), &tiny).await["id"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    })
    .await;
    assert_eq!(paged.concat(), listed);
    assert_eq!(added.len(), 2);
    let now = ids(&list(&c, &s, A, "/v1/jobs?page_size=100").await);
    assert_eq!(now.len(), 8);
    assert_eq!(&now[2..], &listed[..]);
}
