"""Schemathesis hooks for CI (SCHEMATHESIS_HOOKS=schemathesis_hooks, PYTHONPATH=.ci).

The Idempotency-Key of POST /v1/jobs binds a key to one request body: the same key with
another body is 422 `idempotency-key-reused`, as draft-ietf-httpapi-idempotency-key-header
says, and a schema cannot express a rule across requests. Schemathesis reuses the few keys
it generates with many bodies; a real client makes one key per request. So each valid key is
suffixed with a digest of the body: the same body keeps the same key (replays are still
exercised), another body gets another key. Keys the schema rejects are left alone, so the
negative tests still send them.
"""

import hashlib
import json
import re

import schemathesis

VALID_KEY = re.compile(r"^[\x21-\x7e]{1,255}$")


@schemathesis.hook
def before_call(ctx, case, **kwargs):
    headers = case.headers or {}
    key = headers.get("Idempotency-Key")
    if not isinstance(key, str) or not VALID_KEY.match(key):
        return
    body = json.dumps(case.body, sort_keys=True, default=repr)
    digest = hashlib.sha256(body.encode()).hexdigest()[:16]
    headers["Idempotency-Key"] = f"{key[:200]}-{digest}"
    case.headers = headers
