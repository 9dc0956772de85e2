#!/usr/bin/env bash
# kill -9 at random moments, many times: tests/kill_trials.rs with N kills per backend
# (default 1000; CI runs 20 as part of `cargo test`). SQLite: one server; PostgreSQL: three
# replicas on a fresh database of the server on 127.0.0.1:5432 (BONESET_TEST_POSTGRES_URL to
# use another). Prints each backend's figures: kills, acknowledged cases and jobs, lost (the
# test fails on any), repeated webhook sends, worst restart-to-ready time.
#
#   scripts/kill-trials.sh [N]        # about 25 min for 1000 of each on 2 cores
set -euo pipefail
cd "$(dirname "$0")/.."
N="${1:-1000}"
BONESET_REQUIRE_POSTGRES=1 BONESET_KILL_TRIALS="$N" \
    cargo test --test kill_trials -- --nocapture --test-threads 1 2>&1 |
    grep -v '^{"timestamp' | grep -E 'kills|^test |test result|panicked|SKIPPED'
